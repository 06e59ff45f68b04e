"""The code's own structure: no module reaches into another's private names, no import
circle, and docs/architecture.md names every module."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("palpation", "maps", "stage", "estimator", "benchmarks")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = f.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def _imports(name: str, path: Path):
    """(module imported, names taken from it, line) for every import in the file, anywhere
    in it (function-level imports too), relative ones resolved."""
    is_pkg = path.name == "__init__.py"
    here = name.split(".") if is_pkg else name.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, [], node.lineno
        elif isinstance(node, ast.ImportFrom):
            base = here[:len(here) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            yield mod, [a.name for a in node.names], node.lineno


def test_no_module_imports_another_modules_private_names():
    mods = _modules()
    bad = []
    for name, path in mods.items():
        for mod, names, line in _imports(name, path):
            if mod == "__future__" or mod.split(".")[0] not in PACKAGES:
                continue
            for n in names:
                if not n.startswith("_") or n.startswith("__"):
                    continue
                if f"{mod}.{n}" in mods and mod.split(".")[0] == name.split(".")[0]:
                    continue   # a private module of the same package (estimator._core)
                bad.append(f"{path.relative_to(ROOT)}:{line}: from {mod} import {n}")
    assert not bad, "\n".join(bad)


def test_no_import_circle():
    mods = _modules()
    graph = {}
    for name, path in mods.items():
        deps = set()
        for mod, names, _ in _imports(name, path):
            for target in [mod] + [f"{mod}.{n}" for n in names]:
                if target in mods and target != name and not name.startswith(target + "."):
                    deps.add(target)   # (a package's own __init__, which runs first anyway, is no edge)
        graph[name] = deps
    state, stack, circles = {}, [], []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                circles.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2
    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not circles, "\n".join(" -> ".join(c) for c in circles)


def test_the_architecture_page_names_every_module():
    page = (ROOT / "docs" / "architecture.md").read_text()
    missing = [f"{n}" for n in _modules() if not n.startswith("benchmarks") and "." in n
               and f"`{n.split('.')[-1]}`" not in page and f"`{n}`" not in page]
    assert not missing, missing


def test_one_atomic_write_replaces_every_file():
    """Every file the product replaces (scan files, figures, PDFs, CSVs, copies) is renamed
    into place by ``maps.outputs.install`` alone: one set of guarantees (fsync, mode and
    owner, signals held, directory fsync'd)."""
    import re
    renames = []
    for name, path in _modules().items():
        text = Path(path).read_text()
        for m in re.finditer(r"\bos\.(replace|rename)\(|\.rename\(|shutil\.move\(", text):
            renames.append((name, text[:m.start()].count("\n") + 1))
    assert [n for n, _ in renames] == ["maps.outputs"], renames


def test_the_scan_files_interface_lists_every_public_name():
    """``maps.scanfile`` passes on its neighbours' names (errors, path, lock) beside its
    own: its ``__all__`` names every public name it defines, and each it lists exists."""
    import maps.scanfile as sf
    tree = ast.parse((ROOT / "maps" / "scanfile.py").read_text())
    own = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    own |= {t.id for n in tree.body if isinstance(n, ast.Assign) for t in n.targets if isinstance(t, ast.Name)}
    own |= {n.target.id for n in tree.body if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)}
    public = {n for n in own if not n.startswith("_")}
    assert public <= set(sf.__all__), sorted(public - set(sf.__all__))
    assert all(hasattr(sf, n) for n in sf.__all__), [n for n in sf.__all__ if not hasattr(sf, n)]


def test_every_package_is_installed():
    """A wheel holds the packages pyproject lists, not what the tree holds (the tests run
    from the tree, so a package left out passes them and fails on install): every folder
    with an ``__init__.py`` in the four packages is listed."""
    import tomllib
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(f.parent.relative_to(ROOT).parts) for pkg in PACKAGES if pkg != "benchmarks"
             for f in (ROOT / pkg).rglob("__init__.py")}
    assert found <= listed, sorted(found - listed)

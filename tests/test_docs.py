"""The documentation: the README and its docs/ pages. Every link resolves, every command
shown is one the CLI has (with the options it names), the command reference names every
option, and every example command runs (the README's tour in order, then the pages'
examples on its files)."""
import argparse
import glob
import re
import shlex
from pathlib import Path

import pytest

from tests.helpers import cli

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
#: examples that need the bench (a GRBL stage and LC3 load cells on serial ports)
NEEDS_THE_BENCH = {"palpation hardware check bench.toml", "palpation calibrate loadcells bench.toml",
                   "palpation scan bench.toml -o strip.h5"}


def slug(heading: str) -> str:
    """A heading's anchor as GitHub makes it."""
    t = heading.strip().lstrip("#").strip().lower()
    return re.sub(r"[^\w\- ]", "", t).replace(" ", "-")


def _prose_and_fences(text: str):
    """(prose lines, fenced lines) of a markdown page."""
    prose, fenced, fence = [], [], False
    for line in text.split("\n"):
        if line.startswith("```"):
            fence = not fence
            continue
        (fenced if fence else prose).append(line)
    return prose, fenced


def anchors(path: Path) -> set[str]:
    prose, _ = _prose_and_fences(path.read_text())
    return {slug(line) for line in prose if line.startswith("#")}


def commands(path: Path) -> list[str]:
    """Every ``palpation ...`` a page shows: its fenced lines and its inline code."""
    prose, fenced = _prose_and_fences(path.read_text())
    out = [line.strip() for line in fenced if line.strip().startswith("palpation ")]
    for line in prose:
        out += re.findall(r"`(palpation [^`]*)`", line)
    return out


def is_synopsis(command: str) -> bool:
    """A usage line (options in brackets, alternatives, placeholders such as SCAN.h5),
    not an example to run."""
    return bool(re.search(r"\[|\||\.\.\.|\b[A-Z][A-Z0-9_]*(\.[a-z0-9]+)?\b", command))


def _parsers():
    """{"detect": parser, "import probing": parser, ...} of the CLI."""
    from palpation.cli import build_parser

    def subs(parser, prefix=""):
        out = {}
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    inner = subs(sub, f"{prefix}{name} ")
                    out.update(inner if inner else {f"{prefix}{name}": sub})
        return out
    return subs(build_parser())


def _command_of(words: list[str], parsers) -> str | None:
    for n in (2, 1):
        name = " ".join(words[1:1 + n])
        if name in parsers:
            return name
    return None


def test_the_readme_is_a_front_page_linking_every_docs_page():
    readme = (ROOT / "README.md").read_text()
    assert len(readme) < 15_000, len(readme)   # the reference lives in docs/
    assert "## Quick start" in readme and "## A tour" in readme and "## Commands" in readme
    for page in (ROOT / "docs").glob("*.md"):
        assert f"](docs/{page.name})" in readme, page.name


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_link_and_picture_resolves(page):
    for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
        if re.match(r"[a-z]+://", target):
            continue
        file, _, anchor = target.partition("#")
        dest = (page.parent / file).resolve() if file else page
        assert dest.exists(), (page.name, target)
        if anchor:
            assert anchor in anchors(dest), (page.name, target)


def test_every_command_shown_is_the_clis_with_the_options_it_has():
    parsers = _parsers()
    for page in PAGES:
        for c in commands(page):
            words = c.replace("\\|", "|").split()
            name = _command_of(words, parsers)
            if name is None and any(w.split("|")[0] in {n.split()[0] for n in parsers} for w in words[1:2]):
                continue   # "calibrate kinematics|loadcells|forces ...": the group, its members below
            assert name is not None, (page.name, c)
            known = {s for a in parsers[name]._actions for s in a.option_strings}
            for flag in re.findall(r"(?<![\w-])(--?[a-z][\w-]*)", c):
                assert flag in known, (page.name, c, flag)


def test_the_command_reference_names_every_option():
    text = (ROOT / "docs" / "commands.md").read_text()
    for name, parser in _parsers().items():
        assert f"palpation {name}" in text or name.split()[0] in ("calibrate",), name
        for a in parser._actions:
            names = [s for s in a.option_strings if s not in ("-h", "--help", "--debug")]
            if names:   # its long or its short name
                assert any(re.search(rf"(?<![\w-]){re.escape(n)}(?![\w-])", text) for n in names), (name, names)


def _run(command: str, cwd: Path):
    words = shlex.split(command)[1:]
    expanded = []
    for w in words:   # the shell's globbing
        hits = sorted(glob.glob(str(cwd / w))) if any(ch in w for ch in "*?") else []
        expanded += [str(Path(h).relative_to(cwd)) for h in hits] or [w]
    return cli(*expanded, cwd=cwd, timeout=300)


def _tour() -> list[str]:
    readme = (ROOT / "README.md").read_text()
    return readme.split("## A tour", 1)[1].split("```", 2)[1].strip().splitlines()


@pytest.mark.heavy
def test_the_tour_runs_in_order(tmp_path):
    """The README's tour, each command on the files the ones before made: the demo at its
    own size (the default job's scan and the import of its records are most of the time)."""
    tour = _tour()
    assert len(tour) >= 10
    for command in tour:
        r = _run(command, tmp_path)
        assert r.returncode == 0, (command, r.stderr)
    assert (tmp_path / "demo_report.pdf").read_bytes().startswith(b"%PDF")


def test_every_pages_example_runs(tmp_path, small_scan):
    """The pages' other examples, on the files they name: the bench's config from the
    hardware page, and scan files (the small test job's; the tour's own commands run in
    test_the_tour_runs_in_order)."""
    hardware = (ROOT / "docs" / "hardware.md").read_text()
    bench = next(b for b in hardware.split("```")[1::2] if "bench.toml" in b.split("\n", 2)[1])
    (tmp_path / "bench.toml").write_text(bench.split("\n", 1)[1])
    small_scan(tmp_path / "strip.h5")
    (tmp_path / "runs").mkdir()
    for k in (1, 2):
        small_scan(tmp_path / "runs" / f"run{k}.h5")
    parsers = _parsers()
    tour = set(_tour())
    ran, skipped = set(), set()
    for page in PAGES:
        for command in commands(page):
            words = command.split()
            if is_synopsis(command) or command in tour or command in ran:
                continue
            if len(words) == 2 and words[1] not in ("config",):
                assert words[1] in parsers or any(n.startswith(words[1] + " ") for n in parsers), command
                continue   # the command's name in prose
            if command in NEEDS_THE_BENCH:
                skipped.add(command)
                continue
            r = _run(command, tmp_path)
            assert r.returncode == 0, (page.name, command, r.stderr)
            ran.add(command)
    assert skipped == NEEDS_THE_BENCH   # none of them vanished from the pages unnoticed
    assert len(ran) > 4

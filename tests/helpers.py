import os
import subprocess
import sys
import textwrap
from pathlib import Path

SMALL = """
[scan]
x_mm = [4.0, 20.0]
y_mm = [4.0, 14.0]

[sim]
seed = 7
time_scale = {time_scale}

[sim.phantom]
size_mm = [24.0, 18.0, 15.0]

[[sim.phantom.inclusions]]
center_mm = [12.0, 9.0]
diameter_mm = 8.0
depth_mm = 0.5
"""


def _sections(text):
    out, cur = {}, None
    for line in textwrap.dedent(text).splitlines():
        if line.startswith("["):
            cur = line.strip()
            if cur.startswith("[[") or cur not in out:
                out.setdefault(cur, [])
            continue
        if cur is not None and line.strip():
            out[cur].append(line)
    return out


def _merge(base: dict, extra: str) -> dict:
    """``extra``'s keys added to (or replacing) the sections of ``base``."""
    for sec, lines in _sections(extra).items():
        keys = {ln.split("=")[0].strip() for ln in lines if "=" in ln}
        kept = [ln for ln in base.get(sec, []) if ln.split("=")[0].strip() not in keys]
        base[sec] = kept + [ln for i, ln in enumerate(lines)
                            if "=" not in ln or ln.split("=")[0].strip() not in
                            {x.split("=")[0].strip() for x in lines[i + 1:] if "=" in x}]
    return base


def small_config(tmp_path: Path, time_scale=0.0, extra="", name="job.toml") -> Path:
    """The small test job, with ``extra``'s keys added to (or replacing) its sections
    (a key given twice in ``extra``: the later one)."""
    base = _merge(_sections(SMALL.format(time_scale=time_scale)), extra)
    if not extra.strip().startswith("[") and extra.strip():
        base.setdefault("[scan]", []).append(extra)  # malformed on purpose
    text = "\n".join(f"{sec}\n" + "\n".join(lines) + "\n" for sec, lines in base.items())
    p = tmp_path / name
    p.write_text(text)
    return p


def cli(*args, cwd=None, timeout=120, **kw):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "palpation", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout, env=env, **kw)


def popen(*args, cwd=None):
    return subprocess.Popen([sys.executable, "-m", "palpation", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=cwd)


#: what a scan writes to stderr off a terminal besides errors: its plan line and progress lines
PROGRESS = ("Scanning ", "progress: ")


def one_line_error(r, code=2):
    """The one error line of a failed command (a scan's progress lines in a log aside)."""
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.strip().splitlines() if not ln.startswith(PROGRESS)]
    assert len(lines) == 1 and lines[0].startswith("palpation: error: "), r.stderr
    assert "Traceback" not in r.stderr
    return lines[0]

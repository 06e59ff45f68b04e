import contextlib
import io
import logging
import os
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

from palpation.testing import SMALL_JOB as SMALL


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


#: the warning filters of a fresh interpreter (``python -m palpation``), which pytest's
#: own replace: a command run in-process shows what it would show from a shell
_FRESH_FILTERS = (("default", DeprecationWarning, "__main__"), ("ignore", DeprecationWarning, None),
                  ("ignore", PendingDeprecationWarning, None), ("ignore", ImportWarning, None),
                  ("ignore", ResourceWarning, None))


class _Timeout(BaseException):
    """Raised in the command when its time is up (a BaseException: no handler of the
    command's own takes it for an error of the command)."""


def cli(*args, cwd=None, timeout=120, input=""):
    """``palpation ARGS...`` run in this process through ``cli.main`` (no interpreter to
    start: a command's own time only), as ``subprocess.run`` would report it: returncode,
    stdout, stderr. ``cwd``: the working folder during the command; ``timeout``: seconds
    (SIGALRM) after which the test fails; ``input``: its stdin (never a terminal).
    Signals, kill -9 and locks held by another process need a process: ``popen``."""
    from palpation.cli import main

    argv = [str(a) for a in args]
    out, err = io.StringIO(), io.StringIO()
    here = os.getcwd()
    handlers = list(logging.getLogger().handlers)

    def expire(signum, frame):
        raise _Timeout

    old_alarm = signal.signal(signal.SIGALRM, expire)
    old_stdin = sys.stdin
    try:
        if cwd is not None:
            os.chdir(cwd)
        sys.stdin = io.StringIO(input)
        with warnings.catch_warnings(), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            warnings.resetwarnings()
            for action, category, module in reversed(_FRESH_FILTERS):
                warnings.filterwarnings(action, category=category, module=module or "")
            signal.setitimer(signal.ITIMER_REAL, timeout)
            try:
                code = main(argv)
            except SystemExit as exc:   # argparse's usage errors and --help
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
    except _Timeout:
        raise subprocess.TimeoutExpired(["palpation", *argv], timeout, out.getvalue(), err.getvalue()) from None
    finally:
        signal.signal(signal.SIGALRM, old_alarm)
        sys.stdin = old_stdin
        os.chdir(here)
        root = logging.getLogger()
        for h in root.handlers[:]:   # --debug's basicConfig: its handler writes to this call's stderr
            if h not in handlers:
                root.removeHandler(h)
    return subprocess.CompletedProcess(["palpation", *argv], code, out.getvalue(), err.getvalue())


def _default_sigint():
    # a suite started in the background (nohup, &) ignores SIGINT, and a child inherits
    # that: Python then installs no KeyboardInterrupt handler, and a test's Ctrl+C is lost
    import signal
    signal.signal(signal.SIGINT, signal.SIG_DFL)


ROOT = Path(__file__).resolve().parent.parent


def popen(*args, cwd=None, pause=None):
    """``palpation ARGS`` in a process of its own (stdout, stderr: text pipes). ``pause``
    ("rows=N[,M...]", "made=N", "h5=N"): the process stops itself (SIGSTOP) there, exactly
    (tests/paused.py); ``stopped(p)`` waits for that, SIGCONT lets it go on."""
    head = [sys.executable, "-m", "palpation"] if pause is None else [sys.executable, "-m", "tests.paused", pause]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, (str(ROOT), os.environ.get("PYTHONPATH")))))
    return subprocess.Popen([*head, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=cwd, env=env, preexec_fn=_default_sigint)


def stopped_or_ended(p, timeout=120) -> bool:
    """Wait until the process ``p`` (``popen(..., pause=...)``) has stopped itself at its
    pause (True) or ended (False; reaped: ``p.returncode`` is set). ``timeout``: seconds
    (SIGALRM) after which the test fails (a pause the command never reached)."""
    def expire(signum, frame):
        raise _Timeout

    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        _, status = os.waitpid(p.pid, os.WUNTRACED)
    except _Timeout:
        raise AssertionError(f"the command neither reached its pause nor ended in {timeout} s") from None
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    if os.WIFSTOPPED(status):
        return True
    p.returncode = os.waitstatus_to_exitcode(status)   # reaped here: Popen must not wait for it again
    return False


def stopped(p, timeout=120):
    """Wait until the process ``p`` (``popen(..., pause=...)``) has stopped itself at its
    pause; its end before that fails the test with its output."""
    if not stopped_or_ended(p, timeout):
        out, err = p.communicate()
        raise AssertionError(f"the command ended (exit {p.returncode}) before its pause: {out}{err}")


def go_on(p):
    """Let a process stopped at its pause (``stopped``) go on."""
    os.kill(p.pid, signal.SIGCONT)


#: what a scan writes to stderr off a terminal besides errors: its plan line and progress lines
PROGRESS = ("Scanning ", "progress: ")


def one_line_error(r, code=2):
    """The one error line of a failed command (a scan's progress lines in a log aside)."""
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.strip().splitlines() if not ln.startswith(PROGRESS)]
    assert len(lines) == 1 and lines[0].startswith("palpation: error: "), r.stderr
    assert "Traceback" not in r.stderr
    return lines[0]


def assert_streamed_ramps(plan, stream):
    """A streamed sliding scan's readings (``scanfile.read_stream``) against its plan: each
    ramp's paired positions lie on its own stretch of its line (from 50 um before it: a
    ramp's first reading), and the path indented the planned span below the surface it
    followed (the deepest readings at depth_mm, the shallowest at depth_mm -
    modulation_mm): the planner never starved into a flattened path."""
    import numpy as np
    import pytest

    per, st = plan.ramps_per_line(), plan.settings
    ramp_len = st.speed_mm_s / (2 * st.modulation_hz)
    for row in np.unique(stream["ramp"]):
        ln = plan.lines[row // per]
        a = (stream["position"][stream["ramp"] == row, plan.axis] - ln.start_mm) * ln.direction
        j = row % per
        # (1e-9: a reading exactly at the ramp's end, which the simulated clock can give, is
        # on the ramp: (j + 1) * ramp_len rounds below it)
        assert a.min() >= j * ramp_len - 0.05 and (j == per - 1 or a.max() < (j + 1) * ramp_len + 1e-9), row
    deep = stream["position"][:, 2] - stream["followed_z"]
    assert np.percentile(deep, 99) == pytest.approx(st.depth_mm, abs=0.05)
    assert np.percentile(deep, 1) == pytest.approx(st.depth_mm - st.modulation_mm, abs=0.1)


#: the modules whose ``time`` an inline bench puts on its VirtualClock: the drivers and
#: their serial lines, the readings' timing, the sliding engine's and the rows' clock
_TIMED = ("stage.grbl", "stage.lc3", "stage._serial", "stage.base", "palpation.sliding", "palpation.jobs")


def inline_bench(monkeypatch, clock, grbl, lc3):
    """Join a FakeGrbl and a FakeLc3 made with ``clock`` (a stage.testing.VirtualClock) to
    the real drivers in this thread (``serve_inline``: no pty, no thread): the ports
    "inline://grbl" and "inline://lc3" of a config open them, and the drivers' time is
    ``clock``'s. The drivers' every exchange, retry, timeout and fault then happens as on
    the bench, but in simulated time: what they do does not depend on the machine's load,
    and a scan takes the computer's time, not the bench's. The load cells' reads run the
    stage up to their time first (a reading of the stage's position then). Returns the
    two port URLs."""
    import importlib

    import serial

    ports = {"inline://grbl": grbl.serve_inline(), "inline://lc3": lc3.serve_inline(devices=(grbl,))}
    real = serial.serial_for_url
    monkeypatch.setattr(serial, "serial_for_url",
                        lambda url, *a, **kw: ports[url] if url in ports else real(url, *a, **kw))
    fake_time = clock.module()
    for name in _TIMED:
        monkeypatch.setattr(importlib.import_module(name), "time", fake_time)
    return "inline://grbl", "inline://lc3"

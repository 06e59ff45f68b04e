"""The GRBL 1.1 firmware itself as a test peer: its PC build (grbl-sim) behind a
pseudo-terminal.

The fakes in ``stage.testing`` are models of the controller; this is the controller.
grbl-sim compiles the firmware's own sources (planner, segment preparation, stepper
interrupt, protocol, real-time commands) into a PC program that speaks GRBL on its
standard input and output. ``GrblSim`` runs it with both on the master side of a
pseudo-terminal, gives the driver the slave's path as its port, and reads the
program's step log for where the axes really are (``true_position``), so a test can
pair the firmware's motion with a simulated sample, and check what the driver was told
against what happened.

The build is not part of this distribution. Build it from the public sources of
gnea/grbl and grbl/grbl-sim (``make`` in grbl-sim inside grbl's source folder), with
two local changes: standard input read with read(2) rather than stdio (stdio holds
bytes back, so real-time characters such as ``?`` and 0x85 arrive late), and the step
log written whenever the position changes, flushed. Give the program's path as
``GrblSim(exe)`` or in the environment variable ``PALPATION_GRBL_SIM``.

Known differences from a board: the PC build reports every input pin as active
(``Pn:PXYZRHS``), and its clock is the host's: it simulates the AVR tick by tick, so
it runs slower than real time (about a quarter on an idle 2-core machine, less under
load), which to the driver looks like a feed override it is not told of.
"""
from __future__ import annotations

import atexit
import ctypes
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
import tty
from pathlib import Path

import numpy as np

#: the environment variable naming the grbl-sim program
ENV = "PALPATION_GRBL_SIM"

#: settings written on start: the bench's axes (steps/mm, max rates mm/min,
#: accelerations mm/s^2, travel mm), as ``stage.testing.GRBL_SETTINGS`` has them
BENCH_SETTINGS = {100: 800.0, 101: 800.0, 102: 1600.0, 110: 1500.0, 111: 1500.0, 112: 600.0,
                  120: 200.0, 121: 200.0, 122: 100.0, 130: 200.0, 131: 200.0, 132: 100.0}

# GRBL 1.1 real-time feed override commands (interface.md, "Real-time commands")
FEED_OV_RESET, FEED_OV_PLUS_10, FEED_OV_MINUS_10 = b"\x90", b"\x91", b"\x92"


def _child_setup(cpu):
    """In the child, before the program starts: be killed when the process that started
    it dies (Linux's PR_SET_PDEATHSIG), so a test run killed midway leaves no firmware
    spinning; and run on one core (``cpu``), see ``GrblSim``."""
    def setup():
        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))
        except (OSError, AttributeError):
            pass
        if cpu is not None and hasattr(os, "sched_setaffinity"):
            try:
                os.sched_setaffinity(0, {cpu})
            except OSError:
                pass
    return setup


def find_build(path: str | os.PathLike | None = None) -> Path | None:
    """The grbl-sim program: ``path``, else ``$PALPATION_GRBL_SIM``; None when neither
    is given. A path given that is not an executable file raises ValueError naming it."""
    given = path if path is not None else os.environ.get(ENV)
    if not given:
        return None
    exe = Path(given).expanduser()
    if not (exe.is_file() and os.access(exe, os.X_OK)):
        source = "the path given" if path is not None else f"${ENV}"
        raise ValueError(f"{source} {str(exe)!r} is not an executable grbl-sim build (grbl_sim.exe)")
    return exe


class GrblSim:
    """The firmware's PC build running behind a pseudo-terminal.

    Parameters
    ----------
    exe : path of ``grbl_sim.exe``.
    settings : {number: value} written with ``$N=value`` before the driver connects
        (default ``BENCH_SETTINGS``); they persist in the working folder's EEPROM.DAT.
    report_s : the step log's finest interval, simulated s.
    workdir : the program's working folder (default: a new temporary one, removed on
        ``close``).
    cpu : the one core the program runs on (default: the last one); None lets it run on
        any. grbl-sim runs the firmware's interrupt handlers in a second thread beside
        its main loop, so on two cores they truly run at once, which an AVR never does:
        a handler's save-and-restore of the interrupt flag (``sreg = SREG; cli(); ...;
        SREG = sreg``) racing the main loop's own can restore it cleared, and every
        interrupt, the stepper's first, stays off for good (the axes freeze in Run; only
        an EEPROM write's ``sei()`` turns them back on, and GRBL writes none while it
        moves). On one core the two threads interleave only where the scheduler switches
        them, and the race needs a switch inside a few instructions.

    record : keep every position of the step log (``trajectory()``).

    ``port`` is the path for the driver. ``true_position()`` is where the axes are, mm in
    machine coordinates, from the step log; ``log_lines`` counts its lines.
    """

    def __init__(self, exe, *, settings=None, report_s: float = 0.002, workdir=None, cpu: int | None = -1,
                 record: bool = False):
        self.exe = Path(exe)
        self.settings = dict(BENCH_SETTINGS if settings is None else settings)
        self.report_s = float(report_s)
        ncpu = os.cpu_count() or 1
        self.cpu = None if cpu is None else int(cpu) % ncpu
        self._own_dir = workdir is None
        self.workdir = Path(workdir) if workdir is not None else None
        self.port = None
        self.proc = None
        self._master = self._slave = None
        self._steps = np.zeros(3)
        self._sim_time = 0.0
        self.log_lines = 0
        self.record = bool(record)
        self._path: list[tuple[int, int, int]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._tail = None

    # -- life cycle -------------------------------------------------------------------
    def start(self, timeout_s: float = 20.0) -> str:
        """Start the program, write the settings, and return the port path."""
        if self.workdir is None:
            self.workdir = Path(tempfile.mkdtemp(prefix="grblsim-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        self._master, self._slave = master, slave
        self.port = os.ttyname(slave)
        log = self.workdir / "steps.out"
        log.write_text("")
        self.proc = subprocess.Popen([str(self.exe), "-n", "-r", f"{self.report_s:g}", "-s", str(log), "-b", os.devnull],
                                     stdin=master, stdout=master, stderr=subprocess.DEVNULL, cwd=self.workdir,
                                     start_new_session=True, preexec_fn=_child_setup(self.cpu))
        atexit.register(self.close)   # a program left running would spin a core
        self._tail = threading.Thread(target=self._follow, args=(log,), daemon=True, name="grblsim-steps")
        self._tail.start()
        try:
            self._configure(timeout_s)
        except BaseException:
            self.close()
            raise
        return self.port

    def _configure(self, timeout_s: float):
        """Wake the firmware and write ``settings``, each ``$N=value`` to its ``ok``."""
        import serial

        with serial.Serial(self.port, 115200, timeout=0.02) as ser:
            ser.write(b"\r\n\r\n")
            self._expect(ser, b"['$' for help]", timeout_s, "its banner")
            for k, v in sorted(self.settings.items()):
                ser.write(f"${k}={v:g}\n".encode())
                self._expect(ser, b"ok\r\n", timeout_s, f"'ok' to ${k}={v:g}")
            time.sleep(0.05)
            ser.reset_input_buffer()

    def _expect(self, ser, token: bytes, timeout_s: float, what: str):
        buf, deadline = b"", time.monotonic() + timeout_s
        while token not in buf:
            if self.proc.poll() is not None:
                raise RuntimeError(f"grbl-sim {self.exe} exited with code {self.proc.returncode} before {what}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"grbl-sim {self.exe} sent no {what} within {timeout_s:g} s; got {buf[-200:]!r}")
            buf += ser.read(256)

    def close(self):
        """Stop the program and remove its working folder (when it made one)."""
        self._stop.set()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5)
        if self._tail is not None:
            self._tail.join(timeout=2)
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        if self._own_dir and self.workdir is not None:
            shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self):
        if self.proc is None:
            self.start()
        return self

    def __exit__(self, *exc):
        self.close()

    # -- what happened ----------------------------------------------------------------
    def _follow(self, log: Path):
        """Read the step log as it grows: ``<sim time> <x>, <y>, <z>, <spindle>`` per line, in steps."""
        with open(log, "rb") as f:
            part = b""
            while not self._stop.is_set():
                chunk = f.read(65536)
                if not chunk:
                    time.sleep(0.0005)
                    continue
                part += chunk
                *lines, part = part.split(b"\n")
                for ln in lines:
                    fields = ln.replace(b",", b" ").split()
                    if len(fields) < 4 or ln.startswith(b"#"):
                        continue
                    try:
                        t, sx, sy, sz = float(fields[0]), int(fields[1]), int(fields[2]), int(fields[3])
                    except ValueError:
                        continue
                    with self._lock:
                        self._sim_time = t
                        self._steps = np.array([sx, sy, sz], float)
                        self.log_lines += 1
                        if self.record:
                            self._path.append((sx, sy, sz))

    def true_position(self) -> np.ndarray:
        """Where the axes are, mm (machine coordinates): the step counts over $100-$102."""
        with self._lock:
            steps = self._steps.copy()
        return steps / np.array([self.settings.get(100 + i, 250.0) for i in range(3)])

    def trajectory(self) -> np.ndarray:
        """Every position the step log gave (with ``record``), (n, 3) mm, machine coordinates."""
        with self._lock:
            steps = np.array(self._path, float).reshape(-1, 3)
        return steps / np.array([self.settings.get(100 + i, 250.0) for i in range(3)])

    @property
    def sim_time(self) -> float:
        """The firmware's own clock, s (slower than the host's)."""
        with self._lock:
            return self._sim_time

    # -- what a person at the machine does -------------------------------------------------
    def realtime(self, data: bytes):
        """Send real-time command bytes to the firmware, as a pendant would, beside the
        driver's own traffic (GRBL picks real-time bytes out of the stream anywhere)."""
        os.write(self._slave, data)   # what the slave side writes, the program reads

    def feed_override(self, percent: int):
        """Set the feed override (10-200 %, in steps of 10) with the real-time commands."""
        percent = int(percent)
        if percent % 10 or not 10 <= percent <= 200:
            raise ValueError(f"feed override must be 10-200 % in steps of 10, got {percent}")
        step = FEED_OV_PLUS_10 if percent > 100 else FEED_OV_MINUS_10
        # one at a time: the firmware keeps a flag per command, not a count, so the same
        # command twice before its main loop has seen the first counts once
        for b in [FEED_OV_RESET] + [step] * (abs(percent - 100) // 10):
            self.realtime(b)
            time.sleep(0.05)


def sample_under(sim: GrblSim, rig=None):
    """An LC3 fake whose readings are the simulated robot's touching a simulated sample
    where the firmware's axes truly are (``sim.true_position()``, machine coordinates):
    the firmware's motion paired with a sample. ``rig`` default: the paper's strip with
    its surface at stage Z = 10 mm. Returns (FakeLc3, SimRig); serve the fake with
    ``serve_pty()`` and close it after."""
    from .sim.phantom import Phantom
    from .sim.rig import SimRig, paper_probe_psi
    from .testing import FakeLc3

    rig = rig or SimRig(Phantom(), paper_probe_psi(), [-1, 0, 0], [0, 1, 0], 10.0)
    lock = threading.Lock()
    # the actuation lines' friction is Coulomb's while the stage slides one way: one draw
    # per continuous move (keyed by where it began, as the simulated stage's guarded moves
    # have it), a draw per dwell at rest
    track = {"last": None, "step": None, "t": 0.0, "from": None}

    def reading():
        with lock:
            p, now = sim.true_position(), time.monotonic()
            last, step = track["last"], track["step"]
            track["last"], track["t"], t_last = p, now, track["t"]
            if last is None or np.array_equal(p, last):       # at rest: the dwell's readings
                track["step"] = None
                if not np.array_equal(rig.position, p):
                    rig.moved(p)
                return rig.read(1)[0]
            d = p - last
            if step is None or now - t_last > 0.1 or float(d @ step) <= 0.0:   # a new move begins
                track["from"] = last
            track["step"] = d
            rig.moved(p, rig.path_readings(p[None], moving_from=track["from"])[0])
            return rig.read(1)[0]
    return FakeLc3(source=reading), rig

"""``palpation watch``: a live view of a scan file, running or finished.

The view only reads the file (read-only opens that take no lock, as ``info`` does), so
it never holds up the scan writing it; each refresh reopens the path, and a point's row
counts once its checksummed journal entry is complete. A scan that is no longer running
is drawn once."""
from __future__ import annotations

import contextlib
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .jobs import hms


@dataclass
class Snapshot:
    """What a scan file says at one moment.

    x, y : (n,) mm, the planned points; done : (n,) bool; stiffness : (n,) N/mm.
    order : indices of the finished points in the order they were taken.
    total : the points the scan will probe (an adaptive scan: at most this many).
    running : a live process is writing the file.
    status : the file's status as a user should read it.
    rate_pt_s : points per second over the last points (NaN before two), on the rig's
        clock, which the row times are (simulated seconds on the simulated rig).
    eta_s : seconds left at that rate, on the same clock (NaN when unknown).
    idle_s : wall seconds since the file was last written (NaN when unknown).
    """

    name: str
    x: np.ndarray
    y: np.ndarray
    done: np.ndarray
    stiffness: np.ndarray
    order: np.ndarray
    total: int
    adaptive: bool
    running: bool
    status: str
    region: tuple | None
    step_mm: float
    map: object | None
    inclusions: list | None
    rate_pt_s: float
    eta_s: float
    idle_s: float

    @property
    def n_done(self) -> int:
        return int(self.done.sum())

    def line(self) -> str:
        """One line of progress: points done, rate, ETA, status."""
        pct = 100.0 * self.n_done / max(self.total, 1)
        what = f"{self.n_done}/{'at most ' if self.adaptive and self.running else ''}{self.total} points ({pct:.0f} %)"
        parts = [what]
        if self.running:
            parts.append(f"{self.rate_pt_s:.2f} pt/s" if math.isfinite(self.rate_pt_s) else "rate --")
            parts.append(f"ETA {hms(self.eta_s)}" if math.isfinite(self.eta_s) else "ETA --")
            if math.isfinite(self.idle_s) and self.idle_s > 60:
                parts.append(f"no point for {hms(self.idle_s)}")
        parts.append(self.status)
        return ", ".join(parts)


def snapshot(path, *, now: float | None = None, window: int = 20) -> Snapshot:
    """Read ``path`` once (read-only) into a Snapshot. ``window``: the rate is measured
    over the last this many points. ScanFileError for a file that is not a scan file."""
    import maps
    from maps import scanfile

    from .stored import file_config
    from .analysis import is_imported

    import warnings

    now = time.time() if now is None else now
    meta = maps.read_meta(path)
    with warnings.catch_warnings():
        # a row read while the writer is between its journal entry and its fields: the
        # journal's value is taken, and the next refresh sees both agree
        warnings.simplefilter("ignore", scanfile.ScanFileWarning)
        s = maps.read_samples(path)
    imported = is_imported(meta)
    cfg = None if imported else file_config(path, strict=False)
    done = s.done
    idx = np.nonzero(done)[0]
    order = idx[np.argsort(s.time[idx], kind="stable")]
    adaptive = cfg is not None and cfg.scan.strategy == "adaptive"
    total = len(done)
    if adaptive:
        from .planning import make_plan
        total = int(make_plan(cfg)[0].max_probes)
    holder = scanfile.writer(path) if meta["status"] == scanfile.Status.RUNNING else None
    running = holder is not None
    t = np.sort(s.time[idx])
    t = t[np.isfinite(t)]
    rate = eta = idle = float("nan")
    if len(t) >= 2:
        w = t[-min(window, len(t)):]
        if w[-1] > w[0]:
            rate = (len(w) - 1) / (w[-1] - w[0])
            eta = max(total - len(idx), 0) / rate
    if len(t):
        # row times are the rig's clock (simulated seconds on the simulated rig), not the
        # wall's: how long since the last point is the file's own last write
        with contextlib.suppress(OSError):
            idle = now - os.stat(path).st_mtime
    m = inclusions = None
    if meta["has_map"]:
        m = maps.load(path)
        inclusions = m.inclusions
    return Snapshot(
        name=Path(path).name, x=s.x, y=s.y, done=done, stiffness=np.where(s.usable, s.stiffness, np.nan),
        order=order, total=total, adaptive=adaptive, running=running,
        status=scanfile.Status.RUNNING.value if running else scanfile.describe_status(path, meta),
        region=None if cfg is None else (*cfg.scan.x_mm, *cfg.scan.y_mm),
        step_mm=1.0 if cfg is None else float(cfg.scan.step_mm), map=m, inclusions=inclusions,
        rate_pt_s=rate, eta_s=eta, idle_s=idle)


def draw(snap: Snapshot, fig=None):
    """The live view of ``snap`` (maps.plots.plot_progress); into ``fig`` when given."""
    from maps.plots import plot_progress
    status = snap.line()
    return plot_progress(snap.x, snap.y, snap.done, snap.stiffness, order=snap.order, region=snap.region,
                         m=snap.map, inclusions=snap.inclusions, step_mm=snap.step_mm, fig=fig,
                         title=f"{snap.name}: live view" if snap.running else f"{snap.name}", status=status)


def has_display() -> bool:
    """Whether a window can be shown: a display is set and pyplot's backend is interactive."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) and sys.platform.startswith("linux"):
        return False
    try:
        import matplotlib
        import matplotlib.pyplot  # noqa: F401  (picks the interactive backend it can)
        from matplotlib import rcsetup
        return matplotlib.get_backend().lower() in {b.lower() for b in rcsetup.interactive_bk}
    except Exception:   # no GUI toolkit: the PNG instead
        return False


def watch(path, *, out: Path | None, interval_s: float = 5.0, window: bool = False, stream=None,
          sleep=time.sleep, max_frames: int | None = None, first: Snapshot | None = None) -> Snapshot:
    """Refresh the view of ``path`` every ``interval_s`` seconds while a live process
    writes it, then draw it once more and return the last Snapshot. ``out``: the PNG
    rewritten at each refresh (atomically); ``window``: also show it in a window (pyplot,
    interactive). A progress line goes to ``stream`` (stdout) at each refresh.
    ``max_frames``: stop after this many refreshes (tests). ``first``: a snapshot just
    taken, drawn as the first frame (not read again)."""
    from maps.plots import save_figure

    stream = stream or sys.stdout
    fig = plt = None
    if window:
        import matplotlib.pyplot as plt
        plt.ion()
        fig = plt.figure(figsize=(10, 5))
    frames = 0
    last_line = None
    while True:
        snap = first if first is not None and frames == 0 else snapshot(path)
        f = draw(snap, fig)
        if out is not None:
            save_figure(f, out)
        line = snap.line()
        if line != last_line:   # a stalled scan does not flood the log
            stream.write(line + (f" -> {out}" if out is not None else "") + "\n")
            stream.flush()
            last_line = line
        frames += 1
        if not snap.running or (max_frames is not None and frames >= max_frames):
            break
        if plt is not None:
            plt.pause(interval_s)
        else:
            sleep(interval_s)
    if plt is not None and not snap.running:
        plt.ioff()
        plt.show()   # the final view stays until the window is closed
    return snap

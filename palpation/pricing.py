"""What a plan costs before it runs: its procedures executed on a simulated rig with the
stage's motion model (``price``), the dry run's summary (``dry_run``), an adaptive
scan's bounds, and the per-point prediction a scan's progress starts from."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stage.errors import HardwareError

from .adaptive import AdaptivePlan
from .errors import BadInput
from .executor import Executor, fixed_steps, point_context
from .factory import pricing_devices
from .planning import make_plan, validate_job
from .procedure import PROCEDURES, Move, ProbeSettings
from .slidejob import slip_conditioning_of
from .sliding import SlidingPlan


@dataclass
class Pricing:
    """A plan's predicted cost: points, seconds in all and moving, stage path length."""

    points: int
    duration_s: float
    motion_s: float
    path_length_mm: float
    exact: bool           # every point was priced (else the first ``PRICE_POINTS`` and a mean)

    @property
    def per_point_s(self) -> float:
        return self.duration_s / max(self.points, 1)


#: a plan longer than this is priced on its first points and extrapolated
PRICE_POINTS = 200


def price(cfg, motion=None, *, points: int | None = None, path=None) -> Pricing:
    """Run the plan's procedures on a simulated rig (``factory.pricing_devices``) and add
    up the time with the stage's motion model ``motion`` (default: the config's stage's).

    ``path`` (k, 2) mm: the points in visiting order (default: a raster's points; an
    adaptive plan's coarse pass). The first ``PRICE_POINTS`` points (or ``points``) are
    executed; the rest of a longer path cost the mean probing time of those points plus
    their exact travel between points at travel height.
    """
    from .factory import make_stage
    plan, levels = make_plan(cfg)
    if motion is None:
        motion = make_stage(cfg, None).motion
    if isinstance(plan, SlidingPlan):   # priced whole, from its steps
        start = (cfg.scan.x_mm[0], cfg.scan.y_mm[0], levels.travel)
        total = plan.price(motion, surface_z_mm=cfg.scan.surface_z_mm, start=start)
        return Pricing(len(plan), total, total - len(plan.lines) * plan.settings.baseline_readings / plan.settings.rate_hz,
                       plan.path_length_mm(), True)
    if path is None:
        path = plan.grid.points[plan.coarse] if isinstance(plan, AdaptivePlan) else plan.points
    path = np.asarray(path, float).reshape(-1, 2)
    if motion is None:
        motion = make_stage(cfg, None).motion
    stage, loadcells = pricing_devices(cfg, motion)
    settings = ProbeSettings.from_config(cfg)
    ctx = point_context(cfg, settings, loadcells, plan)
    ex = Executor(stage, loadcells, ctx.sensor, clock=lambda: stage.elapsed_s + loadcells.elapsed_s)
    stage.connect()
    loadcells.connect()
    n = len(path)
    m = min(n, PRICE_POINTS if points is None else int(points))
    procedure = PROCEDURES[settings.surface]
    ex.run(fixed_steps(Move(z=levels.travel, feed=settings.feed_mm_min, kind="start")))
    for x, y in path[:m]:
        res = ex.run(procedure(float(x), float(y), ctx))
        ctx.predictor.add(float(x), float(y), res.surface_z)
    moving = sum(v for k, v in ex.spent.items() if k not in ("read", "dwell"))
    total = sum(ex.spent.values())
    length = stage.path_mm
    if m < n:
        travel = ex.spent.get("travel", 0.0)
        xy_prefix = float(np.sum(np.linalg.norm(np.diff(path[:m], axis=0), axis=1)))
        probe_s, probe_motion_s = (total - travel) / m, (moving - travel) / m
        probe_path = (length - xy_prefix) / m
        rest = path[m - 1:]
        z = np.full((len(rest) - 1, 1), levels.travel)
        starts, ends = np.hstack([rest[:-1], z]), np.hstack([rest[1:], z])
        t_rest = float(np.sum(motion.move_times(starts, ends, settings.feed_mm_min)))
        total += (n - m) * probe_s + t_rest
        moving += (n - m) * probe_motion_s + t_rest
        length += (n - m) * probe_path + float(np.sum(np.linalg.norm(ends - starts, axis=1)))
    return Pricing(n, total, moving, length, m == n)


#: points the progress display's prediction executes (the dry run prices PRICE_POINTS):
#: the ETA it gives stands only until ten points of the run give a measured rate
PROGRESS_PRICE_POINTS = 20


def predicted_per_point(cfg, motion) -> float | None:
    """Predicted seconds per point with the connected stage's motion model, from the
    plan's first PROGRESS_PRICE_POINTS points (a tenth of a second, not the dry run's
    seconds: it is paid at the start of every scan)."""
    try:
        return price(cfg, motion, points=PROGRESS_PRICE_POINTS).per_point_s
    except Exception:   # a prediction is a nicety; it never stops a scan
        return None


def dry_run(cfg):
    """Plan, check and price; return a summary dict. Nothing connects or moves."""
    from .factory import make_stage
    stage = make_stage(cfg, None)
    plan, levels = validate_job(cfg, stage.limits)
    if isinstance(plan, SlidingPlan):
        pr = price(cfg, stage.motion)
        s = plan.settings
        return {"strategy": "sliding", "points": len(plan), "lines": len(plan.lines), "axis": "XY"[plan.axis],
                "line_spacing_mm": plan.lines[1].across_mm - plan.lines[0].across_mm if len(plan.lines) > 1 else 0.0,
                "ramps_per_line": plan.ramps_per_line(), "readings": plan.readings, "speed_mm_s": s.speed_mm_s,
                "modulation_mm": s.modulation_mm, "modulation_hz": s.modulation_hz, "depth_mm": s.depth_mm,
                "peak_z_acceleration": s.peak_z_acceleration(), "z_accel_limit": stage.motion.accel_mm_s2[2],
                "conditioning": slip_conditioning_of(cfg)[plan.axis], "path_length_mm": pr.path_length_mm,
                "predicted_duration_s": pr.duration_s, "motion_s": pr.motion_s, "limits": stage.limits.as_list(),
                "z_travel_mm": levels.travel, "exact": True, "surface": cfg.probe.surface}
    try:
        pr = price(cfg, stage.motion)
    except HardwareError as exc:   # a target the checks before could not foresee
        raise BadInput(f"{cfg.source}: the plan cannot run: {exc}") from None
    out = {"points": pr.points, "grid": f"{plan.shape[1]} x {plan.shape[0]}", "path_length_mm": pr.path_length_mm,
           "predicted_duration_s": pr.duration_s, "motion_s": pr.motion_s, "limits": stage.limits.as_list(),
           "z_travel_mm": levels.travel, "z_indent_mm": levels.indent, "exact": pr.exact,
           "priced": min(pr.points, PRICE_POINTS),
           "surface": cfg.probe.surface, "z_search_mm": levels.deepest, "strategy": cfg.scan.strategy}
    if isinstance(plan, AdaptivePlan):
        # bounds: the coarse pass alone (all classified after it), or every probe the
        # budget allows, each after a stage crossing of the whole field
        lo, hi = plan.probe_bounds(0)
        t_lo, t_hi = adaptive_duration_bounds(cfg, plan, stage.motion, levels, pr.per_point_s, lo, hi)
        out.update(lattice=len(plan), coarse_step_mm=plan.coarse_step_mm, min_probes=lo, max_probes=hi,
                   min_duration_s=t_lo, max_duration_s=t_hi)
    return out


def adaptive_duration_bounds(cfg, plan, motion, levels, per_point_s: float, lo: int, hi: int) -> tuple[float, float]:
    """The seconds an adaptive scan of ``lo`` to ``hi`` more probes takes, at
    ``per_point_s`` a probe: at least the ``lo`` still owed to its coarse pass, at most
    every probe the bound allows with a stage crossing of the whole field before each
    one past the coarse pass. The dry run and the run state these same bounds."""
    (x0, x1), (y0, y1) = cfg.scan.x_mm, cfg.scan.y_mm
    z = levels.travel
    cross = float(motion.move_times(np.array([[x0, y0, z]]), np.array([[x1, y1, z]]), cfg.stage.feed_mm_min)[0])
    return lo * per_point_s, lo * per_point_s + (hi - lo) * (per_point_s + cross)

"""The scan's plan from its config, and every check that must hold before anything
moves: the plan (a raster ``GridPlan``, an ``AdaptivePlan`` over its lattice, or a
``SlidingPlan``) and its Z levels, the grid's and the map's size, the soft limits, the
devices' pairing and the ramp's readings."""
from __future__ import annotations

import numpy as np

import maps.stiffness

from .adaptive import AdaptivePlan, auto_coarse_step
from .errors import BadInput
from .factory import check_sensible
from .plan import GridPlan, Levels, Plan, check_limits


def make_plan(cfg) -> tuple[Plan, Levels]:
    """The scan's plan (a raster ``GridPlan`` or an ``AdaptivePlan`` over its lattice) and Z levels."""
    s, p = cfg.scan, cfg.probe
    if s.strategy == "sliding":
        from .slidejob import make_sliding_plan
        plan = make_sliding_plan(cfg)
    elif s.strategy == "adaptive":
        d = cfg.detect.min_diameter_mm
        shape = GridPlan(s.x_mm, s.y_mm, s.step_mm).shape
        plan = AdaptivePlan(s.x_mm, s.y_mm, s.step_mm, budget=s.budget, confidence=s.confidence,
                            coarse_step_mm=s.coarse_step_mm or auto_coarse_step(d, s.step_mm, shape),
                            level_sigma=cfg.detect.candidate_sigma)
        if plan.covering_radius_mm > max(d, s.step_mm):
            # a ball of the smallest diameter could sit with no probe within its diameter
            # the largest step whose covering radius stays within that diameter
            most = auto_coarse_step(2 * max(d, s.step_mm), s.step_mm, shape)
            raise ValueError(f"[scan] coarse_step_mm = {s.coarse_step_mm:g} leaves up to {plan.covering_radius_mm:g} mm "
                             f"between a point and its nearest probe, more than [detect] min_diameter_mm = {d:g}: a ball "
                             f"that size could be missed; use at most {most:g} mm (or 0: "
                             f"{auto_coarse_step(d, s.step_mm, shape):g} mm, from min_diameter_mm) or raise min_diameter_mm")
        if len(plan.coarse) < 9:
            raise ValueError(f"[scan] x_mm/y_mm: a coarse pass of {len(plan.coarse)} points (coarse step "
                             f"{plan.coarse_step_mm:g} mm) is too small a field for an adaptive scan; use strategy = \"raster\"")
    else:
        plan = GridPlan(s.x_mm, s.y_mm, s.step_mm, s.order)
    return plan, Levels(s.surface_z_mm, s.safe_z_mm, p.depth_mm,
                        p.search_range_mm if p.surface == "search" else 0.0)


def validate_job(cfg, stage_limits):
    """Everything that must hold before anything moves (the grid's and the map's size
    included, so that nothing fails after the scan); BadInput otherwise."""
    try:
        plan, levels = make_plan(cfg)
        s = cfg.scan
        maps.stiffness.map_shape(np.array(s.x_mm), np.array(s.y_mm), min(cfg.map.spacing_mm, s.step_mm), s.step_mm,
                                 layers=planned_layers(cfg))
    except ValueError as exc:
        raise BadInput(f"{cfg.source}: {exc}") from None
    st, lc = cfg.stage.driver, cfg.loadcells.driver
    if (st == "sim") != (lc == "sim"):
        raise BadInput(f"{cfg.source}: [stage] driver = '{st}' with [loadcells] driver = '{lc}': simulated load "
                       "cells can only read the simulated stage; set both to sim, or both to real devices")
    try:
        check_limits(plan, levels, stage_limits)
    except ValueError as exc:
        raise BadInput(f"{cfg.source}: {exc}") from None
    p = cfg.probe
    if p.surface == "search":
        # the ramp reads the load cells once a poll period: the depth must hold its steps
        readings = p.depth_mm / (p.approach_feed_mm_min / 60.0 * cfg.stage.poll_s)
        if readings < p.depth_steps:
            raise BadInput(f"{cfg.source}: [probe] depth_steps = {p.depth_steps} but the ramp takes about "
                           f"{int(readings)} readings over depth_mm = {p.depth_mm:g} mm at approach_feed_mm_min = "
                           f"{p.approach_feed_mm_min:g} ([stage] poll_s = {cfg.stage.poll_s:g} s): use at most "
                           f"{max(2, int(readings))} depth steps, a slower approach or a deeper indentation")
    check_sensible(cfg)
    return plan, levels


def planned_layers(cfg) -> int:
    """The layers a raster scan's map may carry beside the stiffness (``maps.stiffness.
    sample_layers``): the modulus and its standard deviation (a ramp may fit Hertz on any
    sample), and a hold's three relaxation maps."""
    return 2 + (3 if cfg.probe.hold_s > 0 else 0)

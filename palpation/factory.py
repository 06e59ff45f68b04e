"""Build the model objects and devices a config describes."""
from __future__ import annotations

import math

import numpy as np

import estimator as est
import stage
from stage.sim.phantom import Phantom
from stage.sim.rig import LoadCellModel, SimRig

from .config import Config
from .errors import BadInput


def robot_params(cfg: Config) -> est.RobotParams:
    try:
        return cfg.robot.params()
    except ValueError as exc:
        raise BadInput(f"{cfg.source}: [robot] {exc}") from None


def probe_psi(cfg: Config) -> np.ndarray:
    return np.radians([cfg.probe.theta_l_deg, cfg.probe.delta_deg])


def contact_prior(cfg: Config) -> est.ContactPrior:
    return est.ContactPrior.point_contact(cfg.probe.surface_normal, cfg.probe.surface_tangent)


def check_sensible(cfg: Config) -> None:
    """Refuse a probing configuration in which the normal force cannot be sensed."""
    params = robot_params(cfg)
    try:
        est.sense_wrench(probe_psi(cfg), np.zeros(3), params, contact_prior(cfg), tau_free=np.zeros(3))
    except est.InsensibleError as exc:
        raise BadInput(f"{cfg.source}: [probe] theta_l_deg/delta_deg/surface_normal: {exc}") from None


def build_phantom(cfg: Config) -> Phantom:
    ph = cfg.sim_phantom
    try:
        return Phantom(size_mm=tuple(ph.size_mm), youngs_modulus_mpa=ph.youngs_modulus_mpa,
                       nonuniformity=ph.nonuniformity, spikes=ph.spikes,
                       spike_amplitude=ph.spike_amplitude, inclusions=cfg.inclusions, seed=cfg.sim.seed,
                       probe_radius_mm=ph.probe_radius_mm, surface_tilt_deg=tuple(ph.surface_tilt_deg),
                       surface_bow_mm=ph.surface_bow_mm, contact=ph.contact,
                       relaxation_time_s=ph.relaxation_time_s, relaxed_ratio=ph.relaxed_ratio)
    except ValueError as exc:
        raise BadInput(f"{cfg.source}: [sim.phantom] {exc}") from None


def build_rig(cfg: Config, psi=None, sample=None) -> SimRig:
    """The simulated rig of a config (at its probing configuration, or ``psi``; on its
    phantom, or on ``sample``)."""
    s = cfg.sim
    nominal = robot_params(cfg)
    actual = nominal.replace(youngs_modulus_mpa=nominal.youngs_modulus_mpa * s.stiffness_scale,
                             kappa=nominal.kappa + s.kappa_offset,
                             theta_c=nominal.theta_c + math.radians(s.theta_c_offset_deg))
    lc = LoadCellModel(noise_n=s.loadcell_noise_n, friction_n=s.friction_n, preload_n=s.preload_n,
                       range_n=cfg.loadcells.range_n, gains=tuple(s.loadcell_gains))
    z0 = cfg.scan.surface_z_mm - cfg.scan.safe_z_mm
    try:
        rig = SimRig(build_phantom(cfg) if sample is None else sample, probe_psi(cfg) if psi is None else psi,
                     cfg.probe.surface_normal, cfg.probe.surface_tangent,
                     cfg.scan.surface_z_mm + (cfg.sim_phantom.surface_offset_mm if sample is None else 0.0),
                     nominal=nominal,
                     actual=actual, loadcells=lc, seed=s.seed, tip_friction_mu=s.tip_friction_mu,
                     stage_x=cfg.probe.stage_x)
    except ValueError as exc:
        raise BadInput(f"{cfg.source}: [sim] robot mismatch: {exc}") from None
    rig.moved([cfg.scan.x_mm[0], cfg.scan.y_mm[0], z0])
    return rig


def make_stage(cfg: Config, rig: SimRig | None):
    s = cfg.stage
    common = dict(limits_mm=s.limits_mm, feed_mm_min=s.feed_mm_min, home=s.home,
                  timeout_s=s.timeout_s, tolerance_mm=s.tolerance_mm, poll_s=s.poll_s)
    if s.driver == "grbl":
        return stage.GrblStage(s.port, s.baudrate, **common)
    return stage.SimStage(s.port or "sim", s.baudrate, **common, sim_rig=rig,
                          sim_time_scale=cfg.sim.time_scale, sim_faults=cfg.sim_faults.stage_faults())


def make_loadcells(cfg: Config, rig: SimRig | None):
    lc = cfg.loadcells
    if lc.driver == "lc3":
        return stage.Lc3LoadCells(lc.port, lc.baudrate, timeout_s=lc.timeout_s, gains=lc.gains,
                                  range_n=lc.range_n)
    n = cfg.sim_faults.loadcell_fail_after_reads
    return stage.SimLoadCells(lc.port or "sim", lc.baudrate, timeout_s=lc.timeout_s, gains=lc.gains,
                              range_n=lc.range_n, sim_rig=rig, sim_time_scale=cfg.sim.time_scale,
                              sim_fail_after_reads=None if n < 0 else n)


def uses_sim(cfg: Config) -> bool:
    return cfg.stage.driver == "sim" or cfg.loadcells.driver == "sim"


def pricing_devices(cfg: Config, motion):
    """A stage and load cells that run a plan instantly on a simulated rig, keeping the
    time it would take with ``motion`` (the stage's motion model): the config's own rig
    when it is simulated, else a flat uniform sample at ``surface_z_mm``. No faults."""
    from stage.sim.phantom import UniformSample
    rig = build_rig(cfg, sample=None if uses_sim(cfg) else UniformSample())
    s = cfg.stage
    st = stage.SimStage(limits_mm=s.limits_mm, feed_mm_min=s.feed_mm_min, motion=motion, poll_s=s.poll_s,
                        sim_rig=rig)
    lc = stage.SimLoadCells(gains=cfg.loadcells.gains, range_n=cfg.loadcells.range_n, sim_rig=rig)
    return st, lc


def open_devices(cfg: Config):
    """(stage, loadcells, rig): rig is the SimRig when any device is simulated, else None."""
    rig = build_rig(cfg) if uses_sim(cfg) else None
    return make_stage(cfg, rig), make_loadcells(cfg, rig), rig

"""What a scan file says about the instrument and the sample (/entry/instrument and
/entry/sample), as the descriptions ``maps.scanfile.create`` writes: nested dicts whose
"NX_class" names a group's class, whose dict values are subgroups, and whose other
values are datasets: a string, or (value, units[, long name]) with units None for
counts, flags, modes and unit vectors."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .config import Config


def _firmware(device) -> str | None:
    """The firmware a connected device reported (GRBL banner version, LC3 ``ID`` reply),
    or None before it connected."""
    v = getattr(device, "version", None) or getattr(device, "firmware", None)
    return None if v is None else str(v)


def instrument(cfg: Config, stage=None, loadcells=None) -> dict:
    """/entry/instrument of a scan with ``cfg``: the robot (Table II, eq 32), the probing
    configuration, the stage and the load-cell drivers with their ports and, for
    ``stage`` and ``loadcells`` connected, their firmware versions."""
    r = cfg.robot.params()
    p, st, lc = cfg.probe, cfg.stage, cfg.loadcells
    robot = {
        "NX_class": "NXcollection",
        "description": "one-segment continuum robot, primary and three secondary NiTi backbones "
                       "(Xu & Simaan, IEEE T-RO 2008); forces sensed from the actuation forces",
        "length": (r.length_mm, "mm", "primary backbone length L"),
        "pitch_radius": (r.pitch_radius_mm, "mm", "pitch-circle radius r of the secondary backbones"),
        "youngs_modulus": (r.youngs_modulus_mpa, "MPa", "backbone Young's modulus E"),
        "tube_outer_diameter": (r.tube_outer_mm, "mm", "backbone tube outer diameter"),
        "tube_inner_diameter": (r.tube_inner_mm, "mm", "backbone tube inner diameter"),
        "bending_stiffness": (r.bending_stiffness_nmm2, "N*mm^2", "E I of one backbone"),
        "kappa": (r.kappa, None, "eq (32) correction slope (dimensionless)"),
        "theta_c": (math.degrees(r.theta_c), "degree", "eq (32) correction offset"),
    }
    probe = {
        "NX_class": "NXcollection",
        "theta_l": (p.theta_l_deg, "degree", "probing configuration theta_L (90 = straight)"),
        "delta": (p.delta_deg, "degree", "probing configuration delta"),
        "depth": (p.depth_mm, "mm", "indentation depth below the surface"),
        "surface_normal": (np.asarray(p.surface_normal, float), None, "tissue's outward normal in BDS"),
        "surface_tangent": (np.asarray(p.surface_tangent, float), None, "a surface tangent in BDS"),
        "surface": p.surface,
        "baseline": p.baseline,
        "on_force_limit": p.on_force_limit,
        "readings_per_point": (p.samples, None, "load-cell readings averaged per point"),
        "settle_time": (p.settle_s, "s", "wait after indenting before reading"),
        "max_force": (p.max_force_n, "N", "normal force limit"),
        "contact_force": (p.contact_force_n, "N", "contact threshold of the normal force"),
        "free_force": (p.free_force_n, "N", "largest free-space force a baseline may read"),
        "search_range": (p.search_range_mm, "mm", "surface search past the predicted surface"),
        "depth_steps": (p.depth_steps, None, "force-depth points from contact to depth"),
        "approach_feed": (p.approach_feed_mm_min, "mm/min", "feed of the guarded approach and indentation"),
        "approach_margin": (p.approach_margin_mm, "mm", "the slow approach starts this far above the surface"),
    }
    stage_g = {
        "NX_class": "NXcollection",
        "driver": st.driver,
        "port": st.port or "(simulated)",
        "baudrate": (st.baudrate, "Bd", "serial baud rate"),
        "feed": (st.feed_mm_min, "mm/min", "feed for moves"),
        "home": st.home,
        "timeout": (st.timeout_s, "s", "reply timeout"),
        "tolerance": (st.tolerance_mm, "mm", "arrival tolerance"),
    }
    fw = _firmware(stage)
    if fw is not None:
        stage_g["firmware_version"] = fw
    for axis, (lo, hi) in zip("xyz", st.limits_mm):
        stage_g[axis] = {"NX_class": "NXpositioner", "name": f"stage {axis.upper()}",
                         "soft_limit_min": (float(lo), "mm"), "soft_limit_max": (float(hi), "mm")}
    cells = {
        "NX_class": "NXcollection",
        "description": "three load cells, one on each secondary backbone's actuator",
        "driver": lc.driver,
        "port": lc.port or "(simulated)",
        "baudrate": (lc.baudrate, "Bd", "serial baud rate"),
        "timeout": (lc.timeout_s, "s", "reply timeout"),
        "gains": (np.asarray(lc.gains, float), None, "per-channel gains (dimensionless)"),
        "range": (lc.range_n, "N", "full scale of each channel, +/-"),
    }
    fw = _firmware(loadcells)
    if fw is not None:
        cells["firmware_version"] = fw
    return {"NX_class": "NXinstrument", "name": "continuum-robot palpation rig",
            "robot": robot, "probe": probe, "stage": stage_g, "load_cells": cells}


def _region(cfg: Config) -> dict:
    s = cfg.scan
    return {"scan_x_range": (np.asarray(s.x_mm, float), "mm", "scan region along stage X"),
            "scan_y_range": (np.asarray(s.y_mm, float), "mm", "scan region along stage Y"),
            "surface_z": (s.surface_z_mm, "mm", "stage Z at which the probe just touches the surface (config)")}


def sample(cfg: Config, phantom: dict | None) -> dict:
    """/entry/sample of a scan: the simulated phantom (``phantom``: ``Phantom.to_dict()``)
    or, for None, a real sample, of which the file knows the scan region and what [sample]
    says (its name, description and thickness)."""
    given = cfg.sample
    if phantom is None:
        out = {"NX_class": "NXsample", "name": given.name or "real sample", "type": "real",
               "description": given.description or "a real sample on the stage; the config describes only where "
                                                   "it was scanned", **_region(cfg)}
        if given.thickness_mm > 0:
            out["thickness"] = (float(given.thickness_mm), "mm", "thickness over its rigid support ([sample])")
        return out
    inc = phantom.get("inclusions", [])
    out = {"NX_class": "NXsample", "name": given.name or "silicone phantom (simulated)", "type": "simulated",
           "description": given.description or "simulated silicone strip with stiff spherical inclusions; "
                                                "/entry/sim holds it as run"}
    if "size_mm" in phantom:
        out["size"] = (np.asarray(phantom["size_mm"], float), "mm", "strip length, width, thickness")
        out["youngs_modulus"] = (float(phantom["youngs_modulus_mpa"]), "MPa", "silicone Young's modulus")
    else:   # a uniform stand-in sample
        out["stiffness"] = (float(phantom["uniform_stiffness_n_per_mm"]), "N/mm", "contact stiffness everywhere")
    if cfg.layer_mm() > 0:
        out["thickness"] = (float(cfg.layer_mm()), "mm", "thickness over its rigid support, as the Hertz fit and the detector take it")
    out["inclusions"] = {
        "NX_class": "NXcollection",
        "center": (np.array([i["center_mm"] for i in inc], float).reshape(-1, 2), "mm", "centre X, Y"),
        "diameter": (np.array([i["diameter_mm"] for i in inc], float), "mm", "ball diameter"),
        "depth": (np.array([i["depth_mm"] for i in inc], float), "mm", "depth of the ball's top below the surface"),
    }
    out.update(_region(cfg))
    return out


def imported_instrument(source: dict) -> dict:
    """/entry/instrument of an imported file: the other robot is not described, only where
    its records came from."""
    return {"NX_class": "NXinstrument", "name": "unknown (another robot's probing records)",
            "description": f"imported from {source.get('name', 'a probing CSV')}; palpation did not run this "
                           "instrument, so its robot, stage and sensors are not known"}


def imported_sample(src: Path, u, v) -> dict:
    """/entry/sample of an imported file: the probed region in the surface's own u, v."""
    return {"NX_class": "NXsample", "name": f"sample of {Path(src).name}", "type": "imported",
            "description": "the sample of imported probing records; x, y are in-surface u, v",
            "u_range": (np.array([np.min(u), np.max(u)], float), "mm", "probed points' in-surface u"),
            "v_range": (np.array([np.min(v), np.max(v)], float), "mm", "probed points' in-surface v")}

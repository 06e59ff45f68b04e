"""Experiment I on the simulated rig: the nominal robot, and a robot 5 % stiffer than the
model with theta_c off by 1 degree, estimated model-only (the baseline) and with the
free-space baseline tau_free, side by side.

Targets (issue 6): nominal error mean <= 0.34 g, std <= 0.83 g; mismatched with tau_free
within twice those, where model-only is not."""
from __future__ import annotations

import sys

from ._common import report


def main(quick: bool = False) -> bool:
    from palpation import config
    from palpation.calibrate import error_table, estimate_forces, simulate_experiment_one
    from palpation.factory import build_rig, robot_params

    ok = True
    print("calibration: Experiment I (3 configurations x 6 loads x 3 repeats), errors in grams")
    print(f"  {'robot':<34} {'estimate':<10} {'mean':>7} {'std':>7} {'max|e|':>7}")
    results = {}
    for name, scale, dtc in (("nominal", 1.0, 0.0), ("5 % stiffer, theta_c +1 deg", 1.05, 1.0)):
        cfg = config.defaults().updated(sim={"stiffness_scale": scale, "theta_c_offset_deg": dtc})
        trials = simulate_experiment_one(lambda psi, cfg=cfg: build_rig(cfg, psi))
        params = robot_params(cfg)
        for est_name, free in (("model", False), ("tau_free", True)):
            e = error_table(trials, estimate_forces(trials, params, use_free=free))
            results[(name, est_name)] = e
            print(f"  {name:<34} {est_name:<10} {e['mean_error_g']:7.2f} {e['std_error_g']:7.2f} {e['max_abs_error_g']:7.2f}")
    nom = results[("nominal", "model")]
    ok &= report("nominal robot, model", f"mean {nom['mean_error_g']:.2f} std {nom['std_error_g']:.2f} g",
                 "paper 0.34/0.83 g", 0.83 / nom["std_error_g"], "<= 0.34 / 0.83 g",
                 abs(nom["mean_error_g"]) <= 0.34 and nom["std_error_g"] <= 0.83)
    mm, mf = results[("5 % stiffer, theta_c +1 deg", "model")], results[("5 % stiffer, theta_c +1 deg", "tau_free")]
    ok &= report("mismatched robot, tau_free", f"mean {mf['mean_error_g']:.2f} std {mf['std_error_g']:.2f} g",
                 f"model {mm['std_error_g']:.2f} g", mm["std_error_g"] / mf["std_error_g"], "<= 0.68 / 1.66 g",
                 abs(mf["mean_error_g"]) <= 0.68 and mf["std_error_g"] <= 1.66)
    ok &= report("mismatched robot, model-only fails", f"mean {mm['mean_error_g']:.2f} std {mm['std_error_g']:.2f} g",
                 "-", 1.0, "> 0.68 or > 1.66 g", abs(mm["mean_error_g"]) > 0.68 or mm["std_error_g"] > 1.66)
    return ok


if __name__ == "__main__":
    sys.exit(0 if main("--quick" in sys.argv) else 1)

"""The bench commands: ``analyze`` (the model at a configuration), ``hardware`` (the
devices checked) and ``calibrate``."""
from __future__ import annotations

import json
import math
import sys

import numpy as np

from ..errors import BadInput, RunFailed
from ..figures import fmt_number
from .common import checked_picture, drawing


def fmt_matrix(m, fmt="{:9.4f}"):
    """A matrix as the console shows it: one bracketed row a line."""
    return "\n".join("    [" + " ".join(fmt_number(v, fmt) for v in row) + " ]" for row in np.atleast_2d(m))


def cmd_analyze(args):
    import estimator as est

    length = est.RobotParams.paper().length_mm if args.length_mm is None else args.length_mm
    if not (math.isfinite(length) and 0 < length <= 1000):   # [robot] length_mm's range
        raise BadInput(f"--length-mm must be a length in mm, > 0 and <= 1000, got {args.length_mm}")
    for flag, v in (("--theta-l", args.theta_l), ("--delta", args.delta)):
        if not math.isfinite(v):
            raise BadInput(f"{flag} must be a finite angle in degrees, got {v}")
    if not (0 < args.theta_l <= 180):
        raise BadInput(f"--theta-l must be in (0, 180] degrees (90 = straight), got {args.theta_l}")
    if not abs(args.delta) <= 360:   # [probe] delta_deg's range
        raise BadInput(f"--delta must be within +/-360 degrees, got {args.delta:g}")
    psi = np.radians([args.theta_l, args.delta])
    try:
        s = est.sensibility(psi, length, normal=args.normal)
    except ValueError as exc:
        raise BadInput(f"--normal: {exc}") from None
    if args.json:
        out = s.to_dict()
        out.update({"theta_l_deg": args.theta_l, "delta_deg": args.delta, "length_mm": length})
        print(json.dumps(out))
    else:
        print(f"Sensibility at theta_L = {args.theta_l:g} deg, delta = {args.delta:g} deg, L = {length:g} mm")
        print("  J_x_psi (rows v [mm/rad], w [rad/rad]), eq (6):")
        print(fmt_matrix(s.jacobian))
        print(f"  singular values D_x (mm/rad), eq (23): {s.singular_values[0]:.4f}, {s.singular_values[1]:.4f}")
        print(f"  sensible directions: {s.rank}   insensible: {6 - s.rank}")
        print("  U_x (columns 1..rank sensible):")
        print(fmt_matrix(s.U))
        print("  V_x:")
        print(fmt_matrix(s.V))
        print("  screws of U_x columns, eq (31) (ray coordinates):")
        print("    col  kind        direction                   point (mm)                  pitch (mm)")
        for k, sc in enumerate(s.screws):
            kind = "sensible" if k < s.rank else "insensible"
            pt = "       (none)" if np.isnan(sc.point).any() else " ".join(fmt_number(v, "{:8.3f}") for v in sc.point)
            pitch = "inf" if math.isinf(sc.pitch) else fmt_number(sc.pitch)
            print(f"    {k + 1:>3}  {kind:<10} " + " ".join(fmt_number(v, "{:7.4f}") for v in sc.direction)
                  + f"   {pt:<27} {pitch}")
        if s.normal_fraction is not None:
            verdict = "insensible" if s.normal_fraction < 1e-6 else "sensible"
            print(f"  normal force: fraction in the sensible space {s.normal_fraction:.4f}, "
                  f"gain {s.normal_gain_mm:.4f} N mm/N ({verdict})")
    if args.plot:
        from ..figures import plot_sensibility
        with drawing(checked_picture(args.plot)):
            plot_sensibility(psi, length, args.plot)
        if not args.json:
            print(f"  Fig. 6 picture: {args.plot}")
    return 0


def cmd_hardware(args):
    from .. import config
    from ..factory import open_devices

    cfg = config.load(args.config)
    stage, loadcells, rig = open_devices(cfg)

    def report_stage():
        pos = stage.position()
        print(f"  position: X {pos[0]:.3f}  Y {pos[1]:.3f}  Z {pos[2]:.3f} mm")
        print(f"  soft limits: {stage.limits.as_list()} mm")
        print("  controller settings:")
        for line in stage.describe_settings():
            print(f"    {line}")
        m = stage.motion
        print(f"  motion model: max rates {list(m.max_rate_mm_min)} mm/min, accelerations {list(m.accel_mm_s2)} mm/s^2")

    def report_loadcells():
        r = loadcells.read(1)[0]
        print(f"  reading: tau = [{', '.join(fmt_number(v) for v in r)}] N")

    ok = _check_device("Stage", cfg.stage, stage, report_stage)
    ok &= _check_device("Load cells", cfg.loadcells, loadcells, report_loadcells)
    if not ok:

        raise RunFailed("hardware check found a problem (see above)")
    print("Hardware check passed.")
    return 0


def _check_device(title, section, device, report) -> bool:
    """Connect, print the identity and what ``report`` prints, or the problem; always close."""
    from stage.errors import HardwareError

    print(f"{title}: driver {section.driver}, port {section.port or '(simulated)'}, {section.baudrate} baud")
    try:
        print(f"  connected: {device.connect()}")
        how = getattr(device, "left_alarm", None)
        if how:   # $X leaves the alarm but not its cause, nor a homed position
            print(f"  alarm: the controller was in alarm when it connected; {how} ([stage] home = "
                  f"\"{section.home}\")" + ("; its position is not homed, and whatever raised the alarm "
                                             "(a limit switch, an abort) is worth a look before a scan"
                                             if section.home == "unlock" else ""))
        report()
        return True
    except HardwareError as exc:
        print(f"  PROBLEM: {exc}")
        return False
    finally:
        device.close()


def cmd_calibrate(args):
    return {"kinematics": _cal_kinematics, "loadcells": _cal_loadcells, "forces": _cal_forces}[args.what](args)


def _cal_kinematics(args):
    from ..calibrate import fit_kinematics, plot_kinematics, read_csv

    if args.plot:
        checked_picture(args.plot)   # before any work: a picture that cannot be written is refused first
    d = read_csv(args.data, ["desired_deg", "actual_deg"], min_rows=3)
    try:
        fit = fit_kinematics(d["desired_deg"], d["actual_deg"])
    except ValueError as exc:
        raise BadInput(f"{args.data}: {exc}") from None
    if args.plot:
        plot_kinematics(d["desired_deg"], d["actual_deg"], fit, args.plot)
    if args.json:
        print(json.dumps(fit.to_dict()))
        return 0
    print(f"Eq (32) fit from {fit.n} pairs ({args.data}): desired = kappa * actual - theta_c")
    print(f"  kappa   = {fit.kappa:.4f} +/- {fit.kappa_se:.4f}")
    print(f"  theta_c = {fit.theta_c_deg:.3f} +/- {fit.theta_c_deg_se:.3f} deg")
    print(f"  residuals: rms {fit.rms_deg:.3f} deg, max {np.abs(fit.residuals_deg).max():.3f} deg")
    print("Paste into your config:")
    print("[robot]")
    print(f"kappa = {fit.kappa:.4f}")
    print(f"theta_c_deg = {fit.theta_c_deg:.3f}")
    if args.plot:
        print(f"Fig. 10 picture: {args.plot}")
    return 0


def _cal_loadcells(args):
    from stage.errors import HardwareError

    from .. import config
    from stage.base import N_PER_GRAM
    from ..factory import build_rig, make_loadcells

    if not (math.isfinite(args.mass_g) and args.mass_g > 0):
        raise BadInput(f"--mass-g must be a positive mass in grams, got {args.mass_g}")
    cfg = config.load(args.config)
    sim = cfg.loadcells.driver == "sim"
    rig = build_rig(cfg) if sim else None
    lc = make_loadcells(cfg, rig)
    if not sim and not args.yes and not sys.stdin.isatty():
        raise BadInput("calibrate loadcells prompts you to hang the weight; run it on a terminal or pass --yes")
    old = np.asarray(cfg.loadcells.gains, float)
    load_n = args.mass_g * N_PER_GRAM
    gains = old.copy()
    try:
        print(f"Load cells: {lc.connect()}")
        _step(args, "Remove every load from the actuators")
        lc.tare()
        zero = lc.read(32).mean(axis=0)
        print(f"  tared; residual {np.round(zero / N_PER_GRAM, 2).tolist()} g")
        for i in range(3):
            _step(args, f"Hang the {args.mass_g:g} g weight on actuator {i + 1}")
            hang = getattr(lc, "sim_hang_weight", None)   # on the simulated rig, its operator does it
            if hang is not None:
                hang(i, load_n)
            r = lc.read(32).mean(axis=0) - zero
            if hang is not None:
                hang(i, 0.0)
            if abs(r[i]) < 0.2 * load_n:
                raise BadInput(f"channel {i + 1} read {r[i] / N_PER_GRAM:.1f} g for a {args.mass_g:g} g weight: "
                               "is the weight on the right actuator, the cell wired?")
            gains[i] = old[i] * load_n / r[i]
            print(f"  channel {i + 1}: read {r[i] / N_PER_GRAM:.2f} g -> gain {gains[i]:.5f}")
    except HardwareError as exc:

        raise RunFailed(f"load-cell calibration failed: {exc}") from None
    finally:
        lc.close()
    print("Paste into your config:")
    print("[loadcells]")
    print(f"gains = [{gains[0]:.5f}, {gains[1]:.5f}, {gains[2]:.5f}]")
    return 0


def _step(args, text):
    if args.yes or not sys.stdin.isatty():
        print(f"  {text}.")
    else:
        input(f"  {text}, then press Enter: ")


def _cal_forces(args):
    import estimator as est

    from .. import config
    from ..calibrate import error_table, estimate_forces, plot_forces, read_force_csv, simulate_experiment_one
    from ..factory import build_rig, robot_params

    if bool(args.sim) == bool(args.data):
        raise BadInput("calibrate forces takes either DATA.csv or --sim")
    if args.plot:
        checked_picture(args.plot)   # before any work: a picture that cannot be written is refused first
    if args.sim and not 0 <= args.seed <= config.MAX_INT:
        raise BadInput(f"--seed must be an integer from 0 to {config.MAX_INT:,} (got {args.seed})")
    cfg = config.load(args.config)
    params = robot_params(cfg)
    if args.sim:
        cfg = cfg.updated(sim={"seed": args.seed})
        trials = simulate_experiment_one(lambda psi: build_rig(cfg, psi))
    else:
        trials = read_force_csv(args.data)
    use_free = bool(np.all(np.isfinite(trials.tau_free)))
    where = "the simulated rig" if args.sim else str(args.data)
    try:
        sensed_model = estimate_forces(trials, params, use_free=False)
        free_sensed = estimate_forces(trials, params, use_free=True) if use_free else None
    except est.InsensibleError as exc:   # a configuration (theta_L = 90: straight) that cannot sense the force
        raise BadInput(f"{where}: {exc}; use configurations with theta_l_deg in (0, 90)") from None
    table = error_table(trials, sensed_model)
    out = {"mean_error_g": table["mean_error_g"], "std_error_g": table["std_error_g"],
           "mean_abs_error_g": table["mean_abs_error_g"], "max_abs_error_g": table["max_abs_error_g"],
           "estimate": "model", "tables": table["tables"]}
    if use_free:
        free = error_table(trials, free_sensed)
        out["with_tau_free"] = {k: free[k] for k in ("mean_error_g", "std_error_g", "mean_abs_error_g", "max_abs_error_g")}
    if args.plot:
        plot_forces(trials, sensed_model, args.plot)
    if args.json:
        print(json.dumps(out))
        return 0
    from ..calibrate import STAND_IN
    src = f"simulated rig, seed {args.seed}" if args.sim else str(args.data)
    print(f"Experiment I ({src}): S_e = diag(0,0,1,1,1,1), forces in the BDS XY plane; grams")
    for t in table["tables"]:
        stand_in = ("   (a stand-in: the paper's heading for its second configuration is lost)"
                    if args.sim and (round(t["theta_l_deg"]), round(t["delta_deg"])) == STAND_IN else "")
        print(f"\n  theta_L = {t['theta_l_deg']:.0f} deg, delta = {t['delta_deg']:.0f} deg{stand_in}")
        print("      actual force        sensed (mean)          error")
        print("       x        y         x        y         x        y")
        for r in t["rows"]:
            a, s, e = r["actual_g"], r["sensed_g"], r["error_g"]
            print(f"  {a[0]:8.2f} {a[1]:8.2f}  {s[0]:8.2f} {s[1]:8.2f}  {e[0]:8.2f} {e[1]:8.2f}")
    print(f"\nError over all values: mean {out['mean_error_g']:.2f} g, std {out['std_error_g']:.2f} g "
          f"(paper: 0.34 g, 0.83 g); max |error| {out['max_abs_error_g']:.2f} g")
    if use_free:
        w = out["with_tau_free"]
        print(f"With the free-space baseline (tau_free): mean {w['mean_error_g']:.2f} g, std {w['std_error_g']:.2f} g")
    if args.plot:
        print(f"Fig. 13 picture: {args.plot}")
    return 0

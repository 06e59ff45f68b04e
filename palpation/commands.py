"""Handlers of the CLI subcommands. Heavy imports stay inside each handler."""
from __future__ import annotations

import json
import math
import sys

import numpy as np

from .errors import BadInput


def _fmt_matrix(m, fmt="{:9.4f}"):
    return "\n".join("    [" + " ".join(fmt.format(v) for v in row) + " ]" for row in np.atleast_2d(m))


def cmd_analyze(args):
    import estimator as est

    length = est.RobotParams.paper().length_mm if args.length_mm is None else args.length_mm
    if not (math.isfinite(length) and length > 0):
        raise BadInput(f"--length-mm must be a positive length in mm, got {args.length_mm}")
    for flag, v in (("--theta-l", args.theta_l), ("--delta", args.delta)):
        if not math.isfinite(v):
            raise BadInput(f"{flag} must be a finite angle in degrees, got {v}")
    if not (0 < args.theta_l <= 180):
        raise BadInput(f"--theta-l must be in (0, 180] degrees (90 = straight), got {args.theta_l}")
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
        print(_fmt_matrix(s.jacobian))
        print(f"  singular values D_x (mm/rad), eq (23): {s.singular_values[0]:.4f}, {s.singular_values[1]:.4f}")
        print(f"  sensible directions: {s.rank}   insensible: {6 - s.rank}")
        print("  U_x (columns 1..rank sensible):")
        print(_fmt_matrix(s.U))
        print("  V_x:")
        print(_fmt_matrix(s.V))
        print("  screws of U_x columns, eq (31) (ray coordinates):")
        print("    col  kind        direction                   point (mm)                  pitch (mm)")
        for k, sc in enumerate(s.screws):
            kind = "sensible" if k < s.rank else "insensible"
            pt = "       (none)" if np.isnan(sc.point).any() else " ".join(f"{v:8.3f}" for v in sc.point)
            pitch = "inf" if math.isinf(sc.pitch) else f"{sc.pitch:.4f}"
            print(f"    {k + 1:>3}  {kind:<10} " + " ".join(f"{v:7.4f}" for v in sc.direction)
                  + f"   {pt:<27} {pitch}")
        if s.normal_fraction is not None:
            verdict = "insensible" if s.normal_fraction < 1e-6 else "sensible"
            print(f"  normal force: fraction in the sensible space {s.normal_fraction:.4f}, "
                  f"gain {s.normal_gain_mm:.4f} N mm/N ({verdict})")
    if args.plot:
        from .figures import plot_sensibility
        plot_sensibility(psi, length, args.plot)
        if not args.json:
            print(f"  Fig. 6 picture: {args.plot}")
    return 0

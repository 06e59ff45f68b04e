"""Kinematics of the one-segment continuum robot, eqs (1)-(9) and (32)-(34).

psi = [theta_L, delta] (rad), shape (..., 2); theta_0 = pi/2 is the straight pose.
Every function broadcasts over the leading "..." dimensions.
"""
from __future__ import annotations

import math

import numpy as np

from . import _core
from ._checks import as_last_dim, positive
from .params import BETA, THETA_0, RobotParams


def split_psi(psi):
    """``psi`` (..., 2) checked, and its two columns: (psi, theta_L, delta), rad."""
    psi = as_last_dim(psi, "psi", 2)
    return psi, psi[..., 0], psi[..., 1]


def _stack(rows):
    """Stack nested component tuples into an array (..., rows, cols)."""
    return np.stack([np.stack(np.broadcast_arrays(*row), axis=-1) for row in rows], axis=-2)


def jacobian_x_psi(psi, length_mm):
    """J_x_psi, the twist Jacobian of the end disk, eq (6), with eq (7) at theta_L = pi/2.

    The twist is [v; w] in a frame parallel to BDS at the end-disk centre.

    Parameters
    ----------
    psi : array_like, shape (..., 2)
        [theta_L, delta], rad.
    length_mm : float
        Backbone length L, mm.

    Returns
    -------
    ndarray, shape (..., 6, 2)
        Rows 0-2 in mm/rad, rows 3-5 in rad/rad.

    Notes
    -----
    Near the straight pose the entries are evaluated from series in
    theta_L - theta_0 and with 1 - sin(theta_L) = 2 sin^2((theta_L - theta_0)/2), so
    they stay accurate to rounding, not merely finite, as theta_L -> pi/2.
    """
    _, tl, d = split_psi(psi)
    return _stack(_core.jx_components(tl, d, positive(length_mm, "length_mm")))


def jacobian_q_psi(psi, params: RobotParams):
    """J_q_psi = dq/dpsi, the derivative of eq (33) (eq (9) without correction), shape (..., 3, 2).

    Column 0 in mm/rad: kappa r cos(delta_i); column 1 in mm/rad:
    -r (kappa theta_L - theta_c - theta_0) sin(delta_i). The printed eq (34) lacks the
    factor r in column 0; this is the derivative of eq (33) itself.
    """
    _, tl, d = split_psi(psi)
    return _stack(_core.jq_components(tl, d, params))


def joint_values(psi, params: RobotParams):
    """Joint values q_i = L_i - L, eq (33) (eq (1) when kappa = 1, theta_c = 0), mm, shape (..., 3)."""
    _, tl, d = split_psi(psi)
    q = _core.joint_components(tl, d, params)
    return np.stack(np.broadcast_arrays(*q), axis=-1)


def configuration(q, params: RobotParams, *, atol_mm: float = 1e-9):
    """psi = [theta_L, delta] from joint values q (mm), eqs (3)-(4) inverted through eq (33).

    delta = atan2(q_2 - q_1 cos beta, -q_1 sin beta) (eq 4), taking theta_L <= theta_0
    (the bend angle theta_0 - theta_L is non-negative, as in the paper). The bend
    |kappa theta_L - theta_c - theta_0| = |q| sqrt(2/3) / r uses all three backbones
    instead of one ratio q_i / Delta_i (eq 3), which is 0/0 where Delta_i = 0.

    Raises
    ------
    ValueError
        If sum(q) != 0 within ``atol_mm`` (the three lengths of a rigid disk are
        coupled: sum_i cos(delta_i) = 0), or if q = 0, where the robot is straight and
        delta is not determined by q.
    """
    q = as_last_dim(q, "q", 3)
    atol_mm = float(atol_mm)
    s = q.sum(axis=-1)
    scale = np.maximum(np.abs(q).max(axis=-1), 1.0)
    if np.any(np.abs(s) > atol_mm * scale):
        idx = int(np.argmax(np.abs(s) > atol_mm * scale))
        raise ValueError(
            f"q does not determine psi: q1 + q2 + q3 = {np.ravel(s)[idx]:.3g} mm at index {idx}, "
            "but it must be 0 for three backbones at 120 deg")
    norm = np.sqrt((q * q).sum(axis=-1))
    if np.any(norm <= atol_mm):
        idx = int(np.argmax(np.ravel(norm) <= atol_mm))
        raise ValueError(
            f"q does not determine psi: q = 0 at index {idx} is the straight robot, "
            "where delta is undetermined")
    delta = np.arctan2(q[..., 1] - q[..., 0] * math.cos(BETA), -q[..., 0] * math.sin(BETA))
    # |q|^2 = r^2 e'^2 sum cos^2(delta_i) = 1.5 r^2 e'^2
    ep = -norm / (params.pitch_radius_mm * math.sqrt(1.5))
    theta_l = (ep + params.theta_c + THETA_0) / params.kappa
    return np.stack([theta_l, delta], axis=-1)


def tip_position(psi, length_mm):
    """End-disk centre in BDS, eqs (39)-(40), mm, shape (..., 3)."""
    _, tl, d = split_psi(psi)
    L = positive(length_mm, "length_mm")
    e = tl - THETA_0
    _, _, c, se, _ = _core.arc_terms(e)
    # 1p = L [sin(tl) - 1, 0, -cos(tl)] / e = L [c(e), 0, sin(e)/e]
    sinc = np.where(np.abs(e) < 1e-8, 1.0 - e * e / 6.0, se / np.where(e == 0, 1.0, e))
    x1 = L * c
    z1 = L * sinc
    # bR1 = Rz(-delta): x_b = cos(delta) x_1, y_b = -sin(delta) x_1
    return np.stack(np.broadcast_arrays(np.cos(d) * x1, -np.sin(d) * x1, z1), axis=-1)

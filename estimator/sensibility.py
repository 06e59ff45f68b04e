"""Sensibility analysis, eqs (23)-(31): which wrenches the actuator forces can sense."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._checks import as_last_dim, as_unit_vector
from .kinematics import jacobian_x_psi


@dataclass(frozen=True)
class Screw:
    """One column of U_x as a screw in Plücker ray coordinates, eq (31).

    u = kappa_s [n; r_o x n + lambda n]: ``direction`` n (unit), ``point`` r_o (mm, the
    axis point nearest the end-disk centre, in a frame parallel to BDS), ``pitch``
    lambda (mm) and ``magnitude`` kappa_s. A screw whose first three components vanish
    (a pure moment) has infinite pitch, its direction taken from the last three and
    no point (NaN).
    """

    direction: np.ndarray
    point: np.ndarray
    pitch: float
    magnitude: float


def screw_of(u, tol: float = 1e-12) -> Screw:
    """Decompose a 6-vector [a; b] (ray coordinates) into axis, point and pitch, eq (31)."""
    u = np.asarray(u, dtype=float)
    a, b = u[:3], u[3:]
    na = float(np.linalg.norm(a))
    if na <= tol * max(1.0, float(np.linalg.norm(u))):
        nb = float(np.linalg.norm(b))
        return Screw(b / nb if nb else b, np.full(3, np.nan), float("inf"), nb)
    n = a / na
    pitch = float(a @ b) / (na * na)
    point = np.cross(a, b) / (na * na)
    return Screw(n, point, pitch, na)


@dataclass(frozen=True)
class Sensibility:
    """Result of ``sensibility``: the SVD of J_x_psi, eq (23), and its screws.

    Attributes
    ----------
    jacobian : (6, 2)   J_x_psi (mm/rad in rows 0-2).
    singular_values : (2,)   d_1 >= d_2 (mm/rad), eq (23).
    U : (6, 6), V : (2, 2)   left and right singular vectors; signs fixed so that the
        largest entry of each V column is positive.
    rank : int   number of sensible directions (1 at the straight pose).
    sensible : (6, rank)   basis of the sensible wrenches W_sb, eq (28).
    insensible : (6, 6 - rank)   basis of Nul(J_x^T), eq (30).
    screws : list of Screw, one per column of U, eq (31).
    normal_fraction : float or None   |U_s^T [n; 0]|: the share of a unit force along
        the given normal that lies in the sensible space (0: insensible, 1: fully).
    normal_gain_mm : float or None   |J_x^T [n; 0]|, the generalized force a 1 N normal
        force produces (N mm per N).
    """

    jacobian: np.ndarray
    singular_values: np.ndarray
    U: np.ndarray
    V: np.ndarray
    rank: int
    sensible: np.ndarray
    insensible: np.ndarray
    screws: list
    normal_fraction: float | None = None
    normal_gain_mm: float | None = None

    def __repr__(self) -> str:
        d1, d2 = (float(v) for v in self.singular_values)
        extra = "" if self.normal_fraction is None else f", normal fraction {self.normal_fraction:.3f}"
        return f"Sensibility(rank {self.rank}, d = {d1:.4g}, {d2:.4g} mm/rad{extra})"

    def to_dict(self) -> dict:
        def sc(s: Screw):
            return {"direction": s.direction.tolist(),
                    "point_mm": [None if np.isnan(v) else float(v) for v in s.point],
                    "pitch_mm": None if np.isinf(s.pitch) else s.pitch,
                    "magnitude": s.magnitude}
        return {"jacobian": self.jacobian.tolist(),
                "singular_values": self.singular_values.tolist(),
                "U": self.U.tolist(), "V": self.V.tolist(), "rank": self.rank,
                "sensible": self.sensible.tolist(), "insensible": self.insensible.tolist(),
                "screws": [sc(s) for s in self.screws],
                "normal_fraction": self.normal_fraction, "normal_gain_mm": self.normal_gain_mm}


def sensibility(psi, length_mm, normal=None, *, rcond: float = 1e-9) -> Sensibility:
    """SVD-based sensibility analysis, eqs (23)-(31).

    Parameters
    ----------
    psi : array_like, shape (..., 2)
        [theta_L, delta], rad.
    length_mm : float
        Backbone length L, mm.
    normal : array_like, shape (3,), optional
        A surface normal in BDS; reports how well a force along it is sensed.
    rcond : float
        d_2 / d_1 below this counts as rank 1.

    Returns
    -------
    Sensibility
        For one configuration (psi of shape (2,)), ``sensible``/``insensible`` have
        ``rank`` and ``6 - rank`` columns and ``screws`` lists the six screws. For a
        batch every field gains the leading dimensions: ``rank`` is an int array,
        ``sensible`` is U[..., :, :2] and ``insensible`` U[..., :, 2:] (at a rank-1
        configuration the second "sensible" column is insensible; ``rank`` says so),
        and ``screws`` is None (``screw_of`` decomposes any column).
    """
    psi = as_last_dim(psi, "psi", 2)
    jx = jacobian_x_psi(psi, length_mm)
    U, d, Vt = np.linalg.svd(jx, full_matrices=True)
    V = np.swapaxes(Vt, -1, -2).copy()
    # sign convention: the largest |entry| of each V column is positive (U follows)
    idx = np.argmax(np.abs(V), axis=-2)                                   # (..., 2)
    big = np.take_along_axis(V, idx[..., None, :], axis=-2)[..., 0, :]    # (..., 2)
    sign = np.where(big < 0, -1.0, 1.0)
    V *= sign[..., None, :]
    U[..., :, :2] *= sign[..., None, :]
    rank = np.where(d[..., 0] > 0, (d > rcond * d[..., :1]).sum(axis=-1), 0)
    nf = ng = None
    if normal is not None:
        n = as_unit_vector(normal, "normal")
        f = np.concatenate([n, np.zeros(3)])
        proj = np.einsum("...ij,i->...j", U[..., :, :2], f)                # (..., 2)
        proj = np.where(np.arange(2) < rank[..., None], proj, 0.0)
        nf = np.sqrt((proj ** 2).sum(axis=-1))
        ng = np.linalg.norm(np.einsum("...ij,i->...j", jx, f), axis=-1)
    if psi.ndim == 1:
        r = int(rank)
        return Sensibility(jx, d, U, V, r, U[:, :r].copy(), U[:, r:].copy(),
                           [screw_of(U[:, k]) for k in range(6)],
                           None if nf is None else float(nf), None if ng is None else float(ng))
    return Sensibility(jx, d, U, V, rank, U[..., :, :2].copy(), U[..., :, 2:].copy(), None, nf, ng)

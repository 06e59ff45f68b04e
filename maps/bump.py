"""The stiffness bump over a rigid ball, as a function of its diameter and depth.

Why this form
-------------
Pressing a flat probe into silicone above a ball deforms the layer between the probe
and the ball's top, so the measured stiffness rises as that layer thins: the bonded
thin-layer contact law (Dimitriadis et al., Biophys. J. 2002) is a low-order polynomial
in 1/h, k(h) = k_inf (1 + P(1/h)) with P(u) = c1 u + c2 u^2 + c3 u^3 + c4 u^4, where h is
the silicone over whatever is rigid below the probe. Over a ball of radius R whose top
is z below the surface, at lateral distance r < R from its centre, that is
h(r) = z + R - sqrt(R^2 - r^2); away from any ball it is the sample's own thickness T
over its rigid support (``layer_mm``). The map's background is k(T), so the map shows
the relative excess

    e(x, y) = mean over the probe footprint of (1 + P(1/h)) / (1 + P(1/T)) - 1,
    h = min(T, the thinnest layer over any ball),

with the footprint a 7-point disk stencil (centre and hexagon) of radius ``rho_mm``.
Several balls combine through the thinnest layer (the smallest h), as in the contact
law, so touching balls are one model. The thickness matters most for large balls: at
their rim the layer is z + R, not much thinner than T, and a model of the wrong T
mistakes that small step for the rim (a 13 mm ball in a 15 mm strip read 1 mm small
with a model fitted on 20 mm strips). The coefficients c1..c4 and rho_mm are not taken
from any simulator's source: they are fitted (``calibrate``) to scans of phantoms of
known balls and thicknesses, and a lab recalibrates them on its own phantoms the same
way. The stored table (``bump_table.py``) was produced by
``python -m benchmarks.calibrate_bump`` on the simulated rig with calibration seeds that
the benchmark never scores.

Peak height fixes the depth (the thinnest layer, z), the width where the layer stays
thin fixes the radius; so one fit gives both, with error bars from the sample noise.

The Hertz modulus map (``stored("modulus")``) has a table of its own. A spherical tip's
thin-layer factor is f(chi) at chi = sqrt(R d) / h (the sphere's contact radius over
the layer), and the fitted modulus averages it over the ramp's depths d up to the full
indentation D; so its excess is the same kind of polynomial in 1/h, but scaled by the
contact size s = sqrt(R D): coefficient ck goes as s^k. The table records the s it was
calibrated at (``contact_mm``), and ``at_contact`` carries it to a scan's own (a
softer tissue, whose threshold contact comes later, indents deeper; another tip or
depth). A flat punch's footprint is its fixed radius: the stiffness table has no s.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

# 7-point disk stencil (unit radius): centre and hexagon
_ANG = np.arange(6) * np.pi / 3
_STENCIL = np.column_stack([np.concatenate([[0.0], np.cos(_ANG)]), np.concatenate([[0.0], np.sin(_ANG)])])


@dataclass(frozen=True)
class BumpModel:
    """Calibrated bump model.

    Attributes
    ----------
    coeffs : (4,) float
        c1..c4 of the thin-layer polynomial P(1/h) (h in mm; ck in mm^k).
    rho_mm : float
        Radius of the footprint stencil, mm.
    layer_mm : float
        The sample's thickness T over its rigid support, mm (``inf``: a half-space).
        ``with_layer`` gives the model of another sample; the stored table's is its
        reference thickness, used when a sample's is not known.
    diameter_sys_mm, depth_sys_mm : float
        Systematic (model) error of a fitted diameter and depth, mm, measured on the
        calibration phantoms; added in quadrature to the statistical error.
    diameter_range_mm, depth_range_mm, layer_range_mm : (2,) float
        The ranges it was calibrated over.
    note : str
        How the table was produced.
    contact_mm : float
        A modulus table's contact size s = sqrt(R D) at full indentation, mm, that it was
        calibrated at (``at_contact``); NaN for the stiffness's.
    """

    coeffs: tuple
    rho_mm: float
    layer_mm: float = 15.0
    diameter_sys_mm: float = 0.0
    depth_sys_mm: float = 0.0
    diameter_range_mm: tuple = (3.0, 15.0)
    depth_range_mm: tuple = (0.5, 3.0)
    layer_range_mm: tuple = (12.0, 25.0)
    note: str = ""
    contact_mm: float = float("nan")

    def __post_init__(self):
        if len(self.coeffs) != 4:
            raise ValueError(f"coeffs must be c1..c4 (4 numbers), got {len(self.coeffs)}")
        if not (self.layer_mm > 0):
            raise ValueError(f"layer_mm must be a positive thickness in mm (or inf), got {self.layer_mm}")

    @classmethod
    def stored(cls, signal: str = "stiffness") -> "BumpModel":
        """The table committed with the package (see ``bump_table.py``) for the map of
        ``signal``: "stiffness" (a flat probe's slope, N/mm) or "modulus" (the Hertz
        modulus of a spherical tip's ramps, kPa)."""
        from . import bump_table
        names = {"stiffness": "TABLE", "modulus": "MODULUS_TABLE"}
        if signal not in names:
            raise ValueError(f"signal must be one of {', '.join(map(repr, names))}, got {signal!r}")
        return cls(**getattr(bump_table, names[signal]))

    def at_contact(self, contact_mm: float) -> "BumpModel":
        """A modulus table carried to a scan whose sphere contact at full indentation is
        ``contact_mm`` = sqrt(R D), mm: ck scaled by (s / s0)^k and the footprint by s / s0,
        since the excess depends on chi = s / h alone (see the module docstring)."""
        if not math.isfinite(self.contact_mm):
            raise ValueError("this table has no contact size (contact_mm): a flat punch's footprint does not scale")
        if not (isinstance(contact_mm, (int, float)) and math.isfinite(contact_mm) and contact_mm > 0):
            raise ValueError(f"contact_mm must be a positive size in mm, got {contact_mm!r}")
        q = float(contact_mm) / self.contact_mm
        return replace(self, coeffs=tuple(c * q ** (k + 1) for k, c in enumerate(self.coeffs)),
                       rho_mm=self.rho_mm * q, contact_mm=float(contact_mm))

    def with_layer(self, layer_mm: float) -> "BumpModel":
        """The same calibration for a sample ``layer_mm`` thick over its support, mm."""
        return replace(self, layer_mm=float(layer_mm))

    def law(self, u):
        """P(u) of the thin-layer law, u = 1/h in 1/mm: k(h) / k_inf - 1."""
        c1, c2, c3, c4 = self.coeffs
        u = np.asarray(u, float)
        return u * (c1 + u * (c2 + u * (c3 + u * c4)))

    def excess(self, x, y, balls) -> np.ndarray:
        """Relative stiffness excess e over the background at points (x, y).

        Parameters
        ----------
        x, y : array_like, shape (n,)
            Positions, mm.
        balls : array_like, shape (k, 4)
            Rows (x0, y0, diameter, depth), mm.

        Returns
        -------
        ndarray, shape (n,)
            Dimensionless excess (stiffness / background - 1).
        """
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        b = np.atleast_2d(np.asarray(balls, float))
        px = x[:, None] + self.rho_mm * _STENCIL[:, 0]          # (n, 7)
        py = y[:, None] + self.rho_mm * _STENCIL[:, 1]
        h = np.full(px.shape, float(self.layer_mm))
        for x0, y0, d, z in b:
            R = d / 2
            r2 = (px - x0) ** 2 + (py - y0) ** 2
            inside = r2 < R * R
            hb = np.where(inside, z + R - np.sqrt(np.where(inside, R * R - r2, 0.0)), np.inf)
            h = np.minimum(h, hb)
        base = 1.0 + self.law(1.0 / float(self.layer_mm))
        return (1.0 + self.law(1.0 / np.maximum(h, 1e-3))).mean(axis=1) / base - 1.0


@dataclass(frozen=True)
class BallFit:
    """Fitted balls of one cluster: params (k, 4) rows (x0, y0, diameter, depth) mm,
    their standard errors (k, 4) mm (statistical and systematic), the fitted
    background scale and the reduced chi-square of the fit."""

    params: np.ndarray
    std: np.ndarray
    scale: float
    chi2_red: float
    ok: bool


def fit_balls(model: BumpModel, x, y, k, background, sigma, guess, *, others=None) -> BallFit:
    """Fit ``len(guess)`` balls jointly to samples: k = background * s * (1 + e).

    Parameters
    ----------
    model : BumpModel
    x, y : array_like, shape (n,)
        Sample positions, mm.
    k : array_like, shape (n,)
        Measured stiffness, N/mm.
    background : array_like, shape (n,)
        Background stiffness at the samples, N/mm.
    sigma : float
        Sample noise, N/mm (std).
    guess : array_like, shape (m, 4)
        Starting rows (x0, y0, diameter, depth), mm.
    others : array_like, shape (j, 4), optional
        Neighbouring balls held fixed (their bumps are part of the model).

    Returns
    -------
    BallFit
        Standard errors are sqrt(diag((J^T J)^-1)) scaled by the reduced chi-square
        when it exceeds 1, and the model's systematic errors added in quadrature.
    """
    from scipy.optimize import least_squares

    x, y, k, bg = (np.asarray(v, float).ravel() for v in (x, y, k, background))
    g = np.atleast_2d(np.asarray(guess, float)).copy()
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a positive noise level in N/mm, got {sigma}")
    m = len(g)
    lo_d, hi_d = 1.0, 24.0
    lo_z, hi_z = 0.05, 10.0
    g[:, 2] = np.clip(g[:, 2], lo_d + 1e-6, hi_d - 1e-6)
    g[:, 3] = np.clip(g[:, 3], lo_z + 1e-6, hi_z - 1e-6)
    shift = np.maximum(1.5, g[:, 2] / 2)
    lo = np.column_stack([g[:, 0] - shift, g[:, 1] - shift, np.full(m, lo_d), np.full(m, lo_z)]).ravel()
    hi = np.column_stack([g[:, 0] + shift, g[:, 1] + shift, np.full(m, hi_d), np.full(m, hi_z)]).ravel()
    p0 = np.concatenate([g.ravel(), [1.0]])
    lo = np.concatenate([lo, [0.5]])
    hi = np.concatenate([hi, [2.0]])

    fixed = np.zeros((0, 4)) if others is None or not len(others) else np.atleast_2d(np.asarray(others, float))

    def resid(p):
        e = model.excess(x, y, np.vstack([p[:-1].reshape(m, 4), fixed]))
        return (k - bg * p[-1] * (1 + e)) / sigma

    try:
        scale = np.concatenate([np.tile([0.3, 0.3, 0.5, 0.1], m), [0.01]])
        sol = least_squares(resid, p0, bounds=(lo, hi), x_scale=scale, diff_step=1e-4, max_nfev=200 * len(p0))
        if sol.status == 0:   # out of evaluations, not diverged: go on from where it stopped
            sol = least_squares(resid, sol.x, bounds=(lo, hi), x_scale=scale, diff_step=1e-4, max_nfev=800 * len(p0))
        ok = bool(sol.success)
        p = sol.x
        J = sol.jac
        dof = max(1, len(k) - len(p))
        chi2 = float(np.sum(sol.fun ** 2) / dof)
        cov = np.linalg.pinv(J.T @ J) * max(1.0, chi2)
        stat = np.sqrt(np.clip(np.diag(cov)[:-1], 0, None)).reshape(m, 4)
    except (ValueError, np.linalg.LinAlgError):
        ok, p, chi2, stat = False, p0, float("nan"), np.full((m, 4), np.nan)
    sys_ = np.array([0.0, 0.0, model.diameter_sys_mm, model.depth_sys_mm])
    std = np.sqrt(stat ** 2 + sys_ ** 2)
    return BallFit(p[:-1].reshape(m, 4), std, float(p[-1]), chi2, ok)


def calibrate(scans, *, start: BumpModel | None = None, support_mm: float = 2.5) -> BumpModel:
    """Fit the model's coefficients to scans of phantoms whose balls are known.

    Parameters
    ----------
    scans : iterable of dict
        Each with ``x, y, k`` (n,) sample positions (mm) and stiffness (N/mm),
        ``background`` (n,) N/mm, ``sigma`` N/mm, ``balls`` (m, 4) true rows
        (x0, y0, diameter, depth), mm, and ``layer_mm``, the phantom's thickness over
        its support, mm. Phantoms of several thicknesses tell the law's shape P apart
        from any one background.
    start : BumpModel, optional
        Starting coefficients (default: a rough thin-layer guess); its ``layer_mm`` is
        the returned model's.
    support_mm : float
        Samples within a ball's radius + this are used.

    Returns
    -------
    BumpModel
        Coefficients and footprint radius; the systematic errors are left at 0 (the
        caller measures them on held-out fits, see ``benchmarks.calibrate_bump``).
    """
    from scipy.optimize import least_squares

    start = start or BumpModel((0.8, 0.6, 0.4, 0.05), 0.45)
    data = []
    for s in scans:
        balls = np.atleast_2d(np.asarray(s["balls"], float))
        x, y = np.asarray(s["x"], float), np.asarray(s["y"], float)
        near = np.zeros(len(x), bool)
        for x0, y0, d, _ in balls:
            near |= np.hypot(x - x0, y - y0) < d / 2 + support_mm
        data.append((x[near], y[near], np.asarray(s["k"], float)[near], np.asarray(s["background"], float)[near],
                     float(s["sigma"]), balls, float(s["layer_mm"])))
    if not data:
        raise ValueError("calibrate needs at least one scan")

    def resid(p):
        mod = BumpModel(tuple(p[:4]), float(p[4]))
        return np.concatenate([(k - bg * (1 + mod.with_layer(t).excess(x, y, balls))) / sg
                               for x, y, k, bg, sg, balls, t in data])

    p0 = np.array(list(start.coeffs) + [start.rho_mm])
    sol = least_squares(resid, p0, bounds=([-10, -10, -10, -10, 0.0], [10, 10, 10, 10, 2.0]), x_scale="jac")
    return replace(start, coeffs=tuple(float(v) for v in sol.x[:4]), rho_mm=float(sol.x[4]), note="")

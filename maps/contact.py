"""Young's modulus from a force-depth ramp: a spherical (Hertz) contact fit with the
contact point free.

Why this model
--------------
Tissue pressed by a round tip does not answer with a line: the contact area grows with
the depth, so the force rises as depth^1.5 (Hertz, for a sphere of radius R on an
elastic half-space),

    F(d) = F0 + 4/3 E / (1 - nu^2) sqrt(R) (d - d_c)^1.5 f(chi)   for d > d_c,
    F(d) = F0                                                      before contact,

with E Young's modulus, nu Poisson's ratio, d_c the contact point and F0 the force
offset (the load cells' residual tare). f is 1 for a half-space; for a layer h thick
bonded to a rigid support it is the thin-layer correction of Dimitriadis et al.
(Biophys. J. 82, 2002, eq. 12, incompressible layer),

    f(chi) = 1 + 1.133 chi + 1.283 chi^2 + 0.769 chi^3 + 0.0975 chi^4,  chi = sqrt(R (d - d_c)) / h.

As the atomic-force-microscopy tools do (nanite, AtomicJ), the contact point is a free
parameter of the fit over the whole ramp, not a threshold: a threshold declares contact
late, where the curve is already steep, and the slope after it depends on the
threshold. For a given d_c the model is linear in F0 and in the amplitude
A = 4/3 E/(1 - nu^2) sqrt(R), so the fit profiles the residual over d_c (a grid, then
a bounded refinement) with (F0, A) solved exactly at each d_c.

Units: depth mm, force N, R and h mm, so E comes out in N/mm^2 = MPa and is reported in
kPa (x 1000), the unit the literature on liver and tumours uses.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: the bonded, incompressible thin-layer polynomial (Dimitriadis et al. 2002, eq. 12)
THIN_LAYER = (1.0, 1.133, 1.283, 0.769, 0.0975)

#: outliers: a point off the first fit by more than this many noise sigmas is dropped
OUTLIER_SIGMA = 5.0
#: at most this share of a ramp's points may be dropped as outliers
MAX_OUTLIER_SHARE = 0.1
#: a fit whose chi-square exceeds its degrees of freedom by this many of its standard
#: deviations (sqrt(2 dof)) is not explained by the model
CHI2_SIGMA = 5.0
#: a line explains a ramp better than Hertz when its chi-square is lower by this much
#: (a likelihood ratio of exp(12.5), the same 5 sigmas as everywhere here)
LAW_CHI2 = 25.0
#: contact points on the profile's first grid (the refinement then works in the best cell):
#: at low signal the profile is bumpy, and 97 put the softest benchmark phantom's median
#: error at 5.3 % and 54 um instead of 4.5 % and 49 um
GRID_POINTS = 241
#: a ramp needs this many points beyond its contact point for a modulus
MIN_IN_CONTACT = 4


@dataclass(frozen=True)
class HertzFit:
    """The Hertz fit of one force-depth ramp.

    modulus_kpa, modulus_std_kpa : Young's modulus E and its standard error, kPa (NaN
        when the ramp has no usable fit).
    contact_mm, contact_std_mm : the contact point d_c in the ramp's own depth origin
        and its standard error, mm.
    offset_n : the force before contact F0, N (given or fitted).
    rms_n : rms residual of the kept points about the fit, N.
    points : points fitted; in_contact : those beyond d_c; dropped : outliers left out.
    flag : "" for a usable fit, else why it gives no modulus.
    """

    modulus_kpa: float
    modulus_std_kpa: float
    contact_mm: float
    contact_std_mm: float
    offset_n: float
    rms_n: float
    points: int
    in_contact: int
    dropped: int
    flag: str

    @property
    def ok(self) -> bool:
        return not self.flag


def thin_layer_factor(chi):
    """f(chi) of the bonded thin-layer correction (Dimitriadis et al. 2002, eq. 12)."""
    chi = np.asarray(chi, float)
    c = THIN_LAYER
    return c[0] + chi * (c[1] + chi * (c[2] + chi * (c[3] + chi * c[4])))


def contact_size_mm(span_mm, tip_radius_mm: float) -> float:
    """The sphere's contact size at full indentation, s = sqrt(R D), mm, of a scan's
    ramps: R the tip radius (mm), D the median of ``span_mm`` (each ramp's indentation
    from its fitted contact point to its end, mm; NaN entries skipped). The thin-layer
    factor's argument over a layer h is s / h (Dimitriadis et al. 2002), so a modulus
    map's bump over a ball scales with it (``maps.bump.BumpModel.at_contact``). NaN when
    no span is finite and positive."""
    d = np.asarray(span_mm, float)
    d = d[np.isfinite(d) & (d > 0)]
    if not len(d) or not (tip_radius_mm > 0):
        return float("nan")
    return float(math.sqrt(tip_radius_mm * float(np.median(d))))


def _shape(depth, contact, tip_radius_mm, thickness_mm, power=1.5, relaxation=None):
    """(d - d_c)^1.5 f(chi) beyond contact, 0 before: the force per unit amplitude A
    (``power`` 1: a flat punch's line, (d - d_c), whose amplitude is the stiffness);
    with ``relaxation``, that of a standard linear solid (``_hereditary``)."""
    x = np.clip(depth - contact, 0.0, None)
    g = x ** power
    if power != 1 and thickness_mm is not None and math.isfinite(thickness_mm):
        g = g * thin_layer_factor(np.sqrt(tip_radius_mm * x) / thickness_mm)
    return g if relaxation is None else _hereditary(g, depth, relaxation)


def _hereditary(g, depth, relaxation):
    """The elastic shapes ``g`` (..., m) at sorted ``depth`` (m,) of a ramp driven at a
    constant speed, as a standard linear solid answers them (``maps.relaxation``):
    g + (E_0/E_inf - 1) int exp(-(t - s)/tau) dg(s), the integral exact for g linear in
    time between points. ``relaxation`` = (tau s, E_0/E_inf - 1, speed mm/s); the
    amplitude of the result is the relaxed modulus's."""
    tau, gain, speed = relaxation
    dt = np.diff(np.asarray(depth, float)) / speed
    e = np.exp(-dt / tau)
    w = np.where(dt > 0, -tau / np.where(dt > 0, dt, 1.0) * np.expm1(-dt / tau), 1.0)
    g = np.asarray(g, float)
    p = np.empty_like(g)
    p[..., 0] = g[..., 0]
    for i in range(1, g.shape[-1]):
        p[..., i] = p[..., i - 1] * e[i - 1] + (g[..., i] - g[..., i - 1]) * w[i - 1]
    return g + gain * p


def _shape_slope(depth, contact, tip_radius_mm, thickness_mm, power=1.5, relaxation=None, eps=1e-7):
    """d shape / d d_c, by a central difference (the thin-layer factor's makes it messy)."""
    return (_shape(depth, contact + eps, tip_radius_mm, thickness_mm, power, relaxation)
            - _shape(depth, contact - eps, tip_radius_mm, thickness_mm, power, relaxation)) / (2 * eps)


def hertz_force(depth_mm, modulus_kpa, contact_mm, *, tip_radius_mm, poisson=0.5, offset_n=0.0,
                thickness_mm=None, relaxation=None):
    """The model's force at each depth, N (see the module docstring).

    Parameters
    ----------
    depth_mm : array_like, shape (m,)
        Depth of each point, mm, in the same origin as ``contact_mm``.
    modulus_kpa : float
        Young's modulus E, kPa.
    contact_mm : float
        Contact point d_c, mm.
    tip_radius_mm : float
        Radius R of the spherical tip, mm.
    poisson : float
        Poisson's ratio nu of the sample.
    offset_n : float
        Force before contact F0, N.
    thickness_mm : float, optional
        Thickness h of a layer bonded to a rigid support, mm; None: a half-space.
    relaxation : (tau s, E_0/E_inf - 1, speed mm/s), optional
        A standard linear solid pressed at a constant speed (as ``fit_hertz``'s): the
        depths are then the ramp's in order, and ``modulus_kpa`` the relaxed modulus.
    """
    amp = _amplitude(modulus_kpa, tip_radius_mm, poisson)
    return offset_n + amp * _shape(np.asarray(depth_mm, float), contact_mm, tip_radius_mm, thickness_mm,
                                   relaxation=relaxation)


def _amplitude(modulus_kpa, tip_radius_mm, poisson):
    """A = 4/3 E/(1 - nu^2) sqrt(R), N/mm^1.5, for E in kPa."""
    return 4.0 / 3.0 * (modulus_kpa / 1000.0) / (1.0 - poisson ** 2) * math.sqrt(tip_radius_mm)


def _solve(d, f, contact, tip_radius_mm, thickness_mm, offset_n, power=1.5, relaxation=None):
    """(ssr, offset, amplitude) of the linear part at a fixed contact point."""
    g = _shape(d, contact, tip_radius_mm, thickness_mm, power, relaxation)
    if offset_n is None:
        gm, fm = g.mean(), f.mean()
        sgg = float(np.sum((g - gm) ** 2))
        if sgg <= 0:
            return float(np.sum((f - fm) ** 2)), fm, 0.0
        amp = float(np.sum((g - gm) * (f - fm)) / sgg)
        off = fm - amp * gm
        if amp < 0:   # a falling ramp is no contact: the best non-negative amplitude is 0
            amp, off = 0.0, fm
    else:
        off = float(offset_n)
        sgg = float(np.sum(g * g))
        amp = max(0.0, float(np.sum(g * (f - off)) / sgg)) if sgg > 0 else 0.0
    r = f - off - amp * g
    return float(np.sum(r * r)), float(off), amp


def _grid_ssr(d, f, grid, tip_radius_mm, thickness_mm, offset_n, power, relaxation=None):
    """``_solve``'s residual at every contact point of ``grid`` at once, (g,): one (g, m)
    array, not g calls (a ramp is fitted at every point of a scan)."""
    x = np.clip(d[None, :] - grid[:, None], 0.0, None)
    g = x ** power
    if power != 1 and thickness_mm is not None and math.isfinite(thickness_mm):
        g = g * thin_layer_factor(np.sqrt(tip_radius_mm * x) / thickness_mm)
    if relaxation is not None:
        g = _hereditary(g, d, relaxation)
    if offset_n is None:
        gc = g - g.mean(axis=1, keepdims=True)
        fc = f - f.mean()
        sgg = np.einsum("ij,ij->i", gc, gc)
        sgf = gc @ fc
        amp = np.where(sgg > 0, sgf / np.where(sgg > 0, sgg, 1.0), 0.0)
        amp = np.maximum(amp, 0.0)           # a falling ramp is no contact (as _solve)
        r = fc[None, :] - amp[:, None] * gc
    else:
        fo = f - float(offset_n)
        sgg = np.einsum("ij,ij->i", g, g)
        amp = np.maximum(0.0, np.where(sgg > 0, (g @ fo) / np.where(sgg > 0, sgg, 1.0), 0.0))
        r = fo[None, :] - amp[:, None] * g
    return np.einsum("ij,ij->i", r, r)


def _best_contact(d, f, tip_radius_mm, thickness_mm, offset_n, power=1.5, relaxation=None):
    """The contact point that minimises the residual: a grid over [d0 - span, d1], then
    a bounded refinement in the best cell. Returns (contact, ssr, offset, amplitude)."""
    from scipy.optimize import minimize_scalar

    span = float(d[-1] - d[0])
    lo = d[0] - (span if offset_n is not None else 0.0)   # before the ramp only with a known offset
    grid = np.linspace(lo, d[-1], GRID_POINTS)
    ssr = _grid_ssr(d, f, grid, tip_radius_mm, thickness_mm, offset_n, power, relaxation)
    i = int(np.argmin(ssr))
    a, b = grid[max(0, i - 1)], grid[min(len(grid) - 1, i + 1)]
    if b > a:
        res = minimize_scalar(lambda c: _solve(d, f, c, tip_radius_mm, thickness_mm, offset_n, power, relaxation)[0],
                              bounds=(a, b),
                              method="bounded", options={"xatol": 1e-6 * max(span, 1e-3)})
        c = float(res.x) if res.fun <= ssr[i] else float(grid[i])
    else:
        c = float(grid[i])
    s, off, amp = _solve(d, f, c, tip_radius_mm, thickness_mm, offset_n, power, relaxation)
    return c, s, off, amp


def _profile_fit(d, f, tip_radius_mm, thickness_mm, noise_n, offset_n, power, relaxation=None):
    """The contact fit of sorted points, outliers dropped: (d, f, contact, ssr, offset,
    amplitude, offset fitted?, dropped)."""
    n = len(d)

    def fit(d, f):
        c, s, off, amp = _best_contact(d, f, tip_radius_mm, thickness_mm, offset_n, power, relaxation)
        if offset_n is None and np.sum(d < c) < 2:   # begins in contact: F0 cannot be told from d_c
            c, s, off, amp = _best_contact(d, f, tip_radius_mm, thickness_mm, 0.0, power, relaxation)
            return c, s, off, amp, False
        return c, s, off, amp, offset_n is None

    c, s, off, amp, off_free = fit(d, f)
    # outliers (a garbled reading, a spike): the worst point, while it is off the fit by
    # OUTLIER_SIGMA noise sigmas, one at a time (a spike drags the first fit toward it,
    # so its neighbours would look off too)
    dropped = 0
    while dropped < MAX_OUTLIER_SHARE * n:
        r = f - off - amp * _shape(d, c, tip_radius_mm, thickness_mm, power, relaxation)
        sigma = noise_n if noise_n is not None else 1.4826 * float(np.median(np.abs(r - np.median(r))))
        worst = int(np.argmax(np.abs(r)))
        if not (sigma > 0 and abs(r[worst]) > OUTLIER_SIGMA * sigma):
            break
        d, f = np.delete(d, worst), np.delete(f, worst)
        dropped += 1
        c, s, off, amp, off_free = fit(d, f)
    return d, f, c, s, off, amp, off_free, dropped


def _sorted_points(depth_mm, force_n):
    d = np.asarray(depth_mm, float).ravel()
    f = np.asarray(force_n, float).ravel()
    if d.shape != f.shape:
        raise ValueError(f"depth_mm and force_n must have the same length, got {d.shape} and {f.shape}")
    keep = np.isfinite(d) & np.isfinite(f)
    d, f = d[keep], f[keep]
    order = np.argsort(d, kind="stable")
    return d[order], f[order]


@dataclass(frozen=True)
class LineContactFit:
    """A flat punch's contact fit of one ramp, F = F0 + k (d - d_c) beyond d_c: the
    stiffness k (N/mm), the contact point (mm), the rms residual (N), points kept and
    dropped; NaN where there are too few points."""

    stiffness: float
    contact_mm: float
    rms_n: float
    points: int
    dropped: int


def fit_line_contact(depth_mm, force_n, *, noise_n: float | None = None, offset_n: float | None = None) -> LineContactFit:
    """The linear contact law with its contact point free, fitted as ``fit_hertz`` fits
    Hertz's (same profile, same outlier rule): the other law a ramp may follow, to which
    the Hertz fit is compared. Arguments as ``fit_hertz``'s."""
    d, f = _sorted_points(depth_mm, force_n)
    if len(d) < MIN_IN_CONTACT + 1 or np.ptp(d) <= 0:
        return LineContactFit(np.nan, np.nan, np.nan, len(d), 0)
    d, f, c, s, off, amp, _, dropped = _profile_fit(d, f, 1.0, None, noise_n, offset_n, 1.0)
    return LineContactFit(float(amp), float(c), math.sqrt(s / len(d)), len(d), dropped)


def fit_hertz(depth_mm, force_n, *, tip_radius_mm: float, poisson: float = 0.5, noise_n: float | None = None,
              offset_n: float | None = None, thickness_mm: float | None = None,
              relaxation: tuple | None = None) -> HertzFit:
    """Fit the Hertz model with a free contact point to one ramp.

    Parameters
    ----------
    depth_mm : array_like, shape (m,)
        Depth of each point, mm, increasing into the sample (any origin).
    force_n : array_like, shape (m,)
        Normal force of each point, N. Non-finite points are skipped.
    tip_radius_mm : float
        Radius R of the spherical tip, mm.
    poisson : float
        Poisson's ratio nu of the sample (0.5: incompressible tissue and silicone).
    noise_n : float, optional
        The force noise, N (std). Given, it judges outliers and whether the model
        explains the ramp (a chi-square test); else both use the residuals' own
        spread, and only outliers are judged.
    offset_n : float, optional
        The force before contact, N. None: fitted, when at least two points lie
        before the contact point; a ramp that begins in contact cannot tell F0 from
        d_c, so it is then fixed at 0 (the tared load cells) and d_c may lie before
        the ramp's first point.
    thickness_mm : float, optional
        Thickness of a layer bonded to a rigid support, mm: the thin-layer correction.
    relaxation : (tau s, E_0/E_inf - 1, speed mm/s), optional
        A viscoelastic sample (``maps.relaxation``, from a hold) probed by a ramp at a
        constant speed: the model is then the standard linear solid's hereditary
        integral of the Hertz force, and the modulus the relaxed one, E_inf.

    Returns
    -------
    HertzFit
        Standard errors from the Jacobian of all three parameters at the optimum,
        scaled by the residual variance (or the noise's, when given and larger).
    """
    for name, v, ok in (("tip_radius_mm", tip_radius_mm, lambda v: v > 0), ("poisson", poisson, lambda v: -1 < v < 0.5 + 1e-12),
                        ("noise_n", noise_n, lambda v: v is None or v > 0),
                        ("thickness_mm", thickness_mm, lambda v: v is None or v > 0)):
        if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and ok(v)):
            raise ValueError(f"{name} must be a finite number in range, got {v!r}")
    d, f = _sorted_points(depth_mm, force_n)
    n = len(d)

    def empty(flag, **kw):
        base = dict(modulus_kpa=np.nan, modulus_std_kpa=np.nan, contact_mm=np.nan, contact_std_mm=np.nan,
                    offset_n=np.nan, rms_n=np.nan, points=n, in_contact=0, dropped=0, flag=flag)
        return HertzFit(**{**base, **kw})

    if n < MIN_IN_CONTACT + 1 or np.ptp(d) <= 0:
        return empty(f"too few points ({n}, at least {MIN_IN_CONTACT + 1} at distinct depths)")

    d, f, c, s, off, amp, off_free, dropped = _profile_fit(d, f, tip_radius_mm, thickness_mm, noise_n, offset_n, 1.5,
                                                           relaxation)
    m = len(d)
    rms = math.sqrt(s / m)
    inside = int(np.sum(d > c))
    p = 3 if off_free else 2
    dof = max(1, m - p)
    common = dict(contact_mm=c, offset_n=off, rms_n=rms, points=m, in_contact=inside, dropped=dropped)
    if inside < MIN_IN_CONTACT:
        return empty(f"no contact in the ramp (contact point {c:.3f} mm, {inside} point(s) beyond it; "
                     f"at least {MIN_IN_CONTACT} needed)", **common)
    if amp <= 0:
        return empty("no contact in the ramp: the force does not rise with depth", **common)
    # standard errors: Jacobian of (A, d_c[, F0])
    g = _shape(d, c, tip_radius_mm, thickness_mm, relaxation=relaxation)
    cols = [g, -amp * _shape_slope(d, c, tip_radius_mm, thickness_mm, relaxation=relaxation)] + ([np.ones(m)] if off_free else [])
    J = np.column_stack(cols)
    var = s / dof
    if noise_n is not None:
        var = max(var, noise_n ** 2)
    try:
        cov = np.linalg.inv(J.T @ J) * var
    except np.linalg.LinAlgError:
        return empty("the fit's parameters are not determined (singular Jacobian)", **common)
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    to_kpa = 1000.0 * 0.75 * (1.0 - poisson ** 2) / math.sqrt(tip_radius_mm)   # E (kPa) per unit A
    flag = ""
    if noise_n is not None and s / noise_n ** 2 > dof + CHI2_SIGMA * math.sqrt(2 * dof):
        flag = (f"the contact model does not explain the ramp (rms {rms:.3g} N against noise {noise_n:.3g} N)")
    E = amp * to_kpa
    return HertzFit(modulus_kpa=E if not flag else np.nan, modulus_std_kpa=sd[0] * to_kpa if not flag else np.nan,
                    contact_mm=c, contact_std_mm=float(sd[1]), offset_n=off, rms_n=rms, points=m, in_contact=inside,
                    dropped=dropped, flag=flag)


def preferred_law(hertz: HertzFit, line: LineContactFit, noise_n: float | None) -> str:
    """Which contact law explains a ramp decisively better: "hertz", "line", or "" when
    neither does. Decisively: a chi-square lower by ``LAW_CHI2`` (both fits have the same
    number of parameters, so this is their likelihood ratio). Without a noise level, the
    residuals of the better fit stand in for it."""
    if not (np.isfinite(hertz.rms_n) and np.isfinite(line.rms_n)):
        return ""
    sigma2 = noise_n ** 2 if noise_n else min(hertz.rms_n, line.rms_n) ** 2
    if not sigma2 > 0:
        return ""
    diff = (hertz.rms_n ** 2 * hertz.points - line.rms_n ** 2 * line.points) / sigma2
    return "line" if diff > LAW_CHI2 else "hertz" if diff < -LAW_CHI2 else ""


def hertz_fits_better(hertz: HertzFit, line: LineContactFit) -> bool:
    """Whether the Hertz fit leaves less residual than the line (both usable): which
    contact point a ramp's linear stiffness starts from. Not "decisively": the span of a
    curved ramp's slope must not change from point to point with the evidence."""
    if not (hertz.ok and np.isfinite(hertz.rms_n) and np.isfinite(line.rms_n)):
        return False
    return hertz.rms_n ** 2 * hertz.points < line.rms_n ** 2 * line.points


def ramp_noise(depth_mm, force_n) -> float:
    """The force noise of a densely sampled ramp, from itself, N (std): the robust spread
    of the second differences of the force in depth order, which cancel the ramp's own
    slope (and nearly all of its curvature). A load-cell baseline of a few readings
    underestimates it: motion adds noise a still probe does not show. NaN for fewer than
    five points."""
    d, f = _sorted_points(depth_mm, force_n)
    if len(f) < 5:
        return float("nan")
    dd = f[2:] - 2 * f[1:-1] + f[:-2]          # var = 6 sigma^2 for white noise
    return float(1.4826 * np.median(np.abs(dd - np.median(dd))) / math.sqrt(6.0))


@dataclass(frozen=True)
class RampMechanics:
    """One ramp's two contact fits and how they compare: ``hertz`` and ``line`` (the fits),
    ``law`` (``preferred_law``: "hertz", "line" or ""), and ``hertz_better``
    (``hertz_fits_better``). ``has_modulus``: the Hertz fit is usable and the line does not
    explain the ramp decisively better."""

    hertz: HertzFit
    line: LineContactFit
    law: str
    hertz_better: bool

    @property
    def has_modulus(self) -> bool:
        return self.hertz.ok and self.law != "line"


def assess_ramp(depth_mm, force_n, *, tip_radius_mm: float, poisson: float = 0.5, noise_n: float | None = None,
                thickness_mm: float | None = None) -> RampMechanics:
    """Fit a ramp with both contact laws and compare them (arguments as ``fit_hertz``'s)."""
    hz = fit_hertz(depth_mm, force_n, tip_radius_mm=tip_radius_mm, poisson=poisson, noise_n=noise_n,
                   thickness_mm=thickness_mm)
    line = fit_line_contact(depth_mm, force_n, noise_n=noise_n)
    return RampMechanics(hz, line, preferred_law(hz, line, noise_n), hertz_fits_better(hz, line))

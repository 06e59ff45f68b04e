"""Stress relaxation during a hold at full depth: a standard linear solid.

Why this model
--------------
Tissue and silicone are viscoelastic: held at a fixed depth, the force they push back
with decays. The simplest solid that relaxes to a finite force is the standard linear
solid (a spring in parallel with a spring-dashpot arm), whose relaxation modulus is

    E(t) = E_inf + (E_0 - E_inf) exp(-t / tau),

with E_0 the instantaneous and E_inf the relaxed modulus and tau the relaxation time.
For a rigid sphere the elastic contact force is E Phi(d) with
Phi(d) = 4/3 sqrt(R) / (1 - nu^2) d^1.5 f(chi) (``maps.contact``), and by the
correspondence principle (Lee & Radok, J. Appl. Mech. 27, 1960) the viscoelastic one,
while the contact grows, is the hereditary integral

    F(t) = int_0^t E(t - s) dPhi(s)/ds ds
         = E_inf Phi(t) + (E_0 - E_inf) int_0^t exp(-(t - s)/tau) dPhi(s).

Held at depth from t_h on, Phi stays Phi_h and the integral only decays, so every
reading of the hold follows

    F(t) = F_inf + A exp(-(t - t_h) / tau),   F_inf = E_inf Phi_h,  A = (E_0 - E_inf) J,

with J = int_ramp exp(-(t_h - s)/tau) dPhi(s) <= Phi_h: whatever the ramp's shape, one
exponential (``fit_relaxation``). The relaxed-to-instant modulus ratio r = E_inf / E_0
then follows from A / F_inf = (1/r - 1) kappa, kappa = J / Phi_h: the share of the
ramp's load applied "recently" on the scale of tau (1 for an instantaneous step; a ramp
as long as tau has relaxed during its own rise, kappa < 1, and reading r as
F_inf / (F_inf + A) would overstate it). ``relaxed_ratio`` computes kappa from the
ramp's own depths and times. The same holds for a flat punch with Phi proportional to d.

Units: time s, force N, depth mm.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: a relaxation is resolved when the hold spans at least this many fitted time
#: constants (a shorter hold sees the start of a curve, whose tau and amplitude trade off)
MIN_HOLD_TAUS = 1.0
#: ... and the fitted time constant has at most this relative standard error (5 sigmas)
MAX_TAU_REL_ERR = 0.2
#: the force must fall by this many standard errors over the hold, and the decay's
#: fitted amplitude be this many of its own (5 sigmas)
MIN_AMPLITUDE_SIGMA = 5.0
#: time constants tried on the profile's first grid, log-spaced
GRID_POINTS = 97


@dataclass(frozen=True)
class RelaxationFit:
    """The fit of a hold's readings to F(t) = F_inf + A exp(-t / tau).

    relaxed_force_n, relaxed_force_std_n : F_inf and its standard error, N.
    amplitude_n, amplitude_std_n : A, the decaying part at t = 0 (the hold's start), N.
    time_s, time_std_s : tau and its standard error, s (NaN when not resolved).
    rms_n : rms residual, N; points : readings fitted.
    flag : "" when the relaxation is resolved, else why not (a hold too short to tell,
        no decay above the noise).
    """

    relaxed_force_n: float
    relaxed_force_std_n: float
    amplitude_n: float
    amplitude_std_n: float
    time_s: float
    time_std_s: float
    rms_n: float
    points: int
    flag: str = ""

    @property
    def ok(self) -> bool:
        return not self.flag


def _solve(t, f, tau):
    """(F_inf, A, ssr) of the best fit with the time constant fixed at ``tau``."""
    e = np.exp(-t / tau)
    G = np.column_stack([np.ones_like(t), e])
    coef, *_ = np.linalg.lstsq(G, f, rcond=None)
    r = f - G @ coef
    return float(coef[0]), float(coef[1]), float(r @ r)


def fit_relaxation(t_s, force_n, *, noise_n: float | None = None) -> RelaxationFit:
    """Fit a hold's readings with one exponential decay (the standard linear solid).

    Parameters
    ----------
    t_s : (n,) float
        Reading times, s, from the hold's start (the ramp's end: where the depth stopped
        growing).
    force_n : (n,) float
        Normal force of each reading, N.
    noise_n : float, optional
        The readings' noise, N (default: from the fit's residual).

    Returns
    -------
    RelaxationFit
        tau is profiled over a log grid from two reading periods to ten holds (F_inf and
        A solved exactly at each), refined by a bounded scalar search; standard errors
        from the Jacobian of the three-parameter model.
    """
    from scipy.optimize import minimize_scalar

    t = np.asarray(t_s, float).ravel()
    f = np.asarray(force_n, float).ravel()
    if t.shape != f.shape:
        raise ValueError(f"t_s and force_n must have the same length, got {t.shape} and {f.shape}")
    if noise_n is not None and not (math.isfinite(noise_n) and noise_n > 0):
        raise ValueError(f"noise_n must be a positive force in N (or None: from the residual), got {noise_n!r}")
    ok = np.isfinite(t) & np.isfinite(f)
    order = np.argsort(t[ok], kind="stable")   # in time order: the decay test compares the hold's two ends
    t, f = t[ok][order], f[ok][order]
    n = len(t)
    nan = float("nan")
    if n < 8:
        return RelaxationFit(nan, nan, nan, nan, nan, nan, nan, n, f"{n} readings in the hold: a fit needs 8")
    span = float(t.max() - t.min())
    if not span > 0:
        return RelaxationFit(nan, nan, nan, nan, nan, nan, nan, n, "the hold's readings have one time")
    period = span / (n - 1)
    lo, hi = math.log(2 * period), math.log(10 * span)
    grid = np.linspace(lo, hi, GRID_POINTS)
    ssr = np.array([_solve(t, f, math.exp(g))[2] for g in grid])
    i = int(np.argmin(ssr))
    a, b = grid[max(0, i - 1)], grid[min(len(grid) - 1, i + 1)]
    sol = minimize_scalar(lambda g: _solve(t, f, math.exp(g))[2], bounds=(a, b), method="bounded",
                          options={"xatol": 1e-6})
    tau = math.exp(float(sol.x))
    f_inf, amp, s = _solve(t, f, tau)
    rms = math.sqrt(s / n)
    sigma = float(noise_n) if noise_n is not None else math.sqrt(s / max(n - 3, 1))
    e = np.exp(-t / tau)
    J = np.column_stack([np.ones_like(t), e, amp * t / tau ** 2 * e])
    try:
        cov = sigma ** 2 * np.linalg.inv(J.T @ J)
        sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        sd = np.full(3, np.inf)
    out = dict(relaxed_force_n=f_inf, relaxed_force_std_n=float(sd[0]), amplitude_n=amp,
               amplitude_std_n=float(sd[1]), time_s=tau, time_std_s=float(sd[2]), rms_n=rms, points=n)
    # did it decay at all? The first and last tenths of the hold, whatever tau is (a
    # short hold's tau and amplitude trade off, and their errors say nothing of that)
    m = max(2, n // 10)
    drop = float(np.mean(f[:m]) - np.mean(f[-m:]))
    drop_sd = sigma * math.sqrt(2.0 / m)
    if not drop > MIN_AMPLITUDE_SIGMA * drop_sd:
        flag = (f"no relaxation above the noise: the force fell {drop:.4f} N over the hold, "
                f"{MIN_AMPLITUDE_SIGMA:g} sigmas would be {MIN_AMPLITUDE_SIGMA * drop_sd:.4f} N")
    elif tau * MIN_HOLD_TAUS > span:
        flag = (f"the hold ({span:.2f} s) is too short to tell: the fitted time constant is {tau:.2f} s; hold at "
                f"least {MIN_HOLD_TAUS:g} time constant(s), 3 for a 10 % error")
    elif not (amp > MIN_AMPLITUDE_SIGMA * sd[1] and sd[2] <= MAX_TAU_REL_ERR * tau):
        flag = f"the time constant {tau:.2f} +/- {sd[2]:.2f} s is not resolved ({MAX_TAU_REL_ERR:.0%} needed)"
    else:
        flag = ""
    if flag:
        out.update(time_s=nan, time_std_s=nan)
    return RelaxationFit(**out, flag=flag)


def recent_load_share(t_s, shape, tau_s: float) -> float:
    """kappa = J / Phi_h: the ramp's load weighted by how little it relaxed before the
    hold, int exp(-(t_h - s)/tau) dPhi(s) / Phi_h, for the elastic shape Phi sampled at
    the ramp's times (``t_s`` increasing, s; t_h the last) as ``shape`` (any scale).

    Piecewise linear Phi between samples, integrated exactly over each piece."""
    t = np.asarray(t_s, float).ravel()
    phi = np.asarray(shape, float).ravel()
    if t.shape != phi.shape or len(t) < 2:
        raise ValueError("recent_load_share needs two or more (time, shape) samples of equal length")
    if not (tau_s > 0) or not (phi[-1] > 0):
        raise ValueError(f"tau_s must be > 0 and the shape positive at the hold, got {tau_s}, {phi[-1]}")
    th = t[-1]
    dt = np.diff(t)
    dphi = np.diff(phi)
    # int over [t0, t1] of exp(-(th - s)/tau) ds / (t1 - t0), times dPhi
    w = np.where(dt > 0, -tau_s * np.exp(-(th - t[1:]) / tau_s) * np.expm1(-dt / tau_s)
                 / np.where(dt > 0, dt, 1.0), np.exp(-(th - t[1:]) / tau_s))
    return float(np.sum(w * dphi) / phi[-1])


def relaxed_ratio(fit: RelaxationFit, kappa: float, offset_n: float = 0.0, *,
                  peak_force_n: float | None = None) -> tuple[float, float]:
    """r = E_inf / E_0 and its standard error from a resolved fit and the ramp's
    ``recent_load_share`` kappa: A / F_inf = (1/r - 1) kappa (see the module docstring),
    with F_inf net of the force before contact ``offset_n``, N. NaN when not resolved.

    ``peak_force_n``: the tissue's push when the hold began, N, net of any offset (from
    the ramp's fit, whose offset is the ramp's own); F_inf is then that less the decay's
    amplitude A, and the hold's own level, which carries the actuation lines' friction at
    rest (another offset than the moving ramp's), is not used."""
    f_inf = (float(peak_force_n) - fit.amplitude_n if peak_force_n is not None
             else fit.relaxed_force_n - float(offset_n))
    if not fit.ok or not (f_inf > 0) or not (kappa > 0):
        return float("nan"), float("nan")
    q = fit.amplitude_n / (f_inf * kappa)
    r = 1.0 / (1.0 + q)
    # first-order error: q's relative error from A and F_inf (independent enough here)
    rel = math.hypot(fit.amplitude_std_n / max(abs(fit.amplitude_n), 1e-300),
                     fit.relaxed_force_std_n / f_inf)
    return r, r * r * q * rel

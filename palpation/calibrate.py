"""Calibration and validation: the eq (32) kinematic correction, load-cell gains, and
the paper's Experiment I (forces from known weights)."""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import estimator as est
from stage.base import N_PER_GRAM

from .errors import BadInput

#: Experiment I (Fig. 12, Table IV): configurations (theta_L, delta in degrees) and the
#: direction of the applied force in the XY plane of BDS (from Table IV's actual-force
#: columns). The source text lost the second table's heading; (75, 240) deg stands in.
EXPERIMENT_I = (
    ((60.0, 0.0), math.degrees(math.atan2(-0.36, 5.39))),
    ((75.0, 240.0), math.degrees(math.atan2(-2.80, 4.62))),
    ((45.0, 135.0), math.degrees(math.atan2(3.51, 4.10))),
)
#: the configuration that stands in for the paper's second one (not the paper's)
STAND_IN = (75, 240)
MASSES_G = tuple(5.4 + 10.0 * i for i in range(6))   # 5.4 ... 55.4 g
REPEATS = 3


#: the largest |value| a calibration CSV cell takes, by the column's unit suffix: angles
#: in degrees, forces in N (a finite but absurd cell overflows the fits' squares)
CELL_LIMITS = {"_deg": 360.0, "_n": 1e4}


def _cell_limit(column: str) -> float:
    return next((lim for suffix, lim in CELL_LIMITS.items() if column.endswith(suffix)), math.inf)


def read_csv(path, columns: list[str], *, min_rows: int, optional: tuple = ()) -> dict[str, np.ndarray]:
    """Read numeric columns from a CSV with a header; BadInput names the file and row
    (a cell beyond ``CELL_LIMITS`` too)."""
    p = Path(path)
    try:
        # read whole (a calibration CSV is small): a byte that is not UTF-8 is refused here
        text = p.read_bytes().decode("utf-8-sig")   # a BOM (Excel writes one) is no error
    except FileNotFoundError:
        raise BadInput(f"{p}: no such file") from None
    except OSError as exc:
        raise BadInput(f"{p}: cannot read: {exc}") from None
    except UnicodeDecodeError as exc:
        raise BadInput(f"{p}: is not UTF-8 text (byte {exc.start}); re-save it as UTF-8 CSV") from None
    with io.StringIO(text, newline="") as fh:
        reader = csv.reader(row for row in fh if row.strip() and not row.lstrip().startswith("#"))
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise BadInput(f"{p}: empty file; expected a header line {','.join(columns)}") from None
        missing = [c for c in columns if c not in header]
        if missing:
            raise BadInput(f"{p}: missing column(s) {', '.join(missing)} in header {','.join(header)}; "
                           f"expected {','.join(columns)}")
        want = columns + [c for c in optional if c in header]
        idx = [header.index(c) for c in want]
        rows = []
        for n, row in enumerate(reader, start=2):
            if len(row) < len(header):
                raise BadInput(f"{p}: row {n} has {len(row)} fields, the header has {len(header)}")
            vals = []
            for c, i in zip(want, idx):
                try:
                    v = float(row[i])
                except ValueError:
                    raise BadInput(f"{p}: row {n}, column {c}: {row[i].strip()!r} is not a number") from None
                if not math.isfinite(v):
                    raise BadInput(f"{p}: row {n}, column {c}: {row[i].strip()!r} is not finite")
                if abs(v) > _cell_limit(c):
                    raise BadInput(f"{p}: row {n}, column {c}: must be within +/-{_cell_limit(c):g} (got {v:g})")
                vals.append(v)
            rows.append(vals)
    if len(rows) < min_rows:
        raise BadInput(f"{p}: {len(rows)} data row(s); need at least {min_rows}")
    arr = np.array(rows)
    return {c: arr[:, k] for k, c in enumerate(want)}


# -- eq (32) ---------------------------------------------------------------------------

@dataclass
class KinematicFit:
    kappa: float
    theta_c_deg: float
    kappa_se: float
    theta_c_deg_se: float
    residuals_deg: np.ndarray
    n: int

    @property
    def rms_deg(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_deg ** 2)))

    def to_dict(self):
        return {"kappa": self.kappa, "theta_c_deg": self.theta_c_deg, "kappa_se": self.kappa_se,
                "theta_c_deg_se": self.theta_c_deg_se, "residual_rms_deg": self.rms_deg,
                "residuals_deg": self.residuals_deg.tolist(), "n": self.n}


def fit_kinematics(desired_deg, actual_deg) -> KinematicFit:
    """Least-squares fit of eq (32), desired = kappa * actual - theta_c (degrees).

    Standard errors from the residual variance, s^2 (X^T X)^-1 with n - 2 degrees of
    freedom. theta_c is an angle, so it is fitted in degrees as the paper reports it;
    kappa is dimensionless and the same in either unit.
    """
    d = np.asarray(desired_deg, float)
    a = np.asarray(actual_deg, float)
    if d.shape != a.shape or d.ndim != 1 or len(d) < 3:
        raise ValueError("need at least 3 (desired, actual) pairs of equal length")
    if np.ptp(a) <= 1e-9 * max(1.0, float(np.max(np.abs(a)))):
        # one actual angle: the slope kappa is not determined (X^T X is singular)
        raise ValueError(f"every actual_deg is {a[0]:g}: the fit of kappa needs at least two different actual angles")
    X = np.column_stack([a, -np.ones_like(a)])
    coef, *_ = np.linalg.lstsq(X, d, rcond=None)
    res = d - X @ coef
    dof = len(d) - 2
    s2 = float(res @ res) / dof if dof > 0 else float("nan")
    cov = s2 * np.linalg.inv(X.T @ X)
    return KinematicFit(float(coef[0]), float(coef[1]), float(np.sqrt(cov[0, 0])), float(np.sqrt(cov[1, 1])),
                        res, len(d))


def plot_kinematics(desired, actual, fit: KinematicFit, path=None):
    """Fig. 10: actual theta_L against desired (deg), with the eq (32) line, and beneath
    it the residuals of the fit (deg), so errors of a tenth of a degree show. Returns the
    Figure (saved to ``path`` when given)."""
    from matplotlib.figure import Figure
    desired, actual = np.asarray(desired, float), np.asarray(actual, float)
    fig = Figure(figsize=(6.5, 6.5), layout="constrained")
    ax, rx = fig.subplots(2, 1, sharex=True, height_ratios=[3, 1])
    ax.plot(desired, actual, "o", label="measured")
    d = np.linspace(min(desired), max(desired), 50)
    ax.plot(d, (d + fit.theta_c_deg) / fit.kappa, "-",
            label=rf"eq (32): $\kappa$ = {fit.kappa:.3f}, $\theta_c$ = {fit.theta_c_deg:.2f}$^\circ$")
    ax.plot(d, d, ":", color="0.5", label="actual = desired")
    ax.set_ylabel(r"actual $\theta_L$ (deg)")
    ax.set_title("Kinematic correction (Fig. 10)")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    # the fit's own residuals, desired - (kappa actual - theta_c): what the CLI prints
    res = desired - (fit.kappa * actual - fit.theta_c_deg)
    rx.axhline(0, color="0.5", lw=0.8)
    rx.plot(desired, res, "o", ms=4)
    rx.set_xlabel(r"desired $\theta_L$ (deg)")
    rx.set_ylabel("residual (deg)")
    rx.set_title(f"residuals: rms {float(np.sqrt(np.mean(res ** 2))):.3f} deg", fontsize=9)
    rx.grid(alpha=0.3)
    if path is not None:
        from maps.plots import save_figure
        save_figure(fig, path)
    return fig


# -- Experiment I ----------------------------------------------------------------------

@dataclass
class ForceTrials:
    """Rows of Experiment I: configuration (rad), applied force (N), tau and tau_free (N)."""

    psi: np.ndarray          # (n, 2)
    force: np.ndarray        # (n, 3)
    tau: np.ndarray          # (n, 3)
    tau_free: np.ndarray     # (n, 3), NaN where no free-space reading was taken
    config: np.ndarray       # (n,) configuration number
    load: np.ndarray         # (n,) load-step number


def simulate_experiment_one(rig_factory, *, readings: int = 10, repeats: int = REPEATS) -> ForceTrials:
    """The paper's protocol on the simulated rig (its first and third configurations of
    Fig. 12, and ``STAND_IN`` for the second, whose heading the source lost): a thread
    pulling at the end-disk centre parallel to the BDS XY plane with 5.4 ... 55.4 g,
    three repeats; a free-space reading before each load. ``rig_factory(psi)`` makes a
    SimRig at that configuration."""
    rows = {k: [] for k in ("psi", "force", "tau", "tau_free", "config", "load")}
    for c, ((tl, d), ang) in enumerate(EXPERIMENT_I):
        psi = np.radians([tl, d])
        rig = rig_factory(psi)
        u = np.array([math.cos(math.radians(ang)), math.sin(math.radians(ang)), 0.0])
        for rep in range(repeats):
            for j, m in enumerate(MASSES_G):
                rig.trial = rep * 100 + j
                rig.external_wrench = np.zeros(6)
                rig.moved(rig.position)
                free = rig.read(readings).mean(axis=0)
                f = m * N_PER_GRAM * u
                rig.external_wrench = np.concatenate([f, np.zeros(3)])
                rig.moved(rig.position)
                tau = rig.read(readings).mean(axis=0)
                for k, v in (("psi", psi), ("force", f), ("tau", tau), ("tau_free", free), ("config", c), ("load", j)):
                    rows[k].append(v)
    return ForceTrials(*(np.array(rows[k]) for k in ("psi", "force", "tau", "tau_free", "config", "load")))


def estimate_forces(trials: ForceTrials, params: est.RobotParams, *, use_free: bool) -> np.ndarray:
    """Sensed forces (n, 3), N, with S_e = diag(0,0,1,1,1,1): a pure force in the BDS XY plane."""
    prior = est.ContactPrior.point_contact([1, 0, 0], [0, 1, 0])
    tf = trials.tau_free if use_free else None
    if use_free and not np.all(np.isfinite(trials.tau_free)):
        raise BadInput("the data has no tau_free columns; estimate with the model (without --baseline free)")
    return est.sense_wrench(trials.psi, trials.tau, params, prior, tau_free=tf)[:, :3]


def error_table(trials: ForceTrials, sensed: np.ndarray) -> dict:
    """Table IV: per configuration and load, the repeat-averaged actual and sensed X/Y
    forces and their error (grams); mean and std over all error values."""
    tables = []
    errs = []
    for c in np.unique(trials.config):
        rows = []
        for j in np.unique(trials.load[trials.config == c]):
            sel = (trials.config == c) & (trials.load == j)
            actual = trials.force[sel, :2].mean(axis=0) / N_PER_GRAM
            got = sensed[sel, :2].mean(axis=0) / N_PER_GRAM
            e = actual - got       # Table IV's sign: actual - sensed
            errs += list(e)
            rows.append({"actual_g": actual.tolist(), "sensed_g": got.tolist(), "error_g": e.tolist()})
        tl, d = np.degrees(trials.psi[trials.config == c][0])
        tables.append({"theta_l_deg": float(tl), "delta_deg": float(d), "rows": rows})
    errs = np.array(errs)
    return {"mean_error_g": float(errs.mean()), "std_error_g": float(errs.std(ddof=1)),
            "mean_abs_error_g": float(np.abs(errs).mean()),
            "max_abs_error_g": float(np.abs(errs).max()), "tables": tables}


def plot_forces(trials: ForceTrials, sensed: np.ndarray, path=None):
    """Fig. 13: actual and sensed forces in the XY plane of BDS (g), one column per
    configuration, and beneath each the error of every trial, sensed minus actual, in
    f_x and f_y (g), so errors of a fraction of a gram show. ``sensed``: (n, 3) N.
    Returns the Figure (saved to ``path`` when given)."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    cs = np.unique(trials.config)
    fig = Figure(figsize=(4.5 * len(cs), 7.0), layout="constrained")
    axes = fig.subplots(2, len(cs), squeeze=False, height_ratios=[3, 1.3])
    err_max = float(np.nanmax(np.abs(sensed[:, :2] - trials.force[:, :2]))) / N_PER_GRAM if len(sensed) else 1.0
    for ax, rx, c in zip(axes[0], axes[1], cs):
        sel = trials.config == c
        a = trials.force[sel] / N_PER_GRAM
        s = sensed[sel] / N_PER_GRAM
        ax.plot(a[:, 0], a[:, 1], "ko", mfc="none", ms=8)
        ax.plot(s[:, 0], s[:, 1], "r+", ms=8)
        ax.plot([0], [0], "k.", ms=3)
        tl, d = np.degrees(trials.psi[sel][0])
        ax.set_title(rf"$\theta_L$ = {tl:.0f}$^\circ$, $\delta$ = {d:.0f}$^\circ$")
        ax.set_xlabel("$f_x$ (g)")
        ax.set_ylabel("$f_y$ (g)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        e = s[:, :2] - a[:, :2]
        k = np.arange(1, len(e) + 1)
        rx.axhline(0, color="0.5", lw=0.8)
        rx.plot(k, e[:, 0], "o", ms=3, color="C0")
        rx.plot(k, e[:, 1], "s", ms=3, color="C1")
        rx.set_ylim(-1.15 * max(err_max, 1e-3), 1.15 * max(err_max, 1e-3))   # one scale for every column
        rx.set_xlabel("trial")
        rx.xaxis.get_major_locator().set_params(integer=True)
        rx.set_ylabel("sensed - actual (g)")
        rms = float(np.sqrt(np.nanmean(np.sum(e ** 2, axis=1)))) if len(e) else float("nan")
        rx.set_title(f"error: rms {rms:.2f} g", fontsize=9)
        rx.grid(alpha=0.3)
    fig.suptitle("Experiment I: sensed vs applied forces (Fig. 13)")
    fig.legend(handles=[Line2D([], [], ls="", marker="o", mfc="none", mec="k", ms=7, label="actual"),
                        Line2D([], [], ls="", marker="+", color="r", ms=7, label="sensed"),
                        Line2D([], [], ls="", marker="o", color="C0", ms=4, label="error in $f_x$"),
                        Line2D([], [], ls="", marker="s", color="C1", ms=4, label="error in $f_y$")],
               loc="outside lower center", ncols=4, fontsize=8, frameon=False)
    if path is not None:
        from maps.plots import save_figure
        save_figure(fig, path)
    return fig


def read_force_csv(path) -> ForceTrials:
    cols = ["theta_l_deg", "delta_deg", "fx_n", "fy_n", "fz_n", "tau1_n", "tau2_n", "tau3_n"]
    opt = ("tau_free1_n", "tau_free2_n", "tau_free3_n")
    d = read_csv(path, cols, min_rows=1, optional=opt)
    n = len(d["fx_n"])
    psi = np.radians(np.column_stack([d["theta_l_deg"], d["delta_deg"]]))
    tf = np.column_stack([d[c] for c in opt]) if all(c in d for c in opt) else np.full((n, 3), np.nan)
    # configurations and load steps: group identical configurations and forces
    keys = [tuple(np.round(p, 9)) for p in psi]
    cfg_ids = {k: i for i, k in enumerate(dict.fromkeys(keys))}
    config = np.array([cfg_ids[k] for k in keys])
    fk = [tuple(np.round([a, b], 6)) for a, b in zip(d["fx_n"], d["fy_n"])]
    load_ids = {}
    load = np.array([load_ids.setdefault((config[i], fk[i]), len(load_ids)) for i in range(n)])
    return ForceTrials(psi, np.column_stack([d["fx_n"], d["fy_n"], d["fz_n"]]),
                       np.column_stack([d["tau1_n"], d["tau2_n"], d["tau3_n"]]), tf, config, load)

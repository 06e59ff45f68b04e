"""The simulated rig: robot, load cells and sample in one, behind SimStage and SimLoadCells.

The robot is driven to the probing configuration psi by joint values computed with the
*nominal* model (``q = joint_values(psi, nominal)``); a mismatched real robot
(``actual``) then takes the configuration those q give it, and its actuator forces
follow eq (15) at that configuration for the contact wrench, plus a common-mode
preload, per-dwell friction, white noise, 12-bit quantisation and saturation.

Every random draw is a function of (seed, stage position on a micrometre lattice,
phase, reading index since the stage last moved): a rerun, or a resumed run, reads
identical samples at the same grid point.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

import estimator as est

from ..base import N_PER_GRAM, stage_axes_in_bds
from .phantom import Phantom

_M64 = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15


def _mix(x: int) -> int:
    """splitmix64's finaliser on a Python int."""
    x = (x + _GOLDEN) & _M64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _M64
    return x ^ (x >> 31)


def hashed_uniforms(key, n: int) -> np.ndarray:
    """n uniforms in (0, 1), a pure function of the integer ``key`` sequence.

    A counter-based generator: each reading's noise depends only on its key (seed,
    position, phase, reading), not on any generator state, so a rerun or a resumed run
    reads the same noise, and it costs microseconds where seeding a numpy Generator per
    reading costs tens. ``hashed_uniforms_rows`` is the same function on many keys.
    """
    key = [int(k) & _M64 for k in key]
    return hashed_uniforms_rows(np.array([key], dtype=np.uint64).reshape(1, len(key)), n)[0]


def hashed_normals(key, n: int) -> np.ndarray:
    """n standard normals (Box-Muller on ``hashed_uniforms``)."""
    return _box_muller(hashed_uniforms(key, 2 * ((n + 1) // 2))[None], n)[0]


def _box_muller(u: np.ndarray, n: int) -> np.ndarray:
    m = u.shape[-1] // 2
    r = np.sqrt(-2.0 * np.log(u[..., :m]))
    t = 2.0 * np.pi * u[..., m:]
    return np.concatenate([r * np.cos(t), r * np.sin(t)], axis=-1)[..., :n]


def _mix_rows(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser on a uint64 array (wrapping arithmetic)."""
    x = x + np.uint64(_GOLDEN)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


#: one odd 64-bit multiplier per key column (splitmix64 of its number)
_COLUMN_MULT = np.array([_mix(j + 1) | 1 for j in range(32)], dtype=np.uint64)


def hashed_uniforms_rows(keys, n: int) -> np.ndarray:
    """``hashed_uniforms`` of every row of ``keys`` (m, L), non-negative integers < 2^64
    and L <= 32: (m, n). Each row is folded into one word by a multilinear hash (the sum
    of key_j times an odd constant_j, modulo 2^64), stirred by two rounds of splitmix64's
    finaliser, and counted out: u_i = finalise(s + i * golden), i = 1..n."""
    keys = np.asarray(keys, np.uint64)
    s = (keys * _COLUMN_MULT[:keys.shape[1]]).sum(axis=1, dtype=np.uint64)
    s = _mix_rows(_mix_rows(s))
    x = np.arange(1, n + 1, dtype=np.uint64)[None, :] * np.uint64(_GOLDEN) + s[:, None]
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    x = x ^ (x >> np.uint64(31))
    return ((x >> np.uint64(11)).astype(np.float64) + 0.5) * 2.0 ** -53


@dataclass
class LoadCellModel:
    """Load-cell chain of the paper's setup (Omega LC703, 12-bit A/D).

    noise_n : white noise per sample, N (std).
    friction_n : per-dwell friction in the actuation line, N (uniform +/-, per channel).
    preload_n : common-mode preload on the three backbones, N.
    range_n : full scale +/-range_n, N; 12 bits over 2 range_n set the quantum.
    gains : per-channel gain error of the raw signal (1 = exact); calibration undoes it.
    Defaults give about +/-10 g effective resolution (friction +/-5 g, noise 2 g std),
    the paper's figure.
    """

    noise_n: float = 2.0 * N_PER_GRAM
    friction_n: float = 5.0 * N_PER_GRAM
    preload_n: float = 5.0
    range_n: float = 20.0
    bits: int = 12
    gains: tuple[float, float, float] = (1.0, 1.0, 1.0)

    @property
    def quantum_n(self) -> float:
        return 2 * self.range_n / 2 ** self.bits


@dataclass
class SimRig:
    """Shared state of the simulated stage, robot, load cells and phantom.

    Parameters
    ----------
    phantom : the sample.
    psi : probing configuration [theta_L, delta], rad.
    normal, tangent : the tissue's outward normal and a tangent, BDS.
    surface_z_mm : stage Z at which the probe touches the surface at the strip's centre
        (the phantom's tilt and bow move the surface elsewhere: ``surface_z_at``).
    nominal : the robot model the estimator uses.
    actual : the simulated real robot (default: the nominal one).
    loadcells : the load-cell chain.
    seed : seeds every draw.
    """

    phantom: Phantom
    psi: np.ndarray
    normal: np.ndarray
    tangent: np.ndarray
    surface_z_mm: float
    nominal: est.RobotParams = field(default_factory=est.RobotParams.paper)
    actual: est.RobotParams | None = None
    loadcells: LoadCellModel = field(default_factory=LoadCellModel)
    seed: int = 0
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    reads_since_move: int = 0
    extra_load_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tare_offset_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    external_wrench: np.ndarray | None = None
    trial: int = 0      # distinguishes repeated trials at one position (Experiment I)
    in_motion: bool = False   # a guarded move is under way (readings overlap the motion)
    tip_friction_mu: float = 0.0   # Coulomb friction of the tip on the sample (sliding)
    stage_x: np.ndarray | None = None   # BDS direction of stage +X (None: the tangent)
    time_s: float = 0.0   # the clock a viscoelastic phantom relaxes on: s since the tip came to this site (the devices advance it)

    def __post_init__(self):
        self.psi = np.asarray(self.psi, float)
        self.normal = est.unit_vector(self.normal, "normal")   # 1e-320 and 1e308 components too
        self.stage_axes = stage_axes_in_bds(self.normal, self.tangent if self.stage_x is None else self.stage_x)
        self.actual = self.actual or self.nominal
        q = est.joint_values(self.psi, self.nominal)
        # the configuration the (possibly different) real robot takes for those q
        self.psi_actual = est.configuration(q, self.actual) if self.actual != self.nominal else self.psi

    def moved(self, new_position, reading=None):
        """The stage is at ``new_position`` (mm). ``reading``: the first reading there, as
        ``path_readings`` computed it ahead (a guarded move's positions)."""
        self.position = np.asarray(new_position, float).copy()
        self.reads_since_move = 0
        self._tau = None          # noise-free forces at this position, computed on first read
        self._next = reading
        if self._viscous():
            xy = getattr(self, "_ve", None) and self._ve[3]
            if not xy or abs(self.position[0] - xy[0]) > 1e-6 or abs(self.position[1] - xy[1]) > 1e-6:
                # fresh material, and a clock of its own from 0: the same increments from the
                # same start give the same floats, so a resumed scan reads what the whole one did
                self.time_s, self._ve = 0.0, None
            self._ve = self._relax(self.position[None], np.array([self.time_s]))[1]

    # -- a viscoelastic phantom: the standard linear solid's hereditary integral ---------
    def _viscous(self) -> bool:
        return bool(getattr(self.phantom, "viscoelastic", False)) and self.external_wrench is None

    def _relax(self, positions, times):
        """The viscoelastic push at stage positions (m, 3) reached at times (m,) s, from the
        state left by the positions before: (forces (m,) N, the state after the last).

        With w the elastic (relaxed-modulus) force of the contact law at each position,
        F = w + (E_0/E_inf - 1) p, where p(t) = int exp(-(t - s)/tau) dw(s) is the
        Maxwell arm's share, advanced exactly between samples for w linear in time. A new
        (x, y) is fresh material (p = 0). The tip pushes only while it is in: F = 0
        where w = 0, and never a pull."""
        ph = self.phantom
        tau, g = float(ph.relaxation_time_s), 1.0 / float(ph.relaxed_ratio) - 1.0
        w = self.contact_force(positions)
        t_prev, w_prev, p_prev, xy = getattr(self, "_ve", None) or (float(times[0]), 0.0, 0.0, None)
        out = np.empty(len(w))
        for i in range(len(w)):
            here = (float(positions[i, 0]), float(positions[i, 1]))
            if xy is None or abs(here[0] - xy[0]) > 1e-6 or abs(here[1] - xy[1]) > 1e-6:
                t_prev, w_prev, p_prev, xy = float(times[i]), 0.0, 0.0, here
            dt = float(times[i]) - t_prev
            if dt > 0:
                # 1 - exp(-dt/tau) as -expm1: a tau of 1e15 s would round it to 0
                p_prev = p_prev * math.exp(-dt / tau) - (w[i] - w_prev) * tau / dt * math.expm1(-dt / tau)
            else:
                p_prev += w[i] - w_prev
            t_prev, w_prev = float(times[i]), float(w[i])
            out[i] = max(0.0, w[i] + g * p_prev) if w[i] > 0 else 0.0
        return out, (t_prev, w_prev, p_prev, xy)

    def surface_z_at(self, x, y):
        """Stage Z at which the probe touches the surface at (x, y), mm."""
        return self.surface_z_mm - self.phantom.surface_height(x, y)

    def contact_force(self, positions) -> np.ndarray:
        """The tissue's push along the normal at stage positions (m, 3): the phantom's
        contact law (``Phantom.law``: k (z - surface) for the flat punch) where the probe is
        below the surface, else 0; (m,) N."""
        p = np.asarray(positions, float).reshape(-1, 3)
        depth = p[:, 2] - self.surface_z_at(p[:, 0], p[:, 1])
        f = np.zeros(len(p))
        inside = depth > 0
        if inside.any():   # the contact law is the costly part: only where the probe is in, once per (x, y)
            xy = p[inside, :2]
            if np.all(xy == xy[0]):
                key = (float(xy[0, 0]), float(xy[0, 1]))
                if getattr(self, "_law_at", (None,))[0] != key:
                    c, h = self.phantom.law(xy[:1, 0], xy[:1, 1])
                    self._law_at = (key, float(c[0]), float(h[0]))
                _, c, h = self._law_at
            else:
                c, h = self.phantom.law(xy[:, 0], xy[:, 1])
            f[inside] = self.phantom.force(c, h, depth[inside])
        return f

    def contact_wrench(self) -> np.ndarray:
        """Wrench of the tissue on the robot at the current stage position, [f; m] N, N mm."""
        if self.external_wrench is not None:   # Experiment I: weights on a thread
            return np.asarray(self.external_wrench, float)
        w = np.zeros(6)
        w[:3] = float(self.contact_force(self.position)[0]) * self.normal
        return w

    def _affine(self):
        """(tau at no contact, tau per N of normal push): eq (15) is affine in the wrench at
        one configuration, so a contact force f gives tau = t0 + f tn."""
        if getattr(self, "_t_affine", None) is None:
            t0 = est.actuation_forces(self.psi_actual, np.zeros(6), self.actual)
            tn = est.actuation_forces(self.psi_actual, np.concatenate([self.normal, np.zeros(3)]), self.actual) - t0
            self._t_affine = (t0, tn)
        return self._t_affine

    def _keys(self, positions, phase: int, *extra) -> np.ndarray:
        """Noise keys of stage positions (m, 3): seed, position on a micrometre lattice,
        phase, trial, extra."""
        p = np.asarray(positions, float).reshape(-1, 3)
        lattice = (np.rint(p * 1000.0).astype(np.int64) & 0xFFFFFFFF).astype(np.uint64)
        m = len(p)

        def const(v):
            return np.full(m, int(v) & _M64, dtype=np.uint64)
        cols = [const(int(self.seed) & 0xFFFFFFFF), lattice[:, 0], lattice[:, 1], lattice[:, 2], const(phase),
                const(int(self.trial) & 0xFFFFFFFF)] + [const(e) for e in extra]
        return np.column_stack(cols)

    def _raw(self, tau, fric, noise) -> np.ndarray:
        """Readings from noise-free tau (..., 3), friction (..., 3) and unit noise (..., 3)."""
        lc = self.loadcells
        base = (tau + lc.preload_n + self.extra_load_n + fric) * np.asarray(lc.gains)
        q = lc.quantum_n
        raw = np.rint((base + lc.noise_n * noise) * (1.0 / q)) * q
        np.clip(raw, -lc.range_n, lc.range_n - q, out=raw)
        return raw - self.tare_offset_n

    def path_readings(self, positions, moving_from=None, times=None) -> np.ndarray:
        """The first reading at each of the stage positions (m, 3), all at once: (m, 3) N.

        Without ``moving_from``, each is bit for bit what ``moved(p); read(1)`` gives.
        With it, the readings of one continuous move from that position: the friction in
        the actuation lines is Coulomb's while they slide one way, one draw for the whole
        move (keyed by its start) instead of a new one per dwell. ``times`` (m,) s: when the
        stage passes each position (a viscoelastic phantom's force depends on it; default:
        all now).
        """
        p = np.asarray(positions, float).reshape(-1, 3)
        t0, tn = self._affine()
        if self._viscous():
            at = np.full(len(p), self.time_s) if times is None else np.asarray(times, float)
            tau = t0 + self._relax(p, at)[0][:, None] * tn
        else:
            tau = t0 + self.contact_force(p)[:, None] * tn
        if moving_from is None:
            u = hashed_uniforms_rows(self._keys(p, 1), 3)
        else:
            u = hashed_uniforms_rows(self._keys(moving_from, 3), 3)
        fric = self.loadcells.friction_n * (2.0 * u - 1.0)
        noise = _box_muller(hashed_uniforms_rows(self._keys(p, 2, 0), 4), 3)
        return self._raw(tau, fric, noise)

    def _force_map(self):
        """(tau at no contact, d tau / d f (3, 3)): eq (15) is affine in the contact force."""
        if getattr(self, "_t_force", None) is None:
            t0 = est.actuation_forces(self.psi_actual, np.zeros(6), self.actual)
            cols = [est.actuation_forces(self.psi_actual, np.concatenate([e, np.zeros(3)]), self.actual) - t0
                    for e in np.eye(3)]
            self._t_force = (t0, np.stack(cols, axis=-1))
        return self._t_force

    def contact_forces_sliding(self, positions, velocities) -> np.ndarray:
        """The tissue's force on the tip in BDS (m, 3), N, at stage positions (m, 3) mm
        moving at stage velocities (m, 3) mm/s: the normal push N n_n (``contact_force``)
        plus Coulomb friction mu N along the sample's tangential motion, which drags the
        tip with it (the tip slips opposite to the sample, eq 21's n_t is the sample's
        direction of motion). At rest, no friction."""
        p = np.asarray(positions, float).reshape(-1, 3)
        v = np.asarray(velocities, float).reshape(-1, 3)
        fn = self.contact_force(p)
        vt = v[:, :2] @ self.stage_axes[:2]      # the tangential motion, in BDS
        speed = np.linalg.norm(vt, axis=1)
        moving = speed > 1e-9
        slip = np.zeros_like(vt)
        slip[moving] = vt[moving] / speed[moving, None]
        return fn[:, None] * self.normal + (self.tip_friction_mu * fn)[:, None] * slip

    def stream_readings(self, positions, velocities, key: int, first: int = 0) -> np.ndarray:
        """Raw readings (m, 3), N, of a stream taken while the stage slides: one reading
        at each position (m, 3) mm, moving at ``velocities`` (m, 3) mm/s, from the robot's
        statics (eq 15) under the whole contact force (``contact_forces_sliding``). The
        actuation lines' friction is one draw for the stream (``key``: which stream, e.g.
        the line); reading i's noise is keyed by (key, first + i), so the stream read in
        pieces is the stream read whole."""
        t0, a = self._force_map()
        f = self.contact_forces_sliding(positions, velocities)
        tau = t0 + f @ a.T
        m = len(f)
        fric = self.loadcells.friction_n * (2.0 * hashed_uniforms(
            [int(self.seed) & 0xFFFFFFFF, 7, int(key), int(self.trial)], 3) - 1.0)
        keys = np.column_stack([np.full(m, int(self.seed) & 0xFFFFFFFF, np.uint64), np.full(m, 8, np.uint64),
                                np.full(m, int(key) & _M64, np.uint64),
                                np.arange(first, first + m, dtype=np.uint64)])
        noise = _box_muller(hashed_uniforms_rows(keys, 4), 3)
        return self._raw(tau, fric[None, :], noise)

    def read(self, n: int, period_s: float = 0.0) -> np.ndarray:
        """n raw readings (n, 3), N, as the load cells would report them, one every
        ``period_s`` of the simulated clock (which they advance)."""
        if n == 1 and self.reads_since_move == 0 and getattr(self, "_next", None) is not None:
            out, self._next = self._next[None], None
            self.reads_since_move = 1
            self.time_s += period_s
            return out
        if getattr(self, "_tau", None) is None:   # once per dwell: forces, friction, noise key
            if self.external_wrench is not None:
                wkey = self.external_wrench.tobytes()
                extra = [int.from_bytes(wkey[i:i + 8], "little") for i in range(0, len(wkey), 8)]
                self._tau = est.actuation_forces(self.psi_actual, self.contact_wrench(), self.actual)
            else:
                extra = []
                t0, tn = self._affine()
                self._tau = t0 + self.contact_force(self.position)[0] * tn
            self._fric = self.loadcells.friction_n * (2.0 * hashed_uniforms_rows(self._keys(self.position, 1, *extra), 3)[0] - 1.0)
            self._noise_key = [int(k) for k in self._keys(self.position, 2, *extra)[0]]
        tau = self._tau
        if self._viscous():   # the force relaxes from reading to reading
            times = self.time_s + period_s * np.arange(1, n + 1)
            f, self._ve = self._relax(np.repeat(self.position[None], n, axis=0), times)
            t0, tn = self._affine()
            tau = t0 + f[:, None] * tn
        self.time_s += n * period_s
        noise = hashed_normals(self._noise_key + [self.reads_since_move], n * 3).reshape(n, 3)
        self.reads_since_move += n
        return self._raw(tau, self._fric, noise)

    def free_space_tau(self) -> np.ndarray:
        """Noise-free actuator forces at the probing configuration with no contact, N."""
        return est.actuation_forces(self.psi_actual, np.zeros(6), self.actual) + self.loadcells.preload_n


def paper_probe_psi():
    """The default probing configuration: theta_L = 60 deg, delta = 0 (Fig. 12)."""
    return np.array([math.radians(60.0), 0.0])

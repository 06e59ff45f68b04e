"""The simulated sample: a silicone strip with rigid spherical inclusions.

Contact model (why this one)
----------------------------
The paper's Fig. 16 explains its map: a 0.5 mm indentation does not move the balls;
the force comes from the *local* deformation of the silicone between probe and ball.
So the model is a flat probe of radius ``a`` indenting an elastic layer bonded to a
rigid body below, whose local thickness h(x, y) is the silicone between the surface
and whatever is rigid underneath: the top of a ball where there is one, else the
table under the strip. Its stiffness is the flat-punch half-space value 2 a E* with
the bonded thin-layer correction of Dimitriadis et al. (Biophys. J. 2002) for an
incompressible layer:

    k(h) = 2 a E/(1 - nu^2) * (1 + 1.133 chi + 1.283 chi^2 + 0.769 chi^3 + 0.0975 chi^4),
    chi = a / h.

Over a ball of radius R at depth d (surface to top of ball),
h(r) = d + R - sqrt(R^2 - r^2) for lateral distance r < R. This reproduces Fig. 15:
equal-depth balls have the same minimum h = d and so peaks of equal height; a bigger
ball keeps h small over a larger r, so its peak and contour are wider; a deeper ball
has a larger minimum h and a lower peak. The probe's finite footprint is modelled by
averaging k over a 7-point stencil of the contact disk. The modulus carries a smooth
nonuniformity and small isolated spikes (the paper's hand-mixed, naturally cured
silicone). Forces are linear in the indentation depth, as the paper's
stiffness = force / depth assumes.

``contact = "hertz"`` makes the tip a sphere of radius ``probe_radius_mm`` instead, and
the force nonlinear, as tissue answers a round tip: Hertz's
F = 4/3 E/(1 - nu^2) sqrt(R) d^1.5, with the same bonded thin-layer correction for a
sphere (Dimitriadis et al. 2002), f(chi) at chi = sqrt(R d) / h(x, y), so the balls
still stiffen the response above them. It is what the Hertz fit (``maps.contact``) is
tested on; its modulus is ``modulus`` (MPa) and its layer ``layer_thickness``.

``relaxation_time_s`` > 0 makes the silicone viscoelastic, a standard linear solid of
relaxation modulus E(t) = E_inf + (E_0 - E_inf) exp(-t / tau) with E_inf = ``modulus``
(the relaxed modulus: what a slow press feels) and E_0 = E_inf / ``relaxed_ratio``:
the force is the hereditary integral of either contact law's elastic force over the
indentation's history (Lee & Radok 1960; ``maps.relaxation`` derives it), which the
rig integrates on its simulated clock (``SimRig.time_s``). Each probed site starts
relaxed: a new (x, y) is fresh material.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Inclusion:
    """A rigid ball: centre (x, y) in stage mm, diameter mm, depth mm (surface to top)."""

    center_mm: tuple[float, float]
    diameter_mm: float
    depth_mm: float


PAPER_INCLUSIONS = (
    Inclusion((12.0, 10.0), 6.34, 0.5),
    Inclusion((30.0, 10.0), 9.51, 0.5),
    Inclusion((50.0, 10.0), 12.69, 0.5),
)


#: the contact laws of the simulated tip: a flat punch (force linear in depth) or a sphere (Hertz)
CONTACT_LAWS = ("linear", "hertz")


def _thin_layer_factor(chi):
    return 1 + 1.133 * chi + 1.283 * chi ** 2 + 0.769 * chi ** 3 + 0.0975 * chi ** 4


@dataclass(frozen=True)
class Phantom:
    """A strip with its corner at stage X = Y = 0, length along X, width along Y.

    Parameters
    ----------
    size_mm : (length, width, thickness), mm.
    youngs_modulus_mpa : silicone modulus E, MPa.
    nonuniformity : relative amplitude of the smooth modulus variation (0.1 = +/-10 %).
    spikes : number of small isolated stiff spots; spike_amplitude their relative height.
    inclusions : the rigid balls.
    seed : seeds the nonuniformity and spikes.
    probe_radius_mm : contact radius a of the probe tip, mm.
    poisson : Poisson ratio of the silicone.
    surface_tilt_deg : (about_x, about_y), degrees: the strip lies tilted about its
        centre; about_x raises the surface toward the probe by tan(about_x) mm per mm of
        +Y, about_y lowers it by tan(about_y) mm per mm of +X.
    surface_bow_mm : the strip's centre stands this much nearer the probe than its two
        ends (a parabolic bow along its length, X).
    contact : the tip's contact law, "linear" (a flat punch) or "hertz" (a sphere).
    relaxation_time_s : tau of the standard linear solid, s (0: elastic).
    relaxed_ratio : E_inf / E_0 of the standard linear solid (1: elastic).
    """

    size_mm: tuple[float, float, float] = (62.0, 20.0, 15.0)
    youngs_modulus_mpa: float = 0.1
    nonuniformity: float = 0.06
    spikes: int = 6
    spike_amplitude: float = 0.35
    inclusions: tuple[Inclusion, ...] = PAPER_INCLUSIONS
    seed: int = 0
    probe_radius_mm: float = 0.75
    poisson: float = 0.5
    surface_tilt_deg: tuple[float, float] = (0.0, 0.0)
    surface_bow_mm: float = 0.0
    contact: str = "linear"
    relaxation_time_s: float = 0.0
    relaxed_ratio: float = 1.0
    _field: dict = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        L, W, T = (float(v) for v in self.size_mm)
        if min(L, W, T) <= 0:
            raise ValueError(f"size_mm must be three positive lengths, got {list(self.size_mm)}")
        for i, inc in enumerate(self.inclusions):
            x, y = inc.center_mm
            where = f"inclusions[{i}]"
            if inc.diameter_mm <= 0 or inc.depth_mm <= 0:
                raise ValueError(f"{where}: diameter_mm and depth_mm must be positive")
            if not (0 <= x <= L and 0 <= y <= W):
                raise ValueError(f"{where}: center_mm {list(inc.center_mm)} is outside the "
                                 f"{L:g} x {W:g} mm strip (corner at 0, 0)")
            if inc.depth_mm + inc.diameter_mm > T:
                raise ValueError(f"{where}: depth {inc.depth_mm:g} + diameter {inc.diameter_mm:g} mm "
                                 f"exceeds the strip thickness {T:g} mm")
        if len(self.surface_tilt_deg) != 2 or not all(abs(float(a)) < 45 for a in self.surface_tilt_deg):
            raise ValueError(f"surface_tilt_deg must be two angles within +/-45 degrees, got {list(self.surface_tilt_deg)}")
        if self.contact not in CONTACT_LAWS:
            raise ValueError(f"contact must be one of {', '.join(repr(c) for c in CONTACT_LAWS)}, got {self.contact!r}")
        if not (self.relaxation_time_s >= 0 and np.isfinite(self.relaxation_time_s)):
            raise ValueError(f"relaxation_time_s must be a time >= 0 s (0: elastic), got {self.relaxation_time_s}")
        if not (0 < self.relaxed_ratio <= 1):
            raise ValueError(f"relaxed_ratio must be E_inf / E_0 in (0, 1] (1: elastic), got {self.relaxed_ratio}")
        if not np.isfinite(self.surface_bow_mm):
            raise ValueError(f"surface_bow_mm must be a finite length, got {self.surface_bow_mm}")
        rng = np.random.default_rng([int(self.seed) & 0xFFFFFFFF, 0x5EED])
        k = rng.uniform(2 * np.pi / 45, 2 * np.pi / 15, (4, 2)) * rng.choice([-1, 1], (4, 2))
        phase = rng.uniform(0, 2 * np.pi, 4)
        sx = rng.uniform(0, L, self.spikes)
        sy = rng.uniform(0, W, self.spikes)
        sa = self.spike_amplitude * rng.uniform(0.5, 1.0, self.spikes)
        object.__setattr__(self, "_field", dict(k=k, phase=phase, sx=sx, sy=sy, sa=sa))

    def modulus(self, x, y):
        """Local Young's modulus E(x, y), MPa."""
        f = self._field
        x = np.asarray(x, float)[..., None]
        y = np.asarray(y, float)[..., None]
        smooth = np.cos(f["k"][:, 0] * x + f["k"][:, 1] * y + f["phase"]).sum(axis=-1) / 2.0
        spikes = (f["sa"] * np.exp(-((x - f["sx"]) ** 2 + (y - f["sy"]) ** 2) / (2 * 0.3 ** 2))).sum(axis=-1)
        return self.youngs_modulus_mpa * (1 + self.nonuniformity * np.clip(smooth, -1, 1)) * (1 + spikes)

    def surface_height(self, x, y):
        """How far the surface at (x, y) stands nearer the probe than the plane the strip's
        centre lies in, mm: tilt and bow (the stage touches it at ``surface_z - height``)."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        L, W, _ = (float(v) for v in self.size_mm)
        tx, ty = (np.tan(np.radians(float(a))) for a in self.surface_tilt_deg)
        u = 2.0 * (x - L / 2) / L
        return tx * (y - W / 2) - ty * (x - L / 2) + self.surface_bow_mm * (1.0 - u * u)

    def layer_thickness(self, x, y):
        """Silicone between surface and the rigid body below, h(x, y), mm."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        T = float(self.size_mm[2])
        if not self.inclusions:
            return np.full(np.broadcast(x, y).shape, T)
        c = np.array([i.center_mm for i in self.inclusions], float)
        R = np.array([i.diameter_mm / 2 for i in self.inclusions])
        dep = np.array([i.depth_mm for i in self.inclusions])
        r2 = (x[..., None] - c[:, 0]) ** 2 + (y[..., None] - c[:, 1]) ** 2
        inside = r2 < R * R
        hb = np.where(inside, dep + R - np.sqrt(np.where(inside, R * R - r2, 0.0)), T)
        return np.minimum(hb.min(axis=-1), T)

    def _local_stiffness(self, x, y):
        a = self.probe_radius_mm
        e_star = self.modulus(x, y) / (1 - self.poisson ** 2)
        return 2 * a * e_star * _thin_layer_factor(a / self.layer_thickness(x, y))

    def stiffness(self, x, y):
        """Contact stiffness under the probe at (x, y), N/mm; 0 off the strip."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        a = self.probe_radius_mm
        # 7-point disk stencil at 0.6 a: centre and a hexagon (equal weights), evaluated
        # in one vectorised call along a trailing stencil axis
        ang = np.arange(6) * np.pi / 3
        dx = np.concatenate([[0.0], 0.6 * a * np.cos(ang)])
        dy = np.concatenate([[0.0], 0.6 * a * np.sin(ang)])
        k = self._local_stiffness(x[..., None] + dx, y[..., None] + dy).mean(axis=-1)
        L, W, _ = self.size_mm
        on = (x >= 0) & (x <= L) & (y >= 0) & (y <= W)
        return np.where(on, k, 0.0)

    def law(self, x, y):
        """(c, h) of the contact law at points (m,): ``force(c, h, depth)`` is the push.
        Linear: c the stiffness, N/mm. Hertz: c = 4/3 E/(1 - nu^2) sqrt(R), N/mm^1.5, and
        h the layer under the tip, mm."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        if self.contact == "linear":
            return self.stiffness(x, y), np.full(x.shape, np.inf)
        c = 4.0 / 3.0 * self.modulus(x, y) / (1 - self.poisson ** 2) * np.sqrt(self.probe_radius_mm)
        L, W, _ = self.size_mm
        on = (x >= 0) & (x <= L) & (y >= 0) & (y <= W)
        return np.where(on, c, 0.0), self.layer_thickness(x, y)

    def force(self, c, h, depth):
        """The tissue's normal push, N, for law coefficients ``(c, h)`` (``law``) at
        indentations ``depth`` > 0, mm."""
        depth = np.asarray(depth, float)
        if self.contact == "linear":
            return c * depth
        chi = np.sqrt(self.probe_radius_mm * depth) / h
        return c * depth ** 1.5 * _thin_layer_factor(chi)

    @property
    def viscoelastic(self) -> bool:
        """The force relaxes under a held depth (``relaxation_time_s`` > 0, ``relaxed_ratio`` < 1)."""
        return self.relaxation_time_s > 0 and self.relaxed_ratio < 1

    def to_dict(self) -> dict:
        return {"size_mm": list(self.size_mm), "youngs_modulus_mpa": self.youngs_modulus_mpa,
                "nonuniformity": self.nonuniformity, "spikes": self.spikes,
                "spike_amplitude": self.spike_amplitude, "seed": self.seed,
                "probe_radius_mm": self.probe_radius_mm, "poisson": self.poisson,
                "surface_tilt_deg": [float(a) for a in self.surface_tilt_deg], "surface_bow_mm": self.surface_bow_mm,
                "contact": self.contact, "relaxation_time_s": self.relaxation_time_s,
                "relaxed_ratio": self.relaxed_ratio,
                "inclusions": [{"center_mm": list(i.center_mm), "diameter_mm": i.diameter_mm,
                                "depth_mm": i.depth_mm} for i in self.inclusions]}


@dataclass(frozen=True)
class UniformSample:
    """A flat, uniform sample under the whole stage: the world a plan is priced in when
    the real sample is unknown (a dry run for real hardware). Same interface as Phantom.

    stiffness_n_per_mm : its contact stiffness everywhere, N/mm.
    """

    stiffness_n_per_mm: float = 0.2
    inclusions: tuple = ()

    def stiffness(self, x, y):
        return np.full(np.broadcast(np.asarray(x, float), np.asarray(y, float)).shape, self.stiffness_n_per_mm)

    def surface_height(self, x, y):
        return np.zeros(np.broadcast(np.asarray(x, float), np.asarray(y, float)).shape)

    def law(self, x, y):
        """As ``Phantom.law``: a flat punch of this stiffness."""
        k = self.stiffness(x, y)
        return k, np.full(k.shape, np.inf)

    def force(self, c, h, depth):
        return c * np.asarray(depth, float)

    def to_dict(self) -> dict:
        return {"uniform_stiffness_n_per_mm": self.stiffness_n_per_mm, "inclusions": []}

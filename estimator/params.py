"""Robot parameters: the paper's Table II and the eq (32) kinematic correction."""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

from ._checks import positive

#: The straight-pose tangent angle, theta_0 = pi/2 (Table I).
THETA_0 = math.pi / 2
#: Division angle of the secondary backbones, beta = 2 pi / 3 (Table I).
BETA = 2 * math.pi / 3


@dataclass(frozen=True)
class RobotParams:
    """One-segment continuum robot with a primary and three secondary backbones.

    Primary and secondary backbones are identical NiTi tubes, as in Table II.

    Parameters
    ----------
    length_mm : float
        Primary backbone length L, mm.
    pitch_radius_mm : float
        Pitch-circle radius r of the secondary backbones, mm.
    youngs_modulus_mpa : float
        Young's modulus E = E_p = E_s, MPa (N/mm^2). 62 GPa = 62000 MPa.
    tube_outer_mm, tube_inner_mm : float
        Outer and inner tube diameters d_o, d_i, mm.
    kappa : float
        Slope of the eq (32) correction, dimensionless (1 = no correction).
    theta_c : float
        Offset theta_c of the eq (32) correction, radians.
    """

    length_mm: float
    pitch_radius_mm: float
    youngs_modulus_mpa: float
    tube_outer_mm: float
    tube_inner_mm: float
    kappa: float = 1.0
    theta_c: float = 0.0

    def __post_init__(self):
        positive(self.length_mm, "length_mm")
        positive(self.pitch_radius_mm, "pitch_radius_mm")
        positive(self.youngs_modulus_mpa, "youngs_modulus_mpa")
        positive(self.tube_outer_mm, "tube_outer_mm")
        positive(self.kappa, "kappa")
        if not (0 <= self.tube_inner_mm < self.tube_outer_mm):
            raise ValueError(
                f"tube_inner_mm must satisfy 0 <= tube_inner_mm < tube_outer_mm "
                f"({self.tube_outer_mm}), got {self.tube_inner_mm}")
        if not math.isfinite(self.theta_c):
            raise ValueError(f"theta_c must be finite, got {self.theta_c}")
        if self.pitch_radius_mm * math.pi >= self.length_mm:
            # L_i = L + r cos(delta_i) e' must stay positive for every bend up to pi.
            raise ValueError(
                f"pitch_radius_mm ({self.pitch_radius_mm}) is too large for length_mm "
                f"({self.length_mm}): need r * pi < L")

    @classmethod
    def paper(cls) -> "RobotParams":
        """Table II robot (L = 50 mm, r = 3 mm, E = 62 GPa, 0.889/0.762 mm tubes)
        with the eq (32) correction kappa = 1.169, theta_c = 15.21 deg."""
        return cls(50.0, 3.0, 62000.0, 0.889, 0.762, 1.169, math.radians(15.21))

    @classmethod
    def from_tubes(cls, length_mm, pitch_radius_mm, youngs_modulus_mpa,
                   tube_outer_mm, tube_inner_mm, kappa=1.0, theta_c=0.0) -> "RobotParams":
        """Build from tube dimensions (mm), modulus (MPa) and the eq (32) correction
        (kappa, theta_c in radians)."""
        return cls(float(length_mm), float(pitch_radius_mm), float(youngs_modulus_mpa),
                   float(tube_outer_mm), float(tube_inner_mm), float(kappa), float(theta_c))

    @cached_property
    def second_moment_mm4(self) -> float:
        """Cross-sectional second moment of one tube, I = pi (d_o^4 - d_i^4) / 64, mm^4."""
        return math.pi * (self.tube_outer_mm ** 4 - self.tube_inner_mm ** 4) / 64.0

    @cached_property
    def bending_stiffness_nmm2(self) -> float:
        """E I of one backbone, N mm^2 (E_p I_p = E_s I_s here)."""
        return self.youngs_modulus_mpa * self.second_moment_mm4

    def replace(self, **changes) -> "RobotParams":
        from dataclasses import replace
        return replace(self, **changes)

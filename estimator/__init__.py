"""The paper's model: kinematics, statics, intrinsic force sensing and sensibility
analysis of a one-segment multi-backbone continuum robot (Xu & Simaan, IEEE T-RO 2008).

Units: mm, N, N mm, rad. Wrenches are [f; m], twists [v; w].
"""
from ._checks import as_unit_vector as unit_vector
from ._checks import well_scaled
from .kinematics import configuration, jacobian_q_psi, jacobian_x_psi, joint_values, tip_position
from .params import BETA, THETA_0, RobotParams
from .sensibility import Screw, Sensibility, screw_of, sensibility
from .sensing import ContactPrior, InsensibleError, contact_plane_conditioning, normal_force, sense_wrench
from .statics import actuation_forces, elastic_energy, energy_gradient

__all__ = [
    "BETA", "THETA_0", "RobotParams", "ContactPrior", "InsensibleError", "Screw", "Sensibility",
    "actuation_forces", "configuration", "contact_plane_conditioning", "elastic_energy", "energy_gradient", "jacobian_q_psi",
    "jacobian_x_psi", "joint_values", "normal_force", "screw_of", "sense_wrench", "sensibility",
    "tip_position", "unit_vector", "well_scaled",
]

"""The arm model: kinematics and dynamics of the xArm6 (pinocchio), and the paper's PoE form."""

from geoservo.robot.model import (
    ArmModel,
    ArmParameters,
    ArmTerms,
    body_jacobian,
    compute_terms,
    damped_inverse,
    forward_kinematics,
    gravity_torque,
    inverse_task_space_mass,
    mass_matrix,
    potential_energy,
    task_space_mass,
)

__all__ = [
    "ArmModel",
    "ArmParameters",
    "ArmTerms",
    "body_jacobian",
    "compute_terms",
    "damped_inverse",
    "forward_kinematics",
    "gravity_torque",
    "inverse_task_space_mass",
    "mass_matrix",
    "potential_energy",
    "task_space_mass",
]

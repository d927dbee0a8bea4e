"""The arm model: descriptions of the arms (xArm6, FR3, any URDF/MJCF), their kinematics and
dynamics (pinocchio), and the paper's PoE form."""

from geoservo.robot.description import (
    FR3_HOME,
    SHIPPED_ARMS,
    XARM6,
    ArmDescription,
    ArmDescriptionError,
    arm_description,
    fr3,
)
from geoservo.robot.model import (
    ArmModel,
    ArmParameters,
    ArmTerms,
    body_jacobian,
    compute_terms,
    damped_inverse,
    dynamically_consistent_inverse,
    forward_kinematics,
    gravity_torque,
    inverse_task_space_mass,
    mass_matrix,
    null_space_projector,
    potential_energy,
    task_space_mass,
)

__all__ = [
    "FR3_HOME",
    "SHIPPED_ARMS",
    "XARM6",
    "ArmDescription",
    "ArmDescriptionError",
    "ArmModel",
    "ArmParameters",
    "ArmTerms",
    "arm_description",
    "body_jacobian",
    "compute_terms",
    "damped_inverse",
    "dynamically_consistent_inverse",
    "forward_kinematics",
    "fr3",
    "gravity_torque",
    "inverse_task_space_mass",
    "mass_matrix",
    "null_space_projector",
    "potential_energy",
    "task_space_mass",
]

"""Port-Hamiltonian task-space dynamics on SE(3) (paper Section 4.1)."""

from geoservo.dynamics.port_hamiltonian import (
    PortHamiltonianState,
    flatten_state,
    gyroscopic_matrix,
    hamiltonian,
    interconnection,
    state_from_joints,
    state_rate,
    unflatten_state,
)

__all__ = [
    "PortHamiltonianState",
    "flatten_state",
    "gyroscopic_matrix",
    "hamiltonian",
    "interconnection",
    "state_from_joints",
    "state_rate",
    "unflatten_state",
]

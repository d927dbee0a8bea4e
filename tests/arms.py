"""The two shipped arms for the tests that run on both (the xArm6 and the FR3): their models,
simulators, taught and initial joint angles, and random configurations inside their limits."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import numpy as np

from geoservo.robot import XARM6, ArmDescription, ArmModel, ArmParameters, fr3
from tests.conftest import INITIAL_Q, TARGET_Q, random_configurations

#: Names of the arms the parametrised tests run on.
ARMS = ("xarm6", "fr3")

#: The FR3 scenario's taught pose and starts (examples/fr3_square_hole.toml).
FR3_TARGET_Q = np.array([0.1, -0.25, 0.05, -2.25, 0.05, 2.0, 0.9])
FR3_INITIAL_Q = {
    "pose1": np.array([0.075093, -0.085231, 0.011033, -1.797634, 0.20045, 1.711583, 1.011012]),
    "pose2": np.array([0.14824, -0.541932, 0.128104, -2.108704, -0.099039, 1.52739, 0.773893]),
    "pose3": np.array([-0.041929, -0.43647, -0.033424, -1.985698, -0.026902, 1.810475, 1.036125]),
    "pose4": np.array([0.173767, -0.034011, 0.129273, -1.644808, 0.138605, 1.298022, 1.197375]),
}

#: The FR3 joint limits of both its models (the MJCF's are the narrower), rad.
FR3_LOWER = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159])
FR3_UPPER = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])


@dataclass(frozen=True)
class Arm:
    """One arm as the tests use it."""

    name: str
    description: ArmDescription
    target_q: np.ndarray
    initial_q: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def nq(self) -> int:
        return self.description.nq

    def model(self) -> ArmModel:
        return _model(self.name)

    def random_configurations(self, n: int, seed: int = 0) -> np.ndarray:
        """(n, nq) joint vectors: the xArm's practical set (as before), the FR3's uniform
        inside its limits less 0.1 rad."""
        if self.name == "xarm6":
            return random_configurations(n, seed)
        rng = np.random.default_rng(seed)
        return rng.uniform(FR3_LOWER + 0.1, FR3_UPPER - 0.1, size=(n, self.nq))


@cache
def get_arm(name: str) -> Arm:
    if name == "xarm6":
        return Arm("xarm6", XARM6, TARGET_Q, dict(INITIAL_Q))
    if name == "fr3":
        return Arm("fr3", fr3(), FR3_TARGET_Q, dict(FR3_INITIAL_Q))
    raise KeyError(name)


@cache
def _model(name: str) -> ArmModel:
    return ArmModel.build(ArmParameters(arm=get_arm(name).description))

"""How the emulated controller starts (:class:`ControllerSettings`) and how long it takes to answer."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from geoservo.emulator.protocol import Reg

#: The paper's initial pose 1 (rad): where the emulated arm starts by default.
PAPER_POSE_1 = (1.757546, 0.279253, -1.370084, 0.748746, 1.523672, -2.040290)

#: Reply delays, s: what the controller takes before it answers (a real box
#: answers a read in 1-4 ms; enabling the motors takes longest).
DEFAULT_WAITS: dict[int, float] = {
    Reg.MOTION_EN: 0.3,
    Reg.SET_STATE: 0.02,
    Reg.SET_MODE: 0.02,
    Reg.CLEAN_ERR: 0.05,
    Reg.SET_TCP_OFFSET: 0.02,
    Reg.SET_LOAD_PARAM: 0.02,
    Reg.SET_COLLIS_SENS: 0.02,
}
DEFAULT_WAIT_S = 0.002


@dataclass
class ControllerSettings:
    """How the emulated controller starts.

    Attributes:
        q: initial joint angles (6,), rad (default: the paper's pose 1).
        firmware: reported firmware version.
        tcp_offset: the controller's TCP offset, ``[x, y, z mm, roll, pitch, yaw rad]``.
        tcp_load: ``[mass kg, cx, cy, cz mm]``.
        collision_sensitivity: 0-5.
        error_code, warn_code: present at start.
        linear_accel: the ramp's linear acceleration, mm/s^2.
        angular_accel: the ramp's angular acceleration, rad/s^2.
        waits: reply delays by register, s (others :data:`DEFAULT_WAIT_S`).
        position_offset_mm: a calibration offset added to the reported TCP position, mm (a
            controller whose kinematics disagree with geoservo's model).
    """

    q: Sequence[float] = PAPER_POSE_1
    firmware: tuple[int, int, int] = (2, 3, 0)
    tcp_offset: Sequence[float] = (0.0,) * 6
    tcp_load: Sequence[float] = (0.0, 0.0, 0.0, 0.0)
    collision_sensitivity: int = 3
    error_code: int = 0
    warn_code: int = 0
    linear_accel: float = 2000.0
    angular_accel: float = 20.0
    waits: dict[int, float] = field(default_factory=lambda: dict(DEFAULT_WAITS))
    position_offset_mm: Sequence[float] = (0.0, 0.0, 0.0)


__all__ = ["DEFAULT_WAITS", "DEFAULT_WAIT_S", "PAPER_POSE_1", "ControllerSettings"]

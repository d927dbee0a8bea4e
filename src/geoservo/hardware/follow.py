"""A simulated depth camera riding on a real (or emulated) arm.

``geoservo servo --arm xarm --camera sim`` renders geoservo's MuJoCo scene (the
plate with its hole, placed where the target was taught) at the joint angles
the arm itself reports, so a rehearsal against ``geoservo xarm-emulator`` closes
the loop: the hole moves in the image as the arm moves.

- :class:`JointTap` is the arm, passed through, keeping the last joint state it
  read (the servo loop reads the arm at the command rate anyway: the camera
  adds no controller traffic);
- :class:`ArmFollowingCamera` poses the simulator at that state and renders.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TYPE_CHECKING

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics
from geoservo.hardware.interfaces import Arm, DepthFrame, Device, JointState

if TYPE_CHECKING:
    from geoservo.sim.simulator import Simulator


class JointTap(Device):
    """An :class:`~geoservo.hardware.interfaces.Arm` around another, keeping its last joint state.

    Everything else (``drives``, commands, stop, connect) is the wrapped arm's.
    """

    def __init__(self, arm: Arm) -> None:
        self.arm = arm
        self.drives: frozenset[str] = arm.drives
        self._lock = threading.Lock()
        self._last: JointState | None = None

    def __getattr__(self, name: str) -> object:  # the backend's own extras (fault, firmware, ...)
        return getattr(self.arm, name)

    def connect(self) -> None:
        self.arm.connect()

    def disconnect(self) -> None:
        self.arm.disconnect()

    def read_joint_state(self) -> JointState:
        js = self.arm.read_joint_state()
        with self._lock:
            self._last = js
        return js

    def last_joint_state(self) -> JointState:
        """The last state read (reads one if none was yet)."""
        with self._lock:
            last = self._last
        return last if last is not None else self.read_joint_state()

    def send_joint_torque(self, tau: FloatArray) -> None:
        self.arm.send_joint_torque(tau)

    def send_body_velocity(self, xi: FloatArray) -> None:
        self.arm.send_body_velocity(xi)

    def stop(self) -> None:
        self.arm.stop()


class ArmFollowingCamera(Device):
    """The simulator's eye-in-hand depth camera, posed at the joint angles an arm reports.

    Args:
        sim: the scene (feature placed); only its kinematics and renderer are used.
        joints: the arm's last joint state (:meth:`JointTap.last_joint_state`).
        clock: the frames' time stamps, s (the loop's clock).
    """

    def __init__(self, sim: Simulator, joints: Callable[[], JointState], clock: Callable[[], float]) -> None:
        self.sim = sim
        self._joints = joints
        self._clock = clock
        self._index = 0

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.sim.camera.intrinsics

    def connect(self) -> None:
        """Nothing to open."""

    def disconnect(self) -> None:
        """The simulator is closed by its owner."""

    def read_depth(self) -> DepthFrame:
        js = self._joints()
        self.sim.reset(js.q)
        self._index += 1
        return DepthFrame(self._clock(), self.sim.render_depth(), self.intrinsics, self._index)

    def release_thread(self) -> None:
        """Close the renderer in the thread that rendered (an EGL context is current in one
        thread only: closing it from another fails with EGL_BAD_ACCESS)."""
        self.sim.close_renderer()


__all__ = ["ArmFollowingCamera", "JointTap"]

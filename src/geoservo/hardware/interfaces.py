"""The two interfaces the servo loop is written against.

The simulator (``geoservo.sim``) implements both; so do the vendor backends
(``geoservo.hardware.xarm``, ``geoservo.hardware.realsense``) and the replay
camera. Everything is in SI units; twists are flange-frame (body) twists in
the order ``(v, w)``: linear first, angular second.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import TracebackType
from typing import Protocol, Self, runtime_checkable

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics


@dataclass(frozen=True)
class JointState:
    """Joint angles and velocities at time ``t``.

    Attributes:
        t: timestamp in seconds (monotonic clock of the source).
        q: (6,) joint angles, rad.
        qd: (6,) joint velocities, rad/s.
    """

    t: float
    q: FloatArray
    qd: FloatArray


@dataclass(frozen=True)
class DepthFrame:
    """One depth image.

    Attributes:
        t: timestamp in seconds (same clock as the arm's where possible).
        depth: (H, W) depth in metres, 0 where there is no reading.
        intrinsics: the camera intrinsics of this image.
        index: frame counter of the source (increases by one per new frame).
    """

    t: float
    depth: FloatArray
    intrinsics: CameraIntrinsics
    index: int = 0


class Device:
    """Mixin for a connectable device: ``with dev:`` connects, and disconnects on exit.

    Subclasses implement ``connect`` and ``disconnect``; ``disconnect`` must
    leave the hardware safe (an arm at rest) whether or not an exception is
    propagating.
    """

    def connect(self) -> None:
        raise NotImplementedError

    def disconnect(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.disconnect()


@runtime_checkable
class Connectable(Protocol):
    """Something with ``connect``/``disconnect`` that is used as a context manager."""

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


@runtime_checkable
class Arm(Connectable, Protocol):
    """A 6-DOF arm: read joint state, command torque or flange body velocity.

    Use as a context manager: ``with arm: ...`` connects, and on exit (normal
    or by exception) stops the arm and disconnects.
    """

    #: Drives this arm accepts: a subset of {"torque", "velocity"}.
    drives: frozenset[str]

    def read_joint_state(self) -> JointState:
        """Latest joint angles and velocities."""
        ...

    def send_joint_torque(self, tau: FloatArray) -> None:
        """Command joint torques (6,), N m."""
        ...

    def send_body_velocity(self, xi: FloatArray) -> None:
        """Command the flange body twist (6,) = (v m/s, w rad/s) in the flange frame."""
        ...

    def stop(self) -> None:
        """Bring the arm to rest now (zero velocity / hold)."""
        ...


@runtime_checkable
class DepthCamera(Connectable, Protocol):
    """A depth camera giving metric depth frames."""

    @property
    def intrinsics(self) -> CameraIntrinsics: ...

    def read_depth(self) -> DepthFrame:
        """Latest depth frame (blocks until one is available or raises TimeoutError)."""
        ...


class CameraWrapper(Device):
    """A :class:`DepthCamera` around another: the same intrinsics, connect and disconnect;
    subclasses override :meth:`read_depth` to see each frame (guards, recorders)."""

    def __init__(self, camera: DepthCamera) -> None:
        self.camera = camera

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.camera.intrinsics

    def connect(self) -> None:
        self.camera.connect()

    def disconnect(self) -> None:
        self.camera.disconnect()

    def read_depth(self) -> DepthFrame:
        return self.camera.read_depth()

    def release_thread(self) -> None:
        """The reading thread ends: let the wrapped camera free what it holds in that thread."""
        release_reading_thread(self.camera)


def release_reading_thread(camera: object) -> None:
    """Call ``camera.release_thread()`` if it has one (a renderer whose GL context belongs to the
    thread that read it, :class:`~geoservo.hardware.follow.ArmFollowingCamera`)."""
    release = getattr(camera, "release_thread", None)
    if callable(release):
        release()


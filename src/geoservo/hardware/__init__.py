"""Hardware edge: the small ``Arm`` and ``DepthCamera`` interfaces and their backends.

Always importable: the interfaces, the replay camera and recorder, the safety
layer. The vendor backends are explicit submodules (``geoservo.hardware.xarm``,
``geoservo.hardware.realsense``) whose SDKs are optional extras.
"""

from geoservo.hardware.errors import (
    HardwareError,
    MissingExtraError,
    SafetyError,
    UnsafeCommandError,
    WatchdogTripped,
)
from geoservo.hardware.guarded import GuardedArm
from geoservo.hardware.interfaces import Arm, DepthCamera, DepthFrame, JointState
from geoservo.hardware.replay import ReplayCamera, save_recording
from geoservo.hardware.safety import SafetyConfig, SafetyMonitor, Watchdog, WorkspaceBox

__all__ = [
    "Arm",
    "DepthCamera",
    "DepthFrame",
    "GuardedArm",
    "HardwareError",
    "JointState",
    "MissingExtraError",
    "ReplayCamera",
    "SafetyConfig",
    "SafetyError",
    "SafetyMonitor",
    "UnsafeCommandError",
    "Watchdog",
    "WatchdogTripped",
    "WorkspaceBox",
    "save_recording",
]

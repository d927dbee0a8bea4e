"""Hardware edge: the small ``Arm`` and ``DepthCamera`` interfaces and their backends."""

from geoservo.hardware.interfaces import Arm, DepthCamera, DepthFrame, JointState

__all__ = ["Arm", "DepthCamera", "DepthFrame", "JointState"]

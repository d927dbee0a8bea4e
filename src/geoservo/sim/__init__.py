"""MuJoCo simulation edge: the arm's plant (xArm6, FR3, any URDF/MJCF), the eye-in-hand depth
camera, the square-hole scene.

The controller never imports this package; the servo loop talks to it through
the :class:`geoservo.hardware.Arm` and :class:`geoservo.hardware.DepthCamera`
interfaces (:class:`SimArm`, :class:`SimCamera`).
"""

from geoservo.sim.scene import CameraMount, PlantSettings, SceneSettings, build_plant
from geoservo.sim.simulator import SimArm, SimCamera, SimPacer, Simulator

__all__ = [
    "CameraMount",
    "PlantSettings",
    "SceneSettings",
    "SimArm",
    "SimCamera",
    "SimPacer",
    "Simulator",
    "build_plant",
]

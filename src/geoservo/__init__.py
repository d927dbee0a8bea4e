"""geoservo: geometric visual servoing on SE(3) with optimal transport.

Implements Canzini, Pope & Tiwari, "Geometric Visual Servo Via Optimal
Transport": a port-Hamiltonian passivity-based controller on SE(3) (pose
error) and an unbalanced optimal-transport term between depth maps (image
error), for an eye-in-hand depth camera on a 6-DOF arm.

Layers, each importing only those above it:

``geoservo.lie`` -> ``geoservo.robot`` -> ``geoservo.dynamics`` ->
``geoservo.control`` -> ``geoservo.transport`` -> ``geoservo.sim`` /
``geoservo.hardware`` -> ``geoservo.experiment`` / ``geoservo.plots`` /
``geoservo.cli``.
"""

__version__ = "0.1.0"

"""geoservo in ROS 2: ``geoservo ros``, the servo as an rclpy node (extra ``[ros]``).

:mod:`geoservo.ros.convert` (message checks and conversions) and
:mod:`geoservo.ros.pipeline` (the one adapter to the servo pipeline) import no rclpy;
:mod:`geoservo.ros.node` does.
"""

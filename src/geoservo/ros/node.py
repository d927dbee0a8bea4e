"""``geoservo ros``: the servo as a ROS 2 node (rclpy, extra ``[ros]``).

Subscribes a depth ``sensor_msgs/Image`` (``16UC1`` millimetres or ``32FC1`` metres),
its ``sensor_msgs/CameraInfo`` and ``sensor_msgs/JointState``; publishes a
``geometry_msgs/TwistStamped`` (default on MoveIt Servo's ``/servo_node/delta_twist_cmds``,
in the flange or the base frame), the target in use / its image estimate as a
``geometry_msgs/PoseStamped`` (``~/target_pose``) and a ``diagnostic_msgs/DiagnosticArray``
(``/diagnostics``: state, reason, errors); offers ``std_srvs/Trigger`` ``~/teach`` (the
current view becomes the target). The loop is ``geoservo servo``'s
(:mod:`geoservo.ros.pipeline`), in a thread of its own; ROS callbacks only check and
store messages.

Parameters (ROS parameters): ``target`` (target file), ``scenario`` (file or shipped
name), the topics and frames below, ``input_timeout_ms`` (default the scenario's
``safety.depth_timeout_ms``), ``joint_names``, ``nan_is_no_reading``, ``teach_out``
(where ``~/teach`` writes the new target file), ``rerun`` (a ``.rrd`` recording), and
any scenario setting by its scenario name, ``section.key`` (``controller.mode``,
``controller.Kp``, ``safety.linear_speed_limit``, ``run.tol_position``, ...).
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_srvs.srv import Trigger

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics
from geoservo.hardware.errors import WatchdogTripped
from geoservo.hardware.safety import DEPTH_WATCHDOG
from geoservo.ros.convert import (
    TWIST_FRAMES,
    BadMessage,
    depth_from_image,
    intrinsics_from_camera_info,
    joints_from_msg,
    quaternion_xyzw,
    twist_in_frame,
)
from geoservo.ros.pipeline import (
    LatestInputs,
    RefusedInputError,
    ServoParts,
    Shutdown,
    StaleInputError,
    TargetChanged,
    build_parts,
    scenario_data,
    scenario_with,
    servo_once,
    taught_parts,
    trim,
)
from geoservo.scenario import ScenarioError
from geoservo.servo import RunLog

log = logging.getLogger(__name__)

#: the node's own parameters and their defaults (scenario settings are ``section.key``)
DEFAULTS: dict[str, Any] = {
    "target": "",
    "scenario": "",
    "twist_topic": "/servo_node/delta_twist_cmds",
    "twist_frame": "flange",
    "base_frame_id": "link_base",
    "flange_frame_id": "link6",
    "depth_topic": "/camera/camera/depth/image_rect_raw",
    "camera_info_topic": "/camera/camera/depth/camera_info",
    "joint_states_topic": "/joint_states",
    "joint_names": ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6"],
    "input_timeout_ms": 0.0,
    "nan_is_no_reading": False,
    "teach_out": "",
    "rerun": "",
}
SCENARIO_SECTIONS = ("controller", "run", "safety", "camera", "transport", "model", "target")


class ServoNode(Node):
    """The servo node; :meth:`start` starts the loop thread, :meth:`close` ends it."""

    def __init__(self, name: str = "geoservo_servo", **kwargs: Any) -> None:
        super().__init__(
            name,
            allow_undeclared_parameters=True,
            automatically_declare_parameters_from_overrides=True,
            **kwargs,
        )
        for key, default in DEFAULTS.items():
            if not self.has_parameter(key):
                self.declare_parameter(key, default)
        p = {key: self.get_parameter(key).value for key in DEFAULTS}
        if not p["target"]:
            raise ScenarioError("parameter target: give the target file (geoservo teach writes one)")
        if p["twist_frame"] not in TWIST_FRAMES:
            raise ScenarioError(
                f"parameter twist_frame must be one of {TWIST_FRAMES}, got {p['twist_frame']!r}"
            )
        overrides = {
            n: prm.value
            for n, prm in self._parameters.items()
            if n.partition(".")[0] in SCENARIO_SECTIONS and "." in n
        }
        scenario = scenario_with(scenario_data(p["scenario"] or None), overrides, p["scenario"] or "paper")
        self.parts: ServoParts = build_parts(scenario, p["target"], float(p["input_timeout_ms"]) or None)
        timeout_ms = self.parts.safety.depth_timeout_ms
        self.inputs = LatestInputs(timeout_ms / 1e3)
        self.twist_frame = str(p["twist_frame"])
        self.base_frame_id = str(p["base_frame_id"])
        self.flange_frame_id = str(p["flange_frame_id"])
        self.joint_names = list(p["joint_names"])
        self.nan_is_no_reading = bool(p["nan_is_no_reading"])
        self.teach_out = str(p["teach_out"])
        self._intrinsics: CameraIntrinsics | None = None
        self.state = "starting"
        self.reason = ""
        self.runs = 0
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._recorder: Any = None
        if p["rerun"]:
            from geoservo.recording.rerun_recorder import RerunRecorder

            self._recorder = RerunRecorder(
                p["rerun"], self.parts.model, self.parts.intrinsics, self.parts.T_flange_cam,
                taught=self.parts.target, target_depth=self.parts.target_depth,
            )  # fmt: skip
        self.twist_pub = self.create_publisher(TwistStamped, str(p["twist_topic"]), 10)
        self.pose_pub = self.create_publisher(PoseStamped, "~/target_pose", 10)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(Image, str(p["depth_topic"]), self._on_image, 5)
        self.create_subscription(CameraInfo, str(p["camera_info_topic"]), self._on_camera_info, 5)
        self.create_subscription(JointState, str(p["joint_states_topic"]), self._on_joints, 20)
        self.create_service(Trigger, "~/teach", self._on_teach)
        self.create_timer(0.5, self._publish_status)
        self.get_logger().info(
            f"geoservo servo node: mode {self.parts.scenario.controller.mode}, target {p['target']}, "
            f"twists on {p['twist_topic']} ({self.twist_frame} frame) at "
            f"{self.parts.safety.command_rate_hz:.0f} Hz, input timeout {timeout_ms:.0f} ms"
        )

    # ----- subscriptions (executor threads): check, store, never compute the law ----------
    def _refuse(self, kind: str, reason: str) -> None:
        self.get_logger().warning(f"refused {kind} message: {reason}")
        self.inputs.refuse(kind, reason)
        self.publish_twist(np.zeros(6), np.eye(4))

    def _on_camera_info(self, msg: Any) -> None:
        try:
            intr = intrinsics_from_camera_info(
                msg, self.parts.intrinsics.min_range, self.parts.intrinsics.max_range
            )
            if intr.shape != self.parts.intrinsics.shape:
                raise BadMessage(
                    f"CameraInfo is {intr.height}x{intr.width} but the target was taught at "
                    f"{self.parts.intrinsics.height}x{self.parts.intrinsics.width}; "
                    "use the same camera resolution"
                )
        except BadMessage as exc:
            self._refuse("camera_info", str(exc))
            return
        self._intrinsics = intr

    def _on_image(self, msg: Any) -> None:
        intr = self._intrinsics
        if intr is None:
            self._refuse("depth", "no CameraInfo received yet on the camera_info topic")
            return
        try:
            depth = depth_from_image(msg, intr, self.nan_is_no_reading)
        except BadMessage as exc:
            self._refuse("depth", str(exc))
            return
        self.inputs.put_depth(depth, intr, _stamp(msg))

    def _on_joints(self, msg: Any) -> None:
        try:
            q, qd = joints_from_msg(msg, self.joint_names)
        except BadMessage as exc:
            self._refuse("joints", str(exc))
            return
        self.inputs.put_joints(q, qd, _stamp(msg))

    def _on_teach(self, request: Any, response: Any) -> Any:
        frame, js = self.inputs.latest()
        reason = self.inputs.missing()
        if frame is None or js is None or reason is not None:
            response.success = False
            response.message = f"cannot teach now: {reason or 'no depth frame and joint state yet'}"
            return response
        parts = taught_parts(self.parts, frame, js.q)
        if self.teach_out:
            from geoservo.files import write_target

            write_target(self.teach_out, q=js.q, pose=parts.target.matrix, depth_m=frame.depth,
                         intrinsics=frame.intrinsics, T_flange_cam=parts.T_flange_cam.matrix)  # fmt: skip
        with self._lock:
            self.parts = parts
        if self._recorder is not None:  # the runs to come draw the new target
            self._recorder.teach(parts.teaching)
        self.inputs.interrupt(TargetChanged("a new target was taught"))
        p = parts.target.translation
        response.success = True
        response.message = (
            f"taught the current view as the target: flange at ({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}) m"
            + (f", written to {self.teach_out}" if self.teach_out else "")
        )
        self.get_logger().info(response.message)
        return response

    # ----- publishing (any thread) ---------------------------------------------------
    def publish_twist(self, xi: FloatArray, T_base_flange: FloatArray) -> None:
        x = twist_in_frame(xi, self.twist_frame, T_base_flange)
        msg = TwistStamped()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = self.flange_frame_id if self.twist_frame == "flange" else self.base_frame_id
        msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z = (float(v) for v in x[:3])
        msg.twist.angular.x, msg.twist.angular.y, msg.twist.angular.z = (float(v) for v in x[3:])
        self.twist_pub.publish(msg)

    def _publish_pose(self, T: FloatArray) -> None:
        msg = PoseStamped()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = self.base_frame_id
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in T[:3, 3])
        qx, qy, qz, qw = (float(v) for v in quaternion_xyzw(T[:3, :3]))
        msg.pose.orientation.x, msg.pose.orientation.y = qx, qy
        msg.pose.orientation.z, msg.pose.orientation.w = qz, qw
        self.pose_pub.publish(msg)

    def _publish_status(self, values: dict[str, float] | None = None) -> None:
        status = DiagnosticStatus()
        status.name = "geoservo: servo"
        status.hardware_id = self.get_name()
        level = {"servoing": 0, "converged": 0}.get(self.state, 1 if self.state == "waiting" else 2)
        status.level = bytes([level])
        status.message = self.state + (f": {self.reason}" if self.reason else "")
        kv = {"mode": self.parts.scenario.controller.mode, "runs": str(self.runs)}
        kv.update({k: f"{v:.6g}" for k, v in (values or {}).items()})
        status.values = [KeyValue(key=k, value=v) for k, v in kv.items()]
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [status]
        self.diag_pub.publish(msg)

    # ----- the loop thread -----------------------------------------------------------
    def _on_frame(self, k: int, run: RunLog, image_term: Any) -> None:
        parts = self.parts
        rows = run.rows
        if self._recorder is not None:
            self._recorder.watch(image_term)
            self._recorder.on_frame(k, run)
        T_use = parts.target.matrix
        if image_term is not None:
            chosen = image_term.estimate if image_term.estimate is not None else image_term.target_in_use
            if chosen is not None:
                T_use = chosen.matrix
        self._publish_pose(T_use)
        pos, rot, d = (float(rows[key][-1]) for key in ("position_error", "rotation_error", "geodesic"))
        tol = parts.tolerances
        self.state = (
            "converged"
            if pos < tol.tol_position and math.degrees(rot) < tol.tol_rotation_deg and d < tol.tol_geodesic
            else "servoing"
        )
        self.reason = ""
        if k % 5 == 0:
            self._publish_status({"position_error_m": pos, "rotation_error_deg": math.degrees(rot), "d": d,
                                  "compute_ms": float(rows["compute_ms"][-1])})  # fmt: skip
        trim(run)

    def _loop(self) -> None:
        while True:
            reason = self.inputs.wait_ready(0.5)
            if reason == "shutting down":
                return
            if reason is not None:
                if self.state not in ("waiting", "stopped"):
                    self.get_logger().warning(f"not servoing: {reason}")
                    self.state, self.reason = "waiting", reason
                continue
            self.inputs.begin_run()
            self.runs += 1
            self.state, self.reason = "servoing", ""
            try:
                name = f"run{self.runs}"
                tap = None if self._recorder is None else self._recorder.tap
                servo_once(self.parts, self.inputs, self.publish_twist, self._on_frame, name=name, tap=tap)
            except Shutdown:
                return
            except (StaleInputError, RefusedInputError, TargetChanged) as exc:
                self.state, self.reason = ("waiting", str(exc))
                self.get_logger().warning(f"zero twist: {exc}")
            except Exception as exc:  # safety refusals, watchdogs: the arm was stopped
                if isinstance(exc, WatchdogTripped) and exc.watchdog == DEPTH_WATCHDOG:
                    # the depth topic went quiet: the same as stale input (the node's own check
                    # and the pipeline's depth watchdog share one timeout; either may see it first)
                    self.state, self.reason = ("waiting", f"no depth frame: {exc}")
                    self.get_logger().warning(f"zero twist: no depth frame: {exc}")
                else:
                    self.state, self.reason = ("stopped", f"{type(exc).__name__}: {exc}")
                    self.get_logger().error(f"zero twist: {type(exc).__name__}: {exc}")
            self.inputs.mark_stopped()
            self.publish_twist(np.zeros(6), np.eye(4))
            self._publish_status()

    def start(self) -> None:
        """Start the servo loop thread (the caller spins the node)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="geoservo-ros-servo", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Stop the loop (a zero twist is published), close the recording."""
        self.inputs.interrupt(Shutdown("node shutting down"))
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        try:
            self.publish_twist(np.zeros(6), np.eye(4))
        except Exception as exc:  # the context is already gone: nothing can be published
            log.error("could not publish the last zero twist: %s", exc)
        if self._recorder is not None:
            self._recorder.close()


def _stamp(msg: Any) -> float:
    s = msg.header.stamp
    return float(s.sec) + 1e-9 * float(s.nanosec)


def parameters(values: dict[str, Any]) -> list[Parameter]:
    """ROS parameter overrides from a dict (for in-process use: ``ServoNode(parameter_overrides=...)``)."""
    return [Parameter(k, value=v) for k, v in values.items()]


def main(ros_args: list[str] | None = None, values: dict[str, Any] | None = None) -> int:
    """Run the node until Ctrl-C (``geoservo ros``); a zero twist is published on the way out."""
    from rclpy.signals import SignalHandlerOptions

    # Ctrl-C raises KeyboardInterrupt here instead of shutting the context down under the
    # node: the last zero twist must still be publishable
    rclpy.init(args=ros_args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = ServoNode(parameter_overrides=parameters(values or {}))
        node.start()
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


__all__ = ["DEFAULTS", "ServoNode", "main", "parameters"]

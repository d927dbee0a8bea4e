"""The MuJoCo simulator behind ROS 2 topics: a stand-in arm and depth camera for the node.

:class:`SimPlant` publishes the simulator's joint states, rendered depth frames
(``16UC1`` millimetres) and CameraInfo on the topics ``geoservo ros`` subscribes by
default, and integrates the twists it receives on the simulator's velocity drive, in
step with the wall clock. Its thread owns the simulator (and so the EGL context).
:func:`simulated_system` starts the node and the plant together, on localhost in a context
of their own: the node's tests and ``geoservo bench --ros`` use it.
"""

from __future__ import annotations

import array
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from geometry_msgs.msg import TwistStamped
from sensor_msgs.msg import CameraInfo, Image, JointState

from geoservo._types import FloatArray
from geoservo.control.modes import Mode
from geoservo.files import write_target
from geoservo.pipeline import place_feature
from geoservo.robot.model import ArmModel, forward_kinematics
from geoservo.scenario import Scenario, load_scenario
from geoservo.sim.simulator import Simulator

if TYPE_CHECKING:
    from geoservo.ros.node import ServoNode

log = logging.getLogger(__name__)

JOINTS = [f"joint{i}" for i in range(1, 7)]
#: start offset from the taught joint angles (rad) of :func:`simulated_system`: about 3 cm
#: and 4 degrees at the flange
START_OFFSET = np.array([0.04, -0.03, 0.03, 0.04, -0.03, 0.04])


class SimPlant:
    """The simulated xArm6 and its eye-in-hand camera on ROS topics.

    Args:
        node: the rclpy node to publish and subscribe with.
        scenario: the world (feature, camera, plant); the target is taught at ``target_q``.
        start_q: (6,) where the arm starts, rad.
        target_q: (6,) where the target is taught, rad.
        folder: where the target file is written (``target.npz``).
        depth_hz, joint_hz: publication rates (Hz).
        physics_dt: physics step between twist updates (s).
        twist_topic: where the twists come from (flange-frame body twists).
    """

    def __init__(
        self,
        node: Any,
        scenario: Scenario,
        start_q: FloatArray,
        target_q: FloatArray,
        folder: Path,
        *,
        depth_hz: float = 15.0,
        joint_hz: float = 100.0,
        physics_dt: float = 0.004,
        twist_topic: str = "/servo_node/delta_twist_cmds",
        depth_topic: str = "/camera/camera/depth/image_rect_raw",
        camera_info_topic: str = "/camera/camera/depth/camera_info",
        joint_states_topic: str = "/joint_states",
    ) -> None:
        self.node = node
        self.scenario = scenario
        self.start_q = np.asarray(start_q, dtype=np.float64)
        self.target_q = np.asarray(target_q, dtype=np.float64)
        self.folder = Path(folder)
        self.depth_hz, self.joint_hz, self.physics_dt = depth_hz, joint_hz, physics_dt
        self.img_pub = node.create_publisher(Image, depth_topic, 5)
        self.info_pub = node.create_publisher(CameraInfo, camera_info_topic, 5)
        self.js_pub = node.create_publisher(JointState, joint_states_topic, 20)
        node.create_subscription(TwistStamped, twist_topic, self._on_twist, 50)
        self.lock = threading.Lock()
        self.twist = np.zeros(6)
        #: (receive time on time.monotonic, twist (6,)) of every twist received
        self.twists: list[tuple[float, FloatArray]] = []
        #: (publish time on time.monotonic, header stamp s) of every depth frame published
        self.depth_published: list[tuple[float, float]] = []
        self.depth_on = threading.Event()
        self.depth_on.set()
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.flange: FloatArray | None = None
        self.taught_pose: FloatArray | None = None
        self.target_file: Path | None = None
        self.error: BaseException | None = None
        #: the ``/diagnostics`` status messages heard (filled by :func:`simulated_system`)
        self.diagnostics: list[str] = []
        self._thread: threading.Thread | None = None

    def _on_twist(self, msg: Any) -> None:
        t, a = msg.twist.linear, msg.twist.angular
        xi = np.array([t.x, t.y, t.z, a.x, a.y, a.z])
        with self.lock:
            self.twist = xi
            self.twists.append((time.monotonic(), xi))

    def start(self, timeout: float = 60.0) -> Path:
        """Start the plant thread; returns the target file once it is taught."""
        self._thread = threading.Thread(target=self._run_guarded, name="geoservo-sim-plant", daemon=True)
        self._thread.start()
        if not self.ready.wait(timeout) or self.error is not None or self.target_file is None:
            raise RuntimeError(f"the simulated plant did not start: {self.error}")
        return self.target_file

    def close(self) -> None:
        self.stop.set()
        if self._thread is not None:
            self._thread.join(10.0)

    def _run_guarded(self) -> None:
        try:
            self._run()
        except BaseException as exc:
            self.error = exc
            log.exception("simulated plant failed")
            self.ready.set()

    def _run(self) -> None:
        sc = self.scenario
        sim = Simulator(sc.plant, sc.camera, sc.scene)
        model = ArmModel.build(sc.model)
        try:
            T_feature = place_feature(sim, sc, self.target_q)
            depth = sim.render_depth()
            pose = forward_kinematics(model, model.create_data(), self.target_q).matrix
            self.taught_pose = pose
            self.target_file = write_target(
                self.folder / "target.npz", q=self.target_q, pose=pose, depth_m=depth,
                intrinsics=sc.camera.intrinsics, T_flange_cam=sc.camera.T_flange_cam.matrix,
            )  # fmt: skip
            sim.set_feature_pose(sc.scene.feature_offset @ T_feature)
            sim.reset(self.start_q)
            sim.set_body_velocity(np.zeros(6))
            self.flange = sim.flange_pose().matrix.copy()
            self.ready.set()
            self._loop(sim)
        finally:
            sim.close()

    def _loop(self, sim: Simulator) -> None:
        intr = self.scenario.camera.intrinsics
        t0 = time.monotonic()
        next_js = next_img = t0
        sim_t = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            with self.lock:
                sim.set_body_velocity(self.twist)
            # physics in step with the wall clock; more than 50 ms behind, time is dropped
            sim_t = max(sim_t, now - t0 - 0.05)
            while now - t0 - sim_t >= self.physics_dt:
                sim.advance(self.physics_dt)
                sim_t += self.physics_dt
            self.flange = sim.flange_pose().matrix.copy()
            stamp = self.node.get_clock().now().to_msg()
            if now >= next_js:
                js = sim.joint_state()
                msg = JointState(name=JOINTS, position=[float(v) for v in js.q],
                                 velocity=[float(v) for v in js.qd])  # fmt: skip
                msg.header.stamp = stamp
                self.js_pub.publish(msg)
                next_js = max(next_js + 1.0 / self.joint_hz, now)
            if now >= next_img:
                next_img = max(next_img + 1.0 / self.depth_hz, now)
                if self.depth_on.is_set():
                    mm = np.clip(np.rint(sim.render_depth() * 1e3), 0, 65535).astype("<u2")
                    stamp = self.node.get_clock().now().to_msg()
                    img = Image(height=intr.height, width=intr.width, encoding="16UC1", is_bigendian=0,
                                step=2 * intr.width, data=array.array("B", mm.tobytes()))  # fmt: skip
                    img.header.stamp = stamp
                    info = CameraInfo(height=intr.height, width=intr.width)
                    info.k = [float(v) for v in intr.matrix().reshape(-1)]
                    info.header.stamp = stamp
                    self.info_pub.publish(info)
                    self.img_pub.publish(img)
                    with self.lock:
                        self.depth_published.append((time.monotonic(), stamp.sec + 1e-9 * stamp.nanosec))
            time.sleep(0.001)

    def errors(self) -> tuple[float, float]:
        """(m, deg) of the flange from the taught pose, measured in the simulator."""
        assert self.flange is not None and self.taught_pose is not None
        rel = np.linalg.inv(self.taught_pose) @ self.flange
        cos = (np.trace(rel[:3, :3]) - 1.0) / 2.0
        return float(np.linalg.norm(rel[:3, 3])), math.degrees(math.acos(max(-1.0, min(1.0, cos))))

    def twists_since(self, t: float) -> list[tuple[float, FloatArray]]:
        """The twists received at or after ``t`` (time.monotonic)."""
        with self.lock:
            return [(s, x) for s, x in self.twists if s >= t]


@contextmanager
def simulated_system(
    folder: Path,
    mode: Mode = "pose",
    *,
    domain_id: int,
    scenario: str = "paper",
    start_offset: FloatArray = START_OFFSET,
    setup: Callable[[Any], None] | None = None,
    **params: Any,
) -> Iterator[tuple[ServoNode, SimPlant, Any]]:
    """The servo node and the simulated plant, spun on localhost in a ROS context of their own.

    The plant teaches the target at the scenario's ``target_q`` (written to
    ``folder/target.npz``) and starts ``start_offset`` (6,) rad away; the node servos to it
    in ``mode`` (velocity drive). ``params`` are more node parameters (``section.key`` for
    scenario settings). One ``SingleThreadedExecutor`` thread spins both nodes: rclpy 9.1's
    ``MultiThreadedExecutor`` spins hot holding the GIL and stalls the servo loop (see
    docs/ros.md). The plant node collects the ``/diagnostics`` messages in
    ``plant.diagnostics`` (list of str). ``domain_id`` keeps two systems of one process apart.
    ``setup`` is called with the plant's node before the servo loop starts: more publishers
    and subscriptions there are spun by the same executor, and creating them does not hold
    the GIL while the loop runs.

    Yields:
        (node, plant, plant_node): the servo node (its loop started), the plant, and the
        plant's rclpy node (for test publishers and service clients).
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from geoservo.ros.node import ServoNode, parameters

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    sc = load_scenario(scenario)  # the plant's world; the node gets the mode as a parameter
    target_q = np.asarray(sc.target_q)
    plant_node = Node("geoservo_sim_plant", context=context)
    plant = SimPlant(plant_node, sc, target_q + np.asarray(start_offset), target_q, folder)
    plant_node.create_subscription(
        DiagnosticArray, "/diagnostics", lambda m: plant.diagnostics.extend(st.message for st in m.status), 10
    )
    node = None
    executor = SingleThreadedExecutor(context=context)
    spin = threading.Thread(target=executor.spin, name="executor", daemon=True)
    try:
        target = plant.start()
        values = {"target": str(target), "scenario": scenario, "controller.mode": mode, **params}
        node = ServoNode(context=context, parameter_overrides=parameters(values))
        if setup is not None:
            setup(plant_node)
        executor.add_node(node)
        executor.add_node(plant_node)
        spin.start()
        node.start()
        yield node, plant, plant_node
    finally:
        if node is not None:
            node.close()
        plant.close()
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        plant_node.destroy_node()
        rclpy.shutdown(context=context)
        if spin.is_alive():
            spin.join(5)

"""The simulated world and its views as an :class:`Arm` and a :class:`DepthCamera`.

:class:`Simulator` owns the MuJoCo model and data. :class:`SimArm` and
:class:`SimCamera` implement the hardware interfaces on top of it, and
:class:`SimPacer` advances simulated time (the real-time pacer sleeps instead),
so the servo loop is the same code for the simulator and the real arm.

Velocity drive: like the xArm's Cartesian velocity mode, the simulated arm
tracks a commanded flange body twist with its own joint-level servo, run at
every physics step: ``qd_des = J_b^+ xi_cmd`` (the damped inverse; for a redundant
arm the minimum-norm pseudo-inverse, so the servo also damps the self-motion),
``tau = bias(q, qd) + M(q) k_v (qd_des - qd)`` (MuJoCo's own model, standing in for
the arm's firmware; the bias less the gravity the plant already compensates on an arm
with ``gravity_by_arm``).

Joint vectors are (n,), ``n`` the arm's number of joints (``plant.arm``).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics
from geoservo.hardware.interfaces import DepthFrame, Device, JointState
from geoservo.lie import SE3
from geoservo.robot.model import damped_inverse
from geoservo.sim.scene import (
    CAMERA_NAME,
    FEATURE_BODY,
    CameraMount,
    PlantSettings,
    SceneSettings,
    build_plant,
)

log = logging.getLogger(__name__)


class Simulator:
    """MuJoCo world: the arm's plant (``plant.arm``), eye-in-hand camera, square-hole feature.

    Args:
        plant, camera, scene: settings (defaults: the reference scenario's).
        velocity_gain: ``k_v`` (1/s) of the simulated arm's joint velocity servo.
    """

    def __init__(
        self,
        plant: PlantSettings | None = None,
        camera: CameraMount | None = None,
        scene: SceneSettings | None = None,
        velocity_gain: float = 60.0,
    ) -> None:
        self.plant = plant or PlantSettings()
        self.camera = camera or CameraMount()
        self.scene = scene or SceneSettings()
        self.model = build_plant(self.plant, self.camera, self.scene)
        self.data = mujoco.MjData(self.model)
        self.velocity_gain = velocity_gain
        self._flange_id = mujoco.mj_name2id(
            self.model, mujoco.mjtObj.mjOBJ_BODY, self.plant.arm.plant_flange
        )
        if self._flange_id < 0:
            raise ValueError(f"arm.flange: the simulator's model has no body {self.plant.arm.plant_flange!r}")
        self._mocap_id = int(
            self.model.body_mocapid[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, FEATURE_BODY)]
        )
        self._renderer: mujoco.Renderer | None = None
        self._velocity_cmd: FloatArray | None = None
        self._frame_index = 0
        n = int(self.model.nv)
        self._M = np.zeros((n, n))
        self._J = np.zeros((6, n))
        self._jacp = np.zeros((3, n))
        self._jacr = np.zeros((3, n))
        #: (time, qpos) after each step, kept for ``camera.latency_ms`` (a camera that lags)
        self._history: deque[tuple[float, FloatArray]] = deque()

    # ----- state ----------------------------------------------------------
    @property
    def nq(self) -> int:
        """Number of joints of the simulated arm."""
        return int(self.model.nq)

    @property
    def time(self) -> float:
        """Simulated time (s)."""
        return float(self.data.time)

    def reset(self, q: ArrayLike, qd: ArrayLike | None = None) -> None:
        """Put the arm at rest (or at ``qd``) at ``q``, time 0, no command; the feature stays."""
        mocap_pos = self.data.mocap_pos.copy()
        mocap_quat = self.data.mocap_quat.copy()
        mujoco.mj_resetData(self.model, self.data)
        self.data.mocap_pos[:] = mocap_pos
        self.data.mocap_quat[:] = mocap_quat
        self.data.qpos[:] = np.asarray(q, dtype=np.float64)
        self.data.qvel[:] = 0.0 if qd is None else np.asarray(qd, dtype=np.float64)
        self.data.ctrl[:] = 0.0
        self._history.clear()
        self._velocity_cmd = None
        mujoco.mj_forward(self.model, self.data)

    def joint_state(self) -> JointState:
        return JointState(self.time, self.data.qpos.copy(), self.data.qvel.copy())

    def flange_pose(self) -> SE3:
        """``T_base_flange`` from MuJoCo's own kinematics."""
        m = np.eye(4)
        m[:3, :3] = self.data.xmat[self._flange_id].reshape(3, 3)
        m[:3, 3] = self.data.xpos[self._flange_id]
        return SE3(m)

    def camera_pose(self) -> SE3:
        """``T_base_cam`` (optical frame) from MuJoCo's kinematics."""
        return self.flange_pose() @ self.camera.T_flange_cam

    def flange_pose_at(self, q: ArrayLike) -> SE3:
        """Flange pose at ``q`` without disturbing the simulation state."""
        scratch = mujoco.MjData(self.model)
        scratch.qpos[:] = np.asarray(q, dtype=np.float64)
        mujoco.mj_kinematics(self.model, scratch)
        m = np.eye(4)
        m[:3, :3] = scratch.xmat[self._flange_id].reshape(3, 3)
        m[:3, 3] = scratch.xpos[self._flange_id]
        return SE3(m)

    def mass_matrix(self) -> FloatArray:
        """MuJoCo's joint mass matrix (n, n) at the current state (with armature)."""
        mujoco.mj_fullM(self.model, self.data, self._M)
        return self._M.copy()

    def body_jacobian(self) -> FloatArray:
        """MuJoCo's flange body Jacobian (6, n) at the current state, rows (v, w)."""
        mujoco.mj_jacBody(self.model, self.data, self._jacp, self._jacr, self._flange_id)
        R = self.data.xmat[self._flange_id].reshape(3, 3)
        self._J[:3] = R.T @ self._jacp
        self._J[3:] = R.T @ self._jacr
        return self._J.copy()

    def mechanical_energy(self) -> tuple[float, float]:
        """MuJoCo's (potential, kinetic) energy at the current state (J)."""
        mujoco.mj_energyPos(self.model, self.data)
        mujoco.mj_energyVel(self.model, self.data)
        return float(self.data.energy[0]), float(self.data.energy[1])

    # ----- scene ----------------------------------------------------------
    def set_feature_pose(self, T_base_feature: SE3) -> None:
        """Place the plate-and-wall feature."""
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, T_base_feature.rotation.reshape(-1))
        self.data.mocap_pos[self._mocap_id] = T_base_feature.translation
        self.data.mocap_quat[self._mocap_id] = quat
        mujoco.mj_kinematics(self.model, self.data)

    def feature_pose(self) -> SE3:
        m = np.eye(4)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, self.data.mocap_quat[self._mocap_id])
        m[:3, :3] = R.reshape(3, 3)
        m[:3, 3] = self.data.mocap_pos[self._mocap_id]
        return SE3(m)

    # ----- commands and time ---------------------------------------------
    def set_torque(self, tau: ArrayLike) -> None:
        self._velocity_cmd = None
        self.data.ctrl[:] = np.asarray(tau, dtype=np.float64)

    def set_body_velocity(self, xi: ArrayLike) -> None:
        self._velocity_cmd = np.asarray(xi, dtype=np.float64).reshape(6).copy()

    def _velocity_servo(self) -> None:
        assert self._velocity_cmd is not None
        J_inv, _ = damped_inverse(self.body_jacobian())
        qd_des = J_inv @ self._velocity_cmd
        M = self.mass_matrix()
        bias = self.data.qfrc_bias
        if self.plant.arm.gravity_by_arm:
            bias = bias - self.data.qfrc_gravcomp  # the plant compensates gravity already
        tau = bias + M @ (self.velocity_gain * (qd_des - self.data.qvel))
        lo, hi = self.model.actuator_ctrlrange[:, 0], self.model.actuator_ctrlrange[:, 1]
        self.data.ctrl[:] = np.clip(tau, lo, hi)

    def advance(self, duration: float) -> None:
        """Step the physics for ``duration`` seconds (rounded to whole steps, at least one)."""
        n = max(1, round(duration / self.model.opt.timestep))
        for _ in range(n):
            if self._velocity_cmd is not None:
                self._velocity_servo()
            mujoco.mj_step(self.model, self.data)
            if self.camera.latency_ms > 0:
                self._keep_history()

    def _keep_history(self) -> None:
        h = self._history
        h.append((float(self.data.time), self.data.qpos.copy()))
        horizon = 1e-3 * self.camera.latency_ms + 2 * self.model.opt.timestep
        while len(h) > 1 and h[1][0] <= self.data.time - horizon:
            h.popleft()

    # ----- camera ---------------------------------------------------------
    def render_depth(self) -> FloatArray:
        """Depth image (H, W) in metres along the optical axis; 0 outside the camera's range."""
        intr = self.camera.intrinsics
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, intr.height, intr.width)
            self._renderer.enable_depth_rendering()
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        self._renderer.update_scene(self.data, camera=CAMERA_NAME)
        depth = np.asarray(self._renderer.render(), dtype=np.float64)
        depth[(depth < intr.min_range) | (depth > intr.max_range)] = 0.0
        self._frame_index += 1
        return depth

    def close_renderer(self) -> None:
        """Close the depth renderer (from the thread that rendered); the next render makes a new one."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def render_depth_delayed(self) -> FloatArray:
        """The depth image of the arm's pose ``camera.latency_ms`` ago (the newest kept state
        at or before then; the current one when nothing older is kept): a camera that lags.

        The state is restored exactly afterwards, so the physics does not see the render.
        """
        t = self.data.time - 1e-3 * self.camera.latency_ms
        past = [qpos for (ts, qpos) in self._history if ts <= t + 1e-12]
        if self.camera.latency_ms <= 0 or not past:
            return self.render_depth()
        now = self.data.qpos.copy()
        self.data.qpos[:] = past[-1]
        try:
            return self.render_depth()
        finally:
            self.data.qpos[:] = now
            mujoco.mj_kinematics(self.model, self.data)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class SimArm(Device):
    """The simulated arm as an :class:`~geoservo.hardware.Arm` (torque and velocity drive)."""

    drives = frozenset({"torque", "velocity"})

    def __init__(self, sim: Simulator) -> None:
        self.sim = sim
        self.connected = False

    def connect(self) -> None:
        self.connected = True

    def disconnect(self) -> None:
        self.stop()
        self.connected = False

    def read_joint_state(self) -> JointState:
        return self.sim.joint_state()

    def send_joint_torque(self, tau: FloatArray) -> None:
        self.sim.set_torque(tau)

    def send_body_velocity(self, xi: FloatArray) -> None:
        self.sim.set_body_velocity(xi)

    def stop(self) -> None:
        self.sim.set_body_velocity(np.zeros(6))


class SimCamera(Device):
    """The simulated eye-in-hand depth camera as a :class:`~geoservo.hardware.DepthCamera`."""

    def __init__(self, sim: Simulator, noise: Callable[[FloatArray], FloatArray] | None = None) -> None:
        self.sim = sim
        self.noise = noise
        self._index = 0

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.sim.camera.intrinsics

    def connect(self) -> None:
        pass

    def disconnect(self) -> None:
        """Nothing to close: the simulator is closed by its owner."""

    def read_depth(self) -> DepthFrame:
        self._index += 1
        depth = self.sim.render_depth_delayed()
        if self.noise is not None:
            depth = self.noise(depth)
        return DepthFrame(self.sim.time, depth, self.intrinsics, self._index)


class SimPacer:
    """Advances simulated time; the real-time counterpart sleeps instead."""

    def __init__(self, sim: Simulator) -> None:
        self.sim = sim

    def now(self) -> float:
        return self.sim.time

    def wait(self, duration: float) -> None:
        self.sim.advance(duration)

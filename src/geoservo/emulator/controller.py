"""The emulated xArm6 controller: a state machine that answers the SDK's registers.

What it models (each from the SDK's source or UFACTORY's documentation of it, named beside):

- **mode, state, motion enable.** Modes 0 (position), 2 (manual / teach),
  4 (joint velocity), 5 (Cartesian velocity). A mode written with
  ``set_mode`` takes effect at the next ``set_state(0)`` (the SDK examples
  always pair them). Reported states: 1 moving, 2 ready (idle), 4 stopped.
  ``set_state(4)`` is the SDK's ``emergency_stop`` (``xarm/x3/xarm.py``).
- **Cartesian velocity (mode 5).** ``vc_set_cartv``: six fp32 speeds (mm/s,
  rad/s), a coordinate byte (1 tool, 0 base) and, from firmware 1.8.0, a
  ``duration`` fp32 after which the controller sets the speed to zero by itself
  (``> 0`` seconds, ``0`` or absent: no auto-stop; ``uxbus_cmd.py``
  ``vc_set_linev``, ``xarm_api.py`` ``vc_set_cartesian_velocity``). In another
  mode the command is answered 0 and does nothing (the SDK's mode check is
  commented out, ``xarm/x3/xarm.py``). The executed twist follows the command
  through the controller's own acceleration ramp.
- **Reduced mode and the fence, at the TCP.** The boundary ``[x_max, x_min,
  y_max, y_min, z_max, z_min]`` (mm, ``set_reduced_tcp_boundary``) is checked at
  the TCP (flange times the TCP offset); crossing it with the fence on raises
  C35. The reduced TCP speed caps the TCP's linear speed, the reduced joint
  speed each joint.
- **Joint limits.** A joint past its limit raises C23.
- **Errors.** C31 collision, C1 emergency stop (not clearable while pressed),
  C35 boundary, C23 joint limit, servo errors C10-C17 (``clean_error`` clears
  them only after ``motion_enable(True)``). Any error stops the arm (state 4).
  The reply's state byte carries the error / warning / not-ready bits.
- **Waits.** Each register has a reply delay (``motion_enable`` the longest).

The arm's kinematics are geoservo's model (:mod:`geoservo.robot.model`):
joint velocities from the flange body twist through the pseudo-inverse of the
body Jacobian. The controller is pure state plus :meth:`tick`; sockets and
threads live in :mod:`geoservo.emulator.server`.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from geoservo.emulator.protocol import (
    STATE_ERROR,
    STATE_NOT_READY,
    STATE_WARNING,
    Reg,
    ReportState,
    Request,
    f32,
    feedback_frame,
    read_f32,
    reply_frame,
    version_text,
)
from geoservo.emulator.settings import DEFAULT_WAIT_S, DEFAULT_WAITS, PAPER_POSE_1, ControllerSettings
from geoservo.emulator.writes import MOTION_REGISTERS, WRITE_REGISTERS, Write, decode_values, u8
from geoservo.lie import SE3
from geoservo.robot.model import ArmModel, body_jacobian, forward_kinematics

log = logging.getLogger(__name__)


#: Controller error codes the emulator raises (``xarm_api_code.md``, Controller Error Code).
ERROR_ESTOP = 1
ERROR_JOINT_LIMIT = 23
ERROR_COLLISION = 31
ERROR_BOUNDARY = 35
SERVO_ERRORS = range(10, 18)
#: A warning the emulator raises on ``warning`` (W11: the command buffer is full).
WARNING_DEFAULT = 11

@dataclass(frozen=True)
class Reply:
    """What a request produces: the reply after ``delay`` s, then any unasked frames."""

    frame: bytes
    delay: float
    extra: tuple[bytes, ...] = ()


class EmulatedController:
    """The controller's state and its answers (thread-safe; :meth:`tick` advances the motion).

    Args:
        settings: the start state.
        model: geoservo's arm model for the kinematics (default the xArm6).
        clock: the controller's clock, s.
    """

    def __init__(
        self,
        settings: ControllerSettings | None = None,
        model: ArmModel | None = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        import time

        self.settings = settings or ControllerSettings()
        self.model = model if model is not None else ArmModel.build()
        self._data = self.model.create_data()
        self.clock = clock or time.monotonic
        self.lock = threading.RLock()
        s = self.settings
        self.q = np.asarray(s.q, dtype=np.float64).copy()
        #: the joint limits the controller enforces (C23), rad: the model's.
        self.lower_limits = np.asarray(self.model.lower_limits, dtype=np.float64).copy()
        self.upper_limits = np.asarray(self.model.upper_limits, dtype=np.float64).copy()
        self.qd = np.zeros(6)
        self.mode = 0
        self.pending_mode = 0
        self.state = 4
        self.enabled = False
        self.enabled_since_error = False
        self.error_code = int(s.error_code)
        self.warn_code = int(s.warn_code)
        self.estop_pressed = s.error_code == ERROR_ESTOP
        self.tcp_offset = [float(v) for v in s.tcp_offset]
        self.tcp_load = [float(v) for v in s.tcp_load]
        self.collision_sensitivity = int(s.collision_sensitivity)
        self.teach_sensitivity = 3
        self.self_collision = 1
        self.reduced_on = 0
        self.reduced_boundary = [0] * 6
        self.reduced_tcp_speed = 250.0
        self.reduced_joint_speed = math.pi
        self.reduced_joint_ranges = [0.0] * 14
        self.fence_on = 0
        self.collision_rebound = 0
        self.cmd_num = 0
        self.counter = 0
        self.feedback_type = 0
        #: the commanded twist ``[mm/s x3, rad/s x3]``, its frame (1 tool, 0 base) and when it ends.
        self.command = np.zeros(6)
        self.command_tool = True
        self.command_until = math.inf
        #: the twist the controller executes, TCP frame, ``[mm/s x3, rad/s x3]``.
        self.twist = np.zeros(6)
        self.writes: list[Write] = []
        self.events: list[tuple[float, str]] = []
        self.first_motion_t: float | None = None
        #: when the first non-zero velocity command was accepted (scheduled faults count from it).
        self.first_command_t: float | None = None
        self.stopped_t: float | None = None
        self._last_tick = self.clock()

    # ------------------------------------------------------------------ kinematics

    def T_flange_tcp(self) -> np.ndarray:
        """The TCP offset as a transform (m)."""
        o = self.tcp_offset
        return SE3.from_xyz_rpy(np.asarray(o[:3]) / 1000.0, o[3:6]).matrix

    def T_base_tcp(self) -> np.ndarray:
        """The TCP pose in the base frame (m)."""
        return forward_kinematics(self.model, self._data, self.q).matrix @ self.T_flange_tcp()

    def tcp_pose_sdk(self) -> list[float]:
        """``[x, y, z mm, roll, pitch, yaw rad]`` of the TCP (the SDK's ``get_position``)."""
        T = self.T_base_tcp()
        R = T[:3, :3]
        pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
        off = self.settings.position_offset_mm
        return [*(float(c) * 1000.0 + float(o) for c, o in zip(T[:3, 3], off, strict=True)), roll, pitch, yaw]

    @property
    def moving(self) -> bool:
        """Whether the arm moves (any joint faster than 1e-6 rad/s)."""
        return bool(np.any(np.abs(self.qd) > 1e-6))

    # ------------------------------------------------------------------ faults

    def raise_error(self, code: int, why: str) -> None:
        """A controller error: the arm stops at once (state 4)."""
        with self.lock:
            if self.error_code == 0:
                self.error_code = int(code)
                self.enabled_since_error = False
                self.events.append((self.clock(), f"error C{code}: {why}"))
                log.warning("emulated xArm: error C%d (%s)", code, why)
            self.state = 4
            self._halt()

    def press_estop(self) -> None:
        """The emergency-stop button is pressed (C1, not clearable until :meth:`release_estop`)."""
        with self.lock:
            self.estop_pressed = True
            self.enabled = False
            self.raise_error(ERROR_ESTOP, "emergency stop pressed")

    def release_estop(self) -> None:
        with self.lock:
            self.estop_pressed = False

    def raise_warning(self, code: int = WARNING_DEFAULT) -> None:
        with self.lock:
            self.warn_code = int(code)
            self.events.append((self.clock(), f"warning W{code}"))

    def switch_mode(self, mode: int = 2) -> None:
        """Someone else changes the mode (e.g. manual mode in xArm Studio): the arm stops."""
        with self.lock:
            self.mode = self.pending_mode = int(mode)
            self._halt()
            self.events.append((self.clock(), f"mode switched to {mode}"))

    def _halt(self) -> None:
        if self.moving:
            self.stopped_t = self.clock()
        self.command = np.zeros(6)
        self.twist = np.zeros(6)
        self.qd = np.zeros(6)

    # ------------------------------------------------------------------ motion

    def tick(self, now: float | None = None) -> None:
        """Advance the motion to ``now``: the duration stop, the ramp, the limits, the fence."""
        with self.lock:
            t = self.clock() if now is None else now
            dt = max(0.0, t - self._last_tick)
            self._last_tick = t
            if dt <= 0.0:
                return
            self.counter += 1
            target = self.command if t < self.command_until else np.zeros(6)
            if t >= self.command_until and np.any(self.command):
                self.command = np.zeros(6)
                self.events.append((t, "duration expired: speed set to zero"))
            if self.state == 4 or self.mode != 5 or not self.enabled:
                target = np.zeros(6)
            step = self.twist.copy()
            lin = target[:3] - step[:3]
            ang = target[3:] - step[3:]
            nl, na = float(np.linalg.norm(lin)), float(np.linalg.norm(ang))
            max_l, max_a = self.settings.linear_accel * dt, self.settings.angular_accel * dt
            step[:3] += lin if nl <= max_l else lin * (max_l / nl)
            step[3:] += ang if na <= max_a else ang * (max_a / na)
            self.twist = step
            if not np.any(step):
                if self.moving:
                    self.stopped_t = t
                self.qd = np.zeros(6)
                if self.state == 1:
                    self.state = 2
                return
            xi_tcp = self._tool_twist(step)
            if self.reduced_on:
                v = float(np.linalg.norm(xi_tcp[:3])) * 1000.0
                if v > self.reduced_tcp_speed > 0:
                    xi_tcp = xi_tcp * (self.reduced_tcp_speed / v)
            T_ft = SE3.from_matrix(self.T_flange_tcp(), project=True)
            xi_flange = T_ft.adjoint() @ xi_tcp
            J = body_jacobian(self.model, self._data, self.q)
            qd = np.linalg.pinv(J) @ xi_flange
            if self.reduced_on:
                peak = float(np.max(np.abs(qd)))
                if peak > self.reduced_joint_speed > 0:
                    qd = qd * (self.reduced_joint_speed / peak)
            self.qd = qd
            self.q = self.q + qd * dt
            self.state = 1
            if self.first_motion_t is None:
                self.first_motion_t = t
            if np.any(self.q < self.lower_limits) or np.any(self.q > self.upper_limits):
                self.raise_error(ERROR_JOINT_LIMIT, "a joint passed its limit")
                return
            if self.reduced_on and self.fence_on and not self._inside_fence():
                self.raise_error(ERROR_BOUNDARY, "the TCP crossed the reduced-mode boundary")

    def _tool_twist(self, sdk_twist: np.ndarray) -> np.ndarray:
        """The executed command as the TCP body twist ``(v m/s, w rad/s)``."""
        xi = np.concatenate([sdk_twist[:3] / 1000.0, sdk_twist[3:]])
        if self.command_tool:
            return xi
        R = self.T_base_tcp()[:3, :3]  # base coordinates: rotate into the TCP frame
        return np.concatenate([R.T @ xi[:3], R.T @ xi[3:]])

    def _inside_fence(self) -> bool:
        p = self.T_base_tcp()[:3, 3] * 1000.0
        b = self.reduced_boundary
        return bool(b[1] <= p[0] <= b[0] and b[3] <= p[1] <= b[2] and b[5] <= p[2] <= b[4])

    # ------------------------------------------------------------------ the registers

    def state_byte(self) -> int:
        bits = 0
        if self.error_code:
            bits |= STATE_ERROR
        if self.warn_code:
            bits |= STATE_WARNING
        if self.state in (4, 5) or not self.enabled or self.error_code:
            bits |= STATE_NOT_READY
        return bits

    def handle(self, req: Request) -> Reply | None:
        """Answer one request (``None``: a register the emulator does not serve; no reply)."""
        with self.lock:
            self.tick()
            handler = _HANDLERS.get(req.register)
            if handler is None:
                log.warning("emulated xArm: register %d is not emulated (no reply)", req.register)
                self.events.append((self.clock(), f"unknown register {req.register}"))
                return None
            payload, extra = handler(self, req)
            if req.register in WRITE_REGISTERS:
                self.writes.append(Write(self.clock(), req.register, decode_values(req), self.error_code))
            wait = self.settings.waits.get(req.register, DEFAULT_WAIT_S)
            return Reply(reply_frame(req, self.state_byte(), payload), wait, extra)

    def report_state(self) -> ReportState:
        """What the report packets carry now."""
        with self.lock:
            self.tick()
            qd_max = float(np.linalg.norm(self.twist[:3]))
            return ReportState(
                state=self.state,
                mode=self.mode,
                cmd_num=self.cmd_num,
                joint_angles=[*(float(a) for a in self.q), 0.0],
                tcp_pose=self.tcp_pose_sdk(),
                motor_brake=0x7F if self.enabled else 0,
                motor_enable=0x7F if self.enabled else 0,
                error_code=self.error_code,
                warn_code=self.warn_code,
                tcp_offset=list(self.tcp_offset),
                tcp_load=list(self.tcp_load),
                collision_sensitivity=self.collision_sensitivity,
                teach_sensitivity=self.teach_sensitivity,
                tcp_speed=qd_max,
                joint_speeds=[*(float(v) for v in self.qd), 0.0],
                counter=self.counter,
                self_collision=self.self_collision,
                reduced_on=self.reduced_on,
                reduced_tcp_boundary=list(self.reduced_boundary),
                reduced_tcp_speed=self.reduced_tcp_speed,
                reduced_joint_speed=self.reduced_joint_speed,
                reduced_joint_ranges=list(self.reduced_joint_ranges),
                fence_on=self.fence_on,
                collision_rebound=self.collision_rebound,
            )

    # handlers: (controller, request) -> (payload, extra frames)

    def _get_version(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        return version_text(self.settings.firmware), ()

    def _get_sn(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        return b"XF1300000001".ljust(40, b"\0"), ()

    def _motion_enable(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        on = bool(u8(req.payload, 1, 1))
        if self.estop_pressed:
            return b"", ()
        self.enabled = on
        if on:
            self.enabled_since_error = True
        else:
            self.state = 4
            self._halt()
        return b"", ()

    def _set_state(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        value = u8(req.payload)
        if value == 4:
            self.state = 4
            self._halt()
        elif value == 3:
            self.state = 3
        elif value == 0 and self.enabled and not self.error_code:
            self.mode = self.pending_mode
            self.state = 2
        return b"", ()

    def _get_state(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        return bytes([self.state]), ()

    def _get_cmdnum(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        return struct.pack(">H", self.cmd_num), ()

    def _get_error(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        return bytes([self.error_code, self.warn_code]), ()

    def _clean_error(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        code = self.error_code
        if code == ERROR_ESTOP and self.estop_pressed:
            return b"", ()
        if code in SERVO_ERRORS and not self.enabled_since_error:
            return b"", ()  # servo errors need motion_enable first
        if code:
            self.events.append((self.clock(), f"error C{code} cleared"))
        self.error_code = 0
        return b"", ()

    def _clean_warn(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.warn_code = 0
        return b"", ()

    def _set_mode(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.pending_mode = u8(req.payload)
        return b"", ()

    def _set_tcp_offset(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.tcp_offset = read_f32(req.payload, 6)
        return b"", ()

    def _set_load(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.tcp_load = read_f32(req.payload, 4)
        return b"", ()

    def _set_collision(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.collision_sensitivity = u8(req.payload)
        return b"", ()

    def _set_teach(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.teach_sensitivity = u8(req.payload)
        return b"", ()

    def _set_self_collision(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.self_collision = u8(req.payload)
        return b"", ()

    def _get_tcp_pose(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        return f32(self.tcp_pose_sdk()), ()

    def _get_joint_pos(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        angles = [*(float(a) for a in self.q), 0.0]
        if not req.payload:  # get_joint_pos: 7 angles
            return f32(angles), ()
        num = req.payload[0] & 0x0F  # get_joint_states(num): positions, velocities, efforts
        parts = [angles, [*(float(v) for v in self.qd), 0.0], [0.0] * 7][: max(1, num)]
        return b"".join(f32(p) for p in parts), ()

    def _set_reduced_trsv(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.reduced_tcp_speed = read_f32(req.payload, 1)[0]
        return b"", ()

    def _set_reduced_p2pv(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.reduced_joint_speed = read_f32(req.payload, 1)[0]
        return b"", ()

    def _get_reduced_mode(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        return bytes([self.reduced_on]), ()

    def _set_reduced_mode(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.reduced_on = u8(req.payload) & 1
        return b"", ()

    def _set_limit_xyz(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.reduced_boundary = list(struct.unpack_from("<6i", req.payload, 0))
        return b"", ()

    def _get_reduced_state(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        payload = bytes([self.reduced_on])
        payload += struct.pack(">6h", *(max(-32768, min(32767, int(v))) for v in self.reduced_boundary))
        payload += f32([self.reduced_tcp_speed, self.reduced_joint_speed])
        payload += f32(self.reduced_joint_ranges)
        payload += bytes([self.fence_on, self.collision_rebound])
        return payload, ()

    def _set_jrange(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.reduced_joint_ranges = read_f32(req.payload, 14)
        return b"", ()

    def _set_fence(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.fence_on = u8(req.payload) & 1
        return b"", ()

    def _set_rebound(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.collision_rebound = u8(req.payload) & 1
        return b"", ()

    def _vc_set_cartv(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        speeds = np.asarray(read_f32(req.payload, 6))
        tool = bool(u8(req.payload, 24, 0))
        duration = read_f32(req.payload, 1, 25)[0] if len(req.payload) >= 29 else 0.0
        ready = self.enabled and not self.error_code and self.state not in (4, 5)
        if not ready or self.mode != 5:
            return b"", ()  # not ready: the SDK sees the state bit; wrong mode: answered 0, ignored
        if not np.all(np.isfinite(speeds)):
            return b"", ()
        self.command = speeds
        self.command_tool = tool
        now = self.clock()
        self.command_until = now + duration if duration > 0 else math.inf
        if self.first_command_t is None and np.any(speeds):
            self.first_command_t = now
        return b"", ()

    def _vc_set_jointv(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        return b"", ()  # joint velocity is not emulated: answered, ignored

    def _feedback_check(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        # nothing is queued in velocity mode: every task is finished at once
        return b"", (feedback_frame(req.transaction, req.protocol, 2, 0),)

    def _set_feedback_type(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        self.feedback_type = u8(req.payload)
        return b"", ()

    def _empty(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        return b"", ()

    def _zero_byte(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        return b"\0", ()

    def _get_joint_tau(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        return f32([0.0] * 7), ()

    def _get_hd_types(self, req: Request) -> tuple[bytes, tuple[bytes, ...]]:
        return bytes([0, 0]), ()


_Handler = Callable[[EmulatedController, Request], tuple[bytes, tuple[bytes, ...]]]
_HANDLERS: dict[int, _Handler] = {
    Reg.GET_VERSION: EmulatedController._get_version,
    Reg.GET_ROBOT_SN: EmulatedController._get_sn,
    Reg.CHECK_VERIFY: EmulatedController._zero_byte,
    Reg.GET_REPORT_TAU_OR_I: EmulatedController._zero_byte,
    Reg.SYSTEM_CONTROL: EmulatedController._empty,
    Reg.MOTION_EN: EmulatedController._motion_enable,
    Reg.SET_STATE: EmulatedController._set_state,
    Reg.GET_STATE: EmulatedController._get_state,
    Reg.GET_CMDNUM: EmulatedController._get_cmdnum,
    Reg.GET_ERROR: EmulatedController._get_error,
    Reg.CLEAN_ERR: EmulatedController._clean_error,
    Reg.CLEAN_WAR: EmulatedController._clean_warn,
    Reg.SET_BRAKE: EmulatedController._empty,
    Reg.SET_MODE: EmulatedController._set_mode,
    Reg.SET_TCP_OFFSET: EmulatedController._set_tcp_offset,
    Reg.SET_LOAD_PARAM: EmulatedController._set_load,
    Reg.SET_COLLIS_SENS: EmulatedController._set_collision,
    Reg.SET_TEACH_SENS: EmulatedController._set_teach,
    Reg.GET_TCP_POSE: EmulatedController._get_tcp_pose,
    Reg.GET_JOINT_POS: EmulatedController._get_joint_pos,
    Reg.SET_REDUCED_TRSV: EmulatedController._set_reduced_trsv,
    Reg.SET_REDUCED_P2PV: EmulatedController._set_reduced_p2pv,
    Reg.GET_REDUCED_MODE: EmulatedController._get_reduced_mode,
    Reg.SET_REDUCED_MODE: EmulatedController._set_reduced_mode,
    Reg.SET_LIMIT_XYZ: EmulatedController._set_limit_xyz,
    Reg.GET_REDUCED_STATE: EmulatedController._get_reduced_state,
    Reg.GET_JOINT_TAU: EmulatedController._get_joint_tau,
    Reg.SET_REDUCED_JRANGE: EmulatedController._set_jrange,
    Reg.SET_FENSE_ON: EmulatedController._set_fence,
    Reg.SET_COLLIS_REB: EmulatedController._set_rebound,
    Reg.SET_SELF_COLLIS_CHECK: EmulatedController._set_self_collision,
    Reg.VC_SET_JOINTV: EmulatedController._vc_set_jointv,
    Reg.VC_SET_CARTV: EmulatedController._vc_set_cartv,
    Reg.GET_HD_TYPES: EmulatedController._get_hd_types,
    Reg.FEEDBACK_CHECK: EmulatedController._feedback_check,
    Reg.SET_FEEDBACK_TYPE: EmulatedController._set_feedback_type,
}

__all__ = [
    "DEFAULT_WAITS",
    "ERROR_BOUNDARY",
    "ERROR_COLLISION",
    "ERROR_ESTOP",
    "ERROR_JOINT_LIMIT",
    "MOTION_REGISTERS",
    "PAPER_POSE_1",
    "WRITE_REGISTERS",
    "ControllerSettings",
    "EmulatedController",
    "Reply",
    "Write",
]

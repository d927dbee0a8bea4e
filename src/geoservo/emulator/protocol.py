"""The xArm controller's wire protocol, as the SDK speaks it (framing, registers, reports).

Every fact here was read from xarm-python-sdk 1.18.4 / 1.18.5 (UFACTORY, BSD/MIT
licensed); the file each comes from is named beside it. Nothing is imported
from the SDK: the emulator is an independent implementation that the SDK's
own client code is then tested against.

**Commands (control port 502)** — the "private Modbus-TCP" framing
(``xarm/core/wrapper/uxbus_cmd_tcp.py``: ``send_modbus_request``,
``recv_modbus_response``, ``check_private_protocol``):

- request: ``transaction id`` (u16 BE), ``protocol`` (u16 BE: 2, or 3 once the
  SDK's report thread switches to heart-beat mode, ``xarm/x3/base.py``
  ``_report_thread_handle``), ``length`` (u16 BE, = 1 + payload), ``register``
  (u8), payload;
- reply: the same id and protocol, ``length`` = 2 + payload, the register,
  one **state byte**, payload. State bits: ``0x40`` controller error (the SDK
  returns code 1), ``0x20`` warning (code 2), ``0x10`` not ready to move (the
  SDK's ``state_is_ready``; move commands then return 9), ``0x08`` invalid;
- an SDK heart-beat is the 8-byte frame ``00 00 00 01 00 02 00 00``
  (``xarm/core/comm/socket_port.py``, ``HeartBeatThread``): no reply;
- a *feedback* frame is sent unasked with register ``0xFF``: byte 8 the
  feedback type, byte 12 the feedback code (``xarm/x3/base.py``,
  ``_feedback_callback``; ``xarm/core/comm/base.py``, ``RxParse.put``).

Numbers: u16/s16/u32/s32 big-endian except the ``s32`` list of
``set_xyz_limits`` (little-endian), fp32 little-endian
(``xarm/core/utils/bytes_data.py``; ``uxbus_cmd.py`` ``set_xyz_limits``).

**Reports (ports 30001 normal, 30002 rich, 30003 real)** — each packet starts
with its total length (u32 BE); the layout of the rich report is
``_Report30002DataStructure`` in ``xarm/x3/report.py`` and the parser
``__handle_report_rich`` in ``xarm/x3/base.py`` (which also reads bytes 572,
573 and 574-587 directly); the normal report is its first 133 bytes
(``TCP_REPORT_NORMAL_BUF_SIZE``, ``xarm/core/config/x_config.py``); the real
report its first 87 (``__handle_report_real``).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field

#: The SDK's ports (``XCONF.SocketConf``, ``xarm/core/config/x_config.py``).
CONTROL_PORT = 502
REPORT_PORTS = {"realtime": 30000, "normal": 30001, "rich": 30002, "real": 30003}

#: Protocol identifiers (``uxbus_cmd_tcp.py``): 0 standard Modbus-TCP, 2 private, 3 private with heart-beat.
PRIVATE_PROTOCOLS = (2, 3)
HEARTBEAT_PROTOCOL = 1
FEEDBACK_REGISTER = 0xFF

#: State-byte bits of a reply (``uxbus_cmd_tcp.py``, ``check_private_protocol``).
STATE_ERROR = 0x40
STATE_WARNING = 0x20
STATE_NOT_READY = 0x10
STATE_INVALID = 0x08


class Reg:
    """Register numbers (``XCONF.UxbusReg``, ``xarm/core/config/x_config.py``)."""

    GET_VERSION = 1
    GET_ROBOT_SN = 2
    CHECK_VERIFY = 3
    GET_REPORT_TAU_OR_I = 5
    SYSTEM_CONTROL = 10
    MOTION_EN = 11
    SET_STATE = 12
    GET_STATE = 13
    GET_CMDNUM = 14
    GET_ERROR = 15
    CLEAN_ERR = 16
    CLEAN_WAR = 17
    SET_BRAKE = 18
    SET_MODE = 19
    SET_TCP_OFFSET = 35
    SET_LOAD_PARAM = 36
    SET_COLLIS_SENS = 37
    SET_TEACH_SENS = 38
    GET_TCP_POSE = 41
    GET_JOINT_POS = 42
    SET_REDUCED_TRSV = 47
    SET_REDUCED_P2PV = 48
    GET_REDUCED_MODE = 49
    SET_REDUCED_MODE = 50
    SET_LIMIT_XYZ = 52
    GET_REDUCED_STATE = 53
    GET_JOINT_TAU = 55
    SET_REDUCED_JRANGE = 58
    SET_FENSE_ON = 59
    SET_COLLIS_REB = 60
    SET_SELF_COLLIS_CHECK = 77
    VC_SET_JOINTV = 81
    VC_SET_CARTV = 82
    GET_HD_TYPES = 141
    GET_COMMON_INFO = 234
    FEEDBACK_CHECK = 253
    SET_FEEDBACK_TYPE = 254


def f32(values: Sequence[float]) -> bytes:
    """fp32 little-endian, as ``BytesData.from_fp32_list``."""
    return struct.pack(f"<{len(values)}f", *(float(v) for v in values))


def read_f32(data: bytes, n: int, offset: int = 0) -> list[float]:
    """``n`` fp32 little-endian from ``data[offset:]``."""
    return list(struct.unpack_from(f"<{n}f", data, offset))


@dataclass(frozen=True)
class Request:
    """One command frame from the SDK."""

    transaction: int
    protocol: int
    register: int
    payload: bytes


def split_frames(buffer: bytes) -> tuple[list[bytes], bytes]:
    """Cut whole frames off a byte stream (``length`` at bytes 4-5 counts what follows)."""
    frames: list[bytes] = []
    while len(buffer) >= 6:
        n = 6 + struct.unpack_from(">H", buffer, 4)[0]
        if len(buffer) < n:
            break
        frames.append(buffer[:n])
        buffer = buffer[n:]
    return frames, buffer


def parse_request(frame: bytes) -> Request | None:
    """A command frame, or ``None`` for a heart-beat / a frame too short to hold a register."""
    if len(frame) < 7:
        return None
    tid, prot, _length = struct.unpack_from(">HHH", frame, 0)
    if prot == HEARTBEAT_PROTOCOL:
        return None
    return Request(tid, prot, frame[6], bytes(frame[7:]))


def reply_frame(req: Request, state: int, payload: bytes = b"") -> bytes:
    """The reply to ``req``: same id, protocol and register, the state byte, the payload."""
    head = struct.pack(">HHHBB", req.transaction, req.protocol, len(payload) + 2, req.register, state)
    return head + payload


def feedback_frame(transaction: int, protocol: int, feedback_type: int, code: int = 0) -> bytes:
    """An unasked feedback frame for ``transaction`` (register 0xFF; type at byte 8, code at 12)."""
    body = bytes([FEEDBACK_REGISTER, 0, feedback_type & 0xFF, 0, 0, 0, code & 0xFF, 0])
    return struct.pack(">HHH", transaction, protocol, len(body)) + body


# ----------------------------------------------------------------------------- reports


@dataclass
class ReportState:
    """What the report packets carry (SDK units: mm, rad, kg).

    Attributes:
        state: controller state (1 moving, 2 idle / sleeping, 3 paused, 4 stopped, 5 ...).
        mode: controller mode (0 position, 1 servo, 2 manual/teach, 4 joint velocity, 5 Cartesian velocity).
        joint_angles: (7,) rad (unused joints 0).
        tcp_pose: ``[x, y, z mm, roll, pitch, yaw rad]`` of the TCP.
        tcp_offset: ``[x, y, z mm, roll, pitch, yaw rad]``.
        tcp_load: ``[mass kg, cx, cy, cz mm]``.
        joint_speeds: (7,) rad/s; tcp_speed: mm/s.
        reduced_*: the reduced-mode settings (boundary mm as s16; speeds mm/s, rad/s; 14 joint limits rad).
    """

    state: int = 4
    mode: int = 0
    cmd_num: int = 0
    joint_angles: list[float] = field(default_factory=lambda: [0.0] * 7)
    tcp_pose: list[float] = field(default_factory=lambda: [0.0] * 6)
    joint_torques: list[float] = field(default_factory=lambda: [0.0] * 7)
    motor_brake: int = 0
    motor_enable: int = 0
    error_code: int = 0
    warn_code: int = 0
    tcp_offset: list[float] = field(default_factory=lambda: [0.0] * 6)
    tcp_load: list[float] = field(default_factory=lambda: [0.0] * 4)
    collision_sensitivity: int = 3
    teach_sensitivity: int = 3
    robot_type: int = 6
    axis: int = 6
    tcp_speed: float = 0.0
    joint_speeds: list[float] = field(default_factory=lambda: [0.0] * 7)
    counter: int = 0
    self_collision: int = 1
    reduced_on: int = 0
    reduced_tcp_boundary: list[int] = field(default_factory=lambda: [0] * 6)
    reduced_tcp_speed: float = 250.0
    reduced_joint_speed: float = 1.0
    reduced_joint_ranges: list[float] = field(default_factory=lambda: [0.0] * 14)
    fence_on: int = 0
    collision_rebound: int = 0


#: The rich report's total length in bytes (up to the monitor-device fields the SDK parses).
RICH_REPORT_SIZE = 587
NORMAL_REPORT_SIZE = 133
REAL_REPORT_SIZE = 87


def _mask(count: int) -> int:
    return (1 << count) - 1


def rich_report(s: ReportState) -> bytes:
    """The 30002 report packet (``_Report30002DataStructure``, ``xarm/x3/report.py``)."""
    axis_bits = _mask(s.axis)
    head = struct.pack(">BH", (s.mode << 4) | (s.state & 0x0F), s.cmd_num & 0xFFFF)
    body = bytearray()
    body += head  # 4: state|mode<<4, 5-6: cmdnum
    body += f32(s.joint_angles[:7])  # 7
    body += f32(s.tcp_pose[:6])  # 35
    body += f32(s.joint_torques[:7])  # 59
    body += bytes([s.motor_brake & axis_bits, s.motor_enable & axis_bits, s.error_code, s.warn_code])  # 87
    body += f32(s.tcp_offset[:6])  # 91
    body += f32(s.tcp_load[:4])  # 115
    body += bytes([s.collision_sensitivity, s.teach_sensitivity])  # 131
    body += f32([0.0, 0.0, -1.0])  # 133: gravity direction
    body += bytes([s.robot_type, s.axis, 0, 0, 0, 0])  # 145: type, axis, master, slave, motor tid, fid
    body += b"geoservo-emulator".ljust(30, b"\0")  # 151: version text (the SDK does not parse it)
    body += f32([0.0, 0.0, 50000.0, 0.1, 1000.0])  # 181: tcp jerk, min/max acc, min/max speed
    body += f32([0.0, 0.0, 20.0, 0.01, 3.14])  # 201: joint jerk, min/max acc, min/max speed
    body += f32([0.0, 0.0])  # 221: rot jerk, max acc
    body += bytes(14) + bytes(2)  # 229: servo codes, tgpio codes
    body += struct.pack(">7b", *([30] * 7))  # 245: temperatures
    body += f32([s.tcp_speed, *s.joint_speeds[:7]])  # 252
    body += struct.pack(">I", s.counter & 0xFFFFFFFF)  # 284
    body += f32([0.0] * 6)  # 288: world offset
    body += bytes([0, 0, 0, s.self_collision & 1, 0])  # 312: cgpio/tgpio reset, sim, collision det., tool
    body += f32([0.0] * 6)  # 317: collision tool params
    body += struct.pack(">7H", *([4800] * 7))  # 341: joint voltages
    body += f32([0.0] * 7)  # 355: joint currents
    body += bytes(2) + bytes(8) + bytes(8) + bytes(32)  # 383: cgpio status, io words, analog, io configs
    body += f32([0.0] * 12)  # 433: ft ext / raw force
    body += bytes([0])  # 481: identification progress
    body += f32([0.0] * 3)  # 482: axis angle
    body += bytes([0, s.reduced_on & 1])  # 494: config status, reduced mode
    body += struct.pack(">6h", *(int(v) for v in s.reduced_tcp_boundary[:6]))  # 496
    body += f32([s.reduced_tcp_speed, s.reduced_joint_speed])  # 508
    body += f32(s.reduced_joint_ranges[:14])  # 516
    body += bytes([s.fence_on & 1, s.collision_rebound & 1])  # 572
    body += struct.pack(">I", 0)  # 574: cgpio alarm code
    body += bytes([0, 0, 0]) + struct.pack(">3h", 0, 0, 0)  # 578: switch, monitor device
    packet = struct.pack(">I", 4 + len(body)) + bytes(body)
    assert len(packet) == RICH_REPORT_SIZE, len(packet)
    return packet


def _resized(packet: bytes, size: int) -> bytes:
    return struct.pack(">I", size) + packet[4:size]


def normal_report(s: ReportState) -> bytes:
    """The 30001 report: the first 133 bytes of the rich layout, its own length."""
    return _resized(rich_report(s), NORMAL_REPORT_SIZE)


def real_report(s: ReportState) -> bytes:
    """The 30003 report: state, mode, cmdnum, joint angles, TCP pose and torques (87 bytes)."""
    return _resized(rich_report(s), REAL_REPORT_SIZE)


def version_text(firmware: tuple[int, int, int], axis: int = 6, robot_type: int = 6) -> bytes:
    """The 40-byte ``get_version`` answer, in the form the SDK's ``_check_version`` parses.

    ``"<axis>,<type>,<arm sn>,<box sn>,v<major>.<minor>.<revision>"`` (``xarm/x3/base.py``).
    """
    text = f"{axis},{robot_type},XF1300000001,AC1300000001,v{firmware[0]}.{firmware[1]}.{firmware[2]}"
    return text.encode("ascii")[:40].ljust(40, b"\0")


__all__ = [
    "CONTROL_PORT",
    "REPORT_PORTS",
    "Reg",
    "ReportState",
    "Request",
    "feedback_frame",
    "normal_report",
    "parse_request",
    "read_f32",
    "real_report",
    "reply_frame",
    "rich_report",
    "split_frames",
    "version_text",
]

"""What the emulated controller logs of each command: which registers write, and their values.

:class:`Write` is one logged write (the register, its decoded values, the error present);
tests and ``geoservo xarm-emulator --log`` read these to check what reached the controller
(nothing in a dry run, no settings write after a fault, the restore).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

from geoservo.emulator.protocol import Reg, Request, read_f32

#: Registers that change the controller (the others only read it).
WRITE_REGISTERS = frozenset(
    {
        Reg.SYSTEM_CONTROL,
        Reg.MOTION_EN,
        Reg.SET_STATE,
        Reg.CLEAN_ERR,
        Reg.CLEAN_WAR,
        Reg.SET_BRAKE,
        Reg.SET_MODE,
        Reg.SET_TCP_OFFSET,
        Reg.SET_LOAD_PARAM,
        Reg.SET_COLLIS_SENS,
        Reg.SET_TEACH_SENS,
        Reg.SET_REDUCED_TRSV,
        Reg.SET_REDUCED_P2PV,
        Reg.SET_REDUCED_MODE,
        Reg.SET_LIMIT_XYZ,
        Reg.SET_REDUCED_JRANGE,
        Reg.SET_FENSE_ON,
        Reg.SET_COLLIS_REB,
        Reg.SET_SELF_COLLIS_CHECK,
        Reg.VC_SET_JOINTV,
        Reg.VC_SET_CARTV,
    }
)
#: Writes that move or stop the arm (the rest are settings).
MOTION_REGISTERS = frozenset({Reg.VC_SET_CARTV, Reg.VC_SET_JOINTV, Reg.SET_STATE})


@dataclass
class Write:
    """One state-changing command the controller received (``t`` on the controller's clock)."""

    t: float
    register: int
    values: tuple[Any, ...]
    error_code: int  # the controller's error when it arrived

    @property
    def speeds(self) -> tuple[float, ...]:
        """A velocity command's six speeds (mm/s, rad/s)."""
        return tuple(self.values[:6])

    @property
    def duration(self) -> float:
        """A velocity command's ``duration``, s (-1: none sent)."""
        return float(self.values[7]) if len(self.values) > 7 else -1.0

    @property
    def is_setting(self) -> bool:
        """A settings write (not a motion or stop command)."""
        return self.register not in MOTION_REGISTERS


def u8(payload: bytes, i: int = 0, default: int = 0) -> int:
    return payload[i] if len(payload) > i else default


def decode_values(req: Request) -> tuple[Any, ...]:
    """The written values, decoded for the write log (registers of :data:`WRITE_REGISTERS`)."""
    p = req.payload
    if req.register == Reg.VC_SET_CARTV:  # six speeds, the frame (1 tool), the duration (-1: none)
        speeds = tuple(round(v, 6) for v in read_f32(p, 6)) if len(p) >= 24 else ()
        duration = round(read_f32(p, 1, 25)[0], 6) if len(p) >= 29 else -1.0
        return (*speeds, u8(p, 24), duration)
    if req.register == Reg.SET_TCP_OFFSET:
        return tuple(round(v, 6) for v in read_f32(p, 6)) if len(p) >= 24 else ()
    if req.register == Reg.SET_LOAD_PARAM:
        return tuple(round(v, 6) for v in read_f32(p, 4)) if len(p) >= 16 else ()
    if req.register in (Reg.SET_REDUCED_TRSV, Reg.SET_REDUCED_P2PV):
        return tuple(read_f32(p, 1)) if len(p) >= 4 else ()
    if req.register == Reg.SET_LIMIT_XYZ:
        return tuple(struct.unpack_from("<6i", p, 0)) if len(p) >= 24 else ()
    if req.register == Reg.SET_REDUCED_JRANGE:
        return tuple(read_f32(p, 14)) if len(p) >= 56 else ()
    return tuple(p)


__all__ = ["MOTION_REGISTERS", "WRITE_REGISTERS", "Write", "decode_values", "u8"]

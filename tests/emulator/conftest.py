"""Emulated xArm controllers on free ports, for tests that run the real xArm SDK."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import pytest

from geoservo.emulator import ControllerSettings, XArmEmulator
from geoservo.emulator.protocol import CONTROL_PORT, REPORT_PORTS

_next = [11000]


def free_port_offset() -> int:
    """A port offset whose control and report ports are all free on 127.0.0.1."""
    for _ in range(200):
        k = _next[0]
        _next[0] += 7
        ports = [CONTROL_PORT + k, *(p + k for p in REPORT_PORTS.values())]
        socks = []
        try:
            for port in ports:
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                socks.append(s)
                s.bind(("127.0.0.1", port))
            return k
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port offset found")


@pytest.fixture
def emulator() -> Iterator[XArmEmulator]:
    """A started emulator with the default settings (the paper's pose 1, firmware 2.3.0)."""
    with XArmEmulator(port_offset=free_port_offset(), settings=ControllerSettings()) as emu:
        yield emu

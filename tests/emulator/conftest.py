"""Emulated xArm controllers on free ports, for tests that run the real xArm SDK."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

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


@contextmanager
def emulator_process(log: Path, *args: str) -> Iterator[tuple[int, dict[str, Any]]]:
    """``geoservo xarm-emulator`` in its own process (as a control box is its own machine).

    Yields ``(port_offset, record)``; ``record`` is filled, on exit, with the
    controller's log (``--log``: writes, events, final state).
    """
    k = free_port_offset()
    proc = subprocess.Popen(
        [sys.executable, "-m", "geoservo.cli", "xarm-emulator", "--port-offset", str(k),
         "--log", str(log), *args],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    record: dict[str, Any] = {}
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "listening" in line, line
        yield k, record
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    record.update(json.loads(log.read_text()))

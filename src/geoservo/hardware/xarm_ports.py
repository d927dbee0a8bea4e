"""The xArm SDK's connection, optionally on shifted ports (for ``geoservo xarm-emulator``).

A real control box serves the SDK on fixed ports: commands on 502 and the
report streams on 30000-30003 (``XCONF.SocketConf``, xarm-python-sdk
``xarm/core/config/x_config.py``). ``XArmAPI`` takes no port argument, so to
reach an emulator that listens on ``502 + K`` and ``30000 + K`` ... ``30003 + K``
(unprivileged ports, several emulators side by side) geoservo shifts the port
where the SDK opens its sockets and nowhere else:

- the SDK builds each socket as ``SocketPort(ip, port, ...)``, looked up in
  ``xarm.x3.base`` (``xarm/x3/base.py``: ``connect``, ``connect_503`` and
  ``_connect_report``), and decides how to read it from the *unshifted* port
  (``port_type``: ``main-socket`` for 502/503, ``report-socket`` otherwise,
  ``xarm/core/comm/socket_port.py``); the report layout is chosen from the
  unshifted port too (``ReportDataStructure.create``, ``xarm/x3/report.py``);
- so :class:`_ShiftedSocketPort` connects to ``port + K`` for the IP addresses
  registered here and keeps the SDK's own ``port_type`` for the unshifted
  port. Everything else (threads, the command lock, timeouts, report parsing)
  is the SDK's own code.

With offset 0 (a real arm) the SDK is used untouched.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from geoservo.hardware.errors import require_extra

#: The SDK's fixed ports (``XCONF.SocketConf``): control, its second channel, and the reports.
CONTROL_PORT = 502
REPORT_PORTS = (30000, 30001, 30002, 30003)

_lock = threading.Lock()
_offsets: dict[str, int] = {}
_installed = False


def _install_shim() -> None:
    """Put :class:`_ShiftedSocketPort` where the SDK looks ``SocketPort`` up (once)."""
    global _installed
    with _lock:
        if _installed:
            return
        base = require_extra("xarm.x3.base", "the xArm backend", "xarm")
        original = base.SocketPort

        class _ShiftedSocketPort(original):  # type: ignore[misc, valid-type]
            """``SocketPort`` on ``port + K`` for registered IPs; ``port_type`` of the real port."""

            def __init__(self, server_ip: Any, server_port: int, *args: Any, **kwargs: Any) -> None:
                offset = _offsets.get(str(server_ip), 0)
                is_main = server_port in (CONTROL_PORT, CONTROL_PORT + 1)
                self._geoservo_port_type = "main-socket" if is_main else "report-socket"
                super().__init__(server_ip, server_port + offset, *args, **kwargs)

            def start(self) -> None:  # the SDK starts the reader thread inside __init__
                self.port_type = self._geoservo_port_type
                super().start()

        base.SocketPort = _ShiftedSocketPort  # type: ignore[attr-defined]
        _installed = True


def register_offset(ip: str, offset: int) -> None:
    """Connect to ``ip`` on the ports shifted by ``offset`` (0: the real ports)."""
    if offset:
        _install_shim()
    with _lock:
        if offset:
            _offsets[ip] = int(offset)
        else:
            _offsets.pop(ip, None)


def sdk_api_factory(port_offset: int = 0) -> Callable[..., Any]:
    """``(ip, **kwargs) -> XArmAPI``: the SDK's constructor, on ports shifted by ``port_offset``.

    Raises:
        MissingExtraError: without the ``xarm`` extra.
    """
    module = require_extra("xarm.wrapper", "the xArm backend", "xarm")
    api_class: Callable[..., Any] = module.XArmAPI

    def factory(ip: str, *args: Any, **kwargs: Any) -> Any:
        register_offset(str(ip), port_offset)
        return api_class(ip, *args, **kwargs)

    return factory


__all__ = ["CONTROL_PORT", "REPORT_PORTS", "register_offset", "sdk_api_factory"]

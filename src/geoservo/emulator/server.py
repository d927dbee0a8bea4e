"""The emulated xArm on the network: the SDK's ports, its report rates, and its faults.

:class:`XArmEmulator` serves :class:`~geoservo.emulator.controller.EmulatedController`
on the SDK's ports shifted by ``port_offset`` (control ``502 + K``, reports
``30000 + K`` ... ``30003 + K``), so that ``xarm.wrapper.XArmAPI`` (through
:func:`geoservo.hardware.xarm_ports.sdk_api_factory`) talks to it as to a
control box:

- the control port answers each request after the register's wait, one request
  at a time per connection (the controller's command channel is serial);
- the normal (30001) and rich (30002) reports go out at 5 Hz, the real report
  (30003) at 100 Hz; the realtime port (30000) is accepted and silent;
- the motion is integrated at 250 Hz.

Faults (:data:`FAULTS`; ``--fault KIND@SECONDS`` counts from the first
velocity command, or :meth:`XArmEmulator.inject` at once):

- ``collision``: C31, state 4, the arm stops;
- ``estop``: the emergency stop pressed (C1, not clearable while pressed);
- ``cable``: a pulled cable: nothing is answered or reported any more, the
  open sockets stay open (the SDK's calls time out, its report socket times
  out after about 4 s), new connections are refused; no command reaches the
  controller, so only ``duration`` stops the arm;
- ``report-loss``: only the reports stop (sockets left open);
- ``hang``: the next command blocks the command channel for ``hang_s``;
- ``mode-switch``: someone switches to manual mode (2) mid-run;
- ``warning``: a controller warning (W11) appears;
- ``boundary``: C35, as when the TCP crosses the fence.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from geoservo.emulator.controller import (
    ERROR_BOUNDARY,
    ERROR_COLLISION,
    ControllerSettings,
    EmulatedController,
)
from geoservo.emulator.protocol import (
    CONTROL_PORT,
    REPORT_PORTS,
    ReportState,
    normal_report,
    parse_request,
    real_report,
    rich_report,
    split_frames,
)

log = logging.getLogger(__name__)

FAULTS = ("collision", "estop", "cable", "report-loss", "hang", "mode-switch", "warning", "boundary")
#: Report periods, s.
REPORT_PERIODS: dict[str, float] = {"normal": 0.2, "rich": 0.2, "real": 0.01}
TICK_S = 0.004


@dataclass(frozen=True)
class ScheduledFault:
    """A fault at ``seconds`` after the first velocity command (``KIND@SECONDS``)."""

    kind: str
    seconds: float

    @staticmethod
    def parse(text: str) -> ScheduledFault:
        kind, _, at = text.partition("@")
        kind = kind.strip()
        if kind not in FAULTS:
            raise ValueError(f"--fault {text!r}: unknown kind {kind!r}; use one of {', '.join(FAULTS)}")
        try:
            seconds = float(at) if at else 0.0
        except ValueError:
            raise ValueError(f"--fault {text!r}: SECONDS must be a number, e.g. collision@2.5") from None
        if not seconds >= 0:
            raise ValueError(f"--fault {text!r}: SECONDS must be >= 0")
        return ScheduledFault(kind, seconds)


class XArmEmulator:
    """An emulated xArm6 controller serving the SDK's protocol on ``host``.

    Args:
        host: address to listen on (loopback by default).
        port_offset: shift of the SDK's ports (0: the real 502 / 30000-30003, needs root).
        settings: the controller's start state.
        faults: faults to run (:class:`ScheduledFault`).
        hang_s: how long a ``hang`` blocks the command channel, s.

    Use as a context manager, or :meth:`start` / :meth:`stop`.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port_offset: int = 0,
        settings: ControllerSettings | None = None,
        faults: tuple[ScheduledFault, ...] = (),
        hang_s: float = 5.0,
        controller: EmulatedController | None = None,
    ) -> None:
        self.host = host
        self.port_offset = int(port_offset)
        self.controller = controller if controller is not None else EmulatedController(settings)
        self.faults = tuple(faults)
        self.hang_s = float(hang_s)
        self.cable_pulled = False
        self.reports_lost = False
        self._hang_next = False
        self._stop = threading.Event()
        self._listeners: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._fired: set[int] = set()
        #: requests answered, by register.
        self.requests: dict[int, int] = {}

    # ------------------------------------------------------------------ ports

    @property
    def control_port(self) -> int:
        return CONTROL_PORT + self.port_offset

    def report_port(self, kind: str) -> int:
        return REPORT_PORTS[kind] + self.port_offset

    def describe(self) -> str:
        """One line naming the ports."""
        reports = ", ".join(f"{k} {self.report_port(k)}" for k in ("realtime", "normal", "rich", "real"))
        return f"xarm-emulator listening on {self.host}: control {self.control_port}, reports {reports}"

    # ------------------------------------------------------------------ life cycle

    def start(self) -> XArmEmulator:
        """Bind every port, then start serving (raises ``OSError`` naming a port in use)."""
        specs: list[tuple[int, Callable[[socket.socket], None]]] = [(self.control_port, self._serve_control)]
        specs += [(self.report_port("realtime"), self._serve_silent)]
        for kind in ("normal", "rich", "real"):
            specs.append((self.report_port(kind), self._report_server(kind)))
        try:
            for port, handler in specs:
                srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    srv.bind((self.host, port))
                except OSError as exc:
                    srv.close()
                    raise OSError(
                        f"xarm-emulator: cannot listen on {self.host}:{port} ({exc.strerror}); "
                        "choose another --port-offset"
                    ) from exc
                srv.listen(8)
                srv.settimeout(0.2)
                self._listeners.append(srv)
                self._spawn(self._accept_loop, srv, handler)
        except BaseException:
            self.stop()
            raise
        self._spawn(self._tick_loop)
        log.info("%s", self.describe())
        return self

    def stop(self) -> None:
        """Close every socket and end the threads (idempotent)."""
        self._stop.set()
        with self._lock:
            socks = self._listeners + self._conns
            self._listeners, self._conns = [], []
        for s in socks:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []

    def __enter__(self) -> XArmEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _spawn(self, target: Callable[..., None], *args: object) -> None:
        t = threading.Thread(target=target, args=args, daemon=True, name=f"xarm-emulator-{target.__name__}")
        t.start()
        self._threads.append(t)

    # ------------------------------------------------------------------ faults

    def inject(self, kind: str) -> None:
        """Run a fault now (one of :data:`FAULTS`)."""
        c = self.controller
        log.warning("xarm-emulator: fault %s", kind)
        with c.lock:
            c.events.append((c.clock(), f"fault {kind}"))
        if kind == "collision":
            c.raise_error(ERROR_COLLISION, "collision (abnormal current)")
        elif kind == "estop":
            c.press_estop()
        elif kind == "cable":
            self.cable_pulled = True
            with self._lock:
                listeners, self._listeners = self._listeners, []
            for s in listeners:  # new connections are refused; open ones stay open, silent
                s.close()
        elif kind == "report-loss":
            self.reports_lost = True
        elif kind == "hang":
            self._hang_next = True
        elif kind == "mode-switch":
            c.switch_mode(2)
        elif kind == "warning":
            c.raise_warning()
        elif kind == "boundary":
            c.raise_error(ERROR_BOUNDARY, "safety boundary limit")
        else:
            raise ValueError(f"unknown fault {kind!r}; use one of {', '.join(FAULTS)}")

    def _run_scheduled(self) -> None:
        t0 = self.controller.first_command_t
        if t0 is None:
            return
        now = self.controller.clock()
        for i, f in enumerate(self.faults):
            if i not in self._fired and now - t0 >= f.seconds:
                self._fired.add(i)
                self.inject(f.kind)

    # ------------------------------------------------------------------ threads

    def _accept_loop(self, srv: socket.socket, handler: Callable[[socket.socket], None]) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return  # closed (stop, or a pulled cable)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._conns.append(conn)
            self._spawn(handler, conn)

    def _tick_loop(self) -> None:
        while not self._stop.wait(TICK_S):
            self.controller.tick()
            self._run_scheduled()

    def _serve_control(self, conn: socket.socket) -> None:
        buffer = b""
        conn.settimeout(0.2)
        while not self._stop.is_set():
            try:
                data = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            if self.cable_pulled:
                continue  # nothing reaches the controller, nothing comes back
            frames, buffer = split_frames(buffer + data)
            for frame in frames:
                req = parse_request(frame)
                if req is None:
                    continue
                reply = self.controller.handle(req)
                self.requests[req.register] = self.requests.get(req.register, 0) + 1
                if reply is None:
                    continue
                if self._hang_next:
                    self._hang_next = False
                    log.warning("xarm-emulator: command %d hangs for %.1f s", req.register, self.hang_s)
                    if self._stop.wait(self.hang_s):
                        return
                elif reply.delay > 0 and self._stop.wait(reply.delay):
                    return
                if self.cable_pulled:
                    continue
                try:
                    conn.sendall(reply.frame)
                    for extra in reply.extra:
                        conn.sendall(extra)
                except OSError:
                    return

    def _report_server(self, kind: str) -> Callable[[socket.socket], None]:
        build: Callable[[ReportState], bytes] = {
            "normal": normal_report,
            "rich": rich_report,
            "real": real_report,
        }[kind]
        period = REPORT_PERIODS[kind]

        def serve(conn: socket.socket) -> None:
            next_t = time.monotonic()
            while not self._stop.is_set():
                if not (self.cable_pulled or self.reports_lost):
                    try:
                        conn.sendall(build(self.controller.report_state()))
                    except OSError:
                        return
                next_t += period
                delay = next_t - time.monotonic()
                if delay < 0:
                    next_t = time.monotonic()
                    delay = 0.0
                if self._stop.wait(delay):
                    return

        serve.__name__ = f"serve_{kind}_report"
        return serve

    def _serve_silent(self, conn: socket.socket) -> None:
        self._stop.wait()


__all__ = ["FAULTS", "ScheduledFault", "XArmEmulator"]

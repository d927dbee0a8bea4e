"""Fakes of the vendor SDKs, mimicking their method names, arguments and returns.

- :class:`FakeXArmAPI` follows ``xarm.wrapper.XArmAPI`` (xarm-python-sdk 1.18):
  setters return an int code (0 = success), getters a ``(code, value)`` tuple;
  attributes ``connected``, ``error_code``, ``warn_code``, ``mode``, ``state``,
  ``realtime_joint_speeds``. Calls on a disconnected arm return -1 as the SDK's
  ``xarm_is_connected`` decorator does; a velocity command before
  ``motion_enable(True)`` + ``set_state(0)`` returns 9 (state not ready), as the
  SDK's move-command check does. Every call is recorded in ``calls``.
- :func:`make_fake_rs` builds a stand-in ``pyrealsense2`` module with
  ``pipeline``, ``config``, ``stream``, ``format``, ``option`` and the three
  post-processing filters, whose ``process`` records the order it ran in.
"""

from __future__ import annotations

import types
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# --------------------------------------------------------------------------- xArm


@dataclass
class Call:
    """One recorded SDK call."""

    name: str
    args: tuple[Any, ...] = ()
    kwargs: dict[str, Any] = field(default_factory=dict)


class FakeXArmAPI:
    """Stand-in for ``xarm.wrapper.XArmAPI`` (constructor connects, like the SDK)."""

    def __init__(
        self,
        port: str | None = None,
        is_radian: bool = False,
        do_not_open: bool = False,
        *,
        q: Sequence[float] = (0.1, 0.2, -0.3, 0.4, 0.5, -0.6),
        qd: Sequence[float] = (0.0,) * 6,
        fail: dict[str, int] | None = None,
        raise_on: dict[str, BaseException] | None = None,
        error_code: int = 0,
        warn_code: int = 0,
        reachable: bool = True,
    ) -> None:
        self.port = port
        self.is_radian = is_radian
        self.calls: list[Call] = []
        self.fail = dict(fail or {})
        self.raise_on = dict(raise_on or {})
        self.error_code = error_code
        self.warn_code = warn_code
        self.mode = 0
        self.state = 4  # stopped until set_state(0)
        self.motion_enabled = False
        self.tcp_load: list[Any] = [0.0, [0.0, 0.0, 0.0]]
        self.tcp_offset = [0.0] * 6
        self.q = [*q, 0.0]  # the SDK reports 7 joints
        self.qd = [*qd, 0.0]
        self.velocity = [0.0] * 6
        self._connected = False
        self.calls.append(Call("__init__", (port,), {"is_radian": is_radian}))
        if not do_not_open and reachable:
            self._connected = True

    # -- properties of the real SDK --
    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def realtime_joint_speeds(self) -> list[float]:
        return list(self.qd)

    # -- helpers --
    def _record(self, name: str, *args: Any, **kwargs: Any) -> int | None:
        self.calls.append(Call(name, args, kwargs))
        if name in self.raise_on:
            raise self.raise_on[name]
        if name in self.fail:
            return self.fail[name]
        if not self._connected:
            return -1
        return None

    def names(self) -> list[str]:
        """Names of the recorded calls, in order."""
        return [c.name for c in self.calls]

    def velocity_calls(self) -> list[Call]:
        """The recorded ``vc_set_cartesian_velocity`` calls."""
        return [c for c in self.calls if c.name == "vc_set_cartesian_velocity"]

    # -- SDK methods (names and arguments as in xarm/wrapper/xarm_api.py) --
    def connect(
        self,
        port: str | None = None,
        baudrate: int | None = None,
        timeout: float | None = None,
        axis: int | None = None,
        **kwargs: Any,
    ) -> None:
        self.calls.append(Call("connect", (), {"port": port}))
        self._connected = True

    def disconnect(self) -> None:
        self.calls.append(Call("disconnect"))
        self._connected = False

    def clean_error(self) -> int:
        code = self._record("clean_error")
        if code is not None:
            return code
        self.error_code = 0
        return 0

    def clean_warn(self) -> int:
        code = self._record("clean_warn")
        if code is not None:
            return code
        self.warn_code = 0
        return 0

    def motion_enable(self, enable: bool = True, servo_id: int | None = None) -> int:
        code = self._record("motion_enable", enable=enable, servo_id=servo_id)
        if code is not None:
            return code
        self.motion_enabled = bool(enable)
        return 0

    def set_mode(self, mode: int = 0, detection_param: int = 0) -> int:
        code = self._record("set_mode", mode, detection_param=detection_param)
        if code is not None:
            return code
        self.mode = mode
        return 0

    def set_state(self, state: int = 0) -> int:
        code = self._record("set_state", state=state)
        if code is not None:
            return code
        self.state = state
        if state == 4:
            self.velocity = [0.0] * 6
        return 0

    def set_tcp_load(
        self, weight: float, center_of_gravity: Sequence[float], wait: bool = False, **kwargs: Any
    ) -> int:
        code = self._record("set_tcp_load", weight, list(center_of_gravity), wait=wait, **kwargs)
        if code is not None:
            return code
        self.tcp_load = [weight, list(center_of_gravity)]
        return 0

    def set_tcp_offset(
        self,
        offset: Sequence[float],
        is_radian: bool | None = None,
        wait: bool = True,
        **kwargs: Any,
    ) -> int:
        code = self._record("set_tcp_offset", list(offset), is_radian=is_radian, wait=wait)
        if code is not None:
            return code
        self.tcp_offset = list(offset)
        return 0

    def get_joint_states(
        self, is_radian: bool | None = None, num: int = 3
    ) -> tuple[int, list[list[float]] | str]:
        code = self._record("get_joint_states", is_radian=is_radian, num=num)
        if code is not None:
            return code, "xArm is not connect"
        return 0, [list(self.q), list(self.qd), [0.0] * 7]

    def get_servo_angle(
        self, servo_id: int | None = None, is_radian: bool | None = None, is_real: bool = False
    ) -> tuple[int, list[float] | str]:
        code = self._record("get_servo_angle", servo_id=servo_id, is_radian=is_radian)
        if code is not None:
            return code, "xArm is not connect"
        return 0, list(self.q)

    def get_err_warn_code(self, show: bool = False, lang: str = "en") -> tuple[int, list[int]]:
        self.calls.append(Call("get_err_warn_code"))
        return 0, [self.error_code, self.warn_code]

    def vc_set_cartesian_velocity(
        self,
        speeds: Sequence[float],
        is_radian: bool | None = None,
        is_tool_coord: bool = False,
        duration: float = -1,
        **kwargs: Any,
    ) -> int:
        code = self._record(
            "vc_set_cartesian_velocity",
            list(speeds),
            is_radian=is_radian,
            is_tool_coord=is_tool_coord,
            duration=duration,
        )
        if code is not None:
            return code
        if not self.motion_enabled or self.state != 0:
            return 9  # STATE_NOT_READY, as the SDK's _check_code gives for move commands
        self.velocity = [float(s) for s in speeds]
        return 0

    def emergency_stop(self) -> None:
        self.calls.append(Call("emergency_stop"))
        self.velocity = [0.0] * 6


def fake_factory(**kwargs: Any) -> tuple[list[FakeXArmAPI], Any]:
    """A factory ``(ip, is_radian=...) -> FakeXArmAPI`` and the list of APIs it made."""
    made: list[FakeXArmAPI] = []

    def factory(ip: str, is_radian: bool = False, **kw: Any) -> FakeXArmAPI:
        api = FakeXArmAPI(ip, is_radian=is_radian, **kwargs)
        made.append(api)
        return api

    return made, factory


# ------------------------------------------------------------------- pyrealsense2


class FakeFrame:
    """A depth frame: ``get_data``, ``get_timestamp`` (ms), ``get_frame_number``."""

    def __init__(self, data: np.ndarray, timestamp_ms: float, number: int) -> None:
        self.data = data
        self.timestamp_ms = timestamp_ms
        self.number = number
        self.history: list[str] = []

    def get_data(self) -> np.ndarray:
        return self.data

    def get_timestamp(self) -> float:
        return self.timestamp_ms

    def get_frame_number(self) -> int:
        return self.number

    def __bool__(self) -> bool:
        return True


class FakeFrameset:
    def __init__(self, depth: FakeFrame | None) -> None:
        self._depth = depth

    def get_depth_frame(self) -> Any:
        return self._depth if self._depth is not None else _EmptyFrame()


class _EmptyFrame:
    def __bool__(self) -> bool:
        return False


class _Filter:
    kind = "filter"

    def __init__(self, log: list[str]) -> None:
        self.options: dict[Any, float] = {}
        self._log = log

    def set_option(self, option: Any, value: float) -> None:
        self.options[option] = float(value)

    def get_option(self, option: Any) -> float:
        return self.options[option]

    def process(self, frame: FakeFrame) -> FakeFrame:
        out = FakeFrame(frame.data.copy(), frame.timestamp_ms, frame.number)
        out.history = [*frame.history, self.kind]
        self._log.append(self.kind)
        return out


@dataclass
class FakeRealSense:
    """State shared by the fake module's objects (what the tests inspect)."""

    frames: list[FakeFrame]
    depth_scale: float = 0.001
    intrinsics: Any = None
    filter_log: list[str] = field(default_factory=list)
    enabled_streams: list[tuple[Any, ...]] = field(default_factory=list)
    enabled_devices: list[str] = field(default_factory=list)
    started: int = 0
    stopped: int = 0
    fail_start: str | None = None
    wait_timeouts: list[int] = field(default_factory=list)
    last_processed: FakeFrame | None = None
    filters: list[_Filter] = field(default_factory=list)


def make_fake_rs(
    frames: Sequence[FakeFrame],
    *,
    depth_scale: float = 0.001,
    width: int = 640,
    height: int = 480,
    fx: float = 383.2,
    fy: float = 384.1,
    ppx: float = 321.7,
    ppy: float = 238.4,
    fail_start: str | None = None,
) -> tuple[types.SimpleNamespace, FakeRealSense]:
    """A fake ``pyrealsense2`` module and its shared state."""
    st = FakeRealSense(
        frames=list(frames),
        depth_scale=depth_scale,
        intrinsics=types.SimpleNamespace(
            width=width, height=height, fx=fx, fy=fy, ppx=ppx, ppy=ppy, model=None, coeffs=[0] * 5
        ),
        fail_start=fail_start,
    )

    stream = types.SimpleNamespace(depth="stream.depth", color="stream.color")
    fmt = types.SimpleNamespace(z16="format.z16", bgr8="format.bgr8")
    option = types.SimpleNamespace(
        filter_magnitude="option.filter_magnitude",
        filter_smooth_alpha="option.filter_smooth_alpha",
        filter_smooth_delta="option.filter_smooth_delta",
        holes_fill="option.holes_fill",
    )

    class config:  # noqa: N801 (the SDK's class names are lower case)
        def enable_stream(self, stream_type: Any, *args: Any) -> None:
            st.enabled_streams.append((stream_type, *args))

        def enable_device(self, serial: str) -> None:
            st.enabled_devices.append(serial)

    class _Sensor:
        def get_depth_scale(self) -> float:
            return st.depth_scale

    class _Device:
        def first_depth_sensor(self) -> _Sensor:
            return _Sensor()

    class _VideoProfile:
        def get_intrinsics(self) -> Any:
            return st.intrinsics

    class _StreamProfile:
        def as_video_stream_profile(self) -> _VideoProfile:
            return _VideoProfile()

    class _Profile:
        def get_device(self) -> _Device:
            return _Device()

        def get_stream(self, stream_type: Any, stream_index: int = -1) -> _StreamProfile:
            assert stream_type == stream.depth
            return _StreamProfile()

    class pipeline:  # noqa: N801
        def __init__(self) -> None:
            self._running = False

        def start(self, cfg: Any = None) -> _Profile:
            if st.fail_start:
                raise RuntimeError(st.fail_start)
            self._running = True
            st.started += 1
            return _Profile()

        def wait_for_frames(self, timeout_ms: int = 5000) -> FakeFrameset:
            st.wait_timeouts.append(timeout_ms)
            if not self._running:
                raise RuntimeError("wait_for_frames cannot be called before start()")
            if not st.frames:
                raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
            return FakeFrameset(st.frames.pop(0))

        def stop(self) -> None:
            self._running = False
            st.stopped += 1

    def _make_filter(kind: str) -> type[_Filter]:
        class F(_Filter):
            def __init__(self) -> None:
                super().__init__(st.filter_log)
                self.kind = kind
                st.filters.append(self)

        F.__name__ = kind
        return F

    module = types.SimpleNamespace(
        pipeline=pipeline,
        config=config,
        stream=stream,
        format=fmt,
        option=option,
        spatial_filter=_make_filter("spatial"),
        temporal_filter=_make_filter("temporal"),
        hole_filling_filter=_make_filter("hole_filling"),
        decimation_filter=_make_filter("decimation"),
    )
    return module, st

"""The xArm controller settings geoservo changes for a run, and the user's originals on disk.

On connect the backend writes the reduced mode (speeds, TCP boundary, joint
ranges, fence), and when given the TCP offset, the payload, the collision
sensitivity and the self-collision detection. What the controller had before
(:class:`ControllerSettings`, SDK units) is put back on disconnect, but only
when a fresh error read says the controller is clean: after a fault the
controller is left alone.

So that geoservo's own leftovers are never taken for the user's settings,
the originals found on the first connect are saved to a small JSON file
(:class:`SettingsStore`, by default ``$GEOSERVO_STATE_DIR`` or
``$XDG_STATE_HOME/geoservo`` or ``~/.local/state/geoservo``, one file per
controller, :func:`default_settings_path`) *before* anything is written, and
the file is removed once they are restored. A file found on connect means the
previous run did not restore: its values are the originals, not what the
controller has now.
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from geoservo.files import atomic_write_text
from geoservo.hardware.errors import XArmError
from geoservo.hardware.safety import SafetyConfig

log = logging.getLogger(__name__)

#: Version of the settings file's layout.
SETTINGS_FILE_VERSION = 1
#: The controller-side reduced-mode speeds are this factor above the host limits,
#: so that the host limiter binds first and the controller only catches a host fault.
REDUCED_SPEED_MARGIN = 1.25


@dataclass
class ReducedState:
    """The controller's reduced-mode settings (``get_reduced_states``), SDK units.

    Attributes:
        on: reduced mode on.
        tcp_boundary: ``[x_max, x_min, y_max, y_min, z_max, z_min]``, mm.
        tcp_speed: max TCP speed, mm/s.
        joint_speed: max joint speed, rad/s.
        joint_ranges: ``[j1_min, j1_max, ..., j7_min, j7_max]``, rad.
        fence_on: safety boundary (fence) on.
    """

    on: bool
    tcp_boundary: list[float]
    tcp_speed: float
    joint_speed: float
    joint_ranges: list[float] | None
    fence_on: bool | None

    @staticmethod
    def from_sdk(states: Sequence[Any]) -> ReducedState:
        """From ``get_reduced_states(is_radian=True)``'s value (``x3/xarm.py``)."""
        return ReducedState(
            on=bool(states[0]),
            tcp_boundary=[float(c) for c in states[1]],
            tcp_speed=float(states[2]),
            joint_speed=float(states[3]),
            joint_ranges=[float(c) for c in states[4]] if len(states) > 4 and states[4] is not None else None,
            fence_on=bool(states[5]) if len(states) > 5 and states[5] is not None else None,
        )


@dataclass
class ControllerSettings:
    """Settings of the controller that a run changes (``None``: this one is not changed), SDK units.

    Attributes:
        reduced: the reduced mode (``get_reduced_states``).
        tcp_offset: ``[x, y, z mm, roll, pitch, yaw rad]`` (the report's ``tcp_offset``).
        payload: ``[kg, [x, y, z mm]]`` (the report's ``tcp_load``).
        collision_sensitivity: 0-5 (the report's ``collision_sensitivity``).
        self_collision: self-collision detection on (``self_collision_params[0]``).
    """

    reduced: ReducedState | None = None
    tcp_offset: list[float] | None = None
    payload: list[Any] | None = None
    collision_sensitivity: int | None = None
    self_collision: bool | None = None

    def empty(self) -> bool:
        """Whether no setting is held."""
        return all(getattr(self, f.name) is None for f in fields(self))

    def over(self, base: ControllerSettings) -> ControllerSettings:
        """These values where set, ``base``'s elsewhere."""
        out = ControllerSettings()
        for f in fields(self):
            mine = getattr(self, f.name)
            setattr(out, f.name, mine if mine is not None else getattr(base, f.name))
        return out

    def describe(self) -> str:
        """One line, e.g. ``reduced mode off (1000 mm/s), TCP offset [0, 0, 0, 0, 0, 0]``."""
        parts = []
        if self.reduced is not None:
            r = self.reduced
            parts.append(
                f"reduced mode {'on' if r.on else 'off'} ({r.tcp_speed:g} mm/s, {r.joint_speed:g} rad/s, "
                f"boundary {r.tcp_boundary} mm, fence {'on' if r.fence_on else 'off'})"
            )
        if self.tcp_offset is not None:
            parts.append(f"TCP offset {[round(float(c), 6) for c in self.tcp_offset]} (mm, rad)")
        if self.payload is not None:
            parts.append(f"payload {self.payload[0]} kg at {self.payload[1]} mm")
        if self.collision_sensitivity is not None:
            parts.append(f"collision sensitivity {self.collision_sensitivity}")
        if self.self_collision is not None:
            parts.append(f"self-collision detection {'on' if self.self_collision else 'off'}")
        return ", ".join(parts) if parts else "nothing"

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_json(data: dict[str, Any]) -> ControllerSettings:
        """Inverse of :meth:`to_json`; raises ``ValueError`` / ``TypeError`` / ``KeyError`` on a bad file."""
        red = data.get("reduced")
        reduced = None
        if red is not None:
            reduced = ReducedState(
                on=bool(red["on"]),
                tcp_boundary=[float(c) for c in red["tcp_boundary"]],
                tcp_speed=float(red["tcp_speed"]),
                joint_speed=float(red["joint_speed"]),
                joint_ranges=None
                if red.get("joint_ranges") is None
                else [float(c) for c in red["joint_ranges"]],
                fence_on=None if red.get("fence_on") is None else bool(red["fence_on"]),
            )
        off = data.get("tcp_offset")
        load = data.get("payload")
        cs = data.get("collision_sensitivity")
        sc = data.get("self_collision")
        return ControllerSettings(
            reduced=reduced,
            tcp_offset=None if off is None else [float(c) for c in off][:6],
            payload=None if load is None else [float(load[0]), [float(c) for c in load[1]][:3]],
            collision_sensitivity=None if cs is None else int(cs),
            self_collision=None if sc is None else bool(sc),
        )


def default_settings_path(ip: str, port_offset: int = 0) -> Path:
    """Where the originals of the controller at ``ip`` (and ``port_offset``) are kept.

    ``$GEOSERVO_STATE_DIR/xarm_<ip>.json``, else under ``$XDG_STATE_HOME/geoservo``,
    else ``~/.local/state/geoservo``; ``_p<K>`` is appended for an emulator on
    shifted ports (each is a controller of its own).
    """
    base = os.environ.get("GEOSERVO_STATE_DIR")
    if base:
        folder = Path(base)
    else:
        xdg = os.environ.get("XDG_STATE_HOME")
        folder = (Path(xdg) if xdg else Path.home() / ".local" / "state") / "geoservo"
    name = re.sub(r"[^A-Za-z0-9._-]", "_", ip)
    suffix = f"_p{port_offset}" if port_offset else ""
    return folder / f"xarm_{name}{suffix}.json"


class SettingsStore:
    """The user's original controller settings on disk, while a run has its own on the controller."""

    def __init__(self, path: str | Path, ip: str) -> None:
        self.path = Path(path)
        self.ip = ip

    def load(self) -> ControllerSettings | None:
        """The saved originals, or ``None`` when there is no file (an unreadable file is logged, ignored)."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return None
        except OSError as exc:
            log.error("cannot read the saved xArm settings %s (%s); ignoring it", self.path, exc)
            return None
        try:
            data = json.loads(text)
            return ControllerSettings.from_json(data["settings"])
        except (ValueError, TypeError, KeyError, IndexError) as exc:
            log.error(
                "the saved xArm settings %s are unreadable (%s: %s); ignoring them: check the controller's "
                "reduced mode, TCP offset and payload by hand (xArm Studio)",
                self.path,
                type(exc).__name__,
                exc,
            )
            return None

    def save(self, settings: ControllerSettings) -> None:
        """Write ``settings`` (atomically). A failure is logged: the run goes on without a record."""
        data = {
            "version": SETTINGS_FILE_VERSION,
            "ip": self.ip,
            "saved": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "note": "the controller settings geoservo found before its run; removed once restored",
            "settings": settings.to_json(),
        }
        try:
            atomic_write_text(self.path, json.dumps(data, indent=2) + "\n")
        except OSError as exc:
            log.error(
                "cannot save the xArm's original settings to %s (%s): if this run cannot restore them, "
                "they are only in this log: %s",
                self.path,
                exc,
                settings.describe(),
            )

    def clear(self) -> None:
        """Remove the file (the originals are back on the controller)."""
        try:
            self.path.unlink(missing_ok=True)
        except OSError as exc:
            log.error("cannot remove %s (%s); delete it by hand: the settings are restored", self.path, exc)


# ----- reading, writing and restoring them through the SDK ---------------------------------


class SdkCall(Protocol):
    """The backend's checked, time-bounded SDK call (``XArmBackend._call``)."""

    def __call__(
        self,
        call: str,
        fn: Callable[..., Any],
        *args: Any,
        budget: str | None = None,
        check_fault: bool = True,
        **kwargs: Any,
    ) -> Any: ...


def reduced_settings(
    safety: SafetyConfig,
    joint_limits: tuple[ArrayLike, ArrayLike] | None,
    T_flange_tcp: ArrayLike,
) -> ReducedState:
    """The reduced mode a run writes: speeds above the host limits, the box, the joint ranges.

    The controller checks the boundary and the TCP speed at its TCP (flange
    times the TCP offset). The host limits the flange twist to ``|v| <= v_lim``,
    ``|w| <= w_lim``, so the TCP point moves at most
    ``v_lim + w_lim |r_flange_tcp|``: that, times :data:`REDUCED_SPEED_MARGIN`,
    is the TCP speed written (mm/s). The joint speed is the host's joint limit
    times the margin; the joint ranges are the model's limits less half
    ``joint_margin`` (``None``: left alone).
    """
    sc = safety
    lo, hi = sc.workspace.lower, sc.workspace.upper
    boundary = [hi[0], lo[0], hi[1], lo[1], hi[2], lo[2]]
    ranges = None
    if joint_limits is not None:
        jlo = np.asarray(joint_limits[0], float) + 0.5 * sc.joint_margin
        jhi = np.asarray(joint_limits[1], float) - 0.5 * sc.joint_margin
        ranges = [float(v) for pair in zip(jlo, jhi, strict=True) for v in pair] + [0.0, 0.0]
    r = float(np.linalg.norm(np.asarray(T_flange_tcp, float)[:3, 3]))
    tcp_speed = sc.linear_speed_limit + sc.angular_speed_limit * r
    return ReducedState(
        on=True,
        tcp_boundary=[round(1000.0 * b) for b in boundary],
        tcp_speed=round(1000.0 * tcp_speed * REDUCED_SPEED_MARGIN, 3),
        joint_speed=sc.joint_speed_limit * REDUCED_SPEED_MARGIN,
        joint_ranges=ranges,
        fence_on=True,
    )


def read_settings(
    api: Any, safety: SafetyConfig, call: SdkCall, full_report: Callable[[], None]
) -> ControllerSettings:
    """What the controller has now of each setting ``safety`` changes (read before anything is written).

    The reduced mode is asked for (``get_reduced_states``); the TCP offset,
    payload and collision sensitivity come from the reports (the caller has
    waited for the first); ``self_collision_params`` is parsed after the report
    callback (``x3/base.py`` ``__handle_report_rich``), so ``full_report`` waits
    for a second report first.
    """
    sc = safety
    found = ControllerSettings()
    if sc.reduced_mode:
        value = call(
            "get_reduced_states", api.get_reduced_states, is_radian=True, budget="get_reduced_states"
        )
        found.reduced = ReducedState.from_sdk(value)
    if sc.tcp_offset is not None:
        found.tcp_offset = [float(c) for c in api.tcp_offset][:6]
    if sc.payload_kg is not None:
        load = api.tcp_load
        found.payload = [float(load[0]), [float(c) for c in load[1]][:3]]
    if sc.collision_sensitivity is not None:
        found.collision_sensitivity = int(api.collision_sensitivity)
    if sc.self_collision_detection is not None:
        full_report()
        params = getattr(api, "self_collision_params", None)
        if isinstance(params, list | tuple) and params:
            found.self_collision = bool(params[0])
    return found


def write_reduced(api: Any, st: ReducedState, what: str, call: SdkCall, check_fault: bool = True) -> None:
    """Write the reduced mode ``st``; ``set_reduced_mode`` last (the limits take effect with it)."""
    cf = check_fault
    call(f"{what}: set_reduced_max_tcp_speed", api.set_reduced_max_tcp_speed, st.tcp_speed,
         budget="set_reduced_max_tcp_speed", check_fault=cf)  # fmt: skip
    call(f"{what}: set_reduced_max_joint_speed", api.set_reduced_max_joint_speed, st.joint_speed,
         is_radian=True, budget="set_reduced_max_joint_speed", check_fault=cf)  # fmt: skip
    call(f"{what}: set_reduced_tcp_boundary", api.set_reduced_tcp_boundary, st.tcp_boundary,
         budget="set_reduced_tcp_boundary", check_fault=cf)  # fmt: skip
    if st.joint_ranges is not None:
        call(f"{what}: set_reduced_joint_range", api.set_reduced_joint_range, st.joint_ranges,
             is_radian=True, budget="set_reduced_joint_range", check_fault=cf)  # fmt: skip
    if st.fence_on is not None:
        call(f"{what}: set_fence_mode", api.set_fence_mode, st.fence_on, budget="set_fence_mode",
             check_fault=cf)  # fmt: skip
    call(f"{what}: set_reduced_mode", api.set_reduced_mode, st.on, budget="set_reduced_mode",
         check_fault=cf)  # fmt: skip


def restore_settings(api: Any, o: ControllerSettings, call: SdkCall, link_dead: Callable[[], bool]) -> bool:
    """Write the user's settings ``o`` back; True if every call succeeded (each failure is logged).

    Order, from what the SDK needs:

    1. ``set_mode(0)``, ``set_state(0)``: ``set_tcp_load`` is a move command and
       needs the ready state (``x3/base.py`` ``set_tcp_load``: ``_check_code`` with
       ``is_move_cmd``), and the ``wait=True`` of ``set_tcp_offset`` /
       ``set_tcp_load`` waits for the arm to be idle (``wait_all_task_finish``,
       ``wait_move``);
    2. the reduced mode, before the TCP offset: the boundary is checked at the
       TCP, so the user's boundary goes back before the user's TCP does;
    3. the TCP offset and the payload, ``wait=True``;
    4. collision sensitivity, self-collision detection;
    5. ``set_state(0)`` last, as the SDK's own ``set_collision_sensitivity`` ends.

    Stops at a dead link (``link_dead()``): every later call would wait on it.
    """
    MODE_POSITION, STATE_READY = 0, 0

    def step(what: str, fn: Callable[..., Any], *args: Any, budget: str, **kwargs: Any) -> bool:
        if link_dead():
            return False
        try:
            call(f"restore: {what}", fn, *args, budget=budget, check_fault=False, **kwargs)
            return True
        except XArmError as exc:
            log.error("restoring the controller's settings: %s", exc)
            return False

    if not (
        step("set_mode(0)", api.set_mode, MODE_POSITION, budget="set_mode")
        and step("set_state(0)", api.set_state, state=STATE_READY, budget="set_state")
    ):
        return False
    ok = True
    if o.reduced is not None:
        try:
            write_reduced(api, o.reduced, "restore", call, check_fault=False)
        except XArmError as exc:
            log.error("restoring the controller's reduced mode: %s", exc)
            ok = False
    if o.tcp_offset is not None:
        ok &= step("set_tcp_offset", api.set_tcp_offset, list(o.tcp_offset), is_radian=True, wait=True,
                   budget="set_tcp_offset")  # fmt: skip
    if o.payload is not None:
        ok &= step("set_tcp_load", api.set_tcp_load, float(o.payload[0]), list(o.payload[1]), wait=True,
                   budget="set_tcp_load")  # fmt: skip
    if o.collision_sensitivity is not None:
        ok &= step("set_collision_sensitivity", api.set_collision_sensitivity, int(o.collision_sensitivity),
                   budget="set_collision_sensitivity")  # fmt: skip
    if o.self_collision is not None:
        ok &= step("set_self_collision_detection", api.set_self_collision_detection, bool(o.self_collision),
                   budget="set_self_collision_detection")  # fmt: skip
    ok &= step("set_state(0)", api.set_state, state=STATE_READY, budget="set_state")
    return ok


__all__ = [
    "REDUCED_SPEED_MARGIN",
    "ControllerSettings",
    "ReducedState",
    "SdkCall",
    "SettingsStore",
    "default_settings_path",
    "read_settings",
    "reduced_settings",
    "restore_settings",
    "write_reduced",
]

"""The emulated controller through the real xArm SDK (xarm-python-sdk): protocol, controller, faults.

The SDK is the independent reference here: its report parser reads the
emulator's packets, its command layer its replies, and every behaviour below
is what the SDK's own code makes of them (return codes, waits, callbacks).
"""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("xarm", reason="the xarm extra (xarm-python-sdk) is not installed")

from geoservo.emulator import ControllerSettings, XArmEmulator
from geoservo.emulator.controller import ERROR_BOUNDARY, ERROR_JOINT_LIMIT, PAPER_POSE_1
from geoservo.emulator.protocol import RICH_REPORT_SIZE, ReportState, rich_report
from geoservo.hardware.xarm_ports import sdk_api_factory

from .conftest import free_port_offset

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def connect(emu: XArmEmulator) -> Any:
    api = sdk_api_factory(emu.port_offset)("127.0.0.1", is_radian=True)
    assert api.connected
    return api


def wait_for(cond: Any, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return bool(cond())


def velocity_mode(api: Any) -> None:
    assert api.motion_enable(True) == 0
    assert api.set_mode(5) == 0
    assert api.set_state(0) == 0


# ----- protocol: the SDK's own parser reads the emulator's packets --------------------


def test_rich_report_layout_is_the_sdks() -> None:
    from xarm.x3.report import ReportDataStructure

    s = ReportState(
        state=1, mode=5, cmd_num=7, joint_angles=[0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.0],
        tcp_pose=[100.5, -200.25, 300.0, 3.1, -0.2, 1.5], error_code=31, warn_code=11,
        tcp_offset=[1.0, 2.0, 50.0, 0.0, 0.1, 0.0], tcp_load=[0.8, 0.0, 0.0, 30.0],
        collision_sensitivity=2, joint_speeds=[0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.0],
        reduced_on=1, reduced_tcp_boundary=[500, -500, 600, -100, 700, 50], reduced_tcp_speed=125.0,
        reduced_joint_speed=0.75, reduced_joint_ranges=[float(i) / 10 for i in range(14)], fence_on=1,
    )  # fmt: skip
    packet = rich_report(s)
    assert len(packet) == RICH_REPORT_SIZE
    parsed = ReportDataStructure.create(30002, is_radian=True)
    parsed.update(packet)
    assert parsed.data_size == RICH_REPORT_SIZE
    assert (parsed.state, parsed.mode, parsed.cmd_num) == (1, 5, 7)
    assert parsed.actual_joint_angle[:6] == pytest.approx(s.joint_angles[:6], abs=1e-6)
    assert parsed.actual_tcp_pose == pytest.approx(s.tcp_pose, abs=1e-4)
    assert (parsed.error_code, parsed.warn_code) == (31, 11)
    assert parsed.tcp_offset == pytest.approx(s.tcp_offset, abs=1e-6)
    assert parsed.tcp_payload == pytest.approx(s.tcp_load, abs=1e-6)
    assert parsed.collision_sens == 2
    assert parsed.target_joint_speed[:6] == pytest.approx(s.joint_speeds[:6], abs=1e-6)
    assert parsed.is_reduced_mode == 1 and parsed.is_fence_mode == 1
    assert parsed.reduced_tcp_boundary == [[-500, 500], [-100, 600], [50, 700]]  # the SDK pairs them
    assert parsed.reduced_tcp_max_speed == pytest.approx(125.0)
    assert parsed.reduced_joint_max_speed == pytest.approx(0.75)
    flat = [v for pair in parsed.reduced_joint_limits for v in pair]  # the SDK pairs them too
    assert flat == pytest.approx(s.reduced_joint_ranges, abs=1e-6)


def test_connect_version_position_and_report_fed_values(emulator: XArmEmulator) -> None:
    emulator.controller.tcp_offset = [0.0, 0.0, 80.0, 0.0, 0.0, 0.3]
    api = connect(emulator)
    try:
        assert tuple(api.version_number) == (2, 3, 0) and api.axis == 6
        code, pose = api.get_position(is_radian=True)
        assert code == 0
        assert pose == pytest.approx(emulator.controller.tcp_pose_sdk(), abs=1e-3)
        code, (q, _qd, _effort) = api.get_joint_states(is_radian=True)
        assert code == 0 and q[:6] == pytest.approx(list(PAPER_POSE_1), abs=1e-5)
        assert wait_for(lambda: api.tcp_offset[2] == pytest.approx(80.0), 1.0)  # the first 5 Hz report
        assert api.tcp_offset[5] == pytest.approx(0.3, abs=1e-6)
    finally:
        api.disconnect()


def test_the_sdk_script_alone(tmp_path: Path) -> None:
    """examples/xarm_sdk_on_the_emulator.py (SDK only) against `geoservo xarm-emulator` (a process)."""
    k = free_port_offset()
    emu = subprocess.Popen(
        [sys.executable, "-m", "geoservo.cli", "xarm-emulator", "--port-offset", str(k),
         "--fault", "collision@4", "--duration", "60"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert emu.stdout is not None
        line = emu.stdout.readline()
        assert f"control {502 + k}" in line and f"rich {30002 + k}" in line, line
        out = subprocess.run(
            [sys.executable, str(EXAMPLES / "xarm_sdk_on_the_emulator.py"),
             "--port-offset", str(k), "--collide"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
    finally:
        emu.terminate()
        emu.wait(timeout=10)
    assert out.returncode == 0, out.stdout + out.stderr
    lines = [ln for ln in out.stdout.splitlines() if ": " in ln and not ln.startswith("[")]
    values = dict(ln.split(": ", 1) for ln in lines)
    assert values["version"] == "(2, 3, 0)" and values["mode"] == "5"
    assert float(values["moving_rad_per_s"]) > 1e-3
    assert float(values["stopped_by_duration"]) == 0.0
    assert float(values["tcp_offset_wait_s"]) >= 0.5  # the SDK's wait_all_task_finish sleeps 0.5 s
    assert values["collision_error_code"] == "31" and values["state_after_collision"] == "4"


# ----- the controller ---------------------------------------------------------------


def test_duration_stops_the_arm_through_the_ramp(emulator: XArmEmulator) -> None:
    api = connect(emulator)
    c = emulator.controller
    try:
        velocity_mode(api)
        assert wait_for(lambda: api.mode == 5, 1.0)
        t0 = time.monotonic()
        assert api.vc_set_cartesian_velocity([50.0, 0, 0, 0, 0, 0], is_tool_coord=True, duration=0.2) == 0
        assert wait_for(lambda: c.moving, 0.5)
        assert wait_for(lambda: not c.moving, 1.0)
        assert c.stopped_t is not None and 0.15 < c.stopped_t - t0 < 0.45  # duration + the ramp down
        assert any("duration expired" in e for _, e in c.events)
    finally:
        api.disconnect()


def test_a_velocity_command_in_the_wrong_mode_returns_0_and_does_nothing(emulator: XArmEmulator) -> None:
    api = connect(emulator)
    try:
        assert api.motion_enable(True) == 0 and api.set_mode(0) == 0 and api.set_state(0) == 0
        q0 = emulator.controller.q.copy()
        assert api.vc_set_cartesian_velocity([30.0, 0, 0, 0, 0, 0], is_tool_coord=True, duration=0.3) == 0
        time.sleep(0.3)
        assert np.allclose(emulator.controller.q, q0)
    finally:
        api.disconnect()


def test_the_fence_is_checked_at_the_tcp(emulator: XArmEmulator) -> None:
    """A tool 150 mm long: the flange stays inside the box, the TCP crosses it, C35."""
    c = emulator.controller
    c.tcp_offset = [0.0, 0.0, 150.0, 0.0, 0.0, 0.0]
    tcp = np.asarray(c.tcp_pose_sdk()[:3])
    api = connect(emulator)
    try:
        box = [tcp[0] + 400, tcp[0] - 400, tcp[1] + 400, tcp[1] - 400, tcp[2] + 400, tcp[2] - 400]
        assert api.set_reduced_tcp_boundary([int(v) for v in box]) == 0
        assert api.set_fence_mode(True) == [0]  # the raw reply list, as the SDK returns it
        assert api.set_reduced_mode(True) == 0
        velocity_mode(api)
        assert wait_for(lambda: api.mode == 5, 1.0)
        c.reduced_boundary[4] = int(tcp[2] + 5)  # z_max 5 mm above the TCP
        c.reduced_tcp_speed = 500.0
        for _ in range(40):  # the tool's z axis points away from the flange: move along it "up" in base
            R = c.T_base_tcp()[:3, :3]
            v = R.T @ np.array([0.0, 0.0, 60.0])
            api.vc_set_cartesian_velocity([*v, 0, 0, 0], is_tool_coord=True, duration=0.2)
            if c.error_code:
                break
            time.sleep(0.03)
        assert wait_for(lambda: api.get_err_warn_code()[1][0] == ERROR_BOUNDARY, 1.0)
        assert not c.moving and api.get_state()[1] == 4
    finally:
        api.disconnect()


def test_a_joint_past_its_limit_raises_c23() -> None:
    lo_hi = (PAPER_POSE_1[0] - 1.0, PAPER_POSE_1[0] + 0.0005)
    settings = ControllerSettings()
    with XArmEmulator(port_offset=free_port_offset(), settings=settings) as emu:
        emu.controller.upper_limits[0] = lo_hi[1]  # a joint 0.5 mrad below its limit
        api = connect(emu)
        try:
            velocity_mode(api)
            assert wait_for(lambda: api.mode == 5, 1.0)
            for _ in range(30):
                api.vc_set_cartesian_velocity([0, 0, 0, 0, 0, 0.3], is_tool_coord=False, duration=0.2)
                if emu.controller.error_code:
                    break
                time.sleep(0.03)
            assert wait_for(lambda: api.get_err_warn_code()[1][0] == ERROR_JOINT_LIMIT, 1.0)
        finally:
            api.disconnect()


def test_the_estop_is_not_cleared_while_pressed(emulator: XArmEmulator) -> None:
    api = connect(emulator)
    try:
        velocity_mode(api)
        emulator.inject("estop")
        assert wait_for(lambda: api.error_code == 1, 1.0)  # the report carries it
        api.clean_error()
        assert api.get_err_warn_code()[1][0] == 1
        emulator.controller.release_estop()
        api.clean_error()
        assert api.get_err_warn_code()[1][0] == 0
    finally:
        api.disconnect()


def test_a_servo_error_needs_motion_enable_before_clean_error(emulator: XArmEmulator) -> None:
    api = connect(emulator)
    try:
        velocity_mode(api)
        emulator.controller.raise_error(12, "servo motor 2 error")
        api.clean_error()
        assert api.get_err_warn_code()[1][0] == 12
        api.motion_enable(True)
        api.clean_error()
        assert api.get_err_warn_code()[1][0] == 0
    finally:
        api.disconnect()


def test_a_warning_makes_raw_setters_return_2(emulator: XArmEmulator) -> None:
    api = connect(emulator)
    try:
        velocity_mode(api)
        emulator.inject("warning")
        assert api.set_collision_sensitivity(3) == 2  # raw code: the reply's warning bit
        assert api.get_err_warn_code()[1] == [0, 11]
        assert api.clean_warn() == 0 and api.get_err_warn_code()[1] == [0, 0]
    finally:
        api.disconnect()


def test_mode_switch_stops_motion_and_is_reported(emulator: XArmEmulator) -> None:
    api = connect(emulator)
    c = emulator.controller
    try:
        velocity_mode(api)
        assert wait_for(lambda: api.mode == 5, 1.0)
        emulator.inject("mode-switch")
        assert wait_for(lambda: api.mode == 2, 1.0)
        q0 = c.q.copy()
        assert api.vc_set_cartesian_velocity([30.0, 0, 0, 0, 0, 0], is_tool_coord=True, duration=0.3) == 0
        time.sleep(0.2)
        assert np.allclose(c.q, q0)
    finally:
        api.disconnect()


def test_hang_blocks_the_command_channel_and_the_sdk_lock(emulator: XArmEmulator) -> None:
    emulator.hang_s = 1.5
    api = connect(emulator)
    try:
        velocity_mode(api)
        api.set_timeout(0.5)
        emulator.inject("hang")
        t = time.monotonic()
        assert api.get_state()[0] == 3  # the SDK's response timeout
        assert 0.4 < time.monotonic() - t < 1.0
        results: list[float] = []

        def second() -> None:
            t2 = time.monotonic()
            api.get_err_warn_code()
            results.append(time.monotonic() - t2)

        th = threading.Thread(target=second)
        th.start()
        th.join(5.0)
        assert results and results[0] > 0.3  # queued behind the hung channel
    finally:
        api.disconnect()


@pytest.mark.slow
def test_a_pulled_cable_times_calls_out_and_the_report_socket_dies(emulator: XArmEmulator) -> None:
    events: list[dict[str, Any]] = []
    api = connect(emulator)
    try:
        api.register_connect_changed_callback(lambda item: events.append(dict(item)))
        velocity_mode(api)
        api.set_timeout(0.5)
        c = emulator.controller
        assert wait_for(lambda: api.mode == 5, 1.0)
        api.vc_set_cartesian_velocity([20.0, 0, 0, 0, 0, 0], is_tool_coord=True, duration=0.3)
        emulator.inject("cable")
        t = time.monotonic()
        assert api.get_state()[0] == 3 and api.connected  # the main socket stays "connected"
        assert time.monotonic() - t > 0.4
        assert wait_for(lambda: not c.moving, 1.0)  # only duration stopped the arm
        assert wait_for(lambda: any(e.get("reported") is False for e in events), 8.0)
        lost = next(e for e in events if e.get("reported") is False)
        assert lost["connected"] is True
    finally:
        api.disconnect()


def test_faults_are_parsed_with_a_clear_error() -> None:
    from geoservo.emulator import ScheduledFault

    assert ScheduledFault.parse("collision@2.5") == ScheduledFault("collision", 2.5)
    with pytest.raises(ValueError, match="unknown kind 'smoke'"):
        ScheduledFault.parse("smoke@1")
    with pytest.raises(ValueError, match="SECONDS must be a number"):
        ScheduledFault.parse("cable@soon")


def test_a_port_in_use_is_named() -> None:
    k = free_port_offset()
    with XArmEmulator(port_offset=k), pytest.raises(OSError, match=f"{502 + k}.*another --port-offset"):
        XArmEmulator(port_offset=k).start()


def test_rad_units_of_the_tcp_pose() -> None:
    c = XArmEmulator(port_offset=0).controller
    pose = c.tcp_pose_sdk()
    assert all(abs(a) <= math.pi for a in pose[3:])

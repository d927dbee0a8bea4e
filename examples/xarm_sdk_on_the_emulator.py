"""Drive ``geoservo xarm-emulator`` with the xArm SDK alone (no geoservo code in the loop).

Start the emulator in another terminal, then run this script::

    geoservo xarm-emulator --port-offset 10000
    python examples/xarm_sdk_on_the_emulator.py --port-offset 10000

It does what a first session with a real xArm does, with ``xarm.wrapper.XArmAPI``
only: read the version and the position, switch to Cartesian velocity mode 5,
send one velocity command with ``duration`` (the arm moves, then stops by
itself), set a TCP offset with ``wait=True``, and read a collision fault
(``--collide``: the emulator is started with ``--fault collision@0.5``) through
``get_err_warn_code``. It prints one ``key: value`` line per step and exits 1
if a step's result is not what a real controller gives.

The SDK takes no port argument; the example shifts the SDK's class-level
port constants (``XCONF.SocketConf``) and restores the report layout's port
check, the two places the SDK reads them, so that nothing of geoservo is used.
"""

from __future__ import annotations

import argparse
import math
import sys
import time


def shift_sdk_ports(offset: int) -> None:
    """Point the SDK at ports shifted by ``offset`` (its constants, and the report layout's lookup)."""
    from xarm.core.config.x_config import XCONF
    from xarm.x3 import report

    conf = XCONF.SocketConf
    conf.TCP_CONTROL_PORT = 502 + offset
    conf.TCP_REPORT_RT_PORT = 30000 + offset
    conf.TCP_REPORT_NORM_PORT = 30001 + offset
    conf.TCP_REPORT_RICH_PORT = 30002 + offset
    conf.TCP_REPORT_REAL_PORT = 30003 + offset
    create = report.ReportDataStructure.create.__func__  # type: ignore[attr-defined]

    def shifted_create(cls: type, sock_port: int, **kwargs: object) -> object:
        return create(cls, sock_port - offset, **kwargs)

    report.ReportDataStructure.create = classmethod(shifted_create)  # type: ignore[method-assign]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ip", default="127.0.0.1")
    p.add_argument("--port-offset", type=int, default=10000)
    p.add_argument("--collide", action="store_true", help="wait for the emulator's collision fault")
    args = p.parse_args(argv)
    shift_sdk_ports(args.port_offset)
    from xarm.wrapper import XArmAPI

    ok = True

    def check(name: str, value: object, good: bool) -> None:
        nonlocal ok
        ok &= good
        print(f"{name}: {value}{'' if good else '  <-- unexpected'}")

    api = XArmAPI(args.ip, is_radian=True)
    try:
        check("connected", api.connected, bool(api.connected))
        check("version", api.version_number, tuple(api.version_number) >= (1, 8, 0))
        code, pose = api.get_position(is_radian=True)
        check("position_mm_rad", [round(v, 3) for v in pose], code == 0 and len(pose) == 6)
        api.motion_enable(True)
        api.set_mode(5)
        api.set_state(0)
        time.sleep(0.5)  # the mode shows in the next 5 Hz report
        check("mode", api.mode, api.mode == 5)
        _, q0 = api.get_servo_angle(is_radian=True)
        speeds = [20.0, 0.0, 0.0, 0.0, 0.0, 0.0]  # mm/s, rad/s: 2 cm/s along the tool's x
        code = api.vc_set_cartesian_velocity(speeds, is_radian=True, is_tool_coord=True, duration=0.3)
        time.sleep(0.15)
        _, states = api.get_joint_states(is_radian=True)
        speed = math.sqrt(sum(v * v for v in states[1][:6]))
        check("moving_rad_per_s", round(speed, 4), code == 0 and speed > 1e-3)
        time.sleep(0.6)
        _, states = api.get_joint_states(is_radian=True)
        speed = math.sqrt(sum(v * v for v in states[1][:6]))
        _, q1 = api.get_servo_angle(is_radian=True)
        moved = math.sqrt(sum((a - b) ** 2 for a, b in zip(q0[:6], q1[:6], strict=True)))
        check("stopped_by_duration", round(speed, 6), speed < 1e-6 and moved > 1e-4)
        t = time.monotonic()
        code = api.set_tcp_offset([0.0, 0.0, 50.0, 0.0, 0.0, 0.0], is_radian=True, wait=True)
        waited = time.monotonic() - t
        check("tcp_offset_wait_s", round(waited, 3), code == 0 and waited >= 0.5)
        time.sleep(0.5)
        check("tcp_offset_reported", api.tcp_offset, abs(api.tcp_offset[2] - 50.0) < 1e-3)
        if args.collide:
            api.set_mode(5)
            api.set_state(0)
            slow = [5.0, 0.0, 0.0, 0.0, 0.0, 0.0]
            api.vc_set_cartesian_velocity(slow, is_radian=True, is_tool_coord=True, duration=0.2)
            deadline = time.monotonic() + 3.0
            err = 0
            while time.monotonic() < deadline and err == 0:
                code, (err, _warn) = api.get_err_warn_code()
                time.sleep(0.1)
            check("collision_error_code", err, err == 31)
            check("state_after_collision", api.get_state()[1], api.get_state()[1] == 4)
    finally:
        api.disconnect()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

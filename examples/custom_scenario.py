"""A scenario built in Python (dataclasses, no TOML), run in simulation, its results written.

    MUJOCO_GL=egl python examples/custom_scenario.py --out runs/custom [--figures]

The paper's target and one of its initial poses, but a 320x240 camera, stiffer gains (torque
drive, pose law) and a 10 s budget. Writes what
``geoservo run`` writes: ``summary.json``, ``trajectories.npz`` (and ``figures/``).
"""

import argparse
from pathlib import Path

import numpy as np

from geoservo.camera_model import CameraIntrinsics
from geoservo.control.gains import Gains
from geoservo.experiment import run_experiment
from geoservo.plots import write_all_figures
from geoservo.results import format_table, summary, write_summary, write_trajectories
from geoservo.scenario import ControllerSettings, InitialPose, RunSettings, Scenario
from geoservo.sim.scene import CameraMount

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("--out", type=Path, required=True, help="output folder")
p.add_argument("--figures", action="store_true", help="also write the PNG figures")
args = p.parse_args()

scenario = Scenario(
    name="custom",
    target_q=(2.097886, 0.724312, -0.839503, 2.169444, 1.516691, -3.031637),  # rad
    initial=(InitialPose("pose2", (1.612684, 0.706858, -1.507964, 0.647517, 1.398009, -3.286455)),),
    controller=ControllerSettings(
        mode="pose",
        drive="torque",
        gains=Gains(Kp=60.0 * np.eye(3), KR=6.0 * np.eye(3), Kd=np.diag([25.0] * 3 + [1.2] * 3)),
    ),
    run=RunSettings(max_time=10.0, snapshot_steps=(0, 50)),
    camera=CameraMount(
        intrinsics=CameraIntrinsics(width=320, height=240, fx=192.5, fy=192.5, cx=159.5, cy=119.5)
    ),
)

result = run_experiment(scenario)
content = summary(
    scenario.name, result.runs, {"mode": scenario.controller.mode, "drive": scenario.controller.drive}
)
traj = result.trajectories()
write_trajectories(args.out / "trajectories.npz", traj)  # atomic: nothing half-written
write_summary(args.out / "summary.json", content)
if args.figures:
    write_all_figures(traj, args.out / "figures")
print(format_table(content))
print(f"wrote {args.out / 'summary.json'} and {args.out / 'trajectories.npz'}")

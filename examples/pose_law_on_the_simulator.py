"""The pose law ``u = u_ES + u_DI`` servoing the simulated xArm6 from a paper initial pose.

    MUJOCO_GL=egl python examples/pose_law_on_the_simulator.py [--pose pose1] [--max-time 10]

Builds the world as ``geoservo.experiment`` does (MuJoCo plant, the controller's own
pinocchio model, the eye-in-hand depth camera), teaches the target (arm at the target
joints, feature placed in view, depth recorded), then runs Algorithm 1 from the chosen
initial pose of the paper scenario and prints the final errors to the taught pose.
"""

import argparse
from dataclasses import replace

import numpy as np

from geoservo.experiment import build_law, loop_settings, teach
from geoservo.robot.model import ArmModel
from geoservo.scenario import load_scenario
from geoservo.servo import run_servo
from geoservo.sim.simulator import SimArm, SimCamera, SimPacer, Simulator

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("--pose", default="pose1", help="paper initial pose: pose1 ... pose4")
p.add_argument("--max-time", type=float, default=10.0, help="simulated seconds at most")
args = p.parse_args()

scenario = load_scenario("paper").with_initial([args.pose])
scenario = replace(scenario, run=replace(scenario.run, max_time=args.max_time))
model = ArmModel.build(scenario.model)  # the controller's model (not MuJoCo's)
sim = Simulator(scenario.plant, scenario.camera, scenario.scene)
try:
    taught = teach(sim, scenario, model)  # taught.T_base_flange is g*, the target pose
    law = build_law(scenario, model)  # pose mode: u_ES + u_DI, torque drive at 1 kHz
    sim.reset(np.asarray(scenario.initial[0].q))
    with SimArm(sim) as arm:
        run = run_servo(
            args.pose, arm, SimCamera(sim), SimPacer(sim), model,
            taught.T_base_flange, law, loop_settings(scenario),
        )  # fmt: skip
finally:
    sim.close()

print(f"pose: {run.name}")
print(f"converged: {'yes' if run.converged else 'no'} after {run.last('t'):.2f} s ({run.steps} frames)")
print(f"final position error (mm): {1e3 * run.last('position_error'):.3f}")
print(f"final rotation error (deg): {np.degrees(run.last('rotation_error')):.4f}")
print(f"final geodesic d: {run.last('geodesic'):.4f}")

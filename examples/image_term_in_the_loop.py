"""The image term in the loop: hybrid mode follows a feature moved after teaching.

    MUJOCO_GL=egl python examples/image_term_in_the_loop.py [--mode hybrid|image] [--max-time 20]

The shipped ``disturbance`` scenario: the target is taught, then the plate (and the wall
behind its hole) moves by 3.7 cm and 2.9 deg. The arm starts at the taught pose, so the
pose law alone has nothing to do; the image term (one OT solve per camera frame, the
camera motion F, the target estimate g_hat and u_DC) drives the arm to where the camera
sees the moved feature as it saw the taught one. Prints the final errors to that pose
and to the now stale taught pose.
"""

import argparse
from dataclasses import replace

import numpy as np

from geoservo.experiment import run_experiment
from geoservo.lie import SE3, SO3
from geoservo.scenario import load_scenario

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("--mode", choices=("hybrid", "image"), default="hybrid")
p.add_argument("--max-time", type=float, default=20.0, help="simulated seconds at most")
args = p.parse_args()

scenario = load_scenario("disturbance").with_initial(["taught"])
scenario = replace(
    scenario,
    controller=replace(scenario.controller, mode=args.mode),
    run=replace(scenario.run, max_time=args.max_time, snapshot_steps=(0,)),
)
result = run_experiment(scenario)  # teach, move the feature, servo from the taught pose
run = result.runs[0]
T_final = SE3(np.asarray(run.rows["T_base_flange"][-1]))
T_taught = result.teaching.T_base_flange
T_moved = scenario.scene.feature_offset @ T_taught  # the flange pose that sees the moved feature


def errors(T_goal: SE3) -> str:
    rel = T_final.inverse() @ T_goal
    mm, deg = 1e3 * np.linalg.norm(rel.translation), np.degrees(SO3(rel.rotation).angle())
    return f"{mm:.2f} mm, {deg:.3f} deg"


print(f"mode: {args.mode}  converged: {'yes' if run.converged else 'no'} after {run.last('t'):.2f} s")
print(f"OT solves: {int(np.count_nonzero(np.asarray(run.rows['ot_ms']) > 0))} of {run.steps} frames")
print(f"final error to the moved feature: {errors(T_moved)}")
print(f"final error to the taught pose: {errors(T_taught)}")

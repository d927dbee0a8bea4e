"""The torque drive under model error: the README's robustness table, one case and mode at a time.

    python examples/robustness_matrix.py issue hybrid [--poses pose1 pose2] [--max-time 30] [--ki 0]

Each case perturbs the paper scenario's controller model or its plant; ``--ki 0`` turns the
integral action off. Prints, per pose, whether the stop rule was met, the time from which the
run stayed within 1 mm and 0.1 deg, and the final errors.
"""

import argparse
from dataclasses import replace

import numpy as np

from geoservo.experiment import run_experiment
from geoservo.robot.model import DEFAULT_ARMATURE, ArmParameters
from geoservo.scenario import load_scenario
from geoservo.sim import PlantSettings

A = np.array(DEFAULT_ARMATURE)
FRICTION = (0.3, 0.3, 0.3, 0.1, 0.1, 0.1)  # Coulomb, N m
CASES = {
    "nominal": {},
    "issue": {"model": load_scenario("model_error").model, "noise": load_scenario("model_error").noise},
    "mass0.8": {"model": ArmParameters(mass_scale=0.8)},
    "mass1.2+armature": {"model": ArmParameters(mass_scale=1.2, armature=tuple(1.2 * A))},
    "armature-20": {"model": ArmParameters(armature=tuple(0.8 * A))},
    "armature+20": {"model": ArmParameters(armature=tuple(1.2 * A))},
    "payload": {"plant": PlantSettings(payload_mass=0.3, payload_com=(0.05, 0.0, 0.03))},
    "friction": {"plant": PlantSettings(joint_damping=(0.5,) * 6, frictionloss=FRICTION)},
    "coulomb": {"plant": PlantSettings(frictionloss=FRICTION)},
}
p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("case", choices=sorted(CASES))
p.add_argument("mode", choices=["pose", "hybrid"])
p.add_argument("--poses", nargs="+", default=["pose1", "pose2", "pose3", "pose4"])
p.add_argument("--max-time", type=float, default=30.0)
p.add_argument("--ki", type=float, default=None, help="0 turns the integral action off")
args = p.parse_args()

s, case = load_scenario(), CASES[args.case]
c = s.controller
if args.ki is not None:
    c = replace(c, integral=replace(c.integral, Ki=np.full(6, args.ki), Ki_rest=np.full(6, args.ki)))
s = replace(
    s,
    model=case.get("model", s.model),
    plant=case.get("plant", s.plant),
    noise=case.get("noise", s.noise),
    controller=replace(c, mode=args.mode, drive="torque"),
    run=replace(s.run, max_time=args.max_time, snapshot_steps=(0,)),
).with_initial(args.poses)
if args.mode == "pose":  # the pose law never reads the depth: render small
    s = replace(s, camera=replace(s.camera, intrinsics=s.camera.intrinsics.resized(160, 120)))
for run in run_experiment(s).runs:
    t = np.asarray(run.rows["t"])
    mm, deg = 1e3 * np.asarray(run.rows["position_error"]), np.degrees(run.rows["rotation_error"])
    outside = np.nonzero((mm >= 1.0) | (deg >= 0.1))[0]
    settled = t[0] if not outside.size else (t[outside[-1] + 1] if outside[-1] + 1 < t.size else np.nan)
    print(
        f"{args.case} {args.mode} {run.name}: stop rule {'met' if run.converged else 'not met'} at "
        f"{t[-1]:.1f} s, within 1 mm / 0.1 deg from {settled:.1f} s, final {mm[-1]:.3f} mm {deg[-1]:.4f} deg"
    )

"""Does the paper's port-Hamiltonian model hold for an arm? Measured along the paper runs.

Two systems under the same law, ``u = u_ES + u_DI`` (gravity cancelled exactly
in both), from the same initial state:

* the paper's model, eq. (pH-manip) as its own ODE
  (:mod:`geoservo.dynamics.ph_ode`): a rigid body on SE(3) with the task-space
  mass ``Mt`` held constant (at the initial or at the target configuration),
  ``p_dot = p^x xi + u``;
* the arm: the xArm6 joint dynamics (pinocchio ABA, with the armature),
  ``M qdd + C qd + G = tau``, ``tau = G + J_b^T (u_ES + u_DI - J_b^-T G)``,
  whose task-space momentum ``p = J_b^-T M qd`` obeys
  ``p_dot = p^x xi + u + r`` with a residual ``r`` the paper's model leaves
  out (the rate of change of ``Mt(q)`` and the curvature of the arm's
  configuration manifold in task space).

Both are integrated with RK4 at 1 ms, the input held over each step. The
deviations reported: the pose difference along time and at the end, and
``r`` along the arm's own trajectory (``p_dot`` of the arm computed exactly:
ABA for ``qdd`` and a central difference of ``J_b^-T M`` along ``qd``).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from geoservo._types import FloatArray
from geoservo.control.gains import Gains
from geoservo.control.passivity import geometric_error, pose_control, shaped_potential
from geoservo.dynamics.ph_ode import (
    PortHamiltonianSystem,
    PortHamiltonianTrajectory,
    WrenchLaw,
    simulate,
)
from geoservo.dynamics.port_hamiltonian import PortHamiltonianState, gyroscopic_matrix
from geoservo.lie import SE3, SO3
from geoservo.robot.model import ArmModel, compute_terms, forward_kinematics


def pose_law(target: SE3, gains: Gains) -> WrenchLaw:
    """``u_ES + u_DI`` without the gravity wrench: ``-p^x xi - e(g, g*) - K_d xi``."""

    def law(t: float, state: PortHamiltonianState, xi: FloatArray) -> FloatArray:
        return np.asarray(
            -gyroscopic_matrix(state.momentum) @ xi
            - geometric_error(state.pose, target, gains)
            - gains.Kd @ xi,
            dtype=np.float64,
        )

    return law


def desired_energy_along(
    traj: PortHamiltonianTrajectory, system: PortHamiltonianSystem, target: SE3, gains: Gains
) -> FloatArray:
    """``H_d = 1/2 p^T Mt^-1 p + V_shaped(g, g*)`` (J) at every sample of an ODE run."""
    out = np.empty(len(traj.t))
    for k in range(len(traj.t)):
        p = traj.momentum(k)
        out[k] = 0.5 * float(p @ np.linalg.solve(system.Mt, p)) + shaped_potential(
            traj.pose(k), target, gains
        )
    return out


@dataclass(frozen=True)
class ArmRun:
    """The arm's closed loop sampled every step.

    Attributes:
        t: (N,) s.  q, qd: (N, 6).  poses: (N, 4, 4).
        momentum: (N, 6) ``p = J_b^-T M qd``.  xi: (N, 6) body twist.
        u: (N, 6) the non-gravity body wrench ``u_ES + u_DI - J_b^-T G`` held over the step.
        p_dot: (N, 6) the arm's exact ``dp/dt`` at each sample under that wrench.
        residual: (N, 6) ``p_dot - (p^x xi + u)``, what the paper's momentum equation misses.
    """

    t: FloatArray
    q: FloatArray
    qd: FloatArray
    poses: FloatArray
    momentum: FloatArray
    xi: FloatArray
    u: FloatArray
    p_dot: FloatArray
    residual: FloatArray


def _momentum_map(model: ArmModel, data: pin.Data, q: FloatArray) -> FloatArray:
    """``J_b^-T M`` (6x6) at ``q``: ``p = J_b^-T M qd``."""
    terms = compute_terms(model, data, q, np.zeros(6))
    return np.asarray(terms.J_b_inv.T @ terms.M, dtype=np.float64)


def arm_momentum_rate(
    model: ArmModel, data: pin.Data, q: FloatArray, qd: FloatArray, qdd: FloatArray
) -> FloatArray:
    """Exact ``d/dt (J_b^-T M qd)`` (6,): directional central difference of ``J_b^-T M``
    along ``qd`` (step 1e-6 s) plus ``J_b^-T M qdd``."""
    h = 1e-6
    dmap = (_momentum_map(model, data, q + h * qd) - _momentum_map(model, data, q - h * qd)) / (2 * h)
    return np.asarray(dmap @ qd + _momentum_map(model, data, q) @ qdd, dtype=np.float64)


def simulate_arm(
    model: ArmModel,
    q0: FloatArray,
    target: SE3,
    gains: Gains,
    duration: float,
    dt: float = 0.001,
) -> ArmRun:
    """The arm under the pose law (pinocchio ABA, RK4, torque held over each step)."""
    pm = model.pin_model
    data = model.create_data()
    aux = model.create_data()
    steps = round(duration / dt)
    q, qd = np.asarray(q0, dtype=np.float64).copy(), np.zeros(6)
    rows: dict[str, list[FloatArray]] = {k: [] for k in ("q", "qd", "T", "p", "xi", "u", "pd", "r")}

    def acc(qv: FloatArray, qdv: FloatArray, tau: FloatArray) -> FloatArray:
        return np.asarray(pin.aba(pm, data, qv, qdv, tau), dtype=np.float64).copy()

    for k in range(steps + 1):
        terms = compute_terms(model, data, q, qd)
        pc = pose_control(terms, target, gains)
        u_body = pc.u - terms.J_b_inv.T @ terms.gravity  # what the paper's model receives
        qdd = acc(q, qd, pc.tau)
        p_dot = arm_momentum_rate(model, aux, q, qd, qdd)
        rows["q"].append(q.copy())
        rows["qd"].append(qd.copy())
        rows["T"].append(terms.T_base_flange.matrix.copy())
        rows["p"].append(terms.momentum)
        rows["xi"].append(terms.xi)
        rows["u"].append(u_body)
        rows["pd"].append(p_dot)
        rows["r"].append(p_dot - gyroscopic_matrix(terms.momentum) @ terms.xi - u_body)
        if k == steps:
            break
        tau = pc.tau
        k1q, k1v = qd, qdd
        k2q, k2v = qd + 0.5 * dt * k1v, acc(q + 0.5 * dt * k1q, qd + 0.5 * dt * k1v, tau)
        k3q, k3v = qd + 0.5 * dt * k2v, acc(q + 0.5 * dt * k2q, qd + 0.5 * dt * k2v, tau)
        k4q, k4v = qd + dt * k3v, acc(q + dt * k3q, qd + dt * k3v, tau)
        q = q + dt / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q)
        qd = qd + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
    arr = {k: np.asarray(v) for k, v in rows.items()}
    return ArmRun(
        t=dt * np.arange(steps + 1, dtype=np.float64),
        q=arr["q"],
        qd=arr["qd"],
        poses=arr["T"],
        momentum=arr["p"],
        xi=arr["xi"],
        u=arr["u"],
        p_dot=arr["pd"],
        residual=arr["r"],
    )


def _pose_gap(a: FloatArray, b: FloatArray) -> tuple[float, float]:
    """(m, rad) between two 4x4 poses."""
    rel = SE3(a).inverse() @ SE3(b)
    return float(np.linalg.norm(rel.translation)), SO3(rel.rotation).angle()


def _settle_time(t: FloatArray, poses: Sequence[FloatArray], target: SE3, tol: float) -> float:
    """First time after which the position error stays below ``tol`` (m); NaN if never."""
    err = np.array([np.linalg.norm(p[:3, 3] - target.translation) for p in poses])
    above = np.flatnonzero(err >= tol)
    if above.size == 0:
        return 0.0
    if above[-1] == len(err) - 1:
        return float("nan")
    return float(t[above[-1] + 1])


@dataclass(frozen=True)
class ModelGap:
    """The paper's pH model against the arm on one initial pose.

    Attributes:
        name: the initial pose.
        frozen_at: "initial" or "target": where ``Mt`` of the pH model was taken.
        max_position_gap, max_rotation_gap: largest pose difference along time (m, rad).
        final_position_gap, final_rotation_gap: at the end (m, rad).
        arm_final_error, model_final_error: (m) each to the target at the end.
        arm_settle, model_settle: (s) when each is within 1 mm of the target for good.
        residual_rms: ``rms_t |r| / rms_t |p_dot|`` along the arm's run.
        residual_max: ``max_t |r| / max_t |p_dot|``.
        residual_ratio: per component, ``max_t |r_i| / max_t |p_dot_i|`` (6,).
    """

    name: str
    frozen_at: str
    max_position_gap: float
    max_rotation_gap: float
    final_position_gap: float
    final_rotation_gap: float
    arm_final_error: float
    model_final_error: float
    arm_settle: float
    model_settle: float
    residual_rms: float
    residual_max: float
    residual_ratio: FloatArray


def compare(
    model: ArmModel,
    name: str,
    q0: FloatArray,
    target_q: FloatArray,
    gains: Gains,
    duration: float = 8.0,
    dt: float = 0.001,
    arm_run: ArmRun | None = None,
) -> list[ModelGap]:
    """The pH model (``Mt`` frozen at the initial and at the target configuration) vs the arm."""
    data = model.create_data()
    target = forward_kinematics(model, data, target_q)
    arm = arm_run if arm_run is not None else simulate_arm(model, q0, target, gains, duration, dt)
    scale = np.abs(arm.p_dot).max(axis=0)
    rn, pn = np.linalg.norm(arm.residual, axis=1), np.linalg.norm(arm.p_dot, axis=1)
    out = []
    start = compute_terms(model, data, q0, np.zeros(6))
    for frozen_at, qm in (("initial", q0), ("target", target_q)):
        Mt = compute_terms(model, data, qm, np.zeros(6)).Mt
        system = PortHamiltonianSystem(Mt)
        traj = simulate(
            system,
            PortHamiltonianState(start.T_base_flange, np.zeros(6)),
            duration,
            dt,
            pose_law(target, gains),
        )
        gaps = np.array(
            [_pose_gap(arm.poses[k], traj.pose(k).matrix) for k in range(len(arm.t))]
        )
        fin = _pose_gap(arm.poses[-1], traj.pose(len(arm.t) - 1).matrix)
        model_poses = [traj.pose(k).matrix for k in range(len(traj.t))]
        out.append(
            ModelGap(
                name=name,
                frozen_at=frozen_at,
                max_position_gap=float(gaps[:, 0].max()),
                max_rotation_gap=float(gaps[:, 1].max()),
                final_position_gap=fin[0],
                final_rotation_gap=fin[1],
                arm_final_error=float(np.linalg.norm(arm.poses[-1][:3, 3] - target.translation)),
                model_final_error=float(
                    np.linalg.norm(model_poses[-1][:3, 3] - target.translation)
                ),
                arm_settle=_settle_time(arm.t, list(arm.poses), target, 1e-3),
                model_settle=_settle_time(traj.t, model_poses, target, 1e-3),
                residual_rms=float(np.sqrt(np.sum(rn**2) / np.sum(pn**2))),
                residual_max=float(rn.max() / pn.max()),
                residual_ratio=np.abs(arm.residual).max(axis=0) / np.maximum(scale, 1e-300),
            )
        )
    return out


def free_motion_ratio(
    model: ArmModel, q: FloatArray, qd: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Zero gravity, ``u = 0``: the arm's ``dp/dt`` and the model's ``p^x xi`` (6,) each.

    (ABA with ``tau = G`` cancels gravity exactly, so this is free motion.)
    """
    data = model.create_data()
    terms = compute_terms(model, data, q, qd)
    qdd = np.asarray(pin.aba(model.pin_model, data, q, qd, terms.gravity), dtype=np.float64)
    p_dot = arm_momentum_rate(model, model.create_data(), terms.q, terms.qd, qdd)
    return p_dot, gyroscopic_matrix(terms.momentum) @ terms.xi


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m geoservo.ph_vs_arm``: the table of the README (paper poses, default gains)."""
    from geoservo.scenario import load_scenario

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=8.0, help="s per run (default 8)")
    args = parser.parse_args(argv)
    scenario = load_scenario()
    model = ArmModel.build()
    gains = Gains()
    header = (
        "pose   Mt at    max gap mm  max gap deg  final gap mm  arm final mm  model final mm"
        "  arm 1mm s  model 1mm s  |r| rms  |r| max  worst component"
    )
    lines = [header, "-" * len(header)]
    for init in scenario.initial:
        arm = simulate_arm(
            model,
            np.asarray(init.q),
            forward_kinematics(model, model.create_data(), scenario.target_q),
            gains,
            args.duration,
        )
        for gap in compare(
            model, init.name, np.asarray(init.q), np.asarray(scenario.target_q), gains,
            args.duration, arm_run=arm,
        ):
            worst = int(np.argmax(gap.residual_ratio))
            lines.append(
                f"{gap.name:6s} {gap.frozen_at:8s} {1e3 * gap.max_position_gap:10.2f}"
                f"  {np.degrees(gap.max_rotation_gap):11.3f}  {1e3 * gap.final_position_gap:12.4f}"
                f"  {1e3 * gap.arm_final_error:12.4f}  {1e3 * gap.model_final_error:14.4f}"
                f"  {gap.arm_settle:9.2f}  {gap.model_settle:11.2f}  {gap.residual_rms:7.3f}"
                f"  {gap.residual_max:7.3f}  {'v' if worst < 3 else 'w'}"
                f"{'xyz'[worst % 3]} {gap.residual_ratio[worst]:.2f}"
            )
    # free motion at zero gravity (u = 0) from each initial pose, joint rates of 0.3 rad/s
    lines += ["", "free motion, zero gravity: arm dp/dt vs the model's p^x xi, per component"]
    rng = np.random.default_rng(0)
    for init in scenario.initial:
        qd = 0.3 * rng.choice([-1.0, 1.0], size=6)
        true, paper = free_motion_ratio(model, np.asarray(init.q), qd)
        i = int(np.argmax(np.abs(true - paper)))
        lines.append(
            f"{init.name:6s} |dp/dt - p^x xi| / |dp/dt| = "
            f"{np.linalg.norm(true - paper) / np.linalg.norm(true):.2f}; worst component "
            f"{'v' if i < 3 else 'w'}{'xyz'[i % 3]}: arm {true[i]:+.4f}, model {paper[i]:+.4f}"
        )
    import sys

    sys.stdout.write("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``geoservo bench``'s Franka rows: the law's cost and the 1 kHz callback against franky-sim.

- the law as the callback evaluates it (``compute_terms`` + ``ServoLaw.step`` on the FR3 of
  ``examples/fr3_square_hole.toml``: 7 joints, torque drive, integral action, null-space term),
  and its two parts, p50 / p99 / max against the callback's goal (p99 0.3 ms);
- against franky-sim (skipped where it cannot run): the loop's step and period with a zero
  torque (the loop's own cost: state, guard, write), with the law holding the arm where it is,
  and with the law while an OT solve runs in another thread of the process, and while it runs
  in the image worker process (:class:`~geoservo.image_worker.ProcessEstimator`, the servo's).

Each row's ``median_ms`` is the p50; ``p99_ms`` and ``max_ms`` beside it, the period's in
``period_*_ms`` (franky-sim runs its 1 ms cycle on the same machine: on a small one the two
compete for the cores, see docs/franka.md).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

#: The callback's budget: its p99 step, ms.
GOAL_P99_MS = 0.3
EXAMPLE = Path(__file__).resolve().parents[3] / "examples" / "fr3_square_hole.toml"


def _scenario() -> Any:
    from geoservo.scenario import load_scenario

    return load_scenario(EXAMPLE if EXAMPLE.is_file() else None)


def _percentiles(samples_ms: np.ndarray) -> dict[str, float]:
    p50, p99 = np.percentile(samples_ms, [50, 99])
    return {"median_ms": float(p50), "p99_ms": float(p99), "max_ms": float(samples_ms.max())}


def _timed(fn: Callable[[], object], n: int, warmup: int = 50) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    out = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t
    return _percentiles(1e3 * out)


def _row(name: str, stats: dict[str, float], peer: str, peer_ms: float, **more: Any) -> dict[str, Any]:
    return {
        "name": name,
        **stats,
        "peer": peer,
        "peer_median_ms": peer_ms,
        "ratio": peer_ms / stats["median_ms"],
        **more,
    }


def law_rows(repeats: int = 2000) -> list[dict[str, Any]]:
    """The law's cost on the FR3, in this process, no robot (p50 / p99 / max)."""
    from geoservo.control.servo_law import LawState
    from geoservo.hardware.franka_servo import franka_law
    from geoservo.pipeline import build_controller
    from geoservo.robot.model import compute_terms, forward_kinematics

    scenario = _scenario()
    controller = build_controller(scenario)
    model = controller.model
    if model.nq != 7:
        return [{"name": "FR3 law step", "skipped": "the FR3 example scenario is not available"}]
    law = franka_law(controller.law, model)
    data = model.create_data()
    q = np.asarray(scenario.initial[0].q, dtype=np.float64)
    qd = np.full(model.nq, 0.05)
    target = forward_kinematics(model, model.create_data(), np.asarray(scenario.target_q))
    state = LawState()
    terms = compute_terms(model, data, q, qd, coriolis=law.uses_integral)
    goal = f"the callback's goal (p99 {GOAL_P99_MS} ms)"

    def full() -> object:
        return law.step(compute_terms(model, data, q, qd, coriolis=law.uses_integral), target, state)

    data2 = model.create_data()
    today = _timed(lambda: compute_terms(model, data, q, qd, coriolis=law.uses_integral), repeats)
    proposal = _timed(lambda: proposed_terms(model, data2, q, qd, coriolis=law.uses_integral), repeats)
    gap = _largest_difference(terms, proposed_terms(model, data2, q, qd, coriolis=law.uses_integral))
    return [
        _row(
            "FR3 law: compute_terms + ServoLaw.step (7 joints, torque, integral, null space)",
            _timed(full, repeats),
            goal,
            GOAL_P99_MS,
        ),
        _row("  of it: compute_terms (FK, J_b, M, G, inverses, C_t)", today, goal, GOAL_P99_MS),
        _row(
            "  of it: ServoLaw.step",
            _timed(lambda: law.step(terms, target, state), repeats),
            goal,
            GOAL_P99_MS,
        ),
        _row(
            "  proposal: compute_terms in fewer passes (franka_bench.proposed_terms)",
            proposal,
            "today's compute_terms",
            today["median_ms"],
            largest_difference=gap,
        ),
    ]


def proposed_terms(model: Any, data: Any, q: Any, qd: Any, coriolis: bool = False) -> Any:
    """A proposal for ``geoservo.robot.model.compute_terms`` on a redundant arm (not used by the
    servo: measured here against today's, which the model's owner keeps): the same
    :class:`~geoservo.robot.model.ArmTerms` (to 1e-13) with fewer passes.

    - one kinematics pass: ``computeJointJacobiansTimeVariation`` fills the joint Jacobians and
      their time variation together (``C_t``'s ``J_dot``), the flange frame alone updated;
    - ``M^-1`` from pinocchio (``computeMinverse``) instead of ``inv(M)`` and a second
      ``solve(M, J^T)`` in ``inverse_task_space_mass``;
    - ``J M^-1 J^T`` computed once: it is ``Mt_inv``; ``Mt`` is its inverse, ``Jbar = M^-1 J^T Mt``;
    - one SVD (the pseudo-inverse's) gives ``sigma_min`` too.
    """
    import pinocchio as pin

    from geoservo.lie import SE3
    from geoservo.robot.model import ArmTerms, _damping

    pm, fid, n = model.pin_model, model.flange_id, model.nq
    qv = np.asarray(q, dtype=np.float64).reshape(n)
    qdv = np.asarray(qd, dtype=np.float64).reshape(n)
    if coriolis:
        pin.computeJointJacobiansTimeVariation(pm, data, qv, qdv)
    else:
        pin.computeJointJacobians(pm, data, qv)
    pin.updateFramePlacement(pm, data, fid)
    J = pin.getFrameJacobian(pm, data, fid, pin.ReferenceFrame.LOCAL)
    T = SE3(data.oMf[fid].homogeneous)
    M = pin.crba(pm, data, qv)
    M = np.triu(M) + np.triu(M, 1).T
    Minv = pin.computeMinverse(pm, data, qv)
    Minv = np.triu(Minv) + np.triu(Minv, 1).T
    G = pin.computeGeneralizedGravity(pm, data, qv).copy()
    U, sv, Vt = np.linalg.svd(J, full_matrices=False)
    s_min = float(sv[-1])
    lam2 = _damping(s_min, 0.02, 0.05)
    MinvJT = Minv @ J.T
    Mt_inv = J @ MinvJT
    Mt_inv = 0.5 * (Mt_inv + Mt_inv.T)
    A = Mt_inv + lam2 * (float(np.trace(Minv)) / n) * np.eye(6) if lam2 > 0 else Mt_inv
    Mt = np.linalg.inv(A)
    Mt = 0.5 * (Mt + Mt.T)
    Jbar = MinvJT @ Mt
    C_t = None
    if coriolis:
        C = pin.computeCoriolisMatrix(pm, data, qv, qdv)
        J_dot = pin.getFrameJacobianTimeVariation(pm, data, fid, pin.ReferenceFrame.LOCAL)
        C_t = Jbar.T @ (C - M @ Jbar @ J_dot) @ Jbar
    return ArmTerms(
        q=qv, qd=qdv, T_base_flange=T, J_b=J, J_b_inv=Jbar, M=M, Mt=Mt, Mt_inv=Mt_inv, gravity=G,
        xi=J @ qdv, momentum=Jbar.T @ (M @ qdv), sigma_min=s_min,
        manipulability=float(np.sqrt(max(np.linalg.det(J @ J.T), 0.0))), C_t=C_t,
        J_b_pinv=(Vt.T * (sv / (sv * sv + lam2))) @ U.T,
    )  # fmt: skip


def _largest_difference(a: Any, b: Any) -> float:
    """The largest entry-wise difference of two :class:`~geoservo.robot.model.ArmTerms`."""
    diffs = [float(np.abs(a.T_base_flange.matrix - b.T_base_flange.matrix).max())]
    for k in ("J_b", "J_b_inv", "M", "Mt", "Mt_inv", "gravity", "xi", "momentum", "C_t", "J_b_pinv"):
        x, y = getattr(a, k), getattr(b, k)
        if x is not None and y is not None:
            diffs.append(float(np.abs(np.asarray(x) - np.asarray(y)).max()))
    return max(diffs)


def _ot_job(scenario: Any) -> tuple[Any, Any]:
    """An image term and one frame's job on the FR3 scene (a hybrid teaching, the plate moved)."""
    from dataclasses import replace

    from geoservo.lie import SE3
    from geoservo.pipeline import build_controller, teach_in_simulator
    from geoservo.sim.simulator import Simulator

    hybrid = replace(scenario, controller=replace(scenario.controller, mode="hybrid"))
    controller = build_controller(hybrid)
    sim = Simulator(hybrid.plant, hybrid.camera, hybrid.scene)
    try:
        teaching = teach_in_simulator(sim, hybrid, controller.model)
        assert teaching.T_base_feature is not None
        sim.set_feature_pose(
            SE3.from_xyz_rpy([0.008, -0.005, 0.004], [0.0, 0.01, 0.02]) @ teaching.T_base_feature
        )
        depth = sim.render_depth()
    finally:
        sim.close()
    term = controller.image_term(teaching)
    assert term is not None
    job = term.job(depth, hybrid.camera.intrinsics, teaching.T_base_flange)
    return term, job


def _loop_row(name: str, loop: Any, peer: str, peer_ms: float, **more: Any) -> dict[str, Any]:
    s = loop.summary()
    step, period = s["step_ms"], s["period_ms"]
    stats = {"median_ms": step["p50"], "p99_ms": step["p99"], "max_ms": step["max"]}
    return _row(
        name,
        stats,
        peer,
        peer_ms,
        period_p50_ms=period["p50"],
        period_p99_ms=period["p99"],
        period_max_ms=period["max"],
        cycles=s["cycles"],
        step_overruns=s["step_overruns"],
        period_overruns=s["period_overruns"],
        missed_robot_cycles=s["missed_robot_cycles"],
        **more,
    )


def callback_rows(cycles: int = 3000) -> list[dict[str, Any]]:
    """The loop against franky-sim (started here, for these rows): zero torque, the law, the law
    beside an OT solve on a thread and in the worker process."""
    from geoservo.hardware.franka import FrankaBackend, FrankaConfig
    from geoservo.hardware.franka_loop import LoopSettings
    from geoservo.hardware.franka_servo import LawController, franka_law
    from geoservo.hardware.franka_sim import franky_sim, unavailable
    from geoservo.image_worker import ProcessEstimator
    from geoservo.pipeline import build_controller
    from geoservo.robot.model import forward_kinematics

    name = "Franka 1 kHz callback against franky-sim"
    why = unavailable()
    if why is not None:
        return [{"name": name, "skipped": why}]
    scenario = _scenario()
    controller = build_controller(scenario)
    model = controller.model
    if model.nq != 7:
        return [{"name": name, "skipped": "the FR3 example scenario is not available"}]
    law = franka_law(controller.law, model)
    term, job = _ot_job(scenario)
    goal = f"the callback's goal (p99 {GOAL_P99_MS} ms)"
    rows: list[dict[str, Any]] = []
    settings = LoopSettings(max_cycles=cycles)
    with franky_sim() as host, FrankaBackend(FrankaConfig(host)) as backend:

        def run(ctl: Any) -> Any:
            loop = backend.run(ctl, settings)
            loop.wait(cycles / 100 + 30)
            loop.join()
            loop.check()
            return loop

        def law_controller() -> LawController:
            q = backend.read_state().q
            target = forward_kinematics(model, model.create_data(), q)  # hold the arm where it is
            ctl = LawController(model, law, target)
            ctl.warm_up(backend.robot.read_once())
            return ctl

        rows.append(
            _loop_row(
                f"{name}: zero torque (state, guard, write)", run(lambda s: np.zeros(7)), goal, GOAL_P99_MS
            )
        )
        rows.append(_loop_row(f"{name}: the law", run(law_controller()), goal, GOAL_P99_MS))
        stop = threading.Event()
        solves = [0]

        def solver() -> None:
            while not stop.is_set():
                term.solve(job)
                solves[0] += 1

        ctl = law_controller()
        thread = threading.Thread(target=solver, name="bench-ot", daemon=True)
        thread.start()
        try:
            loop = run(ctl)
        finally:
            stop.set()
            thread.join()
        rows.append(
            _loop_row(f"{name}: the law, OT solving on a thread", loop, goal, GOAL_P99_MS, solves=solves[0])
        )
        estimator = ProcessEstimator(term)
        ctl = law_controller()
        try:
            feeder_stop = threading.Event()

            def feeder() -> None:  # a frame every 33 ms, the results applied as the servo does
                while not feeder_stop.wait(1 / 30):
                    estimator.submit(job, time.monotonic())
                    estimator.poll(time.monotonic())

            f = threading.Thread(target=feeder, name="bench-feeder", daemon=True)
            f.start()
            try:
                loop = run(ctl)
            finally:
                feeder_stop.set()
                f.join()
            solved = estimator.stats.solved
        finally:
            estimator.close()
        rows.append(
            _loop_row(f"{name}: the law, OT in the worker process", loop, goal, GOAL_P99_MS, solves=solved)
        )
    return rows


def franka_rows(repeats: int = 200, quick: bool = False) -> list[dict[str, Any]]:
    """All the Franka rows (``geoservo bench``)."""
    n = max(200, 10 * repeats)
    rows = law_rows(n)
    try:
        rows.extend(callback_rows(1000 if quick else 3000))
    except Exception as exc:  # the simulator could not run here: the law rows still stand
        log.warning("bench: the Franka callback rows failed: %s", exc)
        rows.append(
            {"name": "Franka 1 kHz callback against franky-sim", "skipped": f"{type(exc).__name__}: {exc}"}
        )
    return rows


__all__ = ["GOAL_P99_MS", "callback_rows", "franka_rows", "law_rows"]

"""``geoservo bench``: medians of the loop's parts, each beside a peer from the same run.

* controller step: ``compute_terms`` (pinocchio) + the pose law, against the
  same quantities computed with the paper's product-of-exponentials in numpy
  (the authors' approach) as the peer;
* one simulator control period (servo step incl. MuJoCo RK4 physics);
* one 640x480 depth render (MuJoCo EGL) and one camera-rate frame of the loop;
* the compute of one hybrid step on a camera frame (image estimate + law), on the
  paper scene and on the twin of the real target frame (``[scene] from_depth``,
  skipped where ``../shared/reference`` is absent);
* the transport solvers against POT, when ``geoservo.transport.bench`` is present;
* the Franka: the FR3 law's cost, and libfranka's 1 kHz callback against franky-sim (zero
  torque, the law, the law beside an OT solve on a thread and in the worker process;
  :mod:`geoservo.hardware.franka_bench`), p50 / p99 / max.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


def _median_ms(fn: Callable[[], object], repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t)
    return 1e3 * float(np.median(samples))


def run_benchmarks(repeats: int = 200, quick: bool = False) -> list[dict[str, Any]]:
    """Run all benchmarks; returns rows with ``name``, ``median_ms``, ``peer``, ``ratio``."""
    from geoservo.control.servo_law import LawState, ServoLaw
    from geoservo.lie import SE3
    from geoservo.robot.model import (
        ArmModel,
        compute_terms,
        damped_inverse,
        default_urdf_path,
        forward_kinematics,
    )
    from geoservo.robot.poe import ProductOfExponentials
    from geoservo.scenario import load_scenario
    from geoservo.sim.simulator import Simulator

    if quick:
        repeats = max(10, repeats // 10)
    scenario = load_scenario()
    model = ArmModel.build()
    data = model.create_data()
    q = np.asarray(scenario.initial[0].q)
    qd = np.full(6, 0.1)
    target = forward_kinematics(model, data, np.asarray(scenario.target_q))
    law = ServoLaw(effort_limits=model.effort_limits)
    state = LawState()
    poe = ProductOfExponentials.from_urdf(default_urdf_path())

    def controller_step() -> None:
        terms = compute_terms(model, data, q, qd, coriolis=law.uses_integral)
        law.step(terms, target, state)

    def poe_kinematics() -> None:
        g = poe.forward_kinematics(q)
        J = poe.body_jacobian(q)
        damped_inverse(J)
        SE3(g.matrix)

    rows: list[dict[str, Any]] = []
    ours = _median_ms(controller_step, repeats)
    peer = _median_ms(poe_kinematics, repeats)
    rows.append(
        row(
            "controller step (pinocchio terms + pose law)",
            ours,
            "PoE FK + J_b + damped inverse only, numpy",
            peer,
        )
    )
    sim = Simulator()
    sim.reset(q)
    tau = np.zeros(6)

    def sim_period() -> None:
        js = sim.joint_state()
        terms = compute_terms(model, data, js.q, js.qd, coriolis=law.uses_integral)
        cmd, _ = law.step(terms, target, state)
        sim.set_torque(cmd.tau)
        sim.advance(sim.model.opt.timestep)

    def physics_only() -> None:
        sim.set_torque(tau)
        sim.advance(sim.model.opt.timestep)

    ours = _median_ms(sim_period, repeats)
    peer = _median_ms(physics_only, repeats)
    rows.append(
        row("simulator servo period (1 ms: state + law + RK4 step)", ours, "MuJoCo RK4 step alone", peer)
    )
    n_render = max(5, repeats // 10)
    render = _median_ms(sim.render_depth, n_render)
    rows.append(row("depth render 640x480 (MuJoCo EGL)", render, "one 30 Hz camera period", 1e3 / 30))
    period_steps = 33

    def camera_period() -> None:
        sim.render_depth()
        for _ in range(period_steps):
            sim_period()

    sim_ms = _median_ms(camera_period, max(3, repeats // 40), warmup=1)
    rows.append(
        row(
            "one camera period of simulation (render + 33 servo periods)",
            sim_ms,
            "real time (33.3 ms)",
            1e3 / 30,
        )
    )
    rows.extend(_image_term_rows(sim, scenario, model, target, law, repeats))
    sim.close()
    try:
        from geoservo.transport.bench import run_transport_benchmarks
    except ImportError:
        log.info("transport benchmarks not available")
    else:
        rows.extend(run_transport_benchmarks(repeats=max(3, repeats // 40), quick=quick))
    from geoservo.hardware.franka_bench import franka_rows

    rows.extend(franka_rows(repeats=repeats, quick=quick))
    return rows


def _hybrid_frames(sim: Any, scenario: Any, model: Any) -> tuple[Any, Any, list[np.ndarray]]:
    """Teach ``scenario`` in hybrid mode, then render 24 frames of a smooth feature motion.

    The motion (1 cm, 1.2 deg over 24 frames at 30 Hz) is what consecutive camera
    frames of the servo look like: each solve is warm-started from the previous one.
    Returns the hybrid scenario, the teaching and the frames (m).
    """
    from dataclasses import replace

    from geoservo.experiment import teach
    from geoservo.lie import SE3

    hybrid = replace(scenario, controller=replace(scenario.controller, mode="hybrid"))
    taught = teach(sim, hybrid, model)
    assert taught.T_base_feature is not None
    D = SE3.from_xyz_rpy([0.008, -0.005, 0.004], [0.0, 0.01, 0.02])
    n_frames = 24
    frames = []
    for i in range(n_frames):
        sim.set_feature_pose(SE3.exp(D.log() * (i + 1) / n_frames) @ taught.T_base_feature)
        frames.append(sim.render_depth())
    sim.set_feature_pose(taught.T_base_feature)
    return hybrid, taught, frames


def _camera_compute_ms(
    hybrid: Any, taught: Any, frames: list[np.ndarray], model: Any, target: Any, law: Any, repeats: int
) -> float:
    """Median compute (ms) of one hybrid every_frame step on a camera frame: image estimate + law."""
    from geoservo.control.servo_law import LawState
    from geoservo.pipeline import build_controller
    from geoservo.robot.model import compute_terms

    intr = hybrid.camera.intrinsics
    data = model.create_data()
    term = build_controller(hybrid).image_term(taught)
    assert term is not None
    q = np.asarray(hybrid.target_q)
    n_frames = len(frames)
    counter = [0]

    def camera_step() -> None:
        i = counter[0] % (2 * n_frames - 2)
        frame = frames[i if i < n_frames else 2 * n_frames - 2 - i]  # back and forth
        counter[0] += 1
        terms = compute_terms(model, data, q, np.zeros(6), coriolis=law.uses_integral)
        term.on_frame(frame, intr, terms.T_base_flange)
        law.step(terms, target, LawState(), term.wrench(terms, law.gains))

    return _median_ms(camera_step, max(2 * n_frames, repeats // 4))


def row(name: str, ours: float, peer: str, peer_ms: float, **more: Any) -> dict[str, Any]:
    """One benchmark row: our median against a peer's, with their ratio (> 1: we are faster)."""
    return {
        "name": name,
        "median_ms": ours,
        "peer": peer,
        "peer_median_ms": peer_ms,
        "ratio": peer_ms / ours,
        **more,
    }


def reference_frame() -> Path | None:
    """``../shared/reference/target_square_hole.npz`` beside the working folder or the source tree."""
    here = Path(__file__).resolve()
    for root in (Path.cwd(), *here.parents[2:3]):
        candidate = root.parent / "shared" / "reference" / "target_square_hole.npz"
        if candidate.is_file():
            return candidate
    return None


def _image_term_rows(
    sim: Any, scenario: Any, model: Any, target: Any, law: Any, repeats: int
) -> list[dict[str, Any]]:
    """The hybrid step on a camera frame (paper scene and twin) and the cold (init) solve."""
    from geoservo.pipeline import build_controller

    hybrid, taught, frames = _hybrid_frames(sim, scenario, model)
    ours = _camera_compute_ms(hybrid, taught, frames, model, target, law, repeats)
    intr = hybrid.camera.intrinsics
    n = max(2 * len(frames), repeats // 4)
    cold_iters: list[int] = []
    controller = build_controller(hybrid)

    def cold() -> None:
        fresh = controller.image_term(taught)
        assert fresh is not None
        info = fresh.on_frame(frames[-1], intr, taught.T_base_flange)
        cold_iters.append(info.iterations)

    cold_ms = _median_ms(cold, max(3, n // 3), warmup=1)
    return [
        row(
            "hybrid control step on a camera frame (every_frame, warm)",
            ours,
            "the paper's loop (300 ms, quoted)",
            300.0,
        ),
        _twin_row(scenario, model, law, repeats),
        row(
            "initial OT solve (mode init: cold, incl. calibration)",
            cold_ms,
            "the paper's loop (300 ms, quoted)",
            300.0,
            iterations=int(np.median(cold_iters)) if cold_iters else 0,
        ),
    ]


def _twin_row(scenario: Any, model: Any, law: Any, repeats: int) -> dict[str, Any]:
    """The same hybrid step on the twin of the real target frame (skipped without the data)."""
    from dataclasses import replace

    from geoservo.robot.model import forward_kinematics
    from geoservo.scenario import depth_scene
    from geoservo.sim.simulator import Simulator

    name = "hybrid control step on a camera frame, twin of the real target"
    path = reference_frame()
    if path is None:
        log.warning("bench: ../shared/reference/target_square_hole.npz not found; twin row skipped")
        return {"name": name, "skipped": "reference data not found (../shared/reference)"}
    twin = depth_scene(str(path), scenario.camera, Path.cwd())
    assert twin.q is not None
    s = replace(
        scenario, target_q=tuple(float(x) for x in twin.q), scene=replace(scenario.scene, from_depth=twin)
    )
    target = forward_kinematics(model, model.create_data(), twin.q)
    sim = Simulator(s.plant, s.camera, s.scene)
    try:
        hybrid, taught, frames = _hybrid_frames(sim, s, model)
        ours = _camera_compute_ms(hybrid, taught, frames, model, target, law, repeats)
    finally:
        sim.close()
    return row(name, ours, "the paper's loop (300 ms, quoted)", 300.0)


_MAIN_MS = ("median_ms", "peer_median_ms")


def format_bench(rows: list[dict[str, Any]]) -> str:
    lines = [f"{'benchmark':<62} {'median ms':>10} {'peer ms':>10} {'peer/ours':>9}  peer"]
    for r in rows:
        if "skipped" in r:
            lines.append(f"{r['name']:<62} {'-':>10} {'-':>10} {'-':>9}  skipped: {r['skipped']}")
            continue
        lines.append(
            f"{r['name']:<62} {r['median_ms']:>10.3f} {r.get('peer_median_ms', float('nan')):>10.3f} "
            f"{r.get('ratio', float('nan')):>9.2f}  {r.get('peer', '')}"
        )
        more = [f"{k} {v:.3f}" for k, v in r.items() if k.endswith("_ms") and k not in _MAIN_MS]
        if more:
            lines.append(f"{'':<4}{', '.join(more)}")
    return "\n".join(lines)

"""The image term off the control thread: when results are applied, what is dropped, which thread solves."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from geoservo.camera_model import CameraIntrinsics
from geoservo.hardware.interfaces import DepthFrame
from geoservo.image_term import FrameJob, FrameSolution, ImageFrameInfo
from geoservo.image_worker import FrameReader, ScheduledEstimator, ThreadedEstimator
from geoservo.lie import SE3

K = CameraIntrinsics(fx=300.0, fy=300.0, cx=15.5, cy=11.5, width=32, height=24, min_range=0.1, max_range=2.0)


class CountingTerm:
    """A stand-in image term: ``solve`` takes ``cost_s`` of wall time, ``apply`` logs the order."""

    def __init__(self, cost_s: float = 0.0, fail_on: int | None = None) -> None:
        self.cost_s = cost_s
        self.fail_on = fail_on
        self.solved: list[int] = []
        self.applied: list[int] = []
        self.threads: list[int] = []

    def job(self, k: int) -> FrameJob:
        depth = np.full((24, 32), float(k))
        return FrameJob(depth, K, SE3.identity(), None, None, None)

    def solve(self, job: FrameJob) -> FrameSolution:
        k = int(job.depth_m[0, 0])
        if k == self.fail_on:
            raise RuntimeError(f"solve {k} failed")
        self.threads.append(threading.get_ident())
        time.sleep(self.cost_s)
        self.solved.append(k)
        return FrameSolution(job, None, 1e3 * self.cost_s)

    def apply(self, solution: FrameSolution) -> ImageFrameInfo:
        self.applied.append(int(solution.job.depth_m[0, 0]))
        return ImageFrameInfo(ot_ms=solution.ms, ran=True)


def test_scheduled_results_wait_for_latency_and_compute_in_simulated_time() -> None:
    term = CountingTerm()
    est = ScheduledEstimator(term, frame_latency_s=0.010, compute_s=0.020)  # type: ignore[arg-type]
    est.submit(term.job(1), t_frame=1.000)
    assert est.poll(1.029) is None  # 10 ms latency + 20 ms solve: not before 1.030
    info = est.poll(1.030)
    assert info is not None and term.applied == [1]
    assert est.stats.latency_s == [pytest.approx(0.030)]


def test_scheduled_one_solve_at_a_time_the_newest_frame_waits() -> None:
    """Frames at 30 Hz, 50 ms per solve: the worker falls behind, older waiting frames are dropped."""
    term = CountingTerm()
    est = ScheduledEstimator(term, compute_s=0.050)  # type: ignore[arg-type]
    t = 0.0
    for k in range(6):
        t = k / 30.0
        est.submit(term.job(k), t)
        est.poll(t)
    while est.poll(t) is None and t < 1.0:
        t += 0.001
    # frame 0 solved first; 1 waited and was replaced by 2 ...; each solve starts when the last ended
    assert term.applied[0] == 0 and est.stats.replaced >= 2
    assert est.stats.solved == len(term.solved) < 6
    assert all(b > a for a, b in zip(term.applied, term.applied[1:], strict=False))


def test_scheduled_measured_compute_is_the_wall_time() -> None:
    term = CountingTerm(cost_s=0.02)
    est = ScheduledEstimator(term)  # type: ignore[arg-type]
    est.submit(term.job(1), 0.0)
    assert est.poll(0.005) is None  # the solve took >= 20 ms of wall time: not ready at 5 ms
    assert est.poll(1.0) is not None


def test_threaded_solves_off_the_calling_thread_and_never_blocks() -> None:
    term = CountingTerm(cost_s=0.05)
    est = ThreadedEstimator(term)  # type: ignore[arg-type]
    try:
        t0 = time.perf_counter()
        est.submit(term.job(1), 0.0)
        est.submit(term.job(2), 0.0)
        assert est.poll(0.0) is None
        assert time.perf_counter() - t0 < 0.04  # submit and poll returned before a solve could end
        deadline = time.monotonic() + 2.0
        while 2 not in term.applied and time.monotonic() < deadline:
            est.poll(0.1)
            time.sleep(0.005)
        # frame 1 was solved, or replaced in the slot by frame 2 before the thread took it
        assert term.applied in ([1, 2], [2]) and len(term.applied) + est.stats.replaced == 2
        assert threading.get_ident() not in term.threads
        assert est.stats.threads == set(term.threads)
    finally:
        est.close()


def test_threaded_solve_error_is_raised_in_the_control_thread() -> None:
    term = CountingTerm(fail_on=3)
    est = ThreadedEstimator(term)  # type: ignore[arg-type]
    try:
        est.submit(term.job(3), 0.0)
        deadline = time.monotonic() + 2.0
        with pytest.raises(RuntimeError, match="solve 3 failed"):
            while time.monotonic() < deadline:
                est.poll(0.0)
                time.sleep(0.005)
    finally:
        est.close()


class FlakyCamera:
    intrinsics = K

    def __init__(self, frames: int) -> None:
        self.frames = frames
        self.n = 0

    def read_depth(self) -> DepthFrame:
        self.n += 1
        if self.n > self.frames:
            raise TimeoutError(f"no frame within 100 ms after frame {self.frames}")
        return DepthFrame(float(self.n), np.zeros((24, 32)), K, self.n)


def test_frame_reader_hands_over_new_frames_and_the_cameras_error() -> None:
    reader = FrameReader(FlakyCamera(3), period_s=0.01).start()  # type: ignore[arg-type]
    try:
        seen: list[int] = []
        deadline = time.monotonic() + 2.0
        with pytest.raises(TimeoutError, match="after frame 3"):
            while time.monotonic() < deadline:
                f = reader.take()
                if f is not None:
                    seen.append(f.index)
                time.sleep(0.002)
        assert seen and seen == sorted(set(seen)) and seen[-1] <= 3
        assert reader.take() is None  # each frame is handed over once
    finally:
        reader.close()


@pytest.mark.slow
def test_a_simulated_hybrid_run_charges_the_solve_in_simulated_time(tmp_path: Path) -> None:
    """`geoservo run` in hybrid mode (the disturbance scenario, from the taught pose, the feature
    moved): every applied estimate is at least the frame latency plus the
    compute time old, and with compute charged the run differs from a free OT."""
    import json

    from geoservo.cli import main

    scenarios = Path(__file__).resolve().parents[1] / "src/geoservo/scenarios"
    base = (scenarios / "disturbance.toml").read_text().replace("max_time = 20.0", "max_time = 0.6")
    outs: dict[str, Any] = {}
    settings = (("free", "image_compute = 0.0\n"), ("slow", "frame_latency = 0.02\nimage_compute = 0.05\n"))
    for name, extra in settings:
        scenario = tmp_path / f"{name}.toml"
        scenario.write_text(base.replace("[controller]\n", "[controller]\n" + extra, 1))
        out = tmp_path / name
        assert main(["run", "--scenario", str(scenario), "--pose", "taught", "--out", str(out), "-q",
                     "--no-figures"]) in (0, 1)  # fmt: skip
        outs[name] = json.loads((out / "summary.json").read_text())["runs"][0]
        with np.load(out / "trajectories.npz") as traj:
            outs[name + "_latency"] = traj["taught_image_latency_ms"]
    assert outs["free"]["image"]["latency_ms_max"] == pytest.approx(0.0, abs=1e-6)
    lat = outs["slow_latency"][np.isfinite(outs["slow_latency"])]
    assert lat.size and lat.min() >= 70.0 - 1e-6  # 20 ms latency + 50 ms solve
    assert outs["slow"]["image"]["on_control_thread"] is True  # simulated: solved in the loop, charged
    assert outs["slow"]["final_position_error_m"] != outs["free"]["final_position_error_m"]


def test_the_process_estimator_gives_the_same_estimate_as_a_solve_here() -> None:
    """A real image term (the disturbance scenario's taught view, then a frame from pose2):
    solved in the worker process, applied here, the estimate equals the in-process one."""
    import os

    from geoservo.image_worker import ProcessEstimator
    from geoservo.pipeline import build_controller, teach_in_simulator
    from geoservo.scenario import load_scenario
    from geoservo.sim.simulator import Simulator

    os.environ.setdefault("MUJOCO_GL", "egl")
    scenario = load_scenario("disturbance")
    controller = build_controller(scenario)
    sim = Simulator(scenario.plant, scenario.camera, scenario.scene)
    try:
        teaching = teach_in_simulator(sim, scenario, controller.model)
        here, there = controller.image_term(teaching), controller.image_term(teaching)
        assert here is not None and there is not None
        depth = sim.render_depth()  # the taught view with the feature moved (the scenario's disturbance)
        T = sim.flange_pose()
    finally:
        sim.close()
    K = scenario.camera.intrinsics
    job_here, job_there = here.job(depth, K, T), there.job(depth, K, T)
    assert job_here is not None and job_there is not None
    expected = here.apply(here.solve(job_here))
    est = ProcessEstimator(there)
    try:
        est.submit(job_there, 0.0)
        deadline = time.monotonic() + 60.0
        info = None
        while info is None and time.monotonic() < deadline:
            info = est.poll(1.0)
            time.sleep(0.01)
    finally:
        est.close()
    assert info is not None and info.accepted == expected.accepted and info.ran
    assert est.stats.worker == "process" and est.stats.solved == 1
    assert threading.get_ident() not in (est.stats.threads or set())
    assert here.estimate is not None and there.estimate is not None
    np.testing.assert_allclose(there.estimate.matrix, here.estimate.matrix, atol=1e-6)  # float32 depth

"""Algorithm 1, the servo loop, written once against the hardware interfaces.

Two clocks (docs/equations.md section 4): the pose law runs on joint state at the servo rate;
depth frames (and, with the image term, the OT update) come at the camera
rate. On each camera frame the loop records one row of the trajectory; the
loop time of a row is the wall time of reading the depth frame, updating the
image term and computing the command (what the paper reports as 300 ms),
recorded with its two parts: reading (or rendering) the depth frame, and the
compute (arm terms, image estimate and law).
The loop stops when the paper's distance and the plain errors are all below
their tolerances (Algorithm 1), or at ``max_time``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from geoservo._types import FloatArray
from geoservo.control.passivity import shaped_potential
from geoservo.control.servo_law import Command, LawState, ServoLaw
from geoservo.dynamics.port_hamiltonian import hamiltonian
from geoservo.hardware.interfaces import Arm, DepthCamera, DepthFrame
from geoservo.image_term import ImageFrameInfo
from geoservo.image_worker import Estimator, EstimatorStats, FrameReader, ScheduledEstimator
from geoservo.lie import SE3
from geoservo.metrics import PoseDistance, pose_distance
from geoservo.robot.model import ArmModel, ArmTerms, compute_terms, potential_energy

if TYPE_CHECKING:
    from geoservo.camera_model import CameraIntrinsics
    from geoservo.image_term import ImageTerm

log = logging.getLogger(__name__)


class Pacer(Protocol):
    """Keeps the loop's period: the simulator advances time, hardware sleeps."""

    def now(self) -> float: ...

    def wait(self, duration: float) -> None: ...


class RealTimePacer:
    """Sleeps to hold a period on the wall clock."""

    def __init__(self) -> None:
        self._next: float | None = None

    def now(self) -> float:
        return time.monotonic()

    def wait(self, duration: float) -> None:
        t = time.monotonic()
        self._next = t + duration if self._next is None else self._next + duration
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            self._next = time.monotonic()


@dataclass(frozen=True)
class RunSettings:
    """The stop rule and snapshots of a run: the scenario's ``[run]`` table.

    A run converges when the paper's distance ``d < tol_geodesic`` (Algorithm 1)
    and the plain position and rotation errors are below their tolerances.

    Attributes:
        max_time: stop after this many seconds (s).
        tol_geodesic: tolerance on the paper's distance ``d``.
        tol_position: position tolerance (m).
        tol_rotation_deg: rotation tolerance (deg).
        snapshot_steps: camera-frame indices whose depth images are kept.
    """

    max_time: float = 30.0
    tol_geodesic: float = 0.2
    tol_position: float = 0.0005
    tol_rotation_deg: float = 0.05
    snapshot_steps: tuple[int, ...] = (0, 25, 50, 75, 100)

    def converged(self, dist: PoseDistance) -> bool:
        return (
            dist.geodesic < self.tol_geodesic
            and dist.position_error < self.tol_position
            and np.degrees(dist.rotation_error) < self.tol_rotation_deg
        )

    def within(self, position: float, rotation: float) -> bool:
        """Position (m) and rotation (rad) within the plain tolerances."""
        return position < self.tol_position and np.degrees(rotation) < self.tol_rotation_deg


@dataclass(frozen=True)
class LoopSettings:
    """Rates and stop rule of one servo run (built from a scenario by
    :func:`geoservo.pipeline.loop_settings`: the defaults live in its settings).

    Attributes:
        servo_rate_hz: pose-law rate, Hz.
        camera_rate_hz: depth-frame rate, Hz.
        stop: the stop rule and snapshots.
    """

    servo_rate_hz: float
    camera_rate_hz: float
    stop: RunSettings = field(default_factory=RunSettings)


@dataclass
class RunLog:
    """Per-camera-frame trajectory of one run (lists, turned into arrays by :meth:`arrays`)."""

    name: str
    rows: dict[str, list[FloatArray | float]] = field(default_factory=dict)
    depth: list[FloatArray] = field(default_factory=list)
    depth_t: list[float] = field(default_factory=list)
    depth_step: list[int] = field(default_factory=list)
    converged: bool = False
    steps: int = 0
    saturated_steps: int = 0
    #: what the image estimator did (:func:`image_stats`); empty without an image term
    image: dict[str, float | int | bool | str] = field(default_factory=dict)

    def append(self, **values: FloatArray | float) -> None:
        for k, v in values.items():
            self.rows.setdefault(k, []).append(v)

    def arrays(self) -> dict[str, np.ndarray]:
        """``{name}_{key}`` arrays in the trajectories.npz layout."""
        out = {f"{self.name}_{k}": np.asarray(v) for k, v in self.rows.items()}
        if self.depth:
            out[f"{self.name}_depth"] = np.asarray(self.depth, dtype=np.float32)
            out[f"{self.name}_depth_t"] = np.asarray(self.depth_t)
            out[f"{self.name}_depth_step"] = np.asarray(self.depth_step)
        return out

    def last(self, key: str) -> float:
        return float(np.asarray(self.rows[key][-1]))


class FrameLaw(Protocol):
    """A law that makes the velocity-drive command itself (the classical baselines,
    :mod:`geoservo.baselines`): features on each camera frame, a command each servo step."""

    def on_frame(self, depth_m: FloatArray, intrinsics: CameraIntrinsics, T_base_flange: SE3) -> None: ...

    def command(self, terms: ArmTerms) -> Command: ...

    def rows(self) -> dict[str, float]: ...

    def remaining(self, T_base_flange: SE3) -> tuple[float, float] | None:
        """(m, rad) still to go to the law's own target estimate; None: the taught pose's rule."""
        ...


def image_stats(stats: EstimatorStats) -> dict[str, float | int | bool | str]:
    """The ``image`` entry of a run's summary: solves, frames replaced while a solve ran, the
    latency from a frame to the use of its result (ms), and whether any solve ran on the
    control thread (this one)."""
    lat = 1e3 * np.asarray(stats.latency_s or [np.nan], dtype=float)
    return {
        "worker": stats.worker,
        "frames": stats.submitted,
        "solves": stats.solved,
        "replaced": stats.replaced,
        "latency_ms_median": float(np.median(lat)),
        "latency_ms_p95": float(np.percentile(lat, 95)),
        "latency_ms_max": float(np.max(lat)),
        "on_control_thread": threading.get_ident() in (stats.threads or set()),
    }


def _send(arm: Arm, cmd: Command) -> None:
    if cmd.drive == "torque":
        arm.send_joint_torque(cmd.tau)
    else:
        arm.send_body_velocity(cmd.twist)


def _target_in_use(image_term: ImageTerm | None) -> SE3 | None:
    """The equilibrium ``u_DC`` moves the law to (hybrid: ``g_hat``), or None."""
    return None if image_term is None else image_term.target_in_use


def run_servo(
    name: str,
    arm: Arm,
    camera: DepthCamera,
    pacer: Pacer,
    model: ArmModel,
    target: SE3,
    law: ServoLaw,
    settings: LoopSettings,
    on_frame: Callable[[int, RunLog], None] | None = None,
    image_term: ImageTerm | None = None,
    frame_law: FrameLaw | None = None,
    estimator: Estimator | None = None,
    reader: FrameReader | None = None,
) -> RunLog:
    """Servo the arm to ``target`` (Algorithm 1); returns the recorded trajectory.

    ``target`` is the taught pose ``g*``: the distances recorded (the paper's
    ``d``, position and rotation errors) are to it, and without an image
    term the run stops when they are within tolerance. With an image term
    (modes hybrid, image), ``u_DC`` is added and the run stops when the
    motion still to make towards the image-estimated target is within the
    position and rotation tolerances.

    With a ``frame_law`` (modes pbvs, ibvs, dense_depth; not with an image term) the
    command is its own: ``frame_law.on_frame`` on each camera frame, ``frame_law.command``
    each servo step instead of ``law.step``; the rows are recorded as in pose mode (the
    wrenches zero, ``H_d`` NaN) plus ``frame_law.rows()``, and the stop rule is pose mode's,
    unless the law servoes to its own image estimate (PBVS on ``F``: ``frame_law.remaining``
    not None), which then stops like the image modes.

    The image term's solves go through ``estimator`` (:mod:`geoservo.image_worker`): the
    step hands each frame over and applies whatever result is ready, never waiting for a
    solve. The default, a :class:`~geoservo.image_worker.ScheduledEstimator` with no latency
    and no compute time, applies each result in the step of its frame (a free OT). With a
    ``reader`` (a real arm) the camera is read on the reader's thread and a camera step is
    one in which a new frame has arrived.

    The arm must already be connected. On any exception the arm is stopped
    before the exception propagates.
    """
    if frame_law is not None and image_term is not None:
        raise ValueError("run_servo: pass an image term or a frame law, not both")
    data = model.create_data()
    run = RunLog(name)
    law_state = LawState()
    dt = 1.0 / settings.servo_rate_hz
    frame_period = 1.0 / settings.camera_rate_hz
    t0 = pacer.now()
    next_frame = t0
    frame_index = 0
    stop = settings.stop
    snapshots = set(stop.snapshot_steps)
    last_frame: DepthFrame | None = None
    injected = 0.0  # energy injected by target updates since the previous row (J)
    if image_term is not None and estimator is None:
        estimator = ScheduledEstimator(image_term)
    latest_info: ImageFrameInfo | None = None  # the last result applied
    try:
        while True:
            now = pacer.now()
            wall0 = time.perf_counter()
            if reader is not None:
                fresh = reader.take()
                on_camera = fresh is not None
                if fresh is not None:
                    last_frame = fresh
            else:
                on_camera = now >= next_frame - 1e-9
                if on_camera:
                    last_frame = camera.read_depth()
            wall_read = time.perf_counter()
            js = arm.read_joint_state()
            terms = compute_terms(model, data, js.q, js.qd, coriolis=law.uses_integral)
            info = None
            u_dc = None
            if image_term is not None:
                assert estimator is not None
                if on_camera and last_frame is not None:
                    job = image_term.job(last_frame.depth, last_frame.intrinsics, terms.T_base_flange)
                    if job is not None:
                        estimator.submit(job, now)
                    else:  # "init" has its estimate: nothing more to solve
                        latest_info = ImageFrameInfo(accepted=image_term.estimate is not None)
                applied = estimator.poll(now)
                if applied is not None:
                    latest_info = applied
                if on_camera:
                    info = latest_info if latest_info is not None else ImageFrameInfo()
                injected += image_term.advance(terms.T_base_flange, dt, law.gains)
                u_dc = image_term.wrench(terms, law.gains)
            if frame_law is not None:
                if on_camera and last_frame is not None:
                    frame_law.on_frame(last_frame.depth, last_frame.intrinsics, terms.T_base_flange)
                cmd = frame_law.command(terms)
            else:
                cmd, law_state = law.step(terms, target, law_state, u_dc, _target_in_use(image_term))
            if on_camera:
                wall_end = time.perf_counter()
                loop_ms = 1e3 * (wall_end - wall0)
                dist = pose_distance(terms.T_base_flange, target, terms.Mt_inv)
                offset = (
                    0.0 if image_term is None else image_term.energy_offset(terms.T_base_flange, law.gains)
                )
                run.append(
                    t=now - t0,
                    q=js.q,
                    qd=js.qd,
                    T_base_flange=terms.T_base_flange.matrix.copy(),
                    u=cmd.u,
                    u_ES=cmd.u_ES,
                    u_DI=cmd.u_DI,
                    u_gravity=cmd.u_gravity,
                    H=hamiltonian(terms, potential_energy(model, data, js.q)),
                    H_d=cmd.H_d + offset,
                    H_d_taught=cmd.H_d
                    if law.pose_term
                    else cmd.H_d + shaped_potential(terms.T_base_flange, target, law.gains),
                    energy_injected=injected,
                    H_ext=cmd.H_ext,
                    u_I=cmd.u_I,
                    geodesic=dist.geodesic,
                    delta_p=dist.delta_p,
                    delta_R=dist.delta_R,
                    position_error=dist.position_error,
                    rotation_error=dist.rotation_error,
                    kinetic=terms.kinetic_energy,
                    sigma_min=terms.sigma_min,
                    loop_ms=loop_ms,
                    read_ms=1e3 * (wall_read - wall0),
                    compute_ms=1e3 * (wall_end - wall_read),
                )
                remaining = None
                if frame_law is not None:
                    run.append(**frame_law.rows())
                    remaining = frame_law.remaining(terms.T_base_flange)
                    if remaining is not None:
                        run.append(remaining_position=remaining[0], remaining_rotation=remaining[1])
                if image_term is not None:
                    assert info is not None and estimator is not None
                    remaining = image_term.remaining(terms.T_base_flange)
                    latency = estimator.stats.latency_s
                    run.append(image_latency_ms=1e3 * latency[-1] if latency else np.nan)
                    run.append(
                        u_DC=cmd.u_DC,
                        ot_ms=info.ot_ms,
                        ot_iterations=float(info.iterations),
                        ot_marginal_error=info.marginal_error,
                        ot_cost=info.cost,
                        image_error=info.image_error,
                        image_accepted=float(info.accepted),
                        remaining_position=np.nan if remaining is None else remaining[0],
                        remaining_rotation=np.nan if remaining is None else remaining[1],
                    )
                injected = 0.0
                if frame_index in snapshots and last_frame is not None:
                    run.depth.append(last_frame.depth.astype(np.float32))
                    run.depth_t.append(now - t0)
                    run.depth_step.append(frame_index)
                if on_frame is not None:
                    on_frame(frame_index, run)
                frame_index += 1
                next_frame += frame_period if reader is None else 0.0
                if image_term is None and remaining is None and stop.converged(dist):
                    run.converged = True
                    break
                if (
                    remaining is not None
                    and stop.within(*remaining)
                    and (info is None or not info.ran or info.accepted)
                ):
                    run.converged = True
                    break
                if now - t0 >= stop.max_time:
                    break
            run.saturated_steps += int(cmd.saturated)
            _send(arm, cmd)
            pacer.wait(dt)
    except BaseException:
        arm.stop()
        raise
    finally:
        if estimator is not None:
            run.image = image_stats(estimator.stats)
    arm.stop()
    if last_frame is not None and (not run.depth_step or run.depth_step[-1] != frame_index - 1):
        run.depth.append(last_frame.depth.astype(np.float32))
        run.depth_t.append(float(run.rows["t"][-1]))
        run.depth_step.append(frame_index - 1)
    run.steps = frame_index
    return run

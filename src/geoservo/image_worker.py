"""The image term off the control thread: frames go in, estimates come out later.

The servo step never waits for an OT solve. On each camera frame the loop
hands the frame, with the flange pose at that frame, to an estimator; at every
servo step it takes whatever result is ready and applies it
(:meth:`geoservo.image_term.ImageTerm.apply`). The estimate is placed in the
base frame from the pose *at the frame*, so a result that comes later is carried
forward by the arm's own motion. One solve runs at a time; a frame that comes
while one runs waits in a one-frame slot (a newer frame replaces it).

Two estimators, one interface (:class:`Estimator`):

- :class:`ProcessEstimator` (a real arm, the ROS node, the Franka callback): the
  solves run in a process of their own, so none holds the control process's
  interpreter lock; a result is ready when it is done. :class:`ThreadedEstimator`
  does the same on a thread (lighter, but its Python parts hold the lock).
- :class:`ScheduledEstimator` (the simulator): time is simulated, so the solve
  runs when the frame is handed over, and its result is held back until
  ``t_frame + frame_latency + compute`` in simulated time (``compute``: the
  solve's measured wall time, or a fixed number of seconds for repeatable runs).
  The robot waits for the OT in simulation as it does on hardware; a result that
  would be late is late.

On a real arm the camera is read off the control thread too (:class:`FrameReader`).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from geoservo.hardware.interfaces import DepthCamera, DepthFrame, release_reading_thread
from geoservo.image_term import FrameJob, FrameSolution, ImageFrameInfo, ImageTerm

log = logging.getLogger(__name__)


@dataclass
class EstimatorStats:
    """What an estimator did in a run.

    Attributes:
        submitted: frames handed over.
        solved: solves finished.
        replaced: frames dropped from the slot by a newer one before their solve began.
        latency_s: per applied result, time from its frame to its use, s (frame latency,
            waiting, compute).
        threads: the thread identities the solves ran on (a worker process: minus its pid).
        worker: where the solves run: ``"scheduled"`` (the simulator's loop, charged in
            simulated time), ``"thread"`` or ``"process"``.
    """

    submitted: int = 0
    solved: int = 0
    replaced: int = 0
    latency_s: list[float] | None = None
    threads: set[int] | None = None
    worker: str = ""

    def __post_init__(self) -> None:
        self.latency_s = [] if self.latency_s is None else self.latency_s
        self.threads = set() if self.threads is None else self.threads


class Estimator(Protocol):
    """Frames in (:meth:`submit`), results applied to the image term (:meth:`poll`)."""

    stats: EstimatorStats

    def submit(self, job: FrameJob, t_frame: float) -> None:
        """Hand over a frame's job, taken at ``t_frame`` (the loop's clock, s); never blocks."""
        ...

    def poll(self, now: float) -> ImageFrameInfo | None:
        """Apply the result ready at ``now`` (the latest, if several), return its info; else ``None``."""
        ...

    def close(self) -> None: ...


class ScheduledEstimator:
    """The simulator's estimator: the solve's cost is charged in simulated time.

    Args:
        term: the image term (its :meth:`~ImageTerm.solve` and :meth:`~ImageTerm.apply`).
        frame_latency_s: from a frame's time stamp to its arrival at the estimator, s.
        compute_s: the solve's duration in simulated time, s; ``None``: its measured wall time.
    """

    def __init__(self, term: ImageTerm, frame_latency_s: float = 0.0, compute_s: float | None = None) -> None:
        self.term = term
        self.frame_latency_s = float(frame_latency_s)
        self.compute_s = compute_s
        self.stats = EstimatorStats(worker="scheduled")
        self._running: tuple[FrameSolution, float, float] | None = None  # solution, t_frame, t_done
        self._slot: tuple[FrameJob, float] | None = None
        self._free_at = -float("inf")

    def _start(self, job: FrameJob, t_frame: float) -> None:
        t_start = max(t_frame + self.frame_latency_s, self._free_at)
        solution = self.term.solve(job)
        self.stats.solved += 1
        assert self.stats.threads is not None
        self.stats.threads.add(threading.get_ident())
        cost = solution.ms / 1e3 if self.compute_s is None else self.compute_s
        t_done = t_start + cost
        self._free_at = t_done
        self._running = (solution, t_frame, t_done)

    def submit(self, job: FrameJob, t_frame: float) -> None:
        self.stats.submitted += 1
        if self._running is None:
            self._start(job, t_frame)
            return
        if self._slot is not None:
            self.stats.replaced += 1
        self._slot = (job, t_frame)

    def poll(self, now: float) -> ImageFrameInfo | None:
        info = None
        while self._running is not None and self._running[2] <= now + 1e-12:
            solution, t_frame, _ = self._running
            self._running = None
            info = self.term.apply(solution)
            assert self.stats.latency_s is not None
            self.stats.latency_s.append(now - t_frame)
            if self._slot is not None:
                # the next solve starts when the worker is free, with the frame that waited;
                # its prior is the estimate as it was when the frame was taken
                job, t_next = self._slot
                self._slot = None
                self._start(job, t_next)
        return info

    def close(self) -> None:
        self._running = None
        self._slot = None


class ThreadedEstimator:
    """Solves on a thread of its own (real time): the control thread only submits and polls.

    Args:
        term: the image term.
        name: the thread's name.
    """

    def __init__(self, term: ImageTerm, name: str = "geoservo-image") -> None:
        self.term = term
        self.stats = EstimatorStats(worker="thread")
        self._cond = threading.Condition()
        self._slot: tuple[FrameJob, float] | None = None
        self._done: list[tuple[FrameSolution, float]] = []
        self._error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._work, name=name, daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while True:
            with self._cond:
                while self._slot is None and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                assert self._slot is not None
                job, t_frame = self._slot
                self._slot = None
            try:
                solution = self.term.solve(job)
            except BaseException as exc:  # handed to the control thread at its next poll
                with self._cond:
                    self._error = exc
                return
            with self._cond:
                self.stats.solved += 1
                assert self.stats.threads is not None
                self.stats.threads.add(threading.get_ident())
                self._done.append((solution, t_frame))

    def submit(self, job: FrameJob, t_frame: float) -> None:
        with self._cond:
            self.stats.submitted += 1
            if self._slot is not None:
                self.stats.replaced += 1
            self._slot = (job, t_frame)
            self._cond.notify()

    def poll(self, now: float) -> ImageFrameInfo | None:
        with self._cond:
            if self._error is not None:
                error, self._error = self._error, None
                raise error
            done, self._done = self._done, []
        info = None
        for solution, t_frame in done:  # in order: each result is the prior of the next
            info = self.term.apply(solution)
            assert self.stats.latency_s is not None
            self.stats.latency_s.append(now - t_frame)
        return info

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout=5.0)
        if self._thread.is_alive():
            log.warning("the image thread did not end within 5 s (a solve still running)")




def _solve_in_process(conn: Any, term: ImageTerm) -> None:
    """The worker process of :class:`ProcessEstimator`: jobs in, ``(error, ms)`` out, until ``None``."""
    conn.send(("ready", None, 0.0))  # imported and unpickled: the run may start
    while True:
        try:
            job = conn.recv()
        except EOFError:
            return
        if job is None:
            return
        try:
            full = replace(job, depth_m=np.asarray(job.depth_m, dtype=np.float64))
            solution = term.solve(full)
            conn.send(("ok", solution.error, solution.ms))
        except BaseException as exc:  # handed to the control process at its next poll
            conn.send(("error", f"{type(exc).__name__}: {exc}", 0.0))


class ImageWorkerError(RuntimeError):
    """The image worker process failed (its message names the cause)."""


class ProcessEstimator:
    """Solves in a process of its own: no solve shares the control process's interpreter lock.

    A thread's solve still holds the lock in its Python parts, which a 1 kHz callback or a
    100 Hz command loop feels as jitter; a process does not. The taught measure is sent once
    at start; each job goes as float32 depth (half the bytes) and comes back as the image
    error alone (the job stays here).

    Args:
        term: the image term (picklable: settings, the taught measure, the hand-eye transform).
        start_method: the multiprocessing start method. ``"forkserver"`` (default): a clean
            server process, started once, imports the solver; each worker forks from it in
            milliseconds, safe beside this process's threads and GL contexts.
        ready_timeout_s: how long to wait for the worker's start (its imports), s.

    Raises:
        ImageWorkerError: the worker did not start in time.
    """

    def __init__(
        self, term: ImageTerm, start_method: str = "forkserver", ready_timeout_s: float = 120.0
    ) -> None:
        import multiprocessing as mp

        self.term = term
        self.stats = EstimatorStats(worker="process")
        ctx: Any = mp.get_context(start_method)
        if start_method == "forkserver":  # the server imports once; each worker forks from it
            ctx.set_forkserver_preload(["geoservo.image_term", "geoservo.image_worker"])
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_solve_in_process, args=(child, term), name="geoservo-image", daemon=True
        )
        self._proc.start()
        child.close()
        self._busy: tuple[FrameJob, float] | None = None
        self._slot: tuple[FrameJob, float] | None = None
        # wait for the worker's imports here, before the run starts, not during it
        if not self._conn.poll(ready_timeout_s) or self._conn.recv()[0] != "ready":
            self.close()
            raise ImageWorkerError(f"the image worker process did not start within {ready_timeout_s:.0f} s")

    def _send(self, job: FrameJob, t_frame: float) -> None:
        light = replace(job, depth_m=np.asarray(job.depth_m, dtype=np.float32))
        self._conn.send(light)
        self._busy = (job, t_frame)

    def submit(self, job: FrameJob, t_frame: float) -> None:
        self.stats.submitted += 1
        if self._busy is None:
            self._send(job, t_frame)
            return
        if self._slot is not None:
            self.stats.replaced += 1
        self._slot = (job, t_frame)

    def poll(self, now: float) -> ImageFrameInfo | None:
        if self._busy is None or not self._conn.poll():
            if self._busy is not None and not self._proc.is_alive():
                raise ImageWorkerError(f"the image worker process ended (exit code {self._proc.exitcode})")
            return None
        status, payload, ms = self._conn.recv()
        job, t_frame = self._busy
        self._busy = None
        if status != "ok":
            raise ImageWorkerError(f"the image solve failed in the worker process: {payload}")
        self.stats.solved += 1
        assert self.stats.threads is not None and self.stats.latency_s is not None
        self.stats.threads.add(-int(self._proc.pid or 0))  # a process, not a thread of this one
        info = self.term.apply(FrameSolution(job, payload, float(ms)))
        self.stats.latency_s.append(now - t_frame)
        if self._slot is not None:
            next_job, t_next = self._slot
            self._slot = None
            self._send(next_job, t_next)
        return info

    def close(self) -> None:
        with contextlib.suppress(OSError, ValueError):  # already closed
            self._conn.send(None)
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            log.warning("the image worker process did not end within 5 s; terminating it")
            self._proc.terminate()
            self._proc.join(timeout=2.0)
        self._conn.close()


class FrameReader:
    """Reads the camera on a thread of its own at the camera rate; the loop takes the newest frame.

    A camera error (a stalled stream's ``TimeoutError``, a watchdog) is raised in the
    control thread at its next :meth:`take`.

    Args:
        camera: the depth camera (connected by the caller).
        period_s: one read per period at most, s (a camera that paces itself, such as a
            RealSense waiting for its next frame, sets the pace when it is slower).
        clock: the loop's clock, s.
        sleep: the reader's sleep.
    """

    def __init__(
        self,
        camera: DepthCamera,
        period_s: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.camera = camera
        self.period_s = float(period_s)
        self._clock = clock
        self._sleep = sleep
        self._lock = threading.Lock()
        self._latest: tuple[DepthFrame, float] | None = None
        self._taken = 0
        self._count = 0
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self.reads = 0
        self._thread = threading.Thread(target=self._read, name="geoservo-camera", daemon=True)

    def start(self) -> FrameReader:
        self._thread.start()
        return self

    def _read(self) -> None:
        try:
            self._loop()
        finally:
            try:
                release_reading_thread(self.camera)
            except Exception:
                log.exception("releasing the camera's thread resources failed")

    def _loop(self) -> None:
        next_t = self._clock()
        while not self._stop.is_set():
            try:
                frame = self.camera.read_depth()
            except BaseException as exc:  # handed to the control thread
                with self._lock:
                    self._error = exc
                return
            with self._lock:
                self._count += 1
                self._latest = (frame, self._clock())
            self.reads += 1
            next_t += self.period_s
            delay = next_t - self._clock()
            if delay < 0:
                next_t = self._clock()
            elif self._stop.wait(delay):
                return

    def take(self) -> DepthFrame | None:
        """The newest frame not taken yet, or ``None``; raises the reader's error, if any."""
        with self._lock:
            if self._error is not None:
                error, self._error = self._error, None
                raise error
            if self._latest is None or self._count == self._taken:
                return None
            self._taken = self._count
            return self._latest[0]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


__all__ = [
    "Estimator",
    "EstimatorStats",
    "FrameReader",
    "ImageWorkerError",
    "ProcessEstimator",
    "ScheduledEstimator",
    "ThreadedEstimator",
]

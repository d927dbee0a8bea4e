"""Rerun recordings of servo runs, logged off the control path.

The servo loop calls :meth:`RerunRecorder.on_frame` once per camera frame (the
``on_frame(k, run)`` callback of :func:`geoservo.servo.run_servo`). The callback only
takes the newest row of the run (references to values the loop never changes again:
the loop appends a fresh row each frame), the depth frame seen by a tapped camera
and the image term's last correspondences, and puts them on a bounded queue; a
background thread makes every ``rerun`` call. When the queue is full the frame is
dropped (counted in :attr:`RerunRecorder.dropped`), the loop never waits.

Entity layout of a run named ``R`` (timelines ``frame``, the camera-frame index, and
``time``, the run's time in s):

* ``R/world``: base frame, z up;
* ``R/world/arm/<link>``: each URDF link posed by the model's forward kinematics of
  ``q``; ``R/world/arm/<link>/visual_<i>`` its cylinders/boxes/spheres (static);
* ``R/world/camera``: ``T_base_cam``; ``R/world/camera/image`` the frustum (Pinhole,
  static), ``.../image/depth`` the depth frame, ``.../image/correspondences`` the OT
  correspondences (Arrows2D in pixels, thinned: from each working-grid cell of the
  current frame to its barycentric image in the taught view);
* ``R/world/taught_camera``: the camera at the taught pose, with the taught target depth
  (static);
* ``R/world/target/taught`` (static), ``R/world/target/in_use`` (the equilibrium in use:
  hybrid ``g_hat``, else ``g*``), ``R/world/target/estimate`` (the image estimate, once
  there is one), ``R/world/flange``: poses with axes;
* ``R/series/<name>``: Scalars per frame, :data:`SERIES` (``u`` has 6 components).
"""

from __future__ import annotations

import logging
import queue
import threading
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics
from geoservo.hardware.interfaces import CameraWrapper, DepthCamera, DepthFrame
from geoservo.lie import SE3
from geoservo.recording.urdf_visuals import LinkVisual, read_link_visuals
from geoservo.robot.model import ArmModel, default_urdf_path

if TYPE_CHECKING:
    from geoservo.image_term import ImageTerm
    from geoservo.pipeline import Teaching
    from geoservo.scenario import Scenario
    from geoservo.servo import RunLog
    from geoservo.transport.image_error import ImageError

log = logging.getLogger(__name__)

#: the time series logged per frame: RunLog row key -> entity name under ``R/series``
SERIES: dict[str, str] = {
    "position_error": "position_error",
    "rotation_error": "rotation_error",
    "geodesic": "d",
    "H_d": "H_d",
    "kinetic": "kinetic",
    "compute_ms": "compute_ms",
    "u": "u",
}
U_NAMES = ("u_vx", "u_vy", "u_vz", "u_wx", "u_wy", "u_wz")
VIEWER_EXTRA = "pip install 'geoservo[viewer]'"


def require_rerun() -> Any:
    """Import ``rerun`` or raise one clear error naming the extra."""
    try:
        import rerun
    except ImportError as exc:
        raise RuntimeError(f"Rerun recordings need the rerun-sdk package: {VIEWER_EXTRA}") from exc
    return rerun


@dataclass(frozen=True)
class _Frame:
    name: str
    k: int
    t: float
    q: FloatArray
    T_base_flange: FloatArray
    series: dict[str, FloatArray | float]
    depth: FloatArray | None
    T_in_use: FloatArray | None
    T_estimate: FloatArray | None
    correspondences: ImageError | None


class _Tap(CameraWrapper):
    """A depth camera that remembers the last frame it gave (a reference, not a copy)."""

    def __init__(self, camera: DepthCamera, recorder: RerunRecorder) -> None:
        super().__init__(camera)
        self._recorder = recorder

    def __getattr__(self, name: str) -> Any:
        return getattr(self.camera, name)

    def read_depth(self) -> DepthFrame:
        frame = self.camera.read_depth()
        self._recorder._last_depth = frame
        return frame


def _millimetres(depth_m: np.ndarray) -> Any:
    """(H, W) metres -> uint16 millimetres (0 stays 0: no reading; NaN -> 0)."""
    mm = np.nan_to_num(np.asarray(depth_m, dtype=np.float64) * 1e3, nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.rint(mm), 0, 65535).astype(np.uint16)


def _pixels(cells: FloatArray, working: CameraIntrinsics, full: CameraIntrinsics) -> FloatArray:
    """(n, 2) working-grid (row, col) -> (n, 2) full-resolution pixel (u, v)."""
    u = (cells[:, 1] - working.cx) / working.fx * full.fx + full.cx
    v = (cells[:, 0] - working.cy) / working.fy * full.fy + full.cy
    return np.stack([u, v], axis=1)


def thinned_correspondences(
    err: ImageError, working: CameraIntrinsics, full: CameraIntrinsics, max_arrows: int
) -> tuple[FloatArray, FloatArray]:
    """Origins and vectors (pixels, (n, 2) each, ``n <= max_arrows``) of the OT map.

    Only pairs the fit used (positive weight, finite image) are kept, evenly thinned in
    cell order.
    """
    ok = (err.map_weights > 0) & np.all(np.isfinite(err.image_cells), axis=1)
    idx = np.flatnonzero(ok)
    if idx.size > max_arrows:
        idx = idx[np.linspace(0, idx.size - 1, max_arrows).round().astype(int)]
    src = _pixels(err.source_cells[idx], working, full)
    dst = _pixels(err.image_cells[idx], working, full)
    return src, dst - src


class RerunRecorder:
    """Writes the frames of one or more servo runs to a Rerun ``.rrd`` file.

    Args:
        path: the ``.rrd`` file (parent folders are made).
        model: the controller's arm model (its URDF gives the links drawn).
        intrinsics: the camera's (full resolution).
        T_flange_cam: the hand-eye transform.
        taught: the taught flange pose ``g*`` (drawn as a static pose), or None.
        target_depth: (H, W) the taught depth map (m), or None.
        max_arrows: most OT correspondences drawn per frame.
        depth_every: log the depth frame of every this many camera frames (a 640x480
            frame is 0.6 MB in the file, stored as uint16 millimetres).
        queue_size: frames waiting for the logging thread before new ones are dropped.

    Use as a context manager, or call :meth:`close`. For the depth frames, route the
    camera through :meth:`tap`; for the correspondences and the target estimate, pass
    the run's image term to :meth:`watch`. Without a tap, depth frames are logged only
    at the run's snapshot steps.
    """

    def __init__(
        self,
        path: str | Path,
        model: ArmModel,
        intrinsics: CameraIntrinsics,
        T_flange_cam: SE3,
        *,
        taught: SE3 | None = None,
        target_depth: FloatArray | None = None,
        max_arrows: int = 80,
        depth_every: int = 5,
        queue_size: int = 64,
        application_id: str = "geoservo",
    ) -> None:
        rr = require_rerun()
        if max_arrows < 0:
            raise ValueError(f"max_arrows must be >= 0, got {max_arrows}")
        if depth_every < 1:
            raise ValueError(f"depth_every must be >= 1, got {depth_every}")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        if target_depth is not None and np.shape(target_depth) != intrinsics.shape:
            raise ValueError(
                f"target_depth has shape {np.shape(target_depth)}, the camera is {intrinsics.shape}"
            )
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rr = rr
        self._rec = rr.RecordingStream(application_id)
        self._rec.save(str(self.path))
        # the first log call imports what rerun converts with (pandas among them, 0.4 s and
        # more): made here, before the loop starts, not in the logging thread mid-run
        arm = model.parameters.urdf or "the shipped xArm6"
        self._rec.log("geoservo", rr.TextDocument(f"geoservo servo runs, arm {arm}"), static=True)
        self.model = model
        self.intrinsics = intrinsics
        self.T_flange_cam = T_flange_cam
        self.taught = taught
        self.target_depth = None if target_depth is None else np.asarray(target_depth, dtype=np.float32)
        self.max_arrows = max_arrows
        self.depth_every = depth_every
        urdf = model.parameters.urdf or default_urdf_path()
        self._visuals: list[LinkVisual] = read_link_visuals(Path(urdf))
        self._links = sorted({v.link for v in self._visuals}, key=[v.link for v in self._visuals].index)
        self._link_ids = {n: model.pin_model.getFrameId(n) for n in self._links}
        missing = [n for n, i in self._link_ids.items() if i >= model.pin_model.nframes]
        if missing:
            raise ValueError(f"{urdf}: links {missing} are not frames of the arm model")
        self._data = model.create_data()
        self._image_term: ImageTerm | None = None
        self._last_depth: DepthFrame | None = None
        self._last_err: ImageError | None = None
        self._runs_started: set[str] = set()
        self._estimated: set[str] = set()
        self._queue: queue.Queue[_Frame | None] = queue.Queue(maxsize=queue_size)
        self.dropped = 0
        self.logged = 0
        self.error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._worker, name="geoservo-rerun", daemon=True)
        self._thread.start()

    # ----- the control-path side ----------------------------------------------------
    def teach(self, teaching: Teaching) -> None:
        """The taught pose and depth of the runs to come (drawn when a run starts)."""
        if np.shape(teaching.depth) != self.intrinsics.shape:
            raise ValueError(
                f"taught depth has shape {np.shape(teaching.depth)}, the camera is {self.intrinsics.shape}"
            )
        self.taught = teaching.T_base_flange
        self.target_depth = np.asarray(teaching.depth, dtype=np.float32)

    def tap(self, camera: DepthCamera) -> DepthCamera:
        """``camera`` with each frame it reads remembered for the next :meth:`on_frame`."""
        return _Tap(camera, self)

    def watch(self, image_term: ImageTerm | None) -> None:
        """Take correspondences and target poses from ``image_term`` (None: pose mode).

        Watching the term already watched changes nothing (the node calls this per frame).
        """
        if image_term is self._image_term:
            return
        self._image_term = image_term
        self._last_err = None

    def on_frame(self, k: int, run: RunLog) -> None:
        """The servo loop's per-camera-frame callback: snapshot the newest row, enqueue."""
        if self._closed:
            return
        rows = run.rows
        depth = None
        if k % self.depth_every == 0:
            if self._last_depth is not None:
                depth = self._last_depth.depth
            elif run.depth_step and run.depth_step[-1] == k:
                depth = run.depth[-1]
        self._last_depth = None
        term = self._image_term
        err = None
        T_in_use = T_est = None
        if term is not None:
            if term.last_error is not self._last_err:
                err = self._last_err = term.last_error
            T_in_use = None if term.target_in_use is None else term.target_in_use.matrix
            T_est = None if term.estimate is None else term.estimate.matrix
        frame = _Frame(
            name=run.name,
            k=k,
            t=float(rows["t"][-1]),
            q=np.array(rows["q"][-1], dtype=np.float64),
            T_base_flange=np.array(rows["T_base_flange"][-1], dtype=np.float64),
            series={key: rows[key][-1] for key in SERIES if key in rows},
            depth=depth,
            T_in_use=T_in_use,
            T_estimate=T_est,
            correspondences=err,
        )
        try:
            self._queue.put_nowait(frame)
        except queue.Full:
            if self.dropped == 0:
                log.warning("rerun recording: the logging thread falls behind; dropping frames")
            self.dropped += 1

    def close(self) -> None:
        """Log what is queued, flush and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(None)
        self._thread.join()
        self._rec.flush()
        self._rec.disconnect()
        if self.dropped:
            log.warning("rerun recording %s: %d frames dropped", self.path, self.dropped)
        if self.error is not None:
            log.error("rerun recording %s stopped on an error: %s", self.path, self.error)

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ----- the logging thread -------------------------------------------------------
    def _worker(self) -> None:
        while True:
            frame = self._queue.get()
            if frame is None:
                return
            if self.error is not None:
                continue
            try:
                self._log(frame)
                self.logged += 1
            except Exception as exc:  # a recording error must never reach the servo loop
                log.exception("rerun recording: logging frame %d failed", frame.k)
                self.error = exc

    def _pose(self, T: FloatArray) -> Any:
        T = np.asarray(T, dtype=np.float64)
        return self._rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])

    def _start_run(self, name: str) -> None:
        rr, rec = self._rr, self._rec
        rec.log(f"{name}/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        colors = {"cylinder": (200, 200, 210), "box": (200, 200, 210), "sphere": (200, 200, 210)}
        counts: dict[str, int] = {}
        for v in self._visuals:
            i = counts.get(v.link, 0)
            counts[v.link] = i + 1
            path = f"{name}/world/arm/{v.link}/visual_{i}"
            rec.log(path, self._pose(v.T_link_visual.matrix), static=True)
            if v.shape == "cylinder":
                shape = rr.Cylinders3D(lengths=[v.size[1]], radii=[v.size[0]], centers=[[0, 0, 0]],
                                       colors=[colors["cylinder"]])  # fmt: skip
            elif v.shape == "box":
                shape = rr.Boxes3D(sizes=[v.size], colors=[colors["box"]])
            else:
                shape = rr.Ellipsoids3D(half_sizes=[[v.size[0]] * 3], colors=[colors["sphere"]])
            rec.log(path, shape, static=True)
        intr = self.intrinsics
        pinhole = rr.Pinhole(
            image_from_camera=intr.matrix(),
            resolution=[intr.width, intr.height],
            camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=0.1,
        )
        rec.log(f"{name}/world/camera/image", pinhole, static=True)
        for key, entity in SERIES.items():
            if key == "u":
                rec.log(f"{name}/series/{entity}", rr.SeriesLines(names=list(U_NAMES)), static=True)
            else:
                rec.log(f"{name}/series/{entity}", rr.SeriesLines(names=[entity]), static=True)
        if self.taught is not None:
            rec.log(f"{name}/world/target/taught", self._pose(self.taught.matrix), static=True)
            rec.log(f"{name}/world/target/taught", rr.TransformAxes3D(0.08), static=True)
            T_cam = (self.taught @ self.T_flange_cam).matrix
            rec.log(f"{name}/world/taught_camera", self._pose(T_cam), static=True)
            rec.log(f"{name}/world/taught_camera/image", pinhole, static=True)
            if self.target_depth is not None:
                rec.log(
                    f"{name}/world/taught_camera/image/depth",
                    rr.DepthImage(_millimetres(self.target_depth), meter=1000.0),
                    static=True,
                )
        rec.log(f"{name}/world/flange", rr.TransformAxes3D(0.05), static=True)
        rec.log(f"{name}/world/target/in_use", rr.TransformAxes3D(0.06), static=True)

    def _log(self, f: _Frame) -> None:
        rr, rec = self._rr, self._rec
        if f.name not in self._runs_started:
            self._start_run(f.name)
            self._runs_started.add(f.name)
        R = f.name
        rec.set_time("frame", sequence=f.k)
        rec.set_time("time", duration=f.t)
        pin.framesForwardKinematics(self.model.pin_model, self._data, f.q)
        for link, fid in self._link_ids.items():
            rec.log(f"{R}/world/arm/{link}", self._pose(self._data.oMf[fid].homogeneous))
        rec.log(f"{R}/world/flange", self._pose(f.T_base_flange))
        T_cam = f.T_base_flange @ self.T_flange_cam.matrix
        rec.log(f"{R}/world/camera", self._pose(T_cam))
        if f.depth is not None:
            rec.log(f"{R}/world/camera/image/depth", rr.DepthImage(_millimetres(f.depth), meter=1000.0))
        in_use = f.T_in_use
        if in_use is None and self.taught is not None:
            in_use = self.taught.matrix
        if in_use is not None:
            rec.log(f"{R}/world/target/in_use", self._pose(in_use))
        if f.T_estimate is not None:
            if R not in self._estimated:  # no axes at the base origin before an estimate
                rec.log(f"{R}/world/target/estimate", rr.TransformAxes3D(0.04), static=True)
                self._estimated.add(R)
            rec.log(f"{R}/world/target/estimate", self._pose(f.T_estimate))
        if f.correspondences is not None and self._image_term is not None and self.max_arrows > 0:
            working = self._image_term.target.measure.intrinsics
            origins, vectors = thinned_correspondences(
                f.correspondences, working, self.intrinsics, self.max_arrows
            )
            rec.log(
                f"{R}/world/camera/image/correspondences",
                rr.Arrows2D(origins=origins, vectors=vectors, colors=[(255, 140, 0)], radii=[0.8]),
            )
        for key, value in f.series.items():
            rec.log(f"{R}/series/{SERIES[key]}", rr.Scalars(np.atleast_1d(np.asarray(value, np.float64))))


def recorder_for(path: str | Path, scenario: Scenario, **kwargs: Any) -> RerunRecorder:
    """A recorder for the runs of ``scenario`` (its controller model and camera); ``kwargs`` go to
    :class:`RerunRecorder`. Pass it as the pipeline's ``observer`` and chain its
    :meth:`~RerunRecorder.on_frame` into ``on_frame``; close it after the runs."""
    model = ArmModel.build(scenario.model)
    camera = scenario.camera
    return RerunRecorder(path, model, camera.intrinsics, camera.T_flange_cam_calibrated, **kwargs)

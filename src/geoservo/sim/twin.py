"""A simulated twin of a recorded depth frame: the mesh of what the camera saw.

``[scene] from_depth = "PATH.npz"`` replaces the square-hole plate by the
geometry of a recorded (or taught) depth frame. The valid pixels are
back-projected and triangulated on a coarse grid; the mesh sits on the
feature's mocap body, whose frame is the recording camera's optical frame
(``T_base_feature = T_base_flange_recorded T_flange_cam``), so a
``feature_offset`` ``D`` moves it exactly as it moves the plate.

Mesh, from the recorded depth ``(H, W)`` (m, 0 = no reading):

* the image is cut into ``stride x stride`` pixel blocks (``stride`` chosen so
  that at most :data:`MAX_COLUMNS` blocks span the width: 4 for 640x480);
* a block with every pixel valid (a finite reading inside the camera's range:
  not 0, not saturated, not beyond ``max_range``) becomes one vertex, its
  centre pixel back-projected with the block's median depth; any other block
  carries no geometry;
* neighbouring vertices make two triangles per grid square, facing the camera;
  a triangle whose depths differ by more than the step of a surface seen at
  :data:`MAX_INCIDENCE_DEG` from its normal is dropped, so depth discontinuities
  stay open (no false walls between a surface and what lies behind it).

Every pixel the mesh covers, seen from the recording pose, lies in a fully
valid block, so the pixels that had no reading stay empty in the render.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import mujoco
import numpy as np
from numpy.typing import NDArray

from geoservo._types import FloatArray
from geoservo.camera_model import CameraIntrinsics, back_project_pixels, in_view, valid_mask
from geoservo.lie import SE3

#: The mesh grid spans at most this many blocks across the image (160 for a 640-wide frame).
MAX_COLUMNS = 160
#: A triangle steeper than this to the viewing direction is a depth jump, not a surface (deg).
MAX_INCIDENCE_DEG = 75.0
TWIN_MESH = "twin_mesh"
TWIN_GEOM = "twin"


class TwinError(ValueError):
    """The recorded frame cannot make a twin (no valid pixels, no surface left)."""


@dataclass(frozen=True, eq=False)
class DepthScene:
    """A recorded depth frame placed in the base frame: the input of the twin.

    Attributes:
        source: the file it came from.
        depth_m: (H, W) recorded depth, m along the optical axis (0 = no reading).
        intrinsics: the recording camera's intrinsics (shape ``(H, W)``).
        T_base_cam: the recording camera's optical frame in the base frame
            (the file's flange pose times the hand-eye transform), m.
        q: (6,) joint angles of the recording, rad, or None.
    """

    source: Path
    depth_m: FloatArray
    intrinsics: CameraIntrinsics
    T_base_cam: SE3
    q: FloatArray | None = None

    @cached_property
    def mesh(self) -> TwinMesh:
        """The twin's mesh (built once, in the recording camera's optical frame).

        Raises:
            TwinError: the frame has no surface to build.
        """
        return twin_mesh(self.depth_m, self.intrinsics)


@dataclass(frozen=True, eq=False)
class TwinMesh:
    """Triangle mesh in the recording camera's optical frame.

    Attributes:
        vertices: (N, 3) m.
        faces: (M, 3) vertex indices, counter-clockwise seen from the camera.
        stride: block size (pixels) of the grid the vertices sit on.
    """

    vertices: FloatArray
    faces: NDArray[np.int32]
    stride: int


def grid_stride(width: int, max_columns: int = MAX_COLUMNS) -> int:
    """Block size (pixels) so that at most ``max_columns`` blocks span ``width``."""
    return max(1, math.ceil(width / max_columns))


def twin_mesh(
    depth_m: FloatArray,
    intrinsics: CameraIntrinsics,
    max_columns: int = MAX_COLUMNS,
    max_incidence_deg: float = MAX_INCIDENCE_DEG,
) -> TwinMesh:
    """Triangulate the valid pixels of a depth frame (see the module docstring).

    Args:
        depth_m: (H, W) depth, m (0 / NaN / out of range = no reading).
        intrinsics: the camera that recorded it (shape ``(H, W)``).
        max_columns: the grid spans at most this many blocks across.
        max_incidence_deg: triangles seen more obliquely than this are dropped (deg).

    Raises:
        TwinError: no fully valid block, or no triangle left.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    if d.shape != intrinsics.shape:
        raise TwinError(f"depth image shape {d.shape} does not match the intrinsics {intrinsics.shape}")
    s = grid_stride(intrinsics.width, max_columns)
    h, w = d.shape[0] // s, d.shape[1] // s
    if h < 2 or w < 2:
        raise TwinError(f"depth image {d.shape} is too small for a {s}-pixel grid")
    block = d[: h * s, : w * s].reshape(h, s, w, s).transpose(0, 2, 1, 3).reshape(h, w, s * s)
    valid: NDArray[np.bool_] = np.asarray(
        valid_mask(d, intrinsics)[: h * s, : w * s].reshape(h, s, w, s).all(axis=(1, 3))
    )
    if not valid.any():
        raise TwinError(
            "no valid depth pixels to build a surface from (every pixel is 0, saturated, "
            f"or outside the camera range {intrinsics.min_range}-{intrinsics.max_range} m)"
        )
    z = np.where(valid, np.median(np.where(valid[..., None], block, 1.0), axis=2), 0.0)
    i, j = np.nonzero(valid)
    u = (s * j + (s - 1) / 2.0).astype(np.float64)
    v = (s * i + (s - 1) / 2.0).astype(np.float64)
    zz = z[i, j]
    vertices = back_project_pixels(v, u, zz, intrinsics)
    index = np.full((h, w), -1, dtype=np.int64)
    index[i, j] = np.arange(i.size)
    a, b = index[:-1, :-1], index[:-1, 1:]
    c, e = index[1:, :-1], index[1:, 1:]
    # (a, c, b) and (b, c, e): counter-clockwise seen from the camera (normals towards it)
    tris = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, e], -1).reshape(-1, 3)])
    tris = tris[(tris >= 0).all(axis=1)]
    tz = zz[tris]
    # the depth step across one grid diagonal of a plane seen at the largest incidence
    jump = math.tan(math.radians(max_incidence_deg)) * s * math.sqrt(2.0) / min(intrinsics.fx, intrinsics.fy)
    tris = tris[(tz.max(axis=1) - tz.min(axis=1)) <= jump * tz.min(axis=1)]
    if tris.size == 0:
        raise TwinError("the valid depth pixels make no connected surface (isolated readings only)")
    used = np.zeros(i.size, dtype=bool)
    used[tris.ravel()] = True
    remap = np.cumsum(used) - 1
    return TwinMesh(vertices[used], remap[tris].astype(np.int32), s)


def add_twin(spec: mujoco.MjSpec, body: mujoco.MjsBody, mesh: TwinMesh) -> None:
    """Add the mesh as a visual-only geom (no contacts) of ``body`` (the feature's mocap body).

    The mesh inertia is "shell": an open surface has no volume.
    """
    m = spec.add_mesh(name=TWIN_MESH)
    m.uservert = mesh.vertices.astype(np.float32).ravel().tolist()
    m.userface = mesh.faces.ravel().tolist()
    m.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    body.add_geom(
        name=TWIN_GEOM,
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=TWIN_MESH,
        rgba=[0.7, 0.7, 0.72, 1.0],
        contype=0,
        conaffinity=0,
    )


def view_fraction(
    T_base_cam: SE3, T_base_feature: SE3, mesh: TwinMesh, intrinsics: CameraIntrinsics
) -> float:
    """Fraction of the twin's vertices in front of the camera, within range and inside the image."""
    ok = in_view(T_base_cam.inverse().apply(T_base_feature.apply(mesh.vertices)), intrinsics, margin=0.5)
    return float(ok.mean())


__all__ = [
    "MAX_COLUMNS",
    "MAX_INCIDENCE_DEG",
    "DepthScene",
    "TwinError",
    "TwinMesh",
    "add_twin",
    "grid_stride",
    "twin_mesh",
    "view_fraction",
]

"""One unbalanced OT solve between two depth frames, the camera motion F it gives, and a plot.

    python examples/one_ot_solve.py --out ot.png [TARGET.npz CURRENT.npz]
        [--reference ../shared/reference]

With two files (the layout of ``geoservo teach`` / ``../shared/reference``) it solves between
them. Without, the current frame is the real taught frame ``target_square_hole.npz`` seen
from a camera moved by 2 cm along x and 1 deg about y (``warp_depth``), and it also prints
how much of that known motion moving the camera by F^-1 removes. The PNG shows the current
measure with arrows to the barycentric images of its cells, beside the target measure.
"""

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from geoservo.camera_model import CameraIntrinsics, depth_to_metres, warp_depth
from geoservo.cli_transport import load_depth_file
from geoservo.transport.contraction import camera_motion, removed
from geoservo.transport.image_error import ImageTermSettings, estimate_image_error, prepare_target
from geoservo.transport.measure import depth_measure

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("files", nargs="*", help="TARGET.npz CURRENT.npz (default: a known motion of the real frame)")
p.add_argument("--out", type=Path, required=True, help="the PNG to write")
p.add_argument("--reference", default=str(Path(__file__).resolve().parents[2] / "shared" / "reference"))
args = p.parse_args()

if len(args.files) == 2:
    (target_m, intr, _), (current_m, _, _) = (load_depth_file(Path(f)) for f in args.files)
    motion = None
else:
    path = Path(args.reference) / "target_square_hole.npz"
    if args.files or not path.is_file():
        sys.exit(f"one_ot_solve: give TARGET.npz CURRENT.npz, or a reference folder with {path.name}")
    intr, target_m = CameraIntrinsics(), depth_to_metres(np.load(path)["depth_image"])
    motion = camera_motion([2, 0, 0], [0, 1, 0])  # current camera = target camera moved by this
    current_m = warp_depth(target_m, intr, motion.matrix)

settings = ImageTermSettings()  # the defaults of the servo's image term
target = prepare_target(target_m, intr, settings)  # ROI band, target measure, its blur and bias
err = estimate_image_error(current_m, intr, target, settings)  # the OT solve(s) and the rigid fit of F
print(f"iterations: {err.iterations}  converged: {err.converged}  marginal error: {err.marginal_error:.2e}")
print(f"F translation (mm): {np.array2string(1e3 * err.F.translation, precision=2)}")
if motion is not None:
    t, r = removed(motion, err.F)
    print(f"removed by F^-1: translation {t:.1f} %, rotation {r:.1f} %")

current = depth_measure(current_m, intr, settings.measure, target.band).mass
fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
for ax, mass, title in ((axes[0], current, "current -> T(x)"), (axes[1], target.measure.mass, "target")):
    ax.imshow(np.where(mass > 0, mass, np.nan), cmap="viridis")
    ax.set_title(title)
ok = (err.map_weights > 0) & np.all(np.isfinite(err.image_cells), axis=1)
src, dst = err.source_cells[ok], err.image_cells[ok]
d = dst - src  # (row, col) cell displacements
axes[0].quiver(src[:, 1], src[:, 0], d[:, 1], d[:, 0], angles="xy", scale_units="xy", scale=1, color="r")
args.out.parent.mkdir(parents=True, exist_ok=True)
fig.savefig(args.out, dpi=100)
print(f"wrote {args.out}")

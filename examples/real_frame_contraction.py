"""One OT solve between the real taught frame and known motions of it: how much F removes.

    python examples/real_frame_contraction.py [--kind grid|cloud] [--resolution 30 40]
        [--refinements 8] [--depth-weight 300] [--reference ../shared/reference]

Prints the per-motion table of the README ("The image term on real frames"): the real
RealSense target frame warped by each known camera motion, the default image error F, and
the percent of the translation and rotation that moving the camera by F^-1 removes.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

from geoservo.camera_model import CameraIntrinsics
from geoservo.transport.contraction import MOTIONS, contraction_table
from geoservo.transport.image_error import ImageTermSettings
from geoservo.transport.measure import MeasureSettings

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("--kind", choices=("grid", "cloud"), default="grid")
p.add_argument("--resolution", type=int, nargs=2, default=(30, 40))
p.add_argument("--refinements", type=int, default=ImageTermSettings.refinements)
p.add_argument("--depth-weight", type=float, default=ImageTermSettings.depth_weight)
p.add_argument("--motions", nargs="*", default=None, help="motion names (default: all)")
p.add_argument("--reference", default=str(Path(__file__).resolve().parents[2] / "shared" / "reference"))
args = p.parse_args()

path = Path(args.reference) / "target_square_hole.npz"
if not path.is_file():
    sys.exit(f"real_frame_contraction: no reference frame at {path} (pass --reference DIR)")
taught = np.load(path)["depth_image"]
settings = ImageTermSettings(
    measure=MeasureSettings(kind=args.kind, resolution=tuple(args.resolution)),
    refinements=args.refinements,
    depth_weight=args.depth_weight,
)
motions = {n: MOTIONS[n] for n in (args.motions or MOTIONS)}
rows = contraction_table(taught, CameraIntrinsics(), settings, motions)
rows_cols = f"{args.resolution[0]}x{args.resolution[1]}"
print(f"| motion | {args.kind} {rows_cols}: translation / rotation removed (%) | ms |")
print("| --- | --- | --- |")
for r in rows:
    print(f"| {r.motion} | {r.translation_removed:.1f} / {r.rotation_removed:.1f} | {r.solve_ms:.0f} |")
worst_t = min(r.translation_removed for r in rows)
worst_r = min(r.rotation_removed for r in rows)
print(f"| worst | {worst_t:.1f} / {worst_r:.1f} | median {np.median([r.solve_ms for r in rows]):.0f} |")

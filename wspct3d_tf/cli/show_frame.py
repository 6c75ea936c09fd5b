"""`tools/show_frame.py ROOT ID --out PNG`: a frame's image with projected 3D boxes above its BEV.

Labels (when `label_2/` exists) are drawn for diagnostics only.
"""

from __future__ import annotations

import argparse

from wspct3d_tf.cli.common import prog, run_tool
from wspct3d_tf.data.dataset import KittiDataset

PROG = prog("show-frame")
from wspct3d_tf.visualization.overlay import frame_picture, save_picture


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("root", help="KITTI object folder (holds training/)")
    p.add_argument("frame_id", help="frame id, e.g. 000003")
    p.add_argument("--out", required=True, help="output picture (.png or .jpg)")
    p.add_argument("--split", "--subset", dest="subset", default="training", choices=["training", "testing"],
                   help="sub-folder of ROOT (default: training)")
    p.add_argument("--no-labels", action="store_true", help="do not draw label_2 boxes")
    p.add_argument("--width", type=int, default=None, help="output width in pixels (default: image width)")
    p.add_argument("--px-per-m", type=float, default=8.0, help="BEV resolution (default 8)")
    p.add_argument("--x-range", type=float, nargs=2, default=[-40.0, 40.0], metavar=("MIN", "MAX"))
    p.add_argument("--z-range", type=float, nargs=2, default=[0.0, 70.0], metavar=("MIN", "MAX"))
    p.add_argument("--points-on-image", action="store_true", help="also project the LiDAR points into the image")
    p.add_argument("--color-bits", type=int, default=8, help="bits per channel kept (5 makes small PNGs)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool(PROG, lambda: run(args))


def run(args: argparse.Namespace) -> int:
    ds = KittiDataset(args.root, split=None, subset=args.subset, frame_ids=[args.frame_id], require_images=True)
    fid = ds.frame_ids[0]
    labels = ds.labels(fid) if (ds.has_labels and not args.no_labels) else None
    img = frame_picture(ds.points(fid), ds.image(fid), ds.calib(fid), labels, width=args.width,
                        x_range=tuple(args.x_range), z_range=tuple(args.z_range), px_per_m=args.px_per_m,
                        points_on_image=args.points_on_image)
    out = save_picture(args.out, img, args.color_bits)
    print(f"wrote {out} ({img.shape[1]}x{img.shape[0]})")
    return 0

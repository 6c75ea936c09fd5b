"""`tools/visualize.py`: headless pictures of frames: GT, proposals and detections, camera + BEV.

    tools/visualize.py --data-root D --frames 000001 000003 [--results DIR] [--proposals]
        [--cache-dir C] [--subset testing] --out DIR

Each frame gives OUT/NNNNNN.png: the camera image with every box projected, above two
bird's-eye views side by side (GT + proposals | GT + detections). GT only when the frame
has labels (green), proposals yellow, detections red.
"""

from __future__ import annotations

import argparse
import sys

from wspct3d_tf.cli.common import prog, run_tool

PROG = prog("visualize")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--data-root", required=True, help="KITTI object folder")
    p.add_argument("--subset", default="training", choices=["training", "testing"])
    p.add_argument("--frames", nargs="+", required=True, help="frame ids")
    p.add_argument("--results", help="folder of KITTI result files to draw as detections")
    p.add_argument("--proposals", action="store_true", help="draw the test proposals (cached, else UPM's)")
    p.add_argument("--module", default="upm", choices=["upm", "uvpm"], help="proposal module of --proposals")
    p.add_argument("--cache-dir", help="derived-data cache (read; UPM proposals computed here are written)")
    p.add_argument("--config", help="config file or name (map / UPM settings; default: package defaults)")
    p.add_argument("--width", type=int, default=1242, help="picture width in pixels (default 1242)")
    p.add_argument("--color-bits", type=int, default=8, help="bits per colour channel kept (smaller PNGs)")
    p.add_argument("--out", required=True, help="picture folder")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool(PROG, lambda: run(args))


def run(args: argparse.Namespace) -> int:
    from wspct3d_tf.config import load_config
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.inference.detect_tool import visualize_frames

    cfg = load_config(args.config)
    ds = KittiDataset(args.data_root, split=None, subset=args.subset, frame_ids=args.frames,
                      require_images=True)
    paths = visualize_frames(ds, ds.frame_ids, args.out, cfg, results_dir=args.results,
                             show_proposals=args.proposals, cache_dir=args.cache_dir, module=args.module,
                             color_bits=args.color_bits, width=args.width)
    print(f"wrote {len(paths)} pictures to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

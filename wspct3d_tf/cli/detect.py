"""`tools/detect.py`: run the detector, write KITTI result files (16 fields) and optional pictures.

    tools/detect.py --model RUN_DIR --data-root D [--split val | --frames 000001 000007]
        [--subset testing] [--cache-dir C] [--pictures] --out DIR
    tools/detect.py --model student.keras --proposals upm --bin F.bin --calib C.txt [--image I.png] --out DIR

A frame with bad input (truncated / empty .bin, malformed calib) is skipped with an
error naming the file (and its result file from an earlier run removed, so evaluate
never scores a stale one); the others are processed and the exit status is 1.
"""

from __future__ import annotations

import argparse
import logging
import sys

from wspct3d_tf.cli.common import add_set_argument, config_overrides, prog, run_tool
from wspct3d_tf.errors import WSPCT3DError

PROG = prog("detect")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--model", required=True, help="student .keras, or a train_student run folder "
                   "(student.keras + config.yaml)")
    p.add_argument("--config", help="config file or name (default: the run folder's config.yaml, else defaults)")
    add_set_argument(p, "config override (repeatable)")
    p.add_argument("--proposals", choices=["upm", "uvpm"], help="proposal module (default: student.proposals)")
    p.add_argument("--uvpm-model", help="trained uvpm.keras for --proposals uvpm (default: uvpm.model_path)")
    p.add_argument("--data-root", help="KITTI object folder")
    p.add_argument("--subset", default="training", choices=["training", "testing"],
                   help="KITTI subset folder (testing has no label_2)")
    sel = p.add_mutually_exclusive_group()
    sel.add_argument("--split", help="ImageSets split name or file (default: every frame of velodyne/)")
    sel.add_argument("--frames", nargs="+", help="explicit frame ids")
    p.add_argument("--bin", help="raw velodyne .bin (no dataset layout; needs --calib)")
    p.add_argument("--calib", help="calib file of --bin")
    p.add_argument("--image", help="camera image of --bin (optional; for clipping and pictures)")
    p.add_argument("--cache-dir", help="derived-data cache (XYZ maps, planes, proposals); must be writable")
    p.add_argument("--pictures", action="store_true", help="also write OUT/pictures/NNNNNN.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="result folder (NNNNNN.txt)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    # disk full, permission: one line, exit 1; the file being written was not left half-written
    return run_tool(PROG, lambda: run(args))


def run(args: argparse.Namespace) -> int:
    from wspct3d_tf.inference.detect_tool import run_detect

    if args.bin and args.data_root:
        raise WSPCT3DError("give either --data-root or --bin, not both")
    report = run_detect(args.model, args.out, data_root=args.data_root, split=args.split,
                        frame_ids=args.frames, subset=args.subset, bin_path=args.bin,
                        calib_path=args.calib, image_path=args.image, config=args.config,
                        overrides=config_overrides(args),
                        proposals=args.proposals, cache_dir=args.cache_dir, uvpm_model=args.uvpm_model,
                        pictures=args.pictures, show_progress=not args.quiet)
    n = sum(report.detections.values())
    print(f"wrote {len(report.written)} result files ({n} detections) to {args.out}")
    if report.pictures:
        print(f"wrote {len(report.pictures)} pictures to {report.pictures[0].parent}")
    if report.failed:
        print(f"{PROG}: {len(report.failed)} frame(s) failed:", file=sys.stderr)
        for fid, msg in report.failed.items():
            print(f"  {fid}: {msg}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`tools/train_student.py`: distil a trained teacher into the LiDAR student (DESIGN.md section 7).

    tools/train_student.py --config configs/variant5.yaml --data-root data/synthetic \\
        --teacher runs/teacher/teacher.keras --out runs/student5 [--steps 2000] \\
        [--strategy default|mirrored|multiworker] [--set distill.batch_frames=2 ...]

Re-running the same command after a crash resumes from RUN_DIR/backup.
"""

from __future__ import annotations

import argparse
import logging
import sys

from wspct3d_tf.config import load_config, parse_override
from wspct3d_tf.errors import WSPCT3DError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train_student", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="variant5", help="config file or name under configs/ (default variant5)")
    p.add_argument("--data-root", help="KITTI object folder (default: config data.root)")
    p.add_argument("--teacher", help="trained teacher .keras (needed unless teacher outputs are cached)")
    p.add_argument("--cache-dir", help="derived data folder (default: config data.cache_dir or ROOT/cache)")
    p.add_argument("--strategy", default="default", choices=["default", "mirrored", "multiworker"])
    p.add_argument("--steps", type=int, help="optimizer steps (default: config distill.steps)")
    p.add_argument("--epochs", type=int, help="epochs of distill.steps_per_epoch steps")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. student.crop_size=64 (repeatable)")
    p.add_argument("--no-eval", action="store_true", help="skip the val-AP callback")
    p.add_argument("--out", required=True, help="run folder (RUN_DIR)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from wspct3d_tf.training.student_trainer import train_student

    try:
        cfg = load_config(args.config, dict(parse_override(o) for o in args.overrides))
        result = train_student(cfg, args.out, teacher=args.teacher, data_root=args.data_root,
                               cache_dir=args.cache_dir, strategy=args.strategy, steps=args.steps,
                               epochs=args.epochs, evaluate=not args.no_eval)
    except WSPCT3DError as e:
        print(f"train_student: error: {e}", file=sys.stderr)
        return 2
    print(f"trained {result.steps} steps; student saved to {result.student_path}")
    return 0

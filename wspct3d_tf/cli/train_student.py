"""`tools/train_student.py`: distil a trained teacher into the LiDAR student (DESIGN.md section 7).

    tools/train_student.py --config configs/variant5.yaml --data-root data/synthetic \\
        --teacher runs/teacher/teacher.keras --out runs/student5 [--steps 2000] \\
        [--strategy default|mirrored|multiworker] [--set distill.batch_frames=2 ...]

Re-running the same command after a crash (or Ctrl-C) resumes from RUN_DIR/backup; a
resume with `--set` values that change the model's shape is refused, naming them. A
finished run folder is left alone (exit 0) unless `--force`.
"""

from __future__ import annotations

import argparse
import logging
import sys

from wspct3d_tf.cli.common import add_set_argument, config_overrides, positive_int, prog, run_tool
from wspct3d_tf.config import load_config

PROG = prog("train-student")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="variant5", help="config file or name under configs/ (default variant5)")
    p.add_argument("--data-root", help="KITTI object folder (default: config data.root)")
    p.add_argument("--teacher", help="trained teacher .keras (needed unless teacher outputs are cached)")
    p.add_argument("--cache-dir", help="derived data folder (default: config data.cache_dir or ROOT/cache)")
    p.add_argument("--strategy", default="default", choices=["default", "mirrored", "multiworker"])
    p.add_argument("--steps", type=positive_int, help="optimizer steps (default: config distill.steps)")
    p.add_argument("--epochs", type=positive_int, help="epochs of distill.steps_per_epoch steps")
    add_set_argument(p, "config override, e.g. student.crop_size=64 (repeatable)")
    p.add_argument("--no-eval", action="store_true", help="skip the val-AP callback")
    p.add_argument("--force", action="store_true",
                   help="train again from scratch although RUN_DIR holds a finished (or interrupted) run")
    p.add_argument("--out", required=True, help="run folder (RUN_DIR)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    return run_tool(PROG, lambda: run(args), resumable=True)


def run(args: argparse.Namespace) -> int:
    from wspct3d_tf.training.student_trainer import STUDENT_FILE, run_state, train_student

    cfg = load_config(args.config, config_overrides(args))  # validated first
    if run_state(args.out) == "finished" and not args.force:
        print(f"{args.out} is a finished run ({args.out}/{STUDENT_FILE}); nothing to do "
              "(--force trains it again from scratch, or give another --out)")
        return 0
    result = train_student(cfg, args.out, teacher=args.teacher, data_root=args.data_root,
                           cache_dir=args.cache_dir, strategy=args.strategy, steps=args.steps,
                           epochs=args.epochs, evaluate=not args.no_eval, force=args.force)
    if result.recovered:
        print(result.recovered)
    resumed = f" (resumed after epoch {result.resumed_epoch})" if result.resumed_epoch else ""
    print(f"trained {result.steps} steps{resumed}; student saved to {result.student_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

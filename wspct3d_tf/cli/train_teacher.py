"""`tools/train_teacher.py --crops DIR --epochs E --out DIR`: train the image teacher with model.fit.

Thin wrapper over `wspct3d_tf.training.teacher_trainer.train_teacher`. The run
folder gets best.keras / last.keras / teacher.keras, backup/ (rerun the same
command to resume an interrupted run from its last epoch), logs/ (TensorBoard),
history.csv, train_args.json and metrics.json. Defaults come from the config's
`teacher` section (`--config`, `--set teacher.KEY=VALUE`); flags override them.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from wspct3d_tf.cli.common import (add_set_argument, config_overrides, fraction, positive_float, positive_int, prog,
                                    run_tool)

PROG = prog("train-teacher")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--crops", required=True, help="crop folder (labels.csv + images)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--epochs", type=positive_int, help="epochs (config: teacher.epochs)")
    val = p.add_mutually_exclusive_group()
    val.add_argument("--val-crops", help="validation crop folder")
    val.add_argument("--val-fraction", type=fraction, help="hold out this share of --crops (config: teacher.val_fraction)")
    p.add_argument("--imagenet-weights", help="local VGG16 notop .h5 (vgg16_weights_tf_dim_ordering_tf_kernels_notop.h5)")
    p.add_argument("--architecture", choices=["vgg16", "vs3d"], help="teacher network (config: teacher.architecture)")
    p.add_argument("--crop-size", type=positive_int, help="crop side (config: teacher.crop_size, VS3D 64)")
    p.add_argument("--batch-size", type=positive_int, help="crops per batch (config: teacher.batch_size)")
    p.add_argument("--learning-rate", type=positive_float, help="Adam learning rate (config: teacher.learning_rate)")
    p.add_argument("--strategy", default="default", choices=["default", "mirrored", "multiworker"],
                   help="tf.distribute strategy")
    p.add_argument("--seed", type=int, help="seed (config: seed)")
    p.add_argument("--config", help="YAML config (path or name under configs/)")
    add_set_argument(p, "config override, repeatable")
    p.add_argument("--quiet", action="store_true", help="one line per epoch instead of a progress bar")
    return p


def resolve(args: argparse.Namespace):
    """Config + flags -> (TeacherConfig, seed)."""
    from wspct3d_tf.config import load_config

    cfg = load_config(args.config, config_overrides(args))
    flags = {"epochs": args.epochs, "val_fraction": args.val_fraction, "imagenet_weights": args.imagenet_weights,
             "architecture": args.architecture, "crop_size": args.crop_size, "batch_size": args.batch_size,
             "learning_rate": args.learning_rate}
    teacher = dataclasses.replace(cfg.teacher, **{k: v for k, v in flags.items() if v is not None})
    return teacher, cfg.seed if args.seed is None else args.seed


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool(PROG, lambda: run(args), resumable=True)


def run(args: argparse.Namespace) -> int:
    from wspct3d_tf.training.teacher_trainer import train_teacher

    teacher, seed = resolve(args)
    res = train_teacher(teacher, args.crops, args.out, val_crops=args.val_crops, strategy=args.strategy,
                        seed=seed, verbose=2 if args.quiet else 1)
    m = res["metrics"]
    print(f"teacher: {args.out}/teacher.keras  held-out n={m['n']} class accuracy {m['class_accuracy']:.3f}  "
          f"viewpoint median error {m['viewpoint_median_error_deg']:.1f} deg  "
          f"train time {res['train_seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

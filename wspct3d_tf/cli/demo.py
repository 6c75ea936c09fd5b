"""`tools/demo.py`: the end-to-end demo on synthetic data (what `make demo` runs).

    tools/demo.py --out runs/demo [--variant 5] [--frames N] [--quick] [--oracle] [--set KEY=VALUE ...]

Stages (synthetic data, teacher crops, teacher, prepare, UVPM, student, evaluation,
pictures) are skipped when already done, so an interrupted demo resumes.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging

from wspct3d_tf.cli.common import add_set_argument, config_overrides, positive_int, prog, run_tool

PROG = prog("demo")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="demo folder (resumable)")
    p.add_argument("--variant", type=int, default=5, choices=range(0, 6))
    p.add_argument("--frames", type=positive_int, help="synthetic frames (default 48; 8 with --quick)")
    p.add_argument("--steps", type=positive_int, help="student training steps")
    p.add_argument("--quick", action="store_true", help="tiny sizes: a smoke run of every stage")
    p.add_argument("--oracle", action="store_true",
                   help="also train an ORACLE student (labels in place of the teacher; an upper bound, labelled)")
    p.add_argument("--seed", type=int, default=0)
    add_set_argument(p, "config override over the demo's own, e.g. student.crop_frame=proposal (repeatable)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool(PROG, lambda: run(args), resumable=True)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from wspct3d_tf.inference.demo import QUICK, DemoSize, run_demo

    size = QUICK if args.quick else DemoSize()
    if args.frames:
        size = dataclasses.replace(size, frames=args.frames)
    if args.steps:
        size = dataclasses.replace(size, student_steps=args.steps)
    if args.oracle:
        size = dataclasses.replace(size, oracle=True)
    overrides = config_overrides(args)
    run_demo(args.out, variant=args.variant, size=size, seed=args.seed, overrides=overrides)
    return 0

"""`tools/learning_curve.py`: a student's AP3D, yaw error and class precision every N steps.

    tools/learning_curve.py --run D [--variants 0 4] [--signals teacher oracle]
        [--steps 2000] [--every 200] [--out D/curves] [--seed 0]

D is a finished `tools/demo.py` folder. Writes OUT/curves.md, OUT/curves_*.png and one
OUT/v{V}_{signal}/curve.json per curve; rerunning the command resumes. "oracle" curves use the
labels in place of the teacher (an upper bound, named ORACLE, never weak supervision); see
`wspct3d_tf.evaluation.learning_curve`.
"""

from __future__ import annotations

import argparse
import logging

from wspct3d_tf.cli.common import prog, run_tool

PROG = prog("learning-curve")


def build_parser() -> argparse.ArgumentParser:
    from wspct3d_tf.evaluation.learning_curve import SIGNALS

    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--run", required=True, help="a finished tools/demo.py folder (data, caches, teacher)")
    p.add_argument("--variants", type=int, nargs="+", default=[0, 4], choices=range(6), metavar="V",
                   help="student variants (default 0 4; UPM proposals for 0-4)")
    p.add_argument("--signals", nargs="+", default=list(SIGNALS), choices=SIGNALS,
                   help="teacher (weak supervision) and/or oracle (labels: an upper bound)")
    p.add_argument("--steps", type=int, default=2000, help="training steps per curve (default 2000)")
    p.add_argument("--every", type=int, default=200, help="a point every N steps (default 200)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="output folder (default RUN/curves)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    return run_tool(PROG, lambda: run(args), resumable=True)


def run(args) -> int:
    from pathlib import Path

    from wspct3d_tf.evaluation.learning_curve import run_learning_curves

    out = Path(args.out) if args.out else Path(args.run) / "curves"
    run_learning_curves(args.run, args.variants, args.signals, args.steps, args.every, out, seed=args.seed)
    print((out / "curves.md").read_text(), end="")
    print(f"curves: {out}/curves.md, {out}/curves_*.png")
    return 0

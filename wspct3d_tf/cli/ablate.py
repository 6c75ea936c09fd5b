"""`tools/ablate.py`: reproduce the ablation (Tables 1 and 2): train and evaluate variants 1..5.

    tools/ablate.py --variant 4 --data-root data/synthetic --teacher runs/teacher/teacher.keras \\
        --steps 2000 --out runs/ablation [--reuse] [--all] [--set student.crop_size=64 ...]

Needs the prepared cache (tools/prepare_data.py; for variant 5 also the UVPM proposals).
Prints the rows next to the paper's and writes OUT/ablation.md and OUT/ablation.json.
"""

from __future__ import annotations

import argparse
import logging

from wspct3d_tf.cli.common import add_set_argument, config_overrides, positive_int, prog, run_tool

PROG = prog("ablate")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--variant", type=int, action="append", choices=range(0, 6), default=[],
                   help="variant to run (repeatable); 0 = VS3D's student")
    p.add_argument("--all", action="store_true", help="variants 1..5")
    p.add_argument("--data-root", required=True, help="KITTI object folder (val labels for evaluation)")
    p.add_argument("--teacher", help="trained teacher .keras")
    p.add_argument("--uvpm", help="trained UVPM .keras (variant 5, when its proposals are not cached)")
    p.add_argument("--cache-dir", help="prepared cache (default ROOT/cache)")
    p.add_argument("--steps", type=positive_int, help="training steps per variant")
    p.add_argument("--reuse", action="store_true", help="reuse OUT/variantN/student.keras when present")
    p.add_argument("--no-baselines", action="store_true", help="skip untrained-student / raw-proposal rows")
    add_set_argument(p)
    p.add_argument("--out", required=True, help="ablation folder")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not (args.variant or args.all):
        parser.error("give --variant N (repeatable) or --all")  # a usage error: exit 2
    return run_tool(PROG, lambda: run(args), resumable=True)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    variants = sorted(set(args.variant) | (set(range(1, 6)) if args.all else set()))
    from wspct3d_tf.inference.ablation import ablate

    ablate(variants, args.data_root, args.out, teacher=args.teacher, steps=args.steps, reuse=args.reuse,
           overrides=config_overrides(args), cache_dir=args.cache_dir,
           uvpm_model=args.uvpm, baselines=not args.no_baselines)
    return 0

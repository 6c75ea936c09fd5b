"""`tools/make_synthetic.py --out DIR --frames N --seed S`: write a synthetic KITTI-format dataset."""

from __future__ import annotations

import argparse
import json
import sys
import time

from wspct3d_tf.cli.common import add_set_argument, config_overrides, positive_int, prog, run_tool
from wspct3d_tf.config import SyntheticConfig, load_config
from wspct3d_tf.data.synthetic import benchmark_generator, generate_dataset
from wspct3d_tf.errors import WSPCT3DError

PROG = prog("make-synthetic")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--out", help="destination root (gets training/ and ImageSets/)")
    p.add_argument("--frames", type=positive_int, default=None, help="number of frames (default: config synthetic.frames)")
    p.add_argument("--seed", type=int, default=None, help="dataset seed (default: config synthetic.seed)")
    p.add_argument("--val-fraction", type=float, default=None, help="share of frames in val.txt (default 0.5)")
    p.add_argument("--workers", type=positive_int, default=1, help="processes (frames are independent)")
    p.add_argument("--config", default=None, help="YAML config (its synthetic: section is used)")
    add_set_argument(p, "config override, e.g. --set synthetic.cars_per_frame=[2,6]")
    p.add_argument("--benchmark", type=int, default=0, metavar="N",
                   help="time N frames in this process (no files) and print JSON")
    p.add_argument("--no-render", action="store_true", help="with --benchmark: LiDAR + labels only")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.out and not args.benchmark:
        parser.error("--out is required (unless --benchmark N)")  # a usage error: exit 2
    return run_tool(PROG, lambda: run(args))


def run(args: argparse.Namespace) -> int:
    try:
        overrides = config_overrides(args)
        cfg: SyntheticConfig = load_config(args.config, overrides or None).synthetic
        seed = cfg.seed if args.seed is None else args.seed
        if args.benchmark:
            print(json.dumps(benchmark_generator(args.benchmark, seed, render=not args.no_render, cfg=cfg)))
            return 0
        frames = cfg.frames if args.frames is None else args.frames
        val = cfg.val_fraction if args.val_fraction is None else args.val_fraction
        t0 = time.perf_counter()
        out = generate_dataset(args.out, frames=frames, seed=seed, val_fraction=val, cfg=cfg,
                               workers=args.workers, show_progress=True)
    except (WSPCT3DError, ValueError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    dt = time.perf_counter() - t0
    print(f"wrote {frames} frames to {out} in {dt:.1f} s ({frames / dt:.2f} frames/s, {args.workers} worker(s))")
    return 0

#!/usr/bin/env python3
"""Time the KITTI evaluator on 3769 random KITTI-like frames (val-split size).

    .venv/bin/python benchmarks/bench_eval.py [--frames 3769] [--seed 0] [--repeats 3]

Prints JSON: wall seconds (best of repeats), peak RSS, counts. Target: <= 5 s, < 2 GB on 2 cores.
"""
import argparse
import json
import sys

from wspct3d_tf.evaluation.benchmark import benchmark_evaluation


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=3769)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    print(json.dumps(benchmark_evaluation(args.frames, args.seed, args.repeats)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

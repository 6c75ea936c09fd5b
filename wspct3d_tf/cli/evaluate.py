"""`tools/evaluate.py --label-dir L --result-dir R`: KITTI AP (official devkit protocol) of result files."""

from __future__ import annotations

import argparse
import sys

from wspct3d_tf.cli.common import iou_threshold, prog, run_tool
from wspct3d_tf.config import load_config
from wspct3d_tf.errors import WSPCT3DError

PROG = prog("evaluate")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--label-dir", required=True, help="KITTI label_2 folder")
    p.add_argument("--result-dir", required=True,
                   help="folder of NNNNNN.txt result files (or its data/ subfolder, devkit layout); "
                        "a frame without a file has no detections")
    p.add_argument("--split", default=None, help="split file (frame ids); default: every label file")
    p.add_argument("--config", default=None, help="YAML config whose eval: section gives the defaults")
    p.add_argument("--classes", nargs="+", default=None, help="classes to report (default: eval.classes, Car)")
    p.add_argument("--trained-classes", nargs="+", default=None,
                   help="classes the detector was trained for (default: those in the results); "
                        "others are reported as 'not trained'")
    p.add_argument("--iou", nargs="+", type=iou_threshold, default=None,
                   help="IoU thresholds (default: eval.iou_thresholds, 0.3 0.5)")
    p.add_argument("--metric", choices=["R11", "R40", "both"], default=None,
                   help="R11 (11 recall points, VS3D / paper tables), R40 (40 points) or both "
                        "(default: eval.metrics, both)")
    p.add_argument("--kinds", nargs="+", default=None, choices=["bbox", "bev", "3d", "aos"],
                   help="what to evaluate (default: eval.kinds, all four)")
    p.add_argument("--json", default=None, help="write results (AP, curves, counts) to this JSON file")
    p.add_argument("--plot-dir", default=None, help="write PR curves as PNG here")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool(PROG, lambda: run(args))


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from wspct3d_tf.evaluation.kitti_eval import run_evaluation
    from wspct3d_tf.evaluation.report import format_table, write_json

    try:
        # output paths checked before the (long) evaluation: a folder given as --json, a file as --plot-dir
        if args.json and Path(args.json).is_dir():
            raise WSPCT3DError(f"--json {args.json} is a folder; give a file name, e.g. {Path(args.json) / 'ap.json'}")
        if args.plot_dir and Path(args.plot_dir).exists() and not Path(args.plot_dir).is_dir():
            raise WSPCT3DError(f"--plot-dir {args.plot_dir} is a file; give a folder")
        cfg = load_config(args.config).eval
        if args.metric is None:
            metrics = list(cfg.metrics)
        else:
            metrics = ["R11", "R40"] if args.metric == "both" else [args.metric]
        res = run_evaluation(args.label_dir, args.result_dir, args.split, classes=args.classes or cfg.classes,
                             iou_thresholds=args.iou or cfg.iou_thresholds, metrics=metrics,
                             kinds=args.kinds or cfg.kinds, trained_classes=args.trained_classes)
        print(format_table(res))
        if args.json:
            write_json(res, args.json)
            print(f"wrote {args.json}")
        if args.plot_dir:
            from wspct3d_tf.evaluation.plots import save_pr_curves

            paths = save_pr_curves(res, args.plot_dir)
            print(f"wrote {len(paths)} PR curves to {args.plot_dir}")
    except (WSPCT3DError, ValueError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

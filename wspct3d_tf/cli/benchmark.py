"""`tools/benchmark.py`: per-stage medians, p90 and peak memory over real or synthetic frames.

    tools/benchmark.py [--stages xyz_map plane upm uvpm teacher_crops student nms evaluation
                                 end_to_end train_step input_pipeline teacher_train]
        [--data-root D | --synthetic] [--frames N] [--repeats R] [--json OUT]
        [--variants 0 1 2 3 4 5] [--input-modes memory tfrecord] [--set performance.precision=...]
    tools/benchmark.py --suite gpu [--quick] [--json OUT] [--md OUT]

train_step, input_pipeline and teacher_train need no frames (synthetic, sized by the config: --set
student.crop_size=32 ...). `--suite gpu` is the prepared GPU check (benchmarks/gpu_suite.py,
8 minutes on one GPU; --quick: tiny sizes, runs on a CPU in a few minutes).

Default data: ../shared/kitti_sample next to the repository when present (real frames,
~120k points), else a freshly generated synthetic set. Run it niced on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

from wspct3d_tf.cli.common import add_set_argument, config_overrides, prog, run_tool
from wspct3d_tf.config import load_config
from wspct3d_tf.errors import WSPCT3DError

PROG = prog("benchmark")

REPO = Path(__file__).resolve().parents[2]
KITTI_SAMPLE = REPO.parent / "shared" / "kitti_sample"  # the six real frames next to the checkout


def build_parser() -> argparse.ArgumentParser:
    from wspct3d_tf.benchmarks.stages import STAGES

    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--stages", nargs="+", default=list(STAGES), choices=list(STAGES))
    src = p.add_mutually_exclusive_group()
    src.add_argument("--data-root", help="KITTI object folder (default: ../shared/kitti_sample if present)")
    src.add_argument("--synthetic", action="store_true", help="generate synthetic frames instead")
    p.add_argument("--split", default=None, help="split of --data-root (default: every frame)")
    p.add_argument("--frames", type=int, default=6, help="frames to use (default 6)")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per frame (default 3)")
    p.add_argument("--eval-frames", type=int, default=3769, help="synthetic annotated frames for the "
                   "evaluation stage (default 3769, KITTI val)")
    p.add_argument("--config", default=None, help="config file or name (default: package defaults)")
    add_set_argument(p, "config override, e.g. student.crop_size=64 (repeatable)")
    p.add_argument("--json", default=None, help="write the results here (atomic)")
    p.add_argument("--variants", type=int, nargs="+", default=None,
                   help="train_step: variants to time (default: the config's)")
    p.add_argument("--input-modes", nargs="+", default=["memory", "tfrecord"], choices=["memory", "tfrecord"],
                   help="input_pipeline: pipelines to time")
    p.add_argument("--suite", choices=["gpu"], default=None, help="run the prepared GPU check instead of --stages")
    p.add_argument("--quick", action="store_true", help="--suite: tiny sizes (CPU smoke run)")
    p.add_argument("--budget-s", type=float, default=450.0, help="--suite: start no row after this many s")
    p.add_argument("--md", default=None, help="--suite: write the markdown table here (atomic)")
    return p


def machine() -> dict:
    """CPU model, core count, Python / TensorFlow versions: what a timing was measured on."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import tensorflow as tf

    return {"cpu": model, "nproc": os.cpu_count(), "python": platform.python_version(),
            "tensorflow": tf.__version__, "gpus": len(tf.config.list_physical_devices("GPU"))}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool(PROG, lambda: run(args))


def run(args: argparse.Namespace) -> int:
    from wspct3d_tf.benchmarks.stages import format_table, run_benchmark, synthetic_dataset
    from wspct3d_tf.data.dataset import KittiDataset

    if args.suite:
        return run_suite(args)
    try:
        cfg = load_config(args.config, config_overrides(args))
        from wspct3d_tf.training.seeding import seed_run

        seed_run(cfg)  # performance.deterministic: time the stages as a deterministic run runs them
        tmp = None
        from wspct3d_tf.benchmarks.stages import TRAIN_STAGES

        if all(s in TRAIN_STAGES for s in args.stages):
            ds, ids, source = None, [], "synthetic train frames (no scans needed)"
        elif args.synthetic or (args.data_root is None and not (KITTI_SAMPLE / "training" / "velodyne").is_dir()):
            tmp = tempfile.TemporaryDirectory(prefix="wspct3d-bench-")
            ds = synthetic_dataset(tmp.name, args.frames, cfg.seed)
            source = f"synthetic ({args.frames} generated frames)"
        else:
            root = Path(args.data_root) if args.data_root else KITTI_SAMPLE
            ds = KittiDataset(root, split=args.split)
            source = str(root)
        if ds is not None:
            ids = ds.frame_ids[:args.frames]
        info = machine()
        print(f"data: {source}, {len(ids)} frames; repeats {args.repeats}; "
              f"{info['cpu']} x{info['nproc']}, TF {info['tensorflow']}, GPUs {info['gpus']}")
        print(format_table([]))  # header; each stage's line prints as it finishes
        results = run_benchmark(ds, ids, cfg, args.stages, args.repeats, args.eval_frames,
                                variants=args.variants, input_modes=args.input_modes)
        if args.json:
            from wspct3d_tf.utils.io import atomic_write_text

            atomic_write_text(args.json, json.dumps({"data": source, "frames": ids, "repeats": args.repeats,
                                                     "machine": info,
                                                     "stages": [r.as_dict() for r in results]}, indent=2))
            print(f"wrote {args.json}")
        if tmp is not None:
            tmp.cleanup()
    except (WSPCT3DError, ValueError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    return 0


def run_suite(args) -> int:
    """`--suite gpu`: every row of benchmarks.gpu_suite, JSON + markdown."""
    from wspct3d_tf.benchmarks.gpu_suite import markdown_table, run_gpu_suite
    from wspct3d_tf.utils.io import atomic_write_text

    info = machine()
    print(f"suite gpu{' (quick sizes)' if args.quick else ''}: {info['cpu']} x{info['nproc']}, "
          f"TF {info['tensorflow']}, GPUs {info['gpus']}")
    print("| stage | row | figure | peak GPU MiB |\n|---|---|---|---|")
    result = run_gpu_suite(quick=args.quick, budget_s=args.budget_s)
    result["machine"] = info
    if args.json:
        atomic_write_text(args.json, json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    if args.md:
        atomic_write_text(args.md, markdown_table(result) + "\n")
        print(f"wrote {args.md}")
    return 0 if not any("error" in r for r in result["rows"]) else 1


if __name__ == "__main__":
    sys.exit(main())

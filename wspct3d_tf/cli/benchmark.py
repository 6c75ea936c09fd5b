"""`tools/benchmark.py`: per-stage medians, p90 and peak memory over real or synthetic frames.

    tools/benchmark.py [--stages xyz_map plane upm uvpm teacher_crops student nms evaluation]
        [--data-root D | --synthetic] [--frames N] [--repeats R] [--json OUT]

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

from wspct3d_tf.cli.common import prog, run_tool
from wspct3d_tf.config import load_config, parse_override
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
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. student.crop_size=64 (repeatable)")
    p.add_argument("--json", default=None, help="write the results here (atomic)")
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

    try:
        cfg = load_config(args.config, dict(parse_override(o) for o in args.overrides))
        tmp = None
        if args.synthetic or (args.data_root is None and not (KITTI_SAMPLE / "training" / "velodyne").is_dir()):
            tmp = tempfile.TemporaryDirectory(prefix="wspct3d-bench-")
            ds = synthetic_dataset(tmp.name, args.frames, cfg.seed)
            source = f"synthetic ({args.frames} generated frames)"
        else:
            root = Path(args.data_root) if args.data_root else KITTI_SAMPLE
            ds = KittiDataset(root, split=args.split)
            source = str(root)
        ids = ds.frame_ids[:args.frames]
        info = machine()
        print(f"data: {source}, {len(ids)} frames; repeats {args.repeats}; "
              f"{info['cpu']} x{info['nproc']}, TF {info['tensorflow']}, GPUs {info['gpus']}")
        print(format_table([]))  # header; each stage's line prints as it finishes
        results = run_benchmark(ds, ids, cfg, args.stages, args.repeats, args.eval_frames)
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


if __name__ == "__main__":
    sys.exit(main())

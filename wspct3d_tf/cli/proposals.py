"""`tools/proposals.py --data-root D [--split S] [--module upm|uvpm] [--cache-dir C] [--plot-dir DIR]`.

Proposal diagnostics against label_2 (diagnostics only): recall of labelled cars at
BEV IoU 0.3 / 0.5 and centre distance 1 / 2 m, for all cars and for cars within 40 m
with >= 50 points; proposals and seconds per frame; optional BEV pictures of
proposals vs ground truth. Cached proposals (tools/prepare_data.py) are used when
present, else they are computed. Thin wrapper over `wspct3d_tf.proposals.recall`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from wspct3d_tf.cli.common import add_set_argument, config_overrides, prog, run_tool
from wspct3d_tf.errors import WSPCT3DError

PROG = prog("proposals")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--data-root", required=True, help="KITTI object folder with training/label_2")
    p.add_argument("--split", default="val", help="ImageSets split or file; 'all' = every frame (default: val)")
    p.add_argument("--module", default="upm", help="proposal module (upm, uvpm, ...)")
    p.add_argument("--mode", default="test", choices=["train", "test"], help="training or test proposals")
    p.add_argument("--cache-dir", help="cache folder (default DATA_ROOT/cache when it exists)")
    p.add_argument("--no-cache", action="store_true", help="compute proposals, ignore any cache")
    p.add_argument("--plot-dir", help="write a BEV picture per frame here")
    p.add_argument("--max-frames", type=int, help="only the first N frames")
    p.add_argument("--near-distance", type=float, default=40.0, help="m, 'near' cars (default 40)")
    p.add_argument("--near-points", type=int, default=50, help="min LiDAR points of 'near' cars (default 50)")
    p.add_argument("--json", help="also write the numbers here")
    p.add_argument("--config", help="YAML config (path or name under configs/)")
    add_set_argument(p, "config override, repeatable")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool(PROG, lambda: run(args))


def run(args: argparse.Namespace) -> int:
    try:
        from wspct3d_tf.config import load_config
        from wspct3d_tf.data.dataset import KittiDataset
        from wspct3d_tf.errors import MissingDataError
        from wspct3d_tf.proposals.cache import FrameCache, default_cache_dir
        from wspct3d_tf.proposals.recall import PROPOSAL_MODULES, proposal_recall, save_proposals_bev
        from wspct3d_tf.utils.io import atomic_write_json

        cfg = load_config(args.config, config_overrides(args))
        ds = KittiDataset(args.data_root, split=None if args.split == "all" else args.split)
        if not ds.has_labels:
            raise MissingDataError(f"{ds.dir / 'label_2'} not found: recall needs labels")
        cache = None
        if not args.no_cache:
            cdir = default_cache_dir(args.data_root, args.cache_dir or cfg.data.cache_dir)
            cache = FrameCache(cdir, source=ds) if (args.cache_dir or cdir.is_dir()) else None
        ids = ds.frame_ids[: args.max_frames] if args.max_frames else ds.frame_ids
        res = proposal_recall(ds, cfg, args.module, cache, args.mode, ids, args.near_distance, args.near_points,
                              show_progress=True)
        if args.plot_dir:
            fn = PROPOSAL_MODULES[args.module]
            for fid in ids:
                save_proposals_bev(Path(args.plot_dir) / f"{args.module}_{fid}.png", ds, fid,
                                   fn(ds, fid, cfg, cache, args.mode))
        if args.json:
            atomic_write_json(args.json, res)
    except (WSPCT3DError, KeyError) as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1
    print(f"{res['module']} ({res['mode']}) on {res['frames']} frames: {res['proposals_per_frame']:.1f} proposals/frame, "
          f"{1e3 * res['seconds_per_frame']:.0f} ms/frame")
    for key, name in (("all", f"all cars (n={res['all']['count']})"),
                      ("near", f"cars <= {args.near_distance:g} m with >= {args.near_points} points "
                               f"(n={res['near']['count']})")):
        r = res[key]
        print(f"  {name}: recall BEV IoU>=0.3 {r['iou_0.3']:.3f}  IoU>=0.5 {r['iou_0.5']:.3f}  "
              f"centre<=1m {r['dist_1m']:.3f}  centre<=2m {r['dist_2m']:.3f}")
    if args.json:
        print(json.dumps({k: res[k] for k in ("all", "near")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`tools/prepare_data.py --data-root D [--split S] [--cache-dir C] [--workers W] [--teacher T.keras]`.

Computes and caches, per frame: the front-view XYZ map (`xyz_map/ID.npy`), the
ground plane when the data has no `planes/` (`planes/ID.txt`) and UPM proposals
(`proposals_upm_{train|test}/ID.npz`; a train split gets training proposals, any
other split test proposals, unless `--modes` says otherwise). Resumable: rerun the
same command and finished frames are skipped. Never reads label_2.
Thin wrapper over `wspct3d_tf.proposals.prepare.prepare_dataset`.
"""

from __future__ import annotations

import argparse
import sys

from wspct3d_tf.cli.common import add_set_argument, config_overrides, positive_int, prog, run_tool
from wspct3d_tf.errors import WSPCT3DError

PROG = prog("prepare-data")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--data-root", required=True, help="KITTI object folder (training/, ImageSets/)")
    p.add_argument("--split", default="train",
                   help="ImageSets split name or file; 'all' = every frame in velodyne/ (default: train)")
    p.add_argument("--subset", default="training", choices=["training", "testing"])
    p.add_argument("--cache-dir", help="cache folder (config data.cache_dir; default DATA_ROOT/cache)")
    p.add_argument("--modes", nargs="+", choices=["train", "test"],
                   help="proposal modes (default: train for a train split, else test)")
    p.add_argument("--workers", type=positive_int, default=1, help="parallel processes over frames")
    p.add_argument("--teacher", help="saved teacher (.keras): its viewpoint gives the proposals' yaw")
    p.add_argument("--config", help="YAML config (path or name under configs/)")
    add_set_argument(p, "config override, repeatable")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool(PROG, lambda: run(args), resumable=True)


def run(args: argparse.Namespace) -> int:
    from wspct3d_tf.config import load_config
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.proposals.cache import default_cache_dir
    from wspct3d_tf.proposals.prepare import default_modes, prepare_dataset

    cfg = load_config(args.config, config_overrides(args))
    split = None if args.split == "all" else args.split
    ds = KittiDataset(args.data_root, split=split, subset=args.subset)
    cache_dir = default_cache_dir(args.data_root, args.cache_dir or cfg.data.cache_dir)
    modes = tuple(args.modes) if args.modes else default_modes(split)
    try:
        res = prepare_dataset(ds, cfg, cache_dir, modes=modes, workers=args.workers, teacher=args.teacher,
                              show_progress=not args.quiet)
    except PermissionError as e:
        if args.cache_dir or cfg.data.cache_dir:
            raise
        # the default cache lives in the data root, which may be a read-only shared copy
        raise WSPCT3DError(f"cannot write the cache under {cache_dir} ({e.strerror}); pass --cache-dir DIR "
                           "to put it elsewhere") from None
    print(f"prepared {res['computed']} frame(s), skipped {res['skipped']} already done, of {res['frames']} "
          f"({', '.join(modes)} proposals) -> {res['cache_dir']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

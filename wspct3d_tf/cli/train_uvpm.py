"""`tools/train_uvpm.py --data-root D [--split train] [--teacher T.keras] [--epochs E] [--cache-dir C] --out DIR`.

Self-trains UVPM (WSPCT3D's voting proposal module) from UPM pseudo targets, without
labels: teacher-scored UPM proposals with `--teacher` (the recommended source: measured
right far more often, issue 14), else UPM proposals with high density D_c (stand-alone).
Writes DIR/uvpm.keras, DIR/uvpm.calibration.json (objectness threshold from the training
frames), DIR/checkpoints/ (every epoch),
DIR/backup/ (an interrupted run resumes), DIR/config.yaml, DIR/history.json.
With `--write-proposals SPLIT[,SPLIT]` it then caches UVPM train/test proposals of
those splits for the distillation trainer. Thin wrapper over
`wspct3d_tf.training.uvpm_trainer.train_uvpm`.
"""

from __future__ import annotations

import argparse
import sys

from wspct3d_tf.cli.common import add_set_argument, config_overrides, positive_int, prog, run_tool

PROG = prog("train-uvpm")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--data-root", required=True, help="KITTI object folder (label_2 is not read)")
    p.add_argument("--split", default="train", help="ImageSets split to train on (default: train)")
    p.add_argument("--teacher", help="saved teacher .keras: teacher-scored pseudo targets (needs image_2)")
    p.add_argument("--epochs", type=positive_int, help="epochs (default: uvpm.epochs)")
    p.add_argument("--cache-dir", help="per-frame UVPM example cache (default OUT/cache)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--max-frames", type=int, help="only the first N frames of the split")
    p.add_argument("--write-proposals", metavar="SPLITS",
                   help="after training, cache UVPM proposals (train and test mode) of these "
                        "comma-separated splits into --proposal-cache")
    p.add_argument("--proposal-cache", help="tools/prepare_data.py cache (XYZ maps, planes, UPM proposals are "
                                            "read from it; UVPM proposals written to it); default DATA_ROOT/cache")
    p.add_argument("--config", help="YAML config (path or name under configs/)")
    add_set_argument(p, "config override, repeatable")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool(PROG, lambda: run(args), resumable=True)


def run(args: argparse.Namespace) -> int:
    from wspct3d_tf.config import load_config
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.training.uvpm_trainer import train_uvpm

    cfg = load_config(args.config, config_overrides(args))
    ids = None
    if args.max_frames:
        ids = KittiDataset(args.data_root, split=args.split).frame_ids[: args.max_frames]
    res = train_uvpm(cfg, args.data_root, args.out, split=args.split, teacher_path=args.teacher,
                     epochs=args.epochs, cache_dir=args.cache_dir, frame_ids=ids,
                     proposal_cache=args.proposal_cache)
    loss = res["history"].get("loss", [float("nan")])
    print(f"trained UVPM on {res['frames']} frames "
          f"({sum(res['targets_per_frame']) / max(res['frames'], 1):.1f} pseudo targets/frame), "
          f"final loss {loss[-1]:.4f}")
    print(f"wrote {res['model_path']} (objectness threshold "
          f"{res['calibration']['objectness_threshold']:.4f}, calibrated on the training frames)")
    if not args.teacher:
        print("note: stand-alone pseudo targets (no --teacher) are right less often than teacher-scored ones",
              file=sys.stderr)
    if args.write_proposals:
        from wspct3d_tf.proposals.cache import FrameCache, default_cache_dir
        from wspct3d_tf.proposals.uvpm_module import cache_uvpm_proposals, make_uvpm_proposer

        cache = FrameCache(default_cache_dir(args.data_root, args.proposal_cache or cfg.data.cache_dir),
                           source=KittiDataset(args.data_root, split=None))
        proposer = make_uvpm_proposer(res["model_path"], cfg)
        for split in args.write_proposals.split(","):
            ds = KittiDataset(args.data_root, split=split.strip())
            n = cache_uvpm_proposals(ds, cfg, cache, proposer, overwrite=True)
            print(f"cached {n} UVPM proposal files of split {split.strip()} under {cache.root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

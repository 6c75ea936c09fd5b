"""`tools/make_crops.py --data-root D --out DIR [--split train] [--cache C]`: a teacher crop folder from labelled scenes.

Thin wrapper over `wspct3d_tf.data.crops.generate_crops_from_scenes`. Meant for the
synthetic scenes: their `label_2` 2D boxes, classes and alphas serve as image-level crop
labels (the stand-in for Pascal3D+/ImageNet crops); never a 3D-box signal. The default
style cuts proposal-like crops (jittered car-shaped boxes, partial cars, hard negatives);
with `--cache` (a prepared cache) the frames' unsupervised UPM proposals are crop
locations too. `--style centred` keeps the older square crops around the cars.
"""

from __future__ import annotations

import argparse
import sys

from wspct3d_tf.cli.common import prog, run_tool

PROG = prog("make-crops")


def build_parser() -> argparse.ArgumentParser:
    from wspct3d_tf.data.crops import CropGenConfig

    d = CropGenConfig()
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--data-root", required=True, help="KITTI-format root with training/{image_2,label_2}")
    p.add_argument("--out", required=True, help="output crop folder")
    p.add_argument("--split", default="train", help="ImageSets split name, or 'all' for every frame")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--crop-size", type=int, default=64, help="saved crop side (VS3D 64)")
    p.add_argument("--style", choices=("proposals", "centred"), default="proposals",
                   help="proposal-like boxes and hard negatives (default) or square crops centred on cars")
    p.add_argument("--cache", help="prepared cache: its training-mode proposals become crop locations too")
    p.add_argument("--module", choices=("upm", "uvpm"), default="upm", help="which cached proposals")
    p.add_argument("--crops-per-car", type=int, default=d.crops_per_car, help="centred style")
    p.add_argument("--partial-per-car", type=int, default=d.partial_per_car, help="centred style")
    p.add_argument("--background-per-frame", type=int, default=d.background_per_frame, help="centred style")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool(PROG, lambda: run(args))


def run(args: argparse.Namespace) -> int:
    from wspct3d_tf.data.crops import CropGenConfig, generate_crops_from_scenes

    cfg = CropGenConfig(crops_per_car=args.crops_per_car, partial_per_car=args.partial_per_car,
                        background_per_frame=args.background_per_frame)
    idx = generate_crops_from_scenes(args.data_root, args.out, None if args.split == "all" else args.split,
                                     seed=args.seed, crop_size=args.crop_size, cfg=cfg, style=args.style,
                                     proposal_cache=args.cache, proposal_module=args.module)
    car = idx.cls == 1
    print(f"wrote {len(idx)} crops to {args.out}: {int((car & (idx.full == 1)).sum())} whole cars, "
          f"{int((car & (idx.full == 0)).sum())} partial cars, {int((~car).sum())} background")
    return 0


if __name__ == "__main__":
    sys.exit(main())

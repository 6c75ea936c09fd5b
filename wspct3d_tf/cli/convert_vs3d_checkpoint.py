"""`tools/convert_vs3d_checkpoint.py CKPT --out FILE.keras`: VS3D's TF1 teacher checkpoint -> Keras.

Thin wrapper over `wspct3d_tf.models.teacher_vs3d.convert_vs3d_checkpoint`; the
variable-name mapping is tabulated in that module's docstring. CKPT is the
checkpoint prefix (e.g. `models/iter_160000`) or its folder.
"""

from __future__ import annotations

import argparse
import sys

from wspct3d_tf.cli.common import prog, run_tool

PROG = prog("convert-vs3d")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("ckpt", help="TF1 checkpoint prefix or folder")
    p.add_argument("--out", required=True, help="output .keras file")
    p.add_argument("--crop-size", type=int, default=64, help="crop side the checkpoint was trained on (VS3D 64)")
    p.add_argument("--viewpoint-bins", type=int, default=16, help="rotation bins (VS3D 16)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool(PROG, lambda: run(args))


def run(args: argparse.Namespace) -> int:
    from wspct3d_tf.models.teacher_vs3d import convert_vs3d_checkpoint

    model = convert_vs3d_checkpoint(args.ckpt, args.out, args.crop_size, args.viewpoint_bins)
    print(f"wrote {args.out} ({model.count_params()} parameters)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

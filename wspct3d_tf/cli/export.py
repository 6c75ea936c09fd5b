"""`tools/export.py --checkpoint C --out DIR`: export a student `.keras` as `.keras` + SavedModel.

Thin wrapper over `wspct3d_tf.models.student_export`. Writes DIR/student.keras and
DIR/saved_model/ (serving endpoint `serve(xyz_map, boxes, box_indices,
bottom_centers)`), and DIR/student.tflite with `--tflite` when the conversion works
without custom ops. `build_parser` is separate so further modes can add their own options.

With `--end-to-end` it writes instead DIR/end_to_end/: one SavedModel from raw points
and calibration to boxes (`wspct3d_tf.inference.end_to_end`; endpoints
`detect(points, P2, R0_rect, Tr_velo_to_cam, image_shape, plane)` and
`detect_default_plane(...)`), servable with TensorFlow alone.
"""

from __future__ import annotations

import argparse
import sys

from wspct3d_tf.cli.common import prog, run_tool

PROG = prog("export")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True, help="student .keras file (loaded with safe_mode=True)")
    p.add_argument("--out", required=True, help="output folder (student.keras, saved_model/)")
    p.add_argument("--tflite", action="store_true",
                   help="also try a TFLite file with builtin ops only (reported if impossible)")
    p.add_argument("--end-to-end", action="store_true",
                   help="write DIR/end_to_end/: raw points + calibration -> boxes in one SavedModel (UPM proposals)")
    p.add_argument("--config", default=None,
                   help="with --end-to-end: the run's config (default: config.yaml next to the checkpoint, "
                        "else defaults with UPM proposals)")
    return p


def run_student_export(args: argparse.Namespace) -> int:
    """The student-only export (the default mode)."""
    from wspct3d_tf.models.student_export import export_student, load_student_checkpoint

    model = load_student_checkpoint(args.checkpoint)
    result = export_student(model, args.out, tflite=args.tflite)
    print(f"wrote {result['keras']}")
    print(f"wrote {result['saved_model']}/ (endpoint 'serve')")
    if result["tflite"]:
        print(f"wrote {result['tflite']}")
    elif args.tflite:
        print(f"no TFLite file: {result['tflite_error']}", file=sys.stderr)
    return 0


def run_end_to_end_export(args: argparse.Namespace) -> int:
    """`--end-to-end`: the whole detector as one SavedModel (wspct3d_tf.inference.end_to_end)."""
    from pathlib import Path

    from wspct3d_tf.config import load_config
    from wspct3d_tf.inference.end_to_end import export_end_to_end
    from wspct3d_tf.models.student_export import load_student_checkpoint

    model = load_student_checkpoint(args.checkpoint)
    run_cfg = Path(args.checkpoint).parent / "config.yaml"
    if args.config is not None or run_cfg.is_file():
        cfg = load_config(args.config if args.config is not None else run_cfg)
    else:
        cfg = load_config(None)
        cfg.student.proposals = "upm"  # the graph runs UPM; the package default is variant 5 (UVPM)
    path = export_end_to_end(model, cfg, args.out)
    print(f"wrote {path}/ (endpoints 'detect', 'detect_default_plane')")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_tool(PROG, lambda: run(args))


def run(args: argparse.Namespace) -> int:
    if args.end_to_end:
        return run_end_to_end_export(args)
    return run_student_export(args)


if __name__ == "__main__":
    sys.exit(main())

"""`tools/export.py --checkpoint C --out DIR`: export a student `.keras` as `.keras` + SavedModel.

Thin wrapper over `wspct3d_tf.models.student_export`. Writes DIR/student.keras and
DIR/saved_model/ (serving endpoint `serve(xyz_map, boxes, box_indices,
bottom_centers)`), and DIR/student.tflite with `--tflite` when the conversion works
without custom ops. `build_parser` is separate so further modes (an end-to-end
detector export) can add their own options.
"""

from __future__ import annotations

import argparse
import sys

from wspct3d_tf.errors import WSPCT3DError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wspct3d export", description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True, help="student .keras file (loaded with safe_mode=True)")
    p.add_argument("--out", required=True, help="output folder (student.keras, saved_model/)")
    p.add_argument("--tflite", action="store_true",
                   help="also try a TFLite file with builtin ops only (reported if impossible)")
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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return run_student_export(args)
    except WSPCT3DError as e:
        print(f"wspct3d export: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

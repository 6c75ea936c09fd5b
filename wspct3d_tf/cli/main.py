"""`wspct3d SUBCOMMAND ...`: one console script mirroring `tools/*.py`.

Each subcommand is a module `wspct3d_tf.cli.<name>` with `main(argv) -> int`.
"""

from __future__ import annotations

import importlib
import sys

SUBCOMMANDS = {
    "make-synthetic": "make_synthetic",
    "show-frame": "show_frame",
    "prepare-data": "prepare_data",
    "proposals": "proposals",
    "train-teacher": "train_teacher",
    "make-crops": "make_crops",
    "convert-vs3d": "convert_vs3d_checkpoint",
    "train-uvpm": "train_uvpm",
    "train-student": "train_student",
    "ablate": "ablate",
    "detect": "detect",
    "evaluate": "evaluate",
    "visualize": "visualize",
    "export": "export",
    "benchmark": "benchmark",
    "demo": "demo",
    "diagnose": "diagnose",
    "learning-curve": "learning_curve",
}


def run_module(module: str, argv: list[str] | None = None) -> int:
    """Import `wspct3d_tf.cli.<module>` and run its `main(argv)`."""
    mod = importlib.import_module(f"wspct3d_tf.cli.{module}")
    return int(mod.main(argv) or 0)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: wspct3d SUBCOMMAND [args]\n\nsubcommands:\n  " + "\n  ".join(sorted(SUBCOMMANDS)))
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"wspct3d: unknown subcommand {name!r}; known: {', '.join(sorted(SUBCOMMANDS))}", file=sys.stderr)
        return 2
    return run_module(SUBCOMMANDS[name], rest)


if __name__ == "__main__":
    sys.exit(main())

"""What every tool shares: its program name, argument checks, and one error policy.

Exit status of every tool: 0 done, 1 bad input or a failed write (one line naming the
file, no traceback), 2 a usage error (argparse: unknown flag, a flag value out of
range), 130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable

from wspct3d_tf.errors import WSPCT3DError

EXIT_BAD_INPUT = 1
EXIT_INTERRUPTED = 130


def prog(subcommand: str) -> str:
    """`wspct3d NAME`, the name users type (tools/NAME.py runs the same module)."""
    return f"wspct3d {subcommand}"


def run_tool(name: str, body: Callable[[], int | None], resumable: bool = False) -> int:
    """Run a tool's body; its errors become one line on stderr and an exit status.

    Args:
        name: the program name (`prog(...)`).
        body: the tool's work; returns its exit status (None = 0).
        resumable: Ctrl-C says the same command resumes (training tools).
    """
    try:
        return int(body() or 0)
    except WSPCT3DError as e:
        print(f"{name}: error: {e}", file=sys.stderr)
    except OSError as e:  # disk full, read-only folder, a folder where a file is expected...
        text = f"{e.strerror}: {e.filename}" if e.strerror and e.filename else str(e)
        print(f"{name}: error: {text}", file=sys.stderr)
    except KeyboardInterrupt:
        hint = "; rerun the same command to resume" if resumable else ""
        print(f"{name}: interrupted{hint}", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_BAD_INPUT


def _number(kind, text: str, ok: Callable[[float], bool], want: str):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {want}, got {text!r}") from None
    if not ok(value):
        raise argparse.ArgumentTypeError(f"expected {want}, got {text}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _number(int, text, lambda v: v >= 1, "an integer >= 1")


def positive_float(text: str) -> float:
    """argparse type: a number > 0."""
    return _number(float, text, lambda v: v > 0, "a number > 0")


def fraction(text: str) -> float:
    """argparse type: a share in [0, 1)."""
    return _number(float, text, lambda v: 0 <= v < 1, "a fraction in [0, 1)")


def iou_threshold(text: str) -> float:
    """argparse type: an IoU threshold in (0, 1]."""
    return _number(float, text, lambda v: 0 < v <= 1, "an IoU threshold in (0, 1]")


def add_set_argument(p: argparse.ArgumentParser, help: str = "config override (repeatable)") -> None:
    """`--set KEY=VALUE`, repeatable: a config value over the config file's (read by `config_overrides`)."""
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=help)


def config_overrides(args: argparse.Namespace) -> dict:
    """The `--set` values as {key: value} (`config.parse_override`; a malformed one is a ConfigError)."""
    from wspct3d_tf.config import parse_override

    return dict(parse_override(o) for o in args.overrides)

"""A dependency-free progress bar for long loops (prints to stderr)."""

from __future__ import annotations

import sys
import time
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")


def progress(items: Iterable[T], total: int | None = None, desc: str = "",
             stream=None, min_interval_s: float = 0.5) -> Iterator[T]:
    """Yield `items`, printing `desc [n/total] rate eta` at most every `min_interval_s`.

    On a non-terminal stream (CI logs) it prints one line per update instead of
    rewriting the line, so logs stay readable.
    """
    stream = stream or sys.stderr
    if total is None:
        try:
            total = len(items)  # type: ignore[arg-type]
        except TypeError:
            total = None
    tty = hasattr(stream, "isatty") and stream.isatty()
    start = last = time.perf_counter()
    n = 0

    def _emit(final: bool = False) -> None:
        elapsed = time.perf_counter() - start
        rate = n / elapsed if elapsed > 0 else 0.0
        if total:
            eta = (total - n) / rate if rate > 0 else float("inf")
            msg = f"{desc} [{n}/{total}] {rate:.1f} it/s eta {eta:.0f}s"
        else:
            msg = f"{desc} [{n}] {rate:.1f} it/s"
        if tty:
            stream.write("\r" + msg + ("\n" if final else ""))
        else:
            stream.write(msg + "\n")
        stream.flush()

    for item in items:
        yield item
        n += 1
        now = time.perf_counter()
        if now - last >= min_interval_s:
            _emit()
            last = now
    _emit(final=True)

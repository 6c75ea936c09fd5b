"""Atomic file writes: a crash or a full disk never leaves a half-written file.

Everything is written to a temporary file in the destination folder, flushed and
fsynced, then moved into place with `os.replace` (atomic on POSIX and Windows).
On any error the temporary file is removed and the destination is untouched.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import secrets
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[io.IOBase]:
    """Open `path` for writing so that it appears only once complete.

    Args:
        path: destination file; its folder is created if missing.
        mode: "w" (text) or "wb" (binary).
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open supports 'w' and 'wb', got {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode) as f:  # mode, fsync, rename and clean-up: atomic_path
        yield f


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A unique temporary path beside `path` for a writer that takes a file name (`model.save`,
    `save_weights`): on success the file gets the usual mode (0666 minus umask), is fsynced and
    renamed onto `path`; on any error it is removed and `path` is untouched.

    The temporary name keeps `path`'s suffix (Keras checks `.keras` / `.weights.h5`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prefix, suffix = _temporary_affixes(path)
    fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_link(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Make `dst` another name of the finished file `src`, atomically: a hard link (no second
    write of the bytes; the checkpoints' `last.weights.h5` is one), or an atomic copy where the
    file system has no hard links. `dst` is replaced if it exists; `src` must not change after.
    """
    src, dst = Path(src), Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    prefix, suffix = _temporary_affixes(dst)
    tmp = dst.parent / f"{prefix}{secrets.token_hex(8)}{suffix}"  # os.link needs a name that does not exist yet
    try:
        os.link(src, tmp)
    except OSError:  # no hard links here (some network and FAT file systems): copy
        with atomic_path(dst) as tmp_copy:
            shutil.copyfile(src, tmp_copy)
        return
    try:
        os.replace(tmp, dst)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _temporary_affixes(path: Path) -> tuple[str, str]:
    """Prefix and suffix of a temporary beside `path`: hidden, and ending in `path`'s own suffix."""
    return f".{path.name}.", f".tmp{''.join(path.suffixes) or '.tmp'}"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write `text` to `path` atomically."""
    with atomic_open(path, "w") as f:
        f.write(text)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` atomically."""
    with atomic_open(path, "wb") as f:
        f.write(data)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write `obj` as indented JSON to `path` atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def atomic_save_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    """Save one array as `.npy` atomically (load it with `allow_pickle=False`)."""
    with atomic_open(path, "wb") as f:
        np.save(f, np.asarray(array), allow_pickle=False)


def atomic_save_npz(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    """Save named arrays as an uncompressed `.npz` atomically."""
    with atomic_open(path, "wb") as f:
        np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})

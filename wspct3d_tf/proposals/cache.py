"""Per-frame derived data under a cache folder (default ROOT/cache; configurable, since a
data root may be read-only).

Layout::

    CACHE/xyz_map/ID.npy                   [H, W, C] float32 map (np.save, no pickle)
    CACHE/planes/ID.txt                    fitted ground plane (AVOD format, 17 significant digits)
    CACHE/proposals_{module}_{mode}/ID.npz `Proposals.save` (mode "train" or "test")

Every write is atomic (utils.io), so an interrupted run leaves only complete files
and a re-run resumes by skipping frames whose files exist. An unreadable entry (e.g.
damaged by another tool) is removed with a warning naming it and rebuilt; a map of the
wrong shape (another config) raises a `DataFormatError` naming the file.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from wspct3d_tf.data.kitti import parse_plane, plane_to_text, validate_frame_id
from wspct3d_tf.errors import DataFormatError, PlaneFormatError
from wspct3d_tf.proposals.types import Proposals
from wspct3d_tf.utils.io import atomic_save_npy, atomic_write_text

log = logging.getLogger(__name__)

MODES = ("train", "test")


def _discard(path: Path, what: str, error: Exception) -> None:
    """A damaged cache entry: warn naming it, remove it and report it absent (the caller rebuilds it)."""
    log.warning("%s: cached %s unreadable (%s: %s); rebuilding it", path, what, type(error).__name__, error)
    path.unlink(missing_ok=True)
    return None


def default_cache_dir(data_root: str | Path, cache_dir: str | Path | None = None) -> Path:
    """`cache_dir` when given (and non-empty), else DATA_ROOT/cache."""
    return Path(cache_dir) if cache_dir else Path(data_root) / "cache"


class FrameCache:
    """Paths and atomic load/save of one cache folder.

    Args:
        root: the cache folder (created on first write).
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)

    # ------------------------------------------------------------------ paths
    def xyz_map_path(self, frame_id: str) -> Path:
        return self.root / "xyz_map" / f"{validate_frame_id(frame_id)}.npy"

    def plane_path(self, frame_id: str) -> Path:
        return self.root / "planes" / f"{validate_frame_id(frame_id)}.txt"

    def proposals_path(self, module: str, mode: str, frame_id: str) -> Path:
        if mode not in MODES:
            raise ValueError(f"proposal cache mode must be one of {MODES}, got {mode!r}")
        return self.root / f"proposals_{module}_{mode}" / f"{validate_frame_id(frame_id)}.npz"

    # ------------------------------------------------------------------ xyz maps
    def load_xyz_map(self, frame_id: str, shape: tuple[int, int, int] | None = None) -> np.ndarray | None:
        """Cached [H, W, C] map, or None when absent.

        Raises:
            DataFormatError: its shape differs from `shape` (an unreadable file is removed, None).
        """
        p = self.xyz_map_path(frame_id)
        if not p.is_file():
            return None
        try:
            m = np.load(p, allow_pickle=False)
        except Exception as e:  # any unreadable entry (truncated, not .npy, ...) is rebuilt
            return _discard(p, "XYZ map", e)
        if m.ndim != 3 or (shape is not None and tuple(m.shape) != tuple(shape)):
            raise DataFormatError(p, f"cached XYZ map has shape {m.shape}, expected {shape} "
                                     "(built with another config? delete the cache folder to rebuild)")
        return m.astype(np.float32, copy=False)

    def save_xyz_map(self, frame_id: str, xyz_map: np.ndarray) -> None:
        atomic_save_npy(self.xyz_map_path(frame_id), np.asarray(xyz_map, np.float32))

    # ------------------------------------------------------------------ planes
    def load_plane(self, frame_id: str) -> np.ndarray | None:
        """Cached [4] plane, or None when absent or unreadable (removed with a warning)."""
        p = self.plane_path(frame_id)
        if not p.is_file():
            return None
        try:
            return parse_plane(p.read_text(), p)
        except (UnicodeDecodeError, PlaneFormatError, OSError) as e:
            return _discard(p, "ground plane", e)

    def save_plane(self, frame_id: str, plane: np.ndarray) -> np.ndarray:
        """Cache a fitted plane at full precision; returns the plane exactly as `load_plane` will read it
        (parse_plane normalises), so a fresh run and a rerun from the cache give the same results."""
        text = plane_to_text(np.asarray(plane, np.float64), full_precision=True)
        path = self.plane_path(frame_id)
        atomic_write_text(path, text)
        return parse_plane(text, path)

    # ------------------------------------------------------------------ proposals
    def load_proposals(self, module: str, mode: str, frame_id: str) -> Proposals | None:
        """Cached proposals, or None when absent or unreadable (removed with a warning)."""
        p = self.proposals_path(module, mode, frame_id)
        if not p.is_file():
            return None
        try:
            return Proposals.load(p)
        except Exception as e:  # zipfile.BadZipFile, KeyError, ValueError, EOFError, ...
            return _discard(p, "proposals", e)

    def save_proposals(self, module: str, mode: str, frame_id: str, proposals: Proposals) -> None:
        proposals.save(self.proposals_path(module, mode, frame_id))

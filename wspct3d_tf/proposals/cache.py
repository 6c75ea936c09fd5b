"""Per-frame derived data under a cache folder (default ROOT/cache; configurable, since a
data root may be read-only).

Layout::

    CACHE/xyz_map/ID.npy                   [H, W, C] float32 map (np.save, no pickle)
    CACHE/planes/ID.txt                    fitted ground plane (AVOD format, 17 significant digits)
    CACHE/proposals_{module}_{mode}/ID.npz `Proposals.save` (mode "train" or "test")
    CACHE/sources/ID.txt                   what the frame's entries were built from
                                           (`KittiDataset.source_fingerprint`)

A cache opened with its data (`FrameCache(root, source=dataset)`) records each frame's
fingerprint on its first write and compares it on every read: a cache used with another
data root whose frame ids collide (a run folder's `data.cache_dir` passed with another
`--data-root`) raises a `DataFormatError` naming both, instead of serving the other
root's maps. Entries written before fingerprints existed (no `sources/ID.txt`) are read
as before. Every write is atomic (utils.io), so an interrupted run leaves only complete files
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
        source: the `KittiDataset` the entries derive from (or anything with
            `source_fingerprint(frame_id)`); None = no source check (callers that read a
            cache another entry point already checked).
    """

    def __init__(self, root: str | Path, source=None):
        self.root = Path(root)
        self.source = source
        self._checked: set[str] = set()

    # ------------------------------------------------------------------ source check
    def source_path(self, frame_id: str) -> Path:
        return self.root / "sources" / f"{validate_frame_id(frame_id)}.txt"

    def check_source(self, frame_id: str) -> None:
        """Raise `DataFormatError` when the frame's cached entries came from other data (module doc)."""
        if self.source is None or frame_id in self._checked:
            return
        p = self.source_path(frame_id)
        if p.is_file():
            recorded = p.read_text(errors="replace").strip()  # damaged: a mismatch, named
            current = self.source.source_fingerprint(frame_id)
            if recorded != current:
                raise DataFormatError(
                    p, f"the cache's frame {frame_id} was built from other data ({recorded}) than "
                       f"{getattr(self.source, 'root', 'this data root')} has ({current}); pass another cache folder "
                       "(--set data.cache_dir=DIR) or delete this one to rebuild")
        self._checked.add(frame_id)

    def _record_source(self, frame_id: str) -> None:
        """Write the frame's fingerprint on its first cached entry (kept: later writes are the same data)."""
        if self.source is None:
            return
        p = self.source_path(frame_id)
        if not p.is_file():
            atomic_write_text(p, self.source.source_fingerprint(frame_id) + "\n")
        self._checked.add(frame_id)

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
        self.check_source(frame_id)
        try:
            m = np.load(p, allow_pickle=False)
        except Exception as e:  # any unreadable entry (truncated, not .npy, ...) is rebuilt
            return _discard(p, "XYZ map", e)
        if m.ndim != 3 or (shape is not None and tuple(m.shape) != tuple(shape)):
            raise DataFormatError(p, f"cached XYZ map has shape {m.shape}, expected {shape} "
                                     "(built with another config? delete the cache folder to rebuild)")
        return m.astype(np.float32, copy=False)

    def save_xyz_map(self, frame_id: str, xyz_map: np.ndarray) -> None:
        self.check_source(frame_id)
        self._record_source(frame_id)
        atomic_save_npy(self.xyz_map_path(frame_id), np.asarray(xyz_map, np.float32))

    # ------------------------------------------------------------------ planes
    def load_plane(self, frame_id: str) -> np.ndarray | None:
        """Cached [4] plane, or None when absent or unreadable (removed with a warning)."""
        p = self.plane_path(frame_id)
        if not p.is_file():
            return None
        self.check_source(frame_id)
        try:
            return parse_plane(p.read_text(), p)
        except (UnicodeDecodeError, PlaneFormatError, OSError) as e:
            return _discard(p, "ground plane", e)

    def save_plane(self, frame_id: str, plane: np.ndarray) -> np.ndarray:
        """Cache a fitted plane at full precision; returns the plane exactly as `load_plane` will read it
        (parse_plane normalises), so a fresh run and a rerun from the cache give the same results."""
        self.check_source(frame_id)
        self._record_source(frame_id)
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
        self.check_source(frame_id)
        try:
            return Proposals.load(p)
        except Exception as e:  # zipfile.BadZipFile, KeyError, ValueError, EOFError, ...
            return _discard(p, "proposals", e)

    def check_sources(self, frame_ids) -> None:
        """`check_source` for every frame (an entry point's one-off check before reading the cache)."""
        for fid in frame_ids:
            self.check_source(fid)

    def save_proposals(self, module: str, mode: str, frame_id: str, proposals: Proposals) -> None:
        self.check_source(frame_id)
        self._record_source(frame_id)
        proposals.save(self.proposals_path(module, mode, frame_id))

"""Per-frame derived data under a cache folder (default ROOT/cache; configurable, since a
data root may be read-only).

Layout::

    CACHE/xyz_map/ID.npy                   [H, W, C] float32 map (np.save, no pickle)
    CACHE/planes/ID.txt                    fitted ground plane (AVOD format, plane_to_text)
    CACHE/proposals_{module}_{mode}/ID.npz `Proposals.save` (mode "train" or "test")

Every write is atomic (utils.io), so an interrupted run leaves only complete files
and a re-run resumes by skipping frames whose files exist. Unreadable files raise a
`DataFormatError` naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from wspct3d_tf.data.kitti import parse_plane, plane_to_text, validate_frame_id
from wspct3d_tf.errors import DataFormatError, PlaneFormatError
from wspct3d_tf.proposals.types import Proposals
from wspct3d_tf.utils.io import atomic_save_npy, atomic_write_text

MODES = ("train", "test")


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
            DataFormatError: the file is unreadable or its shape differs from `shape`.
        """
        p = self.xyz_map_path(frame_id)
        if not p.is_file():
            return None
        try:
            m = np.load(p, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise DataFormatError(p, f"cannot read cached XYZ map ({e}); delete it to rebuild") from None
        if m.ndim != 3 or (shape is not None and tuple(m.shape) != tuple(shape)):
            raise DataFormatError(p, f"cached XYZ map has shape {m.shape}, expected {shape} "
                                     "(built with another config? delete the cache folder to rebuild)")
        return m.astype(np.float32, copy=False)

    def save_xyz_map(self, frame_id: str, xyz_map: np.ndarray) -> None:
        atomic_save_npy(self.xyz_map_path(frame_id), np.asarray(xyz_map, np.float32))

    # ------------------------------------------------------------------ planes
    def load_plane(self, frame_id: str) -> np.ndarray | None:
        """Cached [4] plane, or None when absent (raises PlaneFormatError when malformed)."""
        p = self.plane_path(frame_id)
        if not p.is_file():
            return None
        try:
            return parse_plane(p.read_text(), p)
        except UnicodeDecodeError:
            raise PlaneFormatError(p, "not a text file") from None

    def save_plane(self, frame_id: str, plane: np.ndarray) -> None:
        atomic_write_text(self.plane_path(frame_id), plane_to_text(np.asarray(plane, np.float64)))

    # ------------------------------------------------------------------ proposals
    def load_proposals(self, module: str, mode: str, frame_id: str) -> Proposals | None:
        """Cached proposals, or None when absent (DataFormatError when unreadable)."""
        p = self.proposals_path(module, mode, frame_id)
        if not p.is_file():
            return None
        try:
            return Proposals.load(p)
        except (ValueError, OSError, KeyError, EOFError) as e:
            raise DataFormatError(p, f"cannot read cached proposals ({e}); delete it to rebuild") from None

    def save_proposals(self, module: str, mode: str, frame_id: str, proposals: Proposals) -> None:
        proposals.save(self.proposals_path(module, mode, frame_id))

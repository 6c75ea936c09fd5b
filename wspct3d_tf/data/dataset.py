"""`KittiDataset`: lazy per-frame access to a KITTI object-detection folder.

Layout (KITTI's own)::

    ROOT/ImageSets/{train,val,trainval,test}.txt
    ROOT/training/{velodyne,calib,image_2}/   required
    ROOT/training/label_2/                    optional (evaluation only)
    ROOT/training/planes/                     optional (ground planes)
    ROOT/testing/...                          the same without label_2
"""

from __future__ import annotations

import collections
import logging
import zlib
from pathlib import Path

import numpy as np

from wspct3d_tf.data.calibration import Calibration, read_calibration
from wspct3d_tf.data.kitti import (ObjectLabels, read_image, read_labels, read_plane, read_velodyne,
                                   validate_frame_id)
from wspct3d_tf.errors import DataFormatError, MissingDataError

log = logging.getLogger(__name__)

REQUIRED_FOLDERS = ("velodyne", "calib")
FINGERPRINT_BYTES = 1 << 18  # 256 KiB of the cloud: ~16k points, enough to tell two scans apart


class KittiDataset:
    """A KITTI root and a list of frames.

    Args:
        root: the KITTI object folder (holding `training/` and `ImageSets/`).
        split: a split name (`ImageSets/{split}.txt`), a path to a split file,
            or None for every frame in `velodyne/`.
        subset: "training" or "testing".
        frame_ids: explicit frame ids (overrides `split`).
        require_images: also require `image_2/` (teacher and pictures need it).

    Raises:
        MissingDataError: a required folder or the split file is missing; the
            message lists what is missing and what was expected.
    """

    def __init__(self, root: str | Path, split: str | Path | None = "train", subset: str = "training",
                 frame_ids: list[str] | None = None, require_images: bool = False):
        self.root = Path(root)
        self.subset = subset
        self.dir = self.root / subset
        required = REQUIRED_FOLDERS + (("image_2",) if require_images else ())
        missing = [name for name in required if not (self.dir / name).is_dir()]
        if missing:
            raise MissingDataError(
                f"data root {self.root} is missing {', '.join(f'{subset}/{m}' for m in missing)}; "
                f"expected {', '.join(f'{subset}/{r}/' for r in required)} "
                f"(optional: {subset}/label_2/, {subset}/planes/, ImageSets/)")
        if frame_ids is not None:
            ids = list(frame_ids)
        elif split is None:
            ids = sorted(p.stem for p in (self.dir / "velodyne").glob("*.bin"))
        else:
            ids = read_split(self._split_path(split))
        self.frame_ids = unique_ids([validate_frame_id(i) for i in ids], "the frame list")

    def _split_path(self, split: str | Path) -> Path:
        p = Path(split)
        if p.suffix == ".txt" or p.is_file():
            if not p.is_file():
                raise MissingDataError(f"split file not found: {p}")
            return p
        p = self.root / "ImageSets" / f"{split}.txt"
        if not p.is_file():
            raise MissingDataError(f"split file not found: {p} (expected ImageSets/{split}.txt)")
        return p

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __iter__(self):
        return iter(self.frame_ids)

    def path(self, folder: str, frame_id: str, suffix: str) -> Path:
        return self.dir / folder / f"{validate_frame_id(frame_id)}{suffix}"

    @property
    def has_labels(self) -> bool:
        return (self.dir / "label_2").is_dir()

    @property
    def has_planes(self) -> bool:
        return (self.dir / "planes").is_dir()

    def points(self, frame_id: str) -> np.ndarray:
        """[N, 4] float32 velodyne points (x, y, z, reflectance)."""
        return read_velodyne(self.path("velodyne", frame_id, ".bin"))

    def calib(self, frame_id: str) -> Calibration:
        return read_calibration(self.path("calib", frame_id, ".txt"))

    def image(self, frame_id: str) -> np.ndarray:
        """[H, W, 3] uint8 RGB left colour image."""
        return read_image(self.path("image_2", frame_id, ".png"))

    def image_shape(self, frame_id: str) -> tuple[int, int]:
        """(H, W) of the frame's image, read from the PNG header without decoding."""
        p = self.path("image_2", frame_id, ".png")
        if not p.is_file():
            raise MissingDataError(f"image file not found: {p}")
        with open(p, "rb") as f:
            head = f.read(24)
        if head[:8] == b"\x89PNG\r\n\x1a\n":
            w = int.from_bytes(head[16:20], "big")
            h = int.from_bytes(head[20:24], "big")
            return h, w
        return tuple(self.image(frame_id).shape[:2])  # type: ignore[return-value]

    def plane(self, frame_id: str) -> np.ndarray | None:
        """[4] ground plane (a, b, c, d) when `planes/` has this frame, else None."""
        p = self.path("planes", frame_id, ".txt")
        return read_plane(p) if p.is_file() else None

    def source_fingerprint(self, frame_id: str) -> str:
        """What the frame's derived data were built from (`frame_fingerprint`)."""
        return frame_fingerprint(self.path("velodyne", frame_id, ".bin"), self.path("calib", frame_id, ".txt"))

    def labels(self, frame_id: str) -> ObjectLabels:
        """Ground-truth objects. Evaluation and diagnostics only; never training."""
        return read_labels(self.path("label_2", frame_id, ".txt"), allow_score=False)


def frame_fingerprint(velodyne_path: str | Path, calib_path: str | Path) -> str:
    """What a frame's derived data (XYZ map, plane, proposals) were built from, in a short string:
    the velodyne file's size and CRC-32 of its first `FINGERPRINT_BYTES`, and the calib file's CRC-32.
    Content, not paths: a copied data root keeps its cache; another root's frame of the same id does not
    (`proposals.cache.FrameCache` compares it). Well under a millisecond a frame."""
    velo, calib = Path(velodyne_path), Path(calib_path)
    try:
        with open(velo, "rb") as f:
            head = f.read(FINGERPRINT_BYTES)
        size = velo.stat().st_size
        calib_crc = zlib.crc32(calib.read_bytes())
    except FileNotFoundError as e:
        raise MissingDataError(f"file not found: {e.filename}") from None
    return f"velodyne {size} {zlib.crc32(head):08x} calib {calib_crc:08x}"


def read_split(path: str | Path) -> list[str]:
    """Frame ids of a split file, one per line (blank lines ignored)."""
    path = Path(path)
    if not path.is_file():
        raise MissingDataError(f"split file not found: {path}")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise DataFormatError(path, "split file is not text") from None
    return unique_ids([validate_frame_id(line) for line in text.split()], str(path))


def unique_ids(ids: list[str], source: str) -> list[str]:
    """`ids` in order without repeats; a repeat (counted twice in evaluation, detected twice) is a warning."""
    seen: dict[str, None] = dict.fromkeys(ids)
    if len(seen) < len(ids):
        dup = sorted(i for i, n in collections.Counter(ids).items() if n > 1)
        log.warning("%s: %d duplicated frame id(s) ignored: %s", source, len(ids) - len(seen),
                    ", ".join(dup[:10]) + (" ..." if len(dup) > 10 else ""))
    return list(seen)

"""Parsers for KITTI object-detection files: velodyne, labels/results, planes, images.

Labels are read only by evaluation and diagnostics: no training path calls
`read_labels` (a test trains with `label_2` absent).
"""

from __future__ import annotations

import dataclasses
import logging
import re
from pathlib import Path

import numpy as np

from wspct3d_tf.errors import (EmptyPointCloudError, ImageFormatError, InvalidFrameIdError,
                               LabelFormatError, MissingDataError, PlaneFormatError,
                               PointCloudFormatError)

log = logging.getLogger(__name__)

POINT_BYTES = 16  # float32 x, y, z, reflectance
SENSOR_RANGE_M = 120.0  # Velodyne HDL-64E datasheet range: a cloud with every point beyond it is suspect
FRAME_ID_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def validate_frame_id(frame_id: str) -> str:
    """Return `frame_id` if it is a plain file stem (no separators, no '..').

    Raises:
        InvalidFrameIdError: otherwise.
    """
    frame_id = str(frame_id).strip()
    if not FRAME_ID_RE.match(frame_id):
        raise InvalidFrameIdError(f"invalid frame id {frame_id!r}: expected letters, digits, '_' or '-'")
    return frame_id


# --------------------------------------------------------------------------- points

def parse_velodyne(data: bytes, path: str | Path = "<velodyne>", drop_nonfinite: bool = True) -> np.ndarray:
    """Decode a velodyne buffer into [N, 4] float32 (x, y, z, reflectance).

    Rows with NaN or inf are dropped with a warning that counts them.

    Raises:
        PointCloudFormatError: size is not a multiple of 16 bytes.
        EmptyPointCloudError: no (finite) points.
    """
    if len(data) % POINT_BYTES:
        raise PointCloudFormatError(
            path, f"size {len(data)} bytes is not a multiple of {POINT_BYTES} (truncated file?)")
    pts = np.frombuffer(data, dtype="<f4").reshape(-1, 4)
    if len(pts) == 0:
        raise EmptyPointCloudError(path, "point cloud is empty")
    if not _plausible_points(pts) and len(data) % (2 * POINT_BYTES) == 0 \
            and _plausible_points(np.frombuffer(data, dtype="<f8").reshape(-1, 4)):
        log.warning("%s: looks like float64 points (KITTI .bin files are float32 x, y, z, reflectance); "
                    "convert it with points.astype(np.float32).tofile(...)", path)
    finite = np.isfinite(pts).all(axis=1)
    n_bad = int((~finite).sum())
    if n_bad:
        if not drop_nonfinite:
            raise PointCloudFormatError(path, f"{n_bad} points contain NaN or inf")
        log.warning("%s: dropped %d of %d points with NaN or inf", path, n_bad, len(pts))
        pts = pts[finite]
        if len(pts) == 0:
            raise EmptyPointCloudError(path, "no finite points")
    ranges = np.sqrt(np.square(pts[:, :3], dtype=np.float64).sum(axis=1))
    if ranges.min() > SENSOR_RANGE_M:
        log.warning("%s: all %d points are beyond %.0f m (the sensor's range; nearest %.0f m): "
                    "wrong units or not a velodyne file?", path, len(pts), SENSOR_RANGE_M, ranges.min())
    return np.array(pts, dtype=np.float32)  # own copy, writable


def _plausible_points(pts: np.ndarray, sample: int = 4096) -> bool:
    """Whether (a sample of) [N, 4] values look like LiDAR points: finite, none absurdly large or
    denormal-small. float64 bytes read as float32 fail this (their low words are noise)."""
    with np.errstate(all="ignore"):
        v = np.abs(np.asarray(pts[:sample], np.float64))
        odd = ~np.isfinite(v) | (v > 1e5) | ((v > 0) & (v < 1e-20))
    return float(odd.mean()) < 0.01


def read_velodyne(path: str | Path, drop_nonfinite: bool = True) -> np.ndarray:
    """Read a KITTI velodyne `.bin` as [N, 4] float32; see `parse_velodyne`."""
    path = Path(path)
    if not path.is_file():
        raise MissingDataError(f"velodyne file not found: {path}")
    return parse_velodyne(path.read_bytes(), path, drop_nonfinite)


def write_velodyne(path: str | Path, points: np.ndarray) -> None:
    """Write [N, 4] points as a KITTI `.bin` (atomically)."""
    from wspct3d_tf.utils.io import atomic_write_bytes

    pts = np.asarray(points, dtype="<f4")
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"points must be [N, 4], got {pts.shape}")
    atomic_write_bytes(path, pts.tobytes())


# --------------------------------------------------------------------------- labels

@dataclasses.dataclass
class ObjectLabels:
    """Objects of one frame as a struct of arrays (KITTI label/result layout).

    Attributes:
        type: [M] class names (str).
        truncated: [M] float in [0, 1].
        occluded: [M] int (0 visible .. 3 unknown; -1 for DontCare).
        alpha: [M] observation angle.
        bbox: [M, 4] image box x1, y1, x2, y2 (pixels).
        dimensions: [M, 3] h, w, l (metres).
        location: [M, 3] bottom centre x, y, z in the rectified camera frame.
        rotation_y: [M] yaw around the camera y axis.
        score: [M] detection score (results only; ones for labels).
    """

    type: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    bbox: np.ndarray
    dimensions: np.ndarray
    location: np.ndarray
    rotation_y: np.ndarray
    score: np.ndarray

    def __len__(self) -> int:
        return len(self.type)

    @classmethod
    def empty(cls) -> "ObjectLabels":
        z = np.zeros((0,), np.float64)
        return cls(np.zeros((0,), dtype="<U16"), z.copy(), np.zeros((0,), np.int64), z.copy(),
                   np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 3)), z.copy(), z.copy())

    def select(self, mask: np.ndarray) -> "ObjectLabels":
        """Subset by boolean mask or index array."""
        return ObjectLabels(**{f.name: getattr(self, f.name)[mask] for f in dataclasses.fields(self)})

    def boxes3d(self) -> np.ndarray:
        """[M, 7] boxes in the internal layout (see geometry.boxes.Box3D)."""
        return np.concatenate([self.location, self.dimensions, self.rotation_y[:, None]], axis=1)

    @classmethod
    def concat(cls, parts: list["ObjectLabels"]) -> "ObjectLabels":
        if not parts:
            return cls.empty()
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                      for f in dataclasses.fields(cls)})

    def to_text(self, with_score: bool | None = None) -> str:
        """KITTI text: 15 fields per line, 16 with `score` (default: 16 iff not all 1)."""
        if with_score is None:
            with_score = bool(len(self)) and not np.all(self.score == 1.0)
        lines = []
        for i in range(len(self)):
            f = [self.type[i], f"{self.truncated[i]:.2f}", f"{int(self.occluded[i])}", f"{self.alpha[i]:.2f}"]
            f += [f"{v:.2f}" for v in self.bbox[i]] + [f"{v:.2f}" for v in self.dimensions[i]]
            f += [f"{v:.2f}" for v in self.location[i]] + [f"{self.rotation_y[i]:.2f}"]
            if with_score:
                f.append(f"{self.score[i]:.4f}")
            lines.append(" ".join(f))
        return "\n".join(lines) + ("\n" if lines else "")


def parse_labels(text: str, path: str | Path = "<labels>", allow_score: bool = True) -> ObjectLabels:
    """Parse KITTI label (15 fields) or result (16 fields: + score) lines.

    Raises:
        LabelFormatError: a line has another field count or a non-number, naming file and line.
    """
    rows = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        parts = raw.split()
        if not parts:
            continue
        ok_counts = (15, 16) if allow_score else (15,)
        if len(parts) not in ok_counts:
            raise LabelFormatError(
                path, f"expected {' or '.join(map(str, ok_counts))} fields, got {len(parts)}", lineno)
        try:
            nums = [float(v) for v in parts[1:]]
        except ValueError:
            raise LabelFormatError(path, "fields 2.. must be numbers", lineno) from None
        if not np.all(np.isfinite(nums)):
            raise LabelFormatError(path, "fields must be finite numbers", lineno)
        rows.append((parts[0], nums))
    if not rows:
        return ObjectLabels.empty()
    names = np.array([r[0] for r in rows])
    v = np.array([r[1] + ([1.0] if len(r[1]) == 14 else []) for r in rows], dtype=np.float64)
    return ObjectLabels(type=names, truncated=v[:, 0], occluded=v[:, 1].astype(np.int64), alpha=v[:, 2],
                        bbox=v[:, 3:7], dimensions=v[:, 7:10], location=v[:, 10:13],
                        rotation_y=v[:, 13], score=v[:, 14])


def read_labels(path: str | Path, allow_score: bool = True) -> ObjectLabels:
    """Read a KITTI label or result file. For evaluation and diagnostics only."""
    path = Path(path)
    if not path.is_file():
        raise MissingDataError(f"label file not found: {path}")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise LabelFormatError(path, "not a text file (KITTI label / result files are text)") from None
    return parse_labels(text, path, allow_score)


# --------------------------------------------------------------------------- planes

def parse_plane(text: str, path: str | Path = "<plane>") -> np.ndarray:
    """Parse an AVOD/VS3D ground-plane file: header lines then `a b c d`.

    Returns:
        [4] float64 (a, b, c, d) with b < 0 (normal pointing up in camera frame),
        normalised so that |(a, b, c)| = 1.
    """
    candidates = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        parts = raw.split()
        if len(parts) != 4:
            continue
        try:
            candidates.append((lineno, np.array([float(p) for p in parts])))
        except ValueError:
            continue
    if not candidates:
        raise PlaneFormatError(path, "no line with four numbers 'a b c d'")
    lineno, plane = candidates[-1]
    norm = np.linalg.norm(plane[:3])
    if not np.isfinite(plane).all() or norm < 1e-6:
        raise PlaneFormatError(path, "plane normal is zero or not finite", lineno)
    plane = plane / norm
    if plane[1] > 0:
        plane = -plane
    return plane


def read_plane(path: str | Path) -> np.ndarray:
    """Read a ground-plane file; see `parse_plane`."""
    path = Path(path)
    if not path.is_file():
        raise MissingDataError(f"plane file not found: {path}")
    return parse_plane(path.read_text(), path)


def plane_to_text(plane: np.ndarray, full_precision: bool = False) -> str:
    """Serialise a plane in the AVOD/VS3D format (`full_precision`: 17 significant digits, exact round trip)."""
    fmt = "{:.17g}" if full_precision else "{:.6e}"
    return "# Plane\nWidth 4\nHeight 1\n" + " ".join(fmt.format(float(v)) for v in plane) + "\n"


# --------------------------------------------------------------------------- images

def read_image(path: str | Path) -> np.ndarray:
    """Read an image as [H, W, 3] uint8 RGB.

    Raises:
        MissingDataError: file absent.  ImageFormatError: cannot be decoded.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise MissingDataError(f"image file not found: {path}")
    buf = np.frombuffer(path.read_bytes(), np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if img is None:
        raise ImageFormatError(path, "cannot decode image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_image(path: str | Path, rgb: np.ndarray) -> None:
    """Write an RGB uint8 image (format from the suffix), atomically."""
    import cv2

    from wspct3d_tf.utils.io import atomic_write_bytes

    ok, buf = cv2.imencode(Path(path).suffix or ".png", cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"cannot encode image for {path}")
    atomic_write_bytes(path, buf.tobytes())

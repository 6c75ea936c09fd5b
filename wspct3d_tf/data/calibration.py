"""KITTI calibration and the velodyne <-> rectified camera <-> image transforms.

Frames (DESIGN.md section 2):
    velodyne: x forward, y left, z up (sensor 1.73 m above the road).
    rect camera: x right, y down, z forward. X_rect = R0_rect @ Tr_velo_to_cam @ X_velo.
    image: pixel = P2 @ X_rect (homogeneous).

All transforms are vectorised over points: [N, 3] in, [N, 3] (or [N, 2]) out.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from wspct3d_tf.errors import CalibrationFormatError, MissingDataError

# Key -> number of values. Keys are looked up by name, never by line position.
REQUIRED_KEYS = {"P2": 12, "R0_rect": 9, "Tr_velo_to_cam": 12}
OPTIONAL_KEYS = {"P0": 12, "P1": 12, "P3": 12, "Tr_imu_to_velo": 12}
# Some KITTI-derived datasets spell these differently.
KEY_ALIASES = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo"}


@dataclasses.dataclass(frozen=True)
class Calibration:
    """Camera-LiDAR calibration of one KITTI frame.

    Attributes:
        P2: [3, 4] left colour camera projection (rectified).
        R0_rect: [3, 3] rectifying rotation.
        Tr_velo_to_cam: [3, 4] velodyne to (unrectified) camera.
    """

    P2: np.ndarray
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray

    @property
    def velo_to_rect(self) -> np.ndarray:
        """[4, 4] homogeneous velodyne -> rectified camera transform."""
        r0 = np.eye(4)
        r0[:3, :3] = self.R0_rect
        tr = np.eye(4)
        tr[:3, :4] = self.Tr_velo_to_cam
        return r0 @ tr

    @property
    def rect_to_velo(self) -> np.ndarray:
        """[4, 4] inverse of `velo_to_rect`."""
        return np.linalg.inv(self.velo_to_rect)

    def velo_to_rect_points(self, pts: np.ndarray) -> np.ndarray:
        """[N, 3] velodyne -> [N, 3] rectified camera."""
        return _apply(self.velo_to_rect, pts)

    def rect_to_velo_points(self, pts: np.ndarray) -> np.ndarray:
        """[N, 3] rectified camera -> [N, 3] velodyne."""
        return _apply(self.rect_to_velo, pts)

    def rect_to_image(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project [N, 3] rectified points to pixels.

        Returns:
            uv: [N, 2] pixel coordinates (meaningless where depth <= 0).
            depth: [N] depth in front of the camera (the homogeneous w).
        """
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
        hom = np.concatenate([pts, np.ones((len(pts), 1))], axis=1)  # [N, 4]
        proj = hom @ self.P2.T  # [N, 3]
        depth = proj[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = proj[:, :2] / depth[:, None]
        return uv, depth

    def velo_to_image(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project [N, 3] velodyne points to pixels; see `rect_to_image`."""
        return self.rect_to_image(self.velo_to_rect_points(pts))

    def to_text(self) -> str:
        """Serialise in KITTI's calib format (P0..P3, R0_rect, Tr_velo_to_cam, Tr_imu_to_velo)."""
        def row(key, m):
            return key + ": " + " ".join(f"{v:.12e}" for v in np.asarray(m).ravel()) + "\n"
        p0 = self.P2.copy()
        p0[:, 3] = 0.0
        out = row("P0", p0) + row("P1", p0) + row("P2", self.P2) + row("P3", self.P2)
        out += row("R0_rect", self.R0_rect) + row("Tr_velo_to_cam", self.Tr_velo_to_cam)
        out += row("Tr_imu_to_velo", np.hstack([np.eye(3), np.zeros((3, 1))]))
        return out


def _apply(t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    return pts @ t[:3, :3].T + t[:3, 3]


def parse_calibration(text: str, path: str | Path = "<calib>") -> Calibration:
    """Parse the text of a KITTI calib file.

    Raises:
        CalibrationFormatError: a required key is missing, a key is repeated, a
            value is not a number, or a matrix has the wrong count of numbers.
            Unknown extra keys are accepted and ignored.
    """
    values: dict[str, np.ndarray] = {}
    known = {**REQUIRED_KEYS, **OPTIONAL_KEYS}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if ":" not in line:
            raise CalibrationFormatError(path, f"expected 'KEY: numbers', got {line[:60]!r}", lineno)
        key, rest = line.split(":", 1)
        key = KEY_ALIASES.get(key.strip(), key.strip())
        if key not in known:
            continue  # extra keys (e.g. calib_time) are allowed
        try:
            nums = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise CalibrationFormatError(path, f"{key}: values must be numbers", lineno) from None
        if nums.size != known[key]:
            raise CalibrationFormatError(
                path, f"{key}: expected {known[key]} numbers, got {nums.size}", lineno)
        if not np.all(np.isfinite(nums)):
            raise CalibrationFormatError(path, f"{key}: values must be finite", lineno)
        if key in values:
            raise CalibrationFormatError(path, f"{key} appears twice", lineno)
        values[key] = nums
    missing = [k for k in REQUIRED_KEYS if k not in values]
    if missing:
        raise CalibrationFormatError(path, f"missing key(s) {', '.join(missing)}")
    return Calibration(
        P2=values["P2"].reshape(3, 4),
        R0_rect=values["R0_rect"].reshape(3, 3),
        Tr_velo_to_cam=values["Tr_velo_to_cam"].reshape(3, 4),
    )


def read_calibration(path: str | Path) -> Calibration:
    """Read a KITTI calib file; see `parse_calibration`."""
    path = Path(path)
    if not path.is_file():
        raise MissingDataError(f"calibration file not found: {path}")
    return parse_calibration(path.read_text(), path)


# KITTI's real calibration of drive 2011_09_26 (training frame 000000), the default
# for synthetic scenes so that their geometry is that of the real benchmark.
KITTI_DEFAULT_CALIB_TEXT = """\
P2: 7.070493e+02 0.000000e+00 6.040814e+02 4.575831e+01 0.000000e+00 7.070493e+02 1.805066e+02 -3.454157e-01 0.000000e+00 0.000000e+00 1.000000e+00 4.981016e-03
R0_rect: 9.999128e-01 1.009263e-02 -8.511932e-03 -1.012729e-02 9.999406e-01 -4.037671e-03 8.470675e-03 4.123522e-03 9.999556e-01
Tr_velo_to_cam: 6.927964e-03 -9.999722e-01 -2.757829e-03 -2.457729e-02 -1.162982e-03 2.749836e-03 -9.999955e-01 -6.127237e-02 9.999753e-01 6.931141e-03 -1.143899e-03 -3.321029e-01
"""


def default_calibration() -> Calibration:
    """KITTI's real calibration (see KITTI_DEFAULT_CALIB_TEXT)."""
    return parse_calibration(KITTI_DEFAULT_CALIB_TEXT, "<kitti-default>")

"""Ground plane of a frame: `planes/` file, cached fit, or RANSAC on the low points.

Planes are (a, b, c, d) in the rectified camera frame, `a x + b y + c z + d = 0`,
normalised with |(a, b, c)| = 1 and b < 0 (camera y points down, so the normal
points up). A flat road 1.65 m below the camera is (0, -1, 0, 1.65).

The fallback, when the fit is poor (too few inliers, too tilted, too few low
points), is the velodyne-frame plane z = -fallback_height (the KITTI mount:
sensor 1.73 m above the road) moved into the camera frame with the frame's
calibration, logged as a warning.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from wspct3d_tf.config import PlaneConfig
from wspct3d_tf.proposals.xyz_map import affine

log = logging.getLogger(__name__)

_MIN_LOW_POINTS = 50  # fewer ground candidates than this cannot support a fit


@dataclasses.dataclass
class PlaneFit:
    """Result of `fit_ground_plane`.

    Attributes:
        plane: [4] float64 (a, b, c, d), camera frame, b < 0, unit normal.
        inlier_ratio: fraction of the ground candidates within the inlier threshold.
        used_fallback: True when the fit was rejected and the fallback plane returned.
    """

    plane: np.ndarray
    inlier_ratio: float
    used_fallback: bool


def normalise_plane(plane: np.ndarray) -> np.ndarray:
    """[..., 4] planes scaled to a unit normal with b < 0."""
    p = np.asarray(plane, dtype=np.float64)
    p = p / np.linalg.norm(p[..., :3], axis=-1, keepdims=True)
    return np.where(p[..., 1:2] > 0, -p, p)


def plane_height_at(plane: np.ndarray, x, z) -> np.ndarray:
    """Camera y of the plane at (x, z): y = -(a x + c z + d) / b."""
    a, b, c, d = np.asarray(plane, dtype=np.float64)
    return -(a * np.asarray(x) + c * np.asarray(z) + d) / b


def fallback_plane(calib, cfg: PlaneConfig) -> np.ndarray:
    """The velodyne plane z = -fallback_height expressed in the camera frame ([4])."""
    n_velo = np.array([0.0, 0.0, 1.0])
    p_velo = np.array([0.0, 0.0, -cfg.fallback_height])
    t = calib.velo_to_rect  # [4, 4]
    n_cam = t[:3, :3] @ n_velo  # rotations keep normals
    p_cam = t[:3, :3] @ p_velo + t[:3, 3]
    return normalise_plane(np.append(n_cam, -n_cam @ p_cam))


def _tilt_deg(plane: np.ndarray) -> np.ndarray:
    """[..., 4] -> angle between the plane normal and camera up (0, -1, 0), degrees."""
    return np.degrees(np.arccos(np.clip(-plane[..., 1], -1.0, 1.0)))


def fit_ground_plane(points_velo: np.ndarray, calib, cfg: PlaneConfig) -> PlaneFit:
    """RANSAC ground plane on the low points, in the camera frame.

    Candidates are points in front of the sensor (velodyne x > 0) lower than
    `cfg.low_point_height` (velodyne z) and within `cfg.max_fit_distance`. All
    `cfg.ransac_iterations` triples are drawn at once from `np.random.default_rng(cfg.seed)`,
    planes tilted more than `cfg.max_tilt_deg` are discarded, the plane with the most
    inliers (distance < `cfg.inlier_threshold`) wins and is refined by least squares
    (SVD) on its inliers.

    Args:
        points_velo: [N, 3+] velodyne points.
        calib: `Calibration` of the frame.
        cfg: RANSAC settings.

    Returns:
        `PlaneFit`; `used_fallback` with a logged warning when the best inlier ratio is
        below `cfg.min_inlier_ratio`, no candidate plane is flat enough, or there are
        too few low points.
    """
    pts = np.asarray(points_velo, dtype=np.float64)[:, :3]
    low = pts[(pts[:, 2] < cfg.low_point_height) & (pts[:, 0] > 0)
              & (np.hypot(pts[:, 0], pts[:, 1]) < cfg.max_fit_distance)]  # [M, 3]
    rng = np.random.default_rng(cfg.seed)
    if len(low) < _MIN_LOW_POINTS:
        log.warning("ground plane: only %d low points; using fallback y = %.2f m below the sensor",
                    len(low), cfg.fallback_height)
        return PlaneFit(fallback_plane(calib, cfg), 0.0, True)
    if len(low) > cfg.max_fit_points:  # scoring subset; the refit below uses it too
        low = low[rng.choice(len(low), cfg.max_fit_points, replace=False)]
    cam = affine(low, calib.velo_to_rect)  # [M, 3]
    tri = cam[rng.integers(0, len(cam), size=(cfg.ransac_iterations, 3))]  # [T, 3, 3]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # [T, 3]
    norm = np.linalg.norm(normal, axis=1)
    ok = norm > 1e-9
    planes = np.concatenate([normal, -np.einsum("tj,tj->t", normal, tri[:, 0])[:, None]], 1)  # [T, 4]
    planes[ok] = normalise_plane(planes[ok])
    ok &= _tilt_deg(planes) <= cfg.max_tilt_deg
    if not ok.any():
        log.warning("ground plane: no RANSAC plane within %.1f deg of level; using fallback",
                    cfg.max_tilt_deg)
        return PlaneFit(fallback_plane(calib, cfg), 0.0, True)
    planes = planes[ok]
    dist = np.abs(np.einsum("mj,tj->mt", cam, planes[:, :3]) + planes[:, 3])  # [M, T] (einsum: no BLAS threads)
    counts = (dist < cfg.inlier_threshold).sum(0)  # [T]
    best = planes[np.argmax(counts)]
    inliers = cam[np.abs(cam @ best[:3] + best[3]) < cfg.inlier_threshold]
    refined = best
    if len(inliers) >= 3:  # least squares: normal = smallest singular vector of centred inliers
        centre = inliers.mean(0)
        normal = np.linalg.svd(inliers - centre, full_matrices=False)[2][-1]
        cand = normalise_plane(np.append(normal, -normal @ centre))
        if _tilt_deg(cand) <= cfg.max_tilt_deg:
            refined = cand
    ratio = float((np.abs(cam @ refined[:3] + refined[3]) < cfg.inlier_threshold).mean())
    if ratio < cfg.min_inlier_ratio:
        log.warning("ground plane: best fit holds only %.0f%% of %d low points (< %.0f%%); using fallback",
                    100 * ratio, len(cam), 100 * cfg.min_inlier_ratio)
        return PlaneFit(fallback_plane(calib, cfg), ratio, True)
    return PlaneFit(refined, ratio, False)


def ground_plane(dataset, frame_id: str, cfg: PlaneConfig, cache=None, points: np.ndarray | None = None,
                 calib=None) -> np.ndarray:
    """The frame's ground plane: `planes/` file, else cached fit, else a fresh fit (cached).

    Args:
        dataset: `KittiDataset`.
        frame_id: frame id.
        cfg: RANSAC settings.
        cache: optional `proposals.cache.FrameCache`; a fresh fit is written to it.
        points, calib: the frame's data when the caller already has it.

    Returns:
        [4] float64 plane (a, b, c, d) in the camera frame.
    """
    plane = dataset.plane(frame_id)
    if plane is not None:
        return plane
    if cache is not None:
        cached = cache.load_plane(frame_id)
        if cached is not None:
            return cached
    calib = calib if calib is not None else dataset.calib(frame_id)
    points = points if points is not None else dataset.points(frame_id)
    fit = fit_ground_plane(points, calib, cfg)
    if cache is not None:
        return cache.save_plane(frame_id, fit.plane)  # the cached value, bit for bit (a rerun reads it)
    return fit.plane

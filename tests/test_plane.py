"""Ground plane: RANSAC recovers a known plane among clutter, falls back with a warning, cache order."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from wspct3d_tf.config import PlaneConfig
from wspct3d_tf.data.calibration import default_calibration
from wspct3d_tf.data.kitti import plane_to_text
from wspct3d_tf.proposals.plane import (fallback_plane, fit_ground_plane, ground_plane, normalise_plane,
                                        plane_height_at)

CALIB = default_calibration()


def _velo_plane_to_camera(n_velo: np.ndarray, d_velo: float) -> np.ndarray:
    """Velodyne plane n . p + d = 0 -> camera-frame (a, b, c, d), b < 0."""
    t = CALIB.velo_to_rect
    n = t[:3, :3] @ n_velo
    p0 = -d_velo * n_velo / (n_velo @ n_velo)  # a point on the plane
    return normalise_plane(np.append(n, -n @ (t[:3, :3] @ p0 + t[:3, 3])))


def _ground_cloud(rng, n_ground=3000, slope=0.02, clutter=1500):
    """Road z = -1.73 + slope * x (velodyne), 2 cm noise, plus boxes of clutter above it."""
    x = rng.uniform(2, 40, n_ground)
    y = rng.uniform(-15, 15, n_ground)
    z = -1.73 + slope * x + rng.normal(0, 0.02, n_ground)
    ground = np.stack([x, y, z], -1)
    # clutter: walls and car-like blobs 0.2 .. 2 m above the road, some of it low (< -1.2)
    cx = rng.uniform(5, 35, clutter)
    cy = rng.choice([-8.0, 6.0], clutter) + rng.normal(0, 0.3, clutter)
    cz = -1.73 + slope * cx + rng.uniform(0.2, 2.0, clutter)
    pts = np.concatenate([ground, np.stack([cx, cy, cz], -1)])
    return np.concatenate([pts, np.zeros((len(pts), 1))], 1).astype(np.float32)


def test_plane_height_at_hand_values():
    assert plane_height_at(np.array([0.0, -1.0, 0.0, 1.73]), 3.0, 20.0) == pytest.approx(1.73)
    # 0.1 x - y + 1.5 = 0 -> y = 0.1 x + 1.5
    assert plane_height_at(np.array([0.1, -1.0, 0.0, 1.5]), 2.0, 7.0) == pytest.approx(1.7)


def test_fit_recovers_known_plane_among_clutter(rng):
    slope = 0.02
    pts = _ground_cloud(rng, slope=slope)
    fit = fit_ground_plane(pts, CALIB, PlaneConfig())
    want = _velo_plane_to_camera(np.array([-slope, 0.0, 1.0]), 1.73)
    assert not fit.used_fallback
    assert fit.plane[1] < 0 and np.linalg.norm(fit.plane[:3]) == pytest.approx(1.0)
    angle = np.degrees(np.arccos(np.clip(fit.plane[:3] @ want[:3], -1, 1)))
    assert angle < 0.3
    for x, z in ((0.0, 10.0), (-5.0, 30.0)):
        assert plane_height_at(fit.plane, x, z) == pytest.approx(plane_height_at(want, x, z), abs=0.03)
    assert fit.inlier_ratio > 0.6


def test_fit_is_deterministic_for_a_seed(rng):
    pts = _ground_cloud(rng)
    a = fit_ground_plane(pts, CALIB, PlaneConfig(seed=3)).plane
    b = fit_ground_plane(pts, CALIB, PlaneConfig(seed=3)).plane
    np.testing.assert_array_equal(a, b)


def test_no_ground_falls_back_with_warning(rng, caplog):
    # only walls: nothing below -1.2 m
    pts = np.stack([rng.uniform(5, 30, 2000), rng.choice([-5.0, 5.0], 2000), rng.uniform(-1.0, 1.0, 2000),
                    np.zeros(2000)], -1).astype(np.float32)
    with caplog.at_level(logging.WARNING, logger="wspct3d_tf.proposals.plane"):
        fit = fit_ground_plane(pts, CALIB, PlaneConfig())
    assert fit.used_fallback
    assert any("fallback" in r.getMessage() for r in caplog.records)
    # the fallback is the velodyne plane z = -1.73: the camera-frame point under the sensor lies on it
    under = CALIB.velo_to_rect_points(np.array([[10.0, 0.0, -1.73]]))[0]
    assert plane_height_at(fit.plane, under[0], under[2]) == pytest.approx(under[1], abs=1e-6)
    np.testing.assert_allclose(fit.plane, fallback_plane(CALIB, PlaneConfig()))


def test_scattered_low_points_fall_back(rng, caplog):
    n = 3000  # low points scattered over 2 m of height: no plane holds 30 % of them
    pts = np.stack([rng.uniform(3, 30, n), rng.uniform(-10, 10, n), rng.uniform(-4.0, -1.3, n), np.zeros(n)],
                   -1).astype(np.float32)
    with caplog.at_level(logging.WARNING, logger="wspct3d_tf.proposals.plane"):
        fit = fit_ground_plane(pts, CALIB, PlaneConfig())
    assert fit.used_fallback and fit.inlier_ratio < 0.3
    assert caplog.records


def test_steep_plane_is_rejected(rng):
    n = 3000  # low points on a 20 degree slope: too tilted for a road
    x = rng.uniform(2, 20, n)
    z = -1.3 - np.tan(np.radians(20)) * (x - 2)
    pts = np.stack([x, rng.uniform(-5, 5, n), z, np.zeros(n)], -1).astype(np.float32)
    fit = fit_ground_plane(pts, CALIB, PlaneConfig())
    assert fit.used_fallback


class _Dataset:
    """Just what `ground_plane` reads."""

    def __init__(self, plane, pts):
        self._plane, self._pts = plane, pts
        self.fits = 0

    def plane(self, frame_id):
        return self._plane

    def points(self, frame_id):
        self.fits += 1
        return self._pts

    def calib(self, frame_id):
        return CALIB


def test_ground_plane_prefers_file_then_cache_then_fit(rng, tmp_path):
    from wspct3d_tf.proposals.cache import FrameCache

    pts = _ground_cloud(rng)
    given = np.array([0.0, -1.0, 0.0, 1.5])
    assert np.allclose(ground_plane(_Dataset(given, pts), "000001", PlaneConfig()), given)
    cache = FrameCache(tmp_path / "cache")
    ds = _Dataset(None, pts)
    fitted = ground_plane(ds, "000001", PlaneConfig(), cache=cache)
    assert ds.fits == 1 and cache.plane_path("000001").is_file()
    again = ground_plane(ds, "000001", PlaneConfig(), cache=cache)
    assert ds.fits == 1  # second call read the cache
    np.testing.assert_allclose(again, fitted, atol=1e-6)
    # a cached plane file in the AVOD format is what is used
    cache.plane_path("000002").write_text(plane_to_text(np.array([0.0, -1.0, 0.0, 1.6])))
    assert plane_height_at(ground_plane(ds, "000002", PlaneConfig(), cache=cache), 0, 10) == pytest.approx(1.6)


def test_real_frames_planes_are_level_and_near_camera_height(kitti_sample, kitti_sample_ids):
    from wspct3d_tf.data.dataset import KittiDataset

    ds = KittiDataset(kitti_sample, split=None)
    for fid in kitti_sample_ids[:3]:
        fit = fit_ground_plane(ds.points(fid), ds.calib(fid), PlaneConfig())
        assert not fit.used_fallback
        assert 1.4 < plane_height_at(fit.plane, 0.0, 10.0) < 1.9  # camera ~1.65 m above the road

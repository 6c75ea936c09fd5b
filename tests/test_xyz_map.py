"""Front-view XYZ map: geometry, nearest point per cell, dense fill, map boxes, numpy vs Keras layer."""

from __future__ import annotations

import numpy as np
import pytest

from wspct3d_tf.config import XYZMapConfig
from wspct3d_tf.data.calibration import default_calibration
from wspct3d_tf.proposals.xyz_map import (bilinear_sample, boxes_to_map_boxes, build_xyz_map,
                                          build_xyz_map_with_mask, channel_index, dense_fill, map_coords,
                                          stored_channels)

CFG = XYZMapConfig()


def _point(azimuth: float, elevation: float, rng: float, refl: float = 0.5) -> np.ndarray:
    """Velodyne point at the given azimuth (+ left), elevation (+ up) and range."""
    c = np.cos(elevation)
    return np.array([rng * c * np.cos(azimuth), rng * c * np.sin(azimuth), rng * np.sin(elevation), refl],
                    np.float32)


def test_point_lands_in_hand_computed_cell():
    # azimuth 0.0101 rad left: col = 256 + floor(-0.0101 * 400) = 256 - 5 = 251
    # elevation -0.05 rad: row = 8 + floor(0.05 / 0.0075) = 8 + 6 = 14
    p = _point(0.0101, -0.05, 20.0, 0.7)
    m, occ = build_xyz_map_with_mask(p[None], XYZMapConfig(dense_fill=False))
    assert m.shape == (64, 512, 5)
    assert occ.sum() == 1 and occ[14, 251]
    np.testing.assert_allclose(m[14, 251], [p[0], p[1], p[2], 20.0, 0.7], rtol=1e-5)
    rows, cols = map_coords(p[None, :3], CFG)
    assert int(np.floor(rows[0])) == 14 and int(np.floor(cols[0])) == 251


def test_straight_ahead_and_elevation_zero_cells():
    # azimuth in (-1/400, 0] -> column 256; elevation in (-7.5e-3, 0] -> row 8
    p = _point(-0.001, -0.001, 10.0)
    _, occ = build_xyz_map_with_mask(p[None], XYZMapConfig(dense_fill=False))
    assert occ[8, 256] and occ.sum() == 1
    # the kept field of view spans exactly rows 0..63 and columns 0..511
    corners = np.stack([_point(0.6399, 0.0599, 10.0), _point(-0.6399, -0.4199, 10.0)])
    _, occ = build_xyz_map_with_mask(corners, XYZMapConfig(dense_fill=False))
    assert occ[0, 0] and occ[63, 511]


def test_points_outside_field_of_view_are_dropped():
    pts = np.stack([
        _point(0.0, 0.0, 10.0) * np.array([-1, 1, 1, 1], np.float32),  # behind (x < 0)
        _point(0.65, -0.1, 10.0),   # |azimuth| > 0.64
        _point(0.0, 0.07, 10.0),    # elevation > 0.06
        _point(0.0, -0.43, 10.0),   # elevation < -0.42
        _point(0.0, -0.1, 80.0),    # x > 74
    ])
    _, occ = build_xyz_map_with_mask(pts, XYZMapConfig(dense_fill=False))
    assert not occ.any()


def test_nearest_point_wins_and_ties_go_to_lower_index():
    far = _point(0.1, -0.1, 30.0, 0.1)
    near = _point(0.1, -0.1, 12.0, 0.9)
    cfg = XYZMapConfig(dense_fill=False)
    for pts in (np.stack([far, near]), np.stack([near, far])):
        m, occ = build_xyz_map_with_mask(pts, cfg)
        assert occ.sum() == 1
        assert m[occ][0, 3] == pytest.approx(12.0, rel=1e-5) and m[occ][0, 4] == pytest.approx(0.9)
    a, b = near.copy(), near.copy()
    a[3], b[3] = 0.2, 0.8  # same position, different reflectance: the first one is kept
    m, occ = build_xyz_map_with_mask(np.stack([a, b]), cfg)
    assert m[occ][0, 4] == pytest.approx(0.2)


def test_dense_fill_interpolates_down_each_column():
    values = np.zeros((6, 3, 1), np.float32)
    filled = np.zeros((6, 3), bool)
    values[1, 0], values[4, 0] = 10.0, 40.0
    filled[1, 0] = filled[4, 0] = True
    values[3, 1], filled[3, 1] = 7.0, True
    out = dense_fill(values, filled)[..., 0]
    np.testing.assert_allclose(out[:, 0], [10, 10, 20, 30, 40, 40])  # nearest at the ends
    np.testing.assert_allclose(out[:, 1], [7] * 6)
    np.testing.assert_allclose(out[:, 2], 0.0)  # a column with no point stays empty


def test_channels_follow_config():
    p = _point(0.0, -0.1, 10.0, 0.3)
    cfg = XYZMapConfig(channels=["height", "range", "reflectance"], dense_fill=False)
    m = build_xyz_map(p[None], cfg)
    # the configured channels first (the student's), then x, y for the proposal geometry
    assert stored_channels(cfg) == ["height", "range", "reflectance", "x", "y"]
    assert m.shape == (64, 512, 5)
    occ = m[..., 1] > 0
    np.testing.assert_allclose(m[occ][0], [p[2], 10.0, 0.3, p[0], p[1]], rtol=1e-5)
    assert channel_index(cfg, "z") == 0 and channel_index(cfg, "x") == 3  # height is velodyne z
    assert stored_channels(XYZMapConfig()) == ["x", "y", "z", "range", "reflectance"]  # default: unchanged


def test_real_frames_are_dense_inside_the_covered_field_of_view(kitti_sample, kitti_sample_ids):
    from wspct3d_tf.data.kitti import read_velodyne

    for fid in kitti_sample_ids[:2]:
        pts = read_velodyne(kitti_sample / "training" / "velodyne" / f"{fid}.bin")
        m, occ = build_xyz_map_with_mask(pts, CFG)
        cols = occ.any(0)
        assert cols.mean() > 0.95  # a real scan covers (almost) every column
        assert (m[:, cols, 3] > 0).all()  # no hole in any covered column
        assert occ.mean() > 0.3
        # filled cells lie between their column's real ranges
        assert m[..., 3].max() <= m[occ][:, 3].max() + 1e-4


def test_bilinear_sample_matches_hand_values():
    img = np.arange(12, dtype=np.float32).reshape(3, 4)  # value = 4 r + c
    vals, _ = bilinear_sample(img, np.array([0.5, 1.0, 2.5]), np.array([0.5, 1.75, 3.5]))
    # cell centres at i + 0.5: (0.5, 0.5) -> cell (0, 0); (1.0, 1.75) -> r 0.5, c 1.25
    np.testing.assert_allclose(vals, [0.0, 4 * 0.5 + 1.25, 11.0], rtol=1e-6)


def test_boxes_to_map_boxes_straight_ahead():
    calib = default_calibration()
    boxes = np.array([[0.0, 1.65, 20.0, 1.5, 1.6, 4.0, np.pi / 2],
                      [-8.0, 1.65, 12.0, 1.5, 1.6, 4.0, 0.0]])
    mb = boxes_to_map_boxes(boxes, calib, CFG)
    assert mb.shape == (2, 4) and mb.dtype == np.float32
    assert np.all(mb >= 0) and np.all(mb <= 1)
    assert np.all(mb[:, 2] > mb[:, 0]) and np.all(mb[:, 3] > mb[:, 1])
    # straight ahead: horizontally centred on column 256 (normalised (256 - 0.5) / 511)
    assert (mb[0, 1] + mb[0, 3]) / 2 == pytest.approx(255.5 / 511, abs=0.01)
    # a car 8 m to the left sits left of centre (columns grow to the right, like the image)
    assert mb[1, 3] < 0.5
    # the box spans the road (elevation below 0: rows below row 8)
    assert mb[0, 2] > 8 / 63


# --------------------------------------------------------------------------- Keras layer

def test_layer_matches_numpy_on_real_frames(kitti_sample, kitti_sample_ids):
    from wspct3d_tf.data.kitti import read_velodyne
    from wspct3d_tf.proposals.xyz_layer import XYZMapEncoder

    layer = XYZMapEncoder.from_map_config(CFG)
    clouds = [read_velodyne(kitti_sample / "training" / "velodyne" / f"{f}.bin") for f in kitti_sample_ids]
    for pts in clouds:
        ref = build_xyz_map(pts, CFG)
        out = np.asarray(layer(pts))
        assert out.shape == ref.shape
        diff = np.abs(out - ref).max(-1)
        assert (diff > 1e-4).mean() < 1e-3  # allow a handful of 1-ulp atan2 boundary cells
        np.testing.assert_allclose(np.median(out[..., 3]), np.median(ref[..., 3]), rtol=1e-6)
    # batched, padded, with per-cloud counts: padding lands in the map unless masked
    a, b = clouds[0], clouds[1]
    n = max(len(a), len(b))
    batch = np.tile(np.array([5.0, 0.0, -0.1, 1.0], np.float32), (2, n, 1))
    batch[0, :len(a)], batch[1, :len(b)] = a, b
    out = np.asarray(layer(batch, num_points=np.array([len(a), len(b)])))
    assert out.shape == (2, 64, 512, 5)
    assert np.abs(out[0] - build_xyz_map(a, CFG)).max() < 1e-4
    assert np.abs(out[1] - build_xyz_map(b, CFG)).max() < 1e-4
    mask = np.zeros((2, n), bool)
    mask[0, :len(a)], mask[1, :len(b)] = True, True
    out_m = np.asarray(layer(batch, point_mask=mask))
    np.testing.assert_array_equal(out_m, out)


def test_layer_serialises_and_agrees_with_crop_and_resize(tmp_path):
    import keras
    import tensorflow as tf

    from wspct3d_tf.proposals.xyz_layer import XYZMapEncoder

    cfg = XYZMapConfig(height=16, width=64, center_col=32, zero_row=2, max_azimuth=0.16, min_elevation=-0.105,
                       max_elevation=0.015)
    rng = np.random.default_rng(0)
    az = rng.uniform(-0.15, 0.15, 400)
    el = rng.uniform(-0.1, 0.01, 400)
    r = rng.uniform(5, 30, 400)
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el),
                    rng.uniform(0, 1, 400)], -1).astype(np.float32)
    inp = keras.Input((None, 4))
    model = keras.Model(inp, XYZMapEncoder.from_map_config(cfg, name="xyz")(inp))
    path = tmp_path / "enc.keras"
    model.save(path)
    loaded = keras.saving.load_model(path, safe_mode=True)
    assert loaded.get_layer("xyz").get_config()["width"] == 64
    out = np.asarray(loaded(pts[None]))[0]
    ref = build_xyz_map(pts, cfg)
    np.testing.assert_allclose(out, ref, atol=1e-4)
    # bilinear_sample == tf.image.crop_and_resize with a 1 x 1 crop at the same point
    rows, cols = np.array([3.3, 10.9]), np.array([7.7, 50.2])
    ny, nx = (rows - 0.5) / (cfg.height - 1), (cols - 0.5) / (cfg.width - 1)
    tf_vals = tf.image.crop_and_resize(ref[None, ..., 3:4], np.stack([ny, nx, ny, nx], -1).astype(np.float32),
                                       [0, 0], [1, 1]).numpy().reshape(-1)
    np.testing.assert_allclose(bilinear_sample(ref[..., 3], rows, cols)[0], tf_vals, rtol=1e-5)

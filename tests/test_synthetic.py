"""Synthetic KITTI-format scenes: determinism, sensor model, labels, files and tools."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from wspct3d_tf.config import SyntheticConfig
from wspct3d_tf.data.calibration import default_calibration, read_calibration
from wspct3d_tf.data.dataset import KittiDataset, read_split
from wspct3d_tf.data.kitti import read_labels
from wspct3d_tf.data.synthetic import generate_dataset, generate_frame
from wspct3d_tf.data.synthetic.lidar import cast_rays, ray_grid, simulate_lidar
from wspct3d_tf.data.synthetic.scene import RoadLayout, Scene, SceneObject, bev_overlaps, sample_scene
from wspct3d_tf.geometry.boxes import (alpha_from_rotation, corners_3d, points_in_boxes, project_boxes_to_image,
                                       wrap_angle)

SEED = 123  # the conftest fixture's seed
KINDS = {"Car", "Van", "Pedestrian", "Cyclist", "DontCare"}


@pytest.fixture(scope="module")
def ds(synthetic_root):
    return KittiDataset(synthetic_root, split="trainval", require_images=True)


def _files(root):
    return sorted(p.relative_to(root) for p in (root / "training").rglob("*") if p.is_file())


# --------------------------------------------------------------------------- determinism

def test_same_seed_gives_byte_identical_files_and_frames_are_independent(synthetic_root, tmp_path):
    out = generate_dataset(tmp_path / "again", frames=2, seed=SEED, val_fraction=0.5)
    files = _files(out)
    assert len(files) == 8  # 2 frames x (velodyne, calib, image_2, label_2)
    for rel in files:  # frames 0 and 1 of a 2-frame set equal those of the 6-frame fixture set
        assert (out / rel).read_bytes() == (synthetic_root / rel).read_bytes(), rel


def test_parallel_workers_write_the_same_bytes(synthetic_root, tmp_path):
    out = generate_dataset(tmp_path / "par", frames=2, seed=SEED, workers=2)
    for rel in _files(out):
        assert (out / rel).read_bytes() == (synthetic_root / rel).read_bytes(), rel


def test_frame_content_depends_only_on_seed_and_index(synthetic_root):
    # frame 4 drawn alone (no render: the LiDAR uses its own random stream) equals the file
    frame = generate_frame(SEED, 4, render=False)
    data = (synthetic_root / "training" / "velodyne" / "000004.bin").read_bytes()
    assert frame.points.astype("<f4").tobytes() == data


def test_different_seeds_differ():
    a = generate_frame(1, 0, render=False)
    b = generate_frame(2, 0, render=False)
    assert a.points.shape != b.points.shape or not np.array_equal(a.points, b.points)
    assert a.labels.to_text() != b.labels.to_text()


def test_splits(synthetic_root):
    train = read_split(synthetic_root / "ImageSets" / "train.txt")
    val = read_split(synthetic_root / "ImageSets" / "val.txt")
    trainval = read_split(synthetic_root / "ImageSets" / "trainval.txt")
    assert len(train) == 3 and len(val) == 3 and not set(train) & set(val)
    assert sorted(train + val) == trainval == [f"{i:06d}" for i in range(6)]


# --------------------------------------------------------------------------- sensor model

def test_point_count_and_vertical_angles_match_hdl64(ds):
    cfg = SyntheticConfig()
    for fid in ds:
        pts = ds.points(fid)
        assert 90_000 <= len(pts) <= 140_000, (fid, len(pts))
        elev = np.rad2deg(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
        assert elev.max() <= cfg.vertical_fov[0] + 0.01 and elev.min() >= cfg.vertical_fov[1] - 0.01
        r = np.linalg.norm(pts[:, :3], axis=1)
        assert r.min() >= cfg.min_range - 0.1 and r.max() <= cfg.max_range + 0.1
        assert 0.0 <= pts[:, 3].min() and pts[:, 3].max() < 1.0
        # 64 distinct beams: elevation histogram has returns in (nearly) every ring
        rings = np.unique(np.round(elev / 0.05).astype(int))
        assert len(rings) >= 55


def test_calibration_is_kittis(ds):
    ref = default_calibration()
    c = read_calibration(ds.path("calib", ds.frame_ids[0], ".txt"))
    np.testing.assert_array_equal(c.P2, ref.P2)
    np.testing.assert_array_equal(c.Tr_velo_to_cam, ref.Tr_velo_to_cam)


def _reference_nearest_hit(origin, dirs, parts):
    """Brute-force slab test of every ray against every part (no culling)."""
    ctr = parts[:, :3].copy()
    ctr[:, 1] -= parts[:, 3] / 2
    c, s = np.cos(parts[:, 6]), np.sin(parts[:, 6])
    half = np.stack([parts[:, 5], parts[:, 3], parts[:, 4]], 1) / 2  # [P, 3]
    rel = origin[None] - ctr
    o = np.stack([c * rel[:, 0] - s * rel[:, 2], rel[:, 1], s * rel[:, 0] + c * rel[:, 2]], 1)  # [P, 3]
    d = np.stack([c[None] * dirs[:, None, 0] - s[None] * dirs[:, None, 2],
                  np.broadcast_to(dirs[:, None, 1], (len(dirs), len(parts))),
                  s[None] * dirs[:, None, 0] + c[None] * dirs[:, None, 2]], -1)  # [R, P, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (-half - o) / d, (half - o) / d
    near = np.minimum(ta, tb).max(-1)
    far = np.maximum(ta, tb).min(-1)
    t = np.where((near <= far) & (near > 0), near, np.inf)
    return t.min(1)


def test_culled_ray_casting_matches_brute_force():
    cfg = SyntheticConfig()
    calib = default_calibration()
    scene = sample_scene(np.random.default_rng([7, 0]), cfg, calib)
    parts = np.concatenate([o.parts for o in scene.objects])
    grid = ray_grid(cfg)
    v2r = calib.velo_to_rect
    dirs = grid.dirs_velo @ v2r[:3, :3].T
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origin = v2r[:3, 3]
    parts_velo = calib.rect_to_velo_points(corners_3d(parts).reshape(-1, 3)).reshape(-1, 8, 3)
    far_plane = np.array([0.0, -1.0, 0.0, -1e6])  # no road within range: only parts count
    t, hit, _, _ = cast_rays(origin, dirs, parts, grid, parts_velo, far_plane, 1e5)
    sub = np.arange(0, len(dirs), 5)  # every 5th ray keeps the reference small
    ref = _reference_nearest_hit(origin, dirs[sub], parts)
    assert np.isfinite(ref).sum() > 5000
    np.testing.assert_array_equal(np.isfinite(t[sub]), np.isfinite(ref))
    ok = np.isfinite(ref)
    np.testing.assert_allclose(t[sub][ok], ref[ok], rtol=1e-9)


def test_noise_free_returns_lie_on_road_or_box_surface():
    cfg = dataclasses.replace(SyntheticConfig(), range_noise=0.0, dropout=0.0, glass_dropout=0.0)
    calib = default_calibration()
    lidar = calib.velo_to_rect_points(np.zeros((1, 3)))[0]
    plane = np.array([0.0, -1.0, 0.0, lidar[1] + 1.73])  # y = lidar_y + 1.73
    box = np.array([1.0, lidar[1] + 1.73, 12.0, 2.0, 3.0, 4.0, 0.3])
    road = RoadLayout(np.zeros(0), np.array([-5.0, 5.0]), np.array([-7.0, 7.0]), np.array([-9.0, 9.0]), 0.0)
    obj = SceneObject("Clutter", box, box[None], np.array([0]), np.array([100.0, 100, 100]), 0.3)
    scan = simulate_lidar(Scene(plane, road, [obj]), calib, cfg, np.random.default_rng(0))
    p = scan.points_rect
    on_box = scan.object_index == 0
    assert on_box.sum() > 500
    np.testing.assert_allclose(p[~on_box, 1], lidar[1] + 1.73, atol=1e-6)  # road returns on the plane
    grown = box + np.array([0, 1e-6, 0, 2e-6, 2e-6, 2e-6, 0])
    shrunk = box + np.array([0, -1e-3, 0, -2e-3, -2e-3, -2e-3, 0])
    assert points_in_boxes(p[on_box], grown).all()  # on the surface: inside a slightly grown box ...
    assert not points_in_boxes(p[on_box], shrunk).any()  # ... and outside a slightly shrunk one
    # the velodyne points are the same returns
    np.testing.assert_allclose(calib.velo_to_rect_points(scan.points_velo[:, :3]), p, atol=1e-4)


def test_bev_overlap_test():
    a = np.array([0.0, 10.0, 4.0, 2.0, 0.0])
    assert bev_overlaps(a, np.array([[3.0, 10.0, 4.0, 2.0, 0.0]]), margin=0.0)   # x extents overlap by 1 m
    assert not bev_overlaps(a, np.array([[0.0, 12.5, 4.0, 2.0, 0.0]]), margin=0.0)  # 0.5 m apart in z
    assert bev_overlaps(a, np.array([[0.0, 12.5, 4.0, 2.0, np.pi / 2]]), margin=0.0)  # rotated: reaches in


# --------------------------------------------------------------------------- labels and images

def test_label_fields_are_well_formed(ds):
    n_cars = 0
    for fid in ds:
        lab = read_labels(ds.path("label_2", fid, ".txt"), allow_score=False)
        text = ds.path("label_2", fid, ".txt").read_text().splitlines()
        assert all(len(line.split()) == 15 for line in text)
        assert set(lab.type) <= KINDS
        care = lab.select(lab.type != "DontCare")
        assert ((care.truncated >= 0) & (care.truncated <= 1)).all()
        assert set(care.occluded.tolist()) <= {0, 1, 2}
        assert (care.dimensions > 0).all()
        assert (np.abs(wrap_angle(care.alpha - alpha_from_rotation(care.rotation_y, care.location[:, 0],
                                                                   care.location[:, 2]))) < 0.011).all()
        cars = care.select(care.type == "Car")
        n_cars += len(cars)
        assert ((cars.dimensions[:, 0] > 1.2) & (cars.dimensions[:, 0] < 1.9)).all()  # KITTI-like h
        assert ((cars.dimensions[:, 2] > 2.9) & (cars.dimensions[:, 2] < 4.8)).all()  # ... and l
        assert (care.location[:, 2] > 0).all()  # nothing behind the camera is labelled
        dc = lab.select(lab.type == "DontCare")
        assert (dc.location == -1000).all() and (dc.dimensions == -1).all() and (dc.alpha == -10).all()
    assert n_cars >= 15


def test_dontcare_only_for_tiny_objects(ds):
    cfg = SyntheticConfig()
    for fid in ds:
        lab = ds.labels(fid)
        h = lab.bbox[:, 3] - lab.bbox[:, 1]
        assert (h[lab.type == "DontCare"] < cfg.dontcare_max_height_px).all()


def test_label_boxes_agree_with_projected_3d_boxes(ds):
    for fid in ds:
        lab = ds.labels(fid)
        care = lab.select(lab.type != "DontCare")
        b2d, valid = project_boxes_to_image(care.boxes3d(), ds.calib(fid).P2, ds.image_shape(fid))
        assert valid.all()
        np.testing.assert_allclose(b2d, care.bbox, atol=0.02)
        # truncation: untruncated boxes lie inside the image
        inside = care.truncated == 0
        assert (care.bbox[inside, 0] > 0).all() and (care.bbox[inside, 2] < 1241).all()


def test_near_visible_cars_have_points_inside(ds):
    checked = 0
    for fid in ds:
        lab = ds.labels(fid)
        cars = lab.select((lab.type == "Car") & (np.linalg.norm(lab.location, axis=1) < 40)
                          & (lab.truncated < 0.5) & (lab.occluded <= 1))
        if not len(cars):
            continue
        pts = ds.calib(fid).velo_to_rect_points(ds.points(fid)[:, :3])
        counts = points_in_boxes(pts, cars.boxes3d()).sum(1)
        assert (counts >= 10).all(), (fid, counts, cars.location)
        checked += len(cars)
    assert checked >= 10


def test_image_shape_and_content(ds):
    for fid in ds.frame_ids[:2]:
        img = ds.image(fid)
        assert img.shape == (375, 1242, 3) and img.dtype == np.uint8
        assert img.std() > 20  # not blank
        assert img[:40].mean(axis=(0, 1))[2] > img[:40].mean(axis=(0, 1))[0]  # blue sky at the top


def test_cars_look_different_from_the_road(ds):
    """The image shows the cars: pixels in car boxes differ from the road just below them."""
    diffs = []
    for fid in ds.frame_ids[:3]:
        img = ds.image(fid).astype(np.float64)
        lab = ds.labels(fid)
        cars = lab.select((lab.type == "Car") & (lab.occluded == 0) & (lab.truncated == 0))
        for x1, y1, x2, y2 in cars.bbox.astype(int):
            if y2 - y1 < 25 or y2 + 6 >= img.shape[0]:
                continue
            inside = img[y1:y2, x1:x2].reshape(-1, 3)
            below = img[y2 + 2:y2 + 6, x1:x2].reshape(-1, 3)
            diffs.append(np.abs(np.median(inside, 0) - np.median(below, 0)).max() + inside.std(0).max())
    assert len(diffs) >= 3 and np.median(diffs) > 15


# --------------------------------------------------------------------------- tools

def test_make_synthetic_cli(tmp_path):
    from wspct3d_tf.cli.make_synthetic import main

    assert main(["--out", str(tmp_path / "s"), "--frames", "1", "--seed", "5", "--val-fraction", "0"]) == 0
    root = tmp_path / "s"
    assert (root / "training" / "velodyne" / "000000.bin").stat().st_size % 16 == 0
    assert read_split(root / "ImageSets" / "train.txt") == ["000000"]
    assert read_split(root / "ImageSets" / "val.txt") == []


def test_show_frame_cli(synthetic_root, tmp_path):
    from wspct3d_tf.cli.show_frame import main
    from wspct3d_tf.data.kitti import read_image

    out = tmp_path / "f.png"
    assert main([str(synthetic_root), "000000", "--out", str(out), "--width", "800"]) == 0
    img = read_image(out)
    assert img.shape[1] == 800 and img.shape[0] > 800 * 375 / 1242 + 300  # image above the BEV
    assert main([str(synthetic_root), "../x", "--out", str(out)]) == 1  # typed error -> exit code 1


def test_planes_written_on_request_match_the_road_returns(tmp_path):
    from wspct3d_tf.data.kitti import read_plane

    cfg = dataclasses.replace(SyntheticConfig(), write_planes=True)
    out = generate_dataset(tmp_path / "pl", frames=1, seed=9, cfg=cfg)
    plane = read_plane(out / "training" / "planes" / "000000.txt")
    frame = generate_frame(9, 0, cfg, render=False)
    np.testing.assert_allclose(plane, frame.plane / np.linalg.norm(frame.plane[:3]), atol=1e-6)
    ground = frame.calib.velo_to_rect_points(frame.points[frame.object_index < 0, :3])
    dist = ground @ plane[:3] + plane[3]
    assert np.percentile(np.abs(dist), 95) < 0.06  # 2 cm range noise, along slanted rays
    lidar = frame.calib.velo_to_rect_points(np.zeros((1, 3)))[0]
    assert abs(abs(lidar @ plane[:3] + plane[3]) - cfg.sensor_height) <= cfg.max_road_offset + 0.01


def test_car_cabin_setback_places_the_cabin_behind_the_body_centre():
    """`car_cabin_setback` (fractions of the length) moves the cabin toward the rear, capped flush."""
    from wspct3d_tf.data.synthetic.scene import make_vehicle
    from wspct3d_tf.geometry.boxes import Box3D

    box = np.array([2.0, 1.6, 20.0, 1.5, 1.6, 4.0, 0.3])  # rear is -x of the car's heading
    heading = np.array([np.cos(0.3), -np.sin(0.3)])  # KITTI: +x of the car in the camera (x, z) plane

    def setback(rng_range):
        car = make_vehicle("Car", box, np.random.default_rng(1), 0.0, cabin_setback=rng_range)
        body, cabin = car.parts
        d = cabin[[Box3D.X, Box3D.Z]] - body[[Box3D.X, Box3D.Z]]
        return float(-(d @ heading)) / box[Box3D.L], cabin[Box3D.L] / box[Box3D.L]

    s, _ = setback((0.1, 0.1))
    assert s == pytest.approx(0.1, abs=1e-6)
    s, lc = setback((0.0, 0.0))
    assert s == pytest.approx(0.0, abs=1e-6)
    s, lc = setback((0.5, 0.5))  # more than the body allows: flush with the rear
    assert s == pytest.approx((1 - lc) / 2, abs=1e-6)
    # the default config keeps the earlier range, so the demo's scenes are unchanged
    assert SyntheticConfig().car_cabin_setback == [0.0, 0.12]

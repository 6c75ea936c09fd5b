"""Crop folder format, tf.data pipeline, flip/azimuth rule, proposal crops, crop generation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import tensorflow as tf

from wspct3d_tf.data.crops import (CropAugment, CropGenConfig, crop_proposals, crop_proposals_batched,
                                   frame_crop_boxes, load_crop_index, make_crop_dataset, mirror_azimuth,
                                   split_crop_index, write_crop_index)
from wspct3d_tf.data.kitti import write_image
from wspct3d_tf.errors import DataFormatError, MissingDataError
from wspct3d_tf.geometry.angles import soft_bin_target
from wspct3d_tf.geometry.boxes import alpha_from_rotation, corners_3d, wrap_angle


def make_folder(root, n=4, size=12, rng=None):
    """n tiny crops: even = car (azimuth k * 0.5 - 1), odd = background; cars 0, 4, 8 whole, 2, 6 partial."""
    rng = rng or np.random.default_rng(0)
    root.mkdir(parents=True, exist_ok=True)
    files, cls, full, az = [], [], [], []
    for k in range(n):
        img = rng.integers(0, 256, (size, size + 2 * k, 3), dtype=np.uint8)
        name = f"c{k}.png"
        write_image(root / name, img)
        files.append(name)
        car = k % 2 == 0
        cls.append(int(car))
        full.append(int(car and k % 4 == 0))  # full != class: whole / partial told apart from car / background
        az.append(k * 0.5 - 1.0 if car else np.nan)
    write_crop_index(root, files, cls, full, az)
    return root


# --------------------------------------------------------------------------- index validation

def test_load_index_roundtrip(tmp_path):
    idx = load_crop_index(make_folder(tmp_path / "c"))
    assert len(idx) == 4
    np.testing.assert_array_equal(idx.cls, [1, 0, 1, 0])
    np.testing.assert_array_equal(idx.full, [1, 0, 0, 0])
    np.testing.assert_allclose(idx.azimuth[[0, 2]], [-1.0, 0.0], atol=1e-6)
    assert np.isnan(idx.azimuth[[1, 3]]).all()


def test_missing_column_names_column_and_file(tmp_path):
    folder = make_folder(tmp_path / "c")
    (folder / "labels.csv").write_text("file,class,azimuth\nc0.png,1,0.1\n")
    with pytest.raises(DataFormatError) as e:
        load_crop_index(folder)
    assert "'full'" in str(e.value) and "labels.csv" in str(e.value)


def test_missing_file_listed(tmp_path):
    folder = make_folder(tmp_path / "c")
    (folder / "c2.png").unlink()
    (folder / "c3.png").unlink()
    with pytest.raises(MissingDataError) as e:
        load_crop_index(folder)
    assert "c2.png" in str(e.value) and "c3.png" in str(e.value) and "2 crop file" in str(e.value)


def test_bad_values_and_missing_csv(tmp_path):
    folder = make_folder(tmp_path / "c")
    (folder / "labels.csv").write_text("file,class,full,azimuth\nc0.png,1,1,\n")
    with pytest.raises(DataFormatError, match=r"labels.csv:2: car crop"):
        load_crop_index(folder)
    (folder / "labels.csv").write_text("file,class,full,azimuth\nc0.png,2,1,0.3\n")
    with pytest.raises(DataFormatError, match=r"'class'"):
        load_crop_index(folder)
    (folder / "labels.csv").unlink()
    with pytest.raises(MissingDataError, match="labels.csv"):
        load_crop_index(folder)


def test_split_is_disjoint_and_seeded(tmp_path):
    idx = load_crop_index(make_folder(tmp_path / "c", n=10))
    tr, va = split_crop_index(idx, 0.3, seed=1)
    assert len(tr) == 7 and len(va) == 3
    assert not set(tr.paths) & set(va.paths)
    tr2, va2 = split_crop_index(idx, 0.3, seed=1)
    np.testing.assert_array_equal(va.paths, va2.paths)


# --------------------------------------------------------------------------- flip rule

def test_flip_mirrors_azimuth_geometrically(rng):
    """Mirror the scene x -> -x: the box corners mirror, alpha must become pi - alpha."""
    n = 50
    boxes = np.stack([rng.uniform(-15, 15, n), np.full(n, 1.6), rng.uniform(5, 40, n),
                      np.full(n, 1.5), np.full(n, 1.6), np.full(n, 4.0), rng.uniform(-np.pi, np.pi, n)], 1)
    mirrored = boxes.copy()
    mirrored[:, 0] = -boxes[:, 0]
    mirrored[:, 6] = wrap_angle(np.pi - boxes[:, 6])
    # The mirrored box's corners are the mirror images of the original's (as a set).
    c0 = corners_3d(boxes) * np.array([-1, 1, 1])
    c1 = corners_3d(mirrored)
    d = np.linalg.norm(c0[:, :, None, :] - c1[:, None, :, :], axis=-1).min(-1)  # [n, 8]
    assert d.max() < 1e-9
    a0 = alpha_from_rotation(boxes[:, 6], boxes[:, 0], boxes[:, 2])
    a1 = alpha_from_rotation(mirrored[:, 6], mirrored[:, 0], mirrored[:, 2])
    np.testing.assert_allclose(np.angle(np.exp(1j * (a1 - mirror_azimuth(a0)))), 0, atol=1e-9)
    # Hand values: alpha 0 (facing right) <-> pi; pi/2 stays pi/2 (rear view); -pi/2 stays.
    np.testing.assert_allclose(mirror_azimuth([0.3, np.pi / 2, -np.pi / 2]),
                               [np.pi - 0.3, np.pi / 2, -np.pi / 2], atol=1e-12)


def test_pipeline_flip_flips_image_and_target(tmp_path):
    """flip_prob=1: the image is mirrored and the soft target is that of pi - alpha."""
    root = tmp_path / "c"
    root.mkdir()
    img = np.zeros((8, 8, 3), np.uint8)
    img[:, :4] = 200  # bright left half
    write_image(root / "a.png", img)
    write_crop_index(root, ["a.png"], [1], [1], [0.4])
    idx = load_crop_index(root)
    aug = CropAugment(flip_prob=1.0, brightness_delta=0.0, scale_jitter=0.0)
    x, y = next(iter(make_crop_dataset(idx, 1, training=True, seed=3, crop_size=8, augment=aug)))
    x = x.numpy()[0]
    assert x[:, 4:].min() > 199 and x[:, :4].max() < 1  # bright half is now on the right
    np.testing.assert_allclose(y["viewpoint_prob"].numpy()[0], soft_bin_target(np.pi - 0.4), atol=1e-5)
    x, y = next(iter(make_crop_dataset(idx, 1, training=False, crop_size=8)))
    assert x.numpy()[0][:, :4].min() > 199
    np.testing.assert_allclose(y["viewpoint_prob"].numpy()[0], soft_bin_target(0.4), atol=1e-5)


def test_pipeline_targets_shapes_and_masking(tmp_path):
    idx = load_crop_index(make_folder(tmp_path / "c", n=4))
    ds = make_crop_dataset(idx, 4, training=False, crop_size=16)
    x, y = next(iter(ds))
    assert x.shape == (4, 16, 16, 3) and x.dtype == tf.float32
    np.testing.assert_array_equal(y["class_prob"].numpy(), np.eye(2)[[1, 0, 1, 0]])
    np.testing.assert_array_equal(y["full_prob"].numpy(), np.eye(2)[[1, 0, 0, 0]])  # car 2 is partial
    vp = y["viewpoint_prob"].numpy()
    np.testing.assert_allclose(vp[[0, 2]].sum(1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(vp[[1, 3]], 0.0)  # background: no viewpoint loss
    np.testing.assert_allclose(vp[0], soft_bin_target(-1.0), atol=1e-5)


def test_pipeline_seeded(tmp_path):
    idx = load_crop_index(make_folder(tmp_path / "c", n=6))
    a = [x.numpy() for x, _ in make_crop_dataset(idx, 3, training=True, seed=5, crop_size=16)]
    b = [x.numpy() for x, _ in make_crop_dataset(idx, 3, training=True, seed=5, crop_size=16)]
    c = [x.numpy() for x, _ in make_crop_dataset(idx, 3, training=True, seed=6, crop_size=16)]
    np.testing.assert_array_equal(np.concatenate(a), np.concatenate(b))
    assert not np.array_equal(np.concatenate(a), np.concatenate(c))


# --------------------------------------------------------------------------- proposal crops

def numpy_crop(image, box, size):
    """Reference bilinear crop: box x1, y1, x2, y2 pixels, samples at linspace(x1, x2, size)."""
    x1, y1, x2, y2 = box
    ys, xs = np.linspace(y1, y2, size), np.linspace(x1, x2, size)
    h, w = image.shape[:2]
    out = np.zeros((size, size, image.shape[2]))
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            y0, x0 = int(np.floor(y)), int(np.floor(x))
            dy, dx = y - y0, x - x0
            y1_, x1_ = min(y0 + 1, h - 1), min(x0 + 1, w - 1)
            out[i, j] = ((1 - dy) * (1 - dx) * image[y0, x0] + (1 - dy) * dx * image[y0, x1_]
                         + dy * (1 - dx) * image[y1_, x0] + dy * dx * image[y1_, x1_])
    return out


def test_crop_proposals_vs_numpy(rng):
    image = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    boxes = np.array([[0, 0, 29, 19], [3.5, 2.0, 10.0, 15.25], [12, 4, 13, 5]], np.float32)
    crops = crop_proposals(image, boxes, 5).numpy()
    assert crops.shape == (3, 5, 5, 3) and crops.dtype == np.float32
    for k in range(3):
        np.testing.assert_allclose(crops[k], numpy_crop(image.astype(np.float64), boxes[k], 5), atol=1e-3)
    # The whole-image box of a square image at the image's size returns the image itself.
    sq = image[:, :20]
    np.testing.assert_allclose(crop_proposals(sq, [[0, 0, 19, 19]], 20).numpy()[0], sq, atol=1e-3)


def test_crop_proposals_batched_in_tf_function(rng):
    images = rng.integers(0, 256, (2, 10, 12, 3), dtype=np.uint8)
    boxes = np.array([[1, 1, 8, 6], [2, 3, 11, 9], [0, 0, 5, 5]], np.float32)
    idx = np.array([1, 0, 1], np.int32)
    f = tf.function(lambda im, b, i: crop_proposals_batched(im, b, i, 4))
    crops = f(tf.constant(images), tf.constant(boxes), tf.constant(idx)).numpy()
    for k in range(3):
        np.testing.assert_allclose(crops[k], numpy_crop(images[idx[k]].astype(np.float64), boxes[k], 4), atol=1e-3)


# --------------------------------------------------------------------------- generation

def test_frame_crop_boxes_labels(rng):
    cars = np.array([[100, 100, 200, 160], [400, 120, 460, 170]], np.float64)
    alpha = np.array([0.5, -2.0])
    cfg = CropGenConfig(crops_per_car=2, partial_per_car=1, background_per_frame=5)
    boxes, cls, full, az = frame_crop_boxes(cars, alpha, (375, 1242), rng, cfg)
    whole = (cls == 1) & (full == 1)
    part = (cls == 1) & (full == 0)
    bg = cls == 0
    assert whole.sum() == 4 and part.sum() == 2 and 1 <= bg.sum() <= 5
    np.testing.assert_allclose(np.sort(az[whole]), [-2.0, -2.0, 0.5, 0.5], atol=1e-6)
    assert np.isnan(az[bg]).all()
    # Whole-car crops contain their car's centre; background crops barely touch any car.
    cx = (cars[:, 0] + cars[:, 2]) / 2
    wb = boxes[whole]
    assert ((wb[:, 0] < np.repeat(cx, 2)) & (wb[:, 2] > np.repeat(cx, 2))).all()
    from wspct3d_tf.data.crops import _overlap_fraction
    assert (_overlap_fraction(boxes[bg].astype(np.float64), cars) <= cfg.background_max_overlap).all()
    # Partial crops are narrower than their car.
    pw = boxes[part, 2] - boxes[part, 0]
    assert (pw < 0.6 * (cars[:, 2] - cars[:, 0])).all()


def test_generate_crops_from_synthetic_scenes(synthetic_root, tmp_path):
    from wspct3d_tf.data.crops import generate_crops_from_scenes

    idx = generate_crops_from_scenes(synthetic_root, tmp_path / "crops", split=None, seed=0, crop_size=32,
                                     show_progress=False)
    assert len(idx) > 0 and (idx.cls == 1).any() and (idx.cls == 0).any()
    assert np.isfinite(idx.azimuth[idx.cls == 1]).all()
    assert (np.abs(idx.azimuth[idx.cls == 1]) <= math.pi + 1e-6).all()


@pytest.mark.large
def test_crop_frame_proposals_on_real_kitti(kitti_sample, kitti_sample_ids):
    from wspct3d_tf.data.crops import crop_frame_proposals
    from wspct3d_tf.data.dataset import KittiDataset

    ds = KittiDataset(kitti_sample, split=None, require_images=True)
    fid = kitti_sample_ids[0]
    image = ds.image(fid)
    h, w = image.shape[:2]
    boxes = np.array([[100.0, 150.0, 180.5, 210.0], [0, 0, w - 1, h - 1]], np.float32)
    crops = crop_frame_proposals(ds, fid, boxes, 8).numpy()
    assert crops.shape == (2, 8, 8, 3)
    np.testing.assert_allclose(crops[0], numpy_crop(image.astype(np.float64), boxes[0], 8), atol=1e-2)
    np.testing.assert_allclose(crops[1][0, 0], image[0, 0], atol=1e-3)  # corners land on the image corners
    np.testing.assert_allclose(crops[1][-1, -1], image[-1, -1], atol=1e-3)


# --------------------------------------------------------------------------- proposal-like crops (issue 13)

def test_label_crop_boxes_rules():
    from wspct3d_tf.data.crops import ProposalCropConfig, label_crop_boxes

    car = np.array([[100.0, 100.0, 200.0, 160.0]])
    van = np.array([[400.0, 100.0, 500.0, 170.0]])
    boxes = np.array([
        [100, 100, 200, 160],   # the car: whole
        [150, 100, 250, 160],   # half off: IoU 1/3 -> part of a car
        [600, 100, 700, 160],   # far from everything: background
        [50, 40, 350, 250],     # holds the whole car but IoU < 0.25: ambiguous, dropped
        [400, 100, 500, 170],   # the van: ignored, dropped
        [180, 100, 280, 160],   # IoU 20/180 and 20 % of the car inside: background (boxes offset off a car)
    ], np.float64)
    keep, cls, full, az = label_crop_boxes(boxes, car, [0.7], van, ProposalCropConfig())
    np.testing.assert_array_equal(keep, [True, True, True, False, False, True])
    np.testing.assert_array_equal(cls[keep], [1, 1, 0, 0])
    np.testing.assert_array_equal(full[keep], [1, 0, 0, 0])
    np.testing.assert_allclose(az[[0, 1]], [0.7, 0.7], atol=1e-6)
    assert np.isnan(az[[2, 5]]).all()


def test_proposal_like_boxes_are_car_shaped_and_jittered():
    from wspct3d_tf.data.crops import ProposalCropConfig, proposal_like_boxes

    cfg = ProposalCropConfig(jitter_per_car=400, offset_per_car=0, partial_per_car=0, context_per_frame=0)
    car = np.array([[900.0, 400.0, 1000.0, 450.0]])  # 50 px high, far from the image edges
    b = proposal_like_boxes(car, (2000, 2000), np.random.default_rng(0), cfg)
    assert len(b) == 400
    h = b[:, 3] - b[:, 1]
    aspect = (b[:, 2] - b[:, 0]) / h
    h0, w0, l0 = cfg.car_size
    assert (h >= 0.8 * 50 - 1e-6).all() and (h <= 1.3 * 50 + 1e-6).all()
    assert aspect.min() >= w0 / h0 - 1e-6 and aspect.max() <= (l0 + w0) / h0 * cfg.perspective + 1e-6
    assert aspect.max() > 2.5 and aspect.min() < 1.3  # side views and end views both occur
    offset = np.abs((b[:, 0] + b[:, 2]) / 2 - 950.0)
    car_width = 50 * w0 / h0
    assert offset.max() <= car_width + 1e-6 and offset.max() > 0.8 * car_width
    assert np.abs(b[:, 3] - 450.0).max() <= cfg.max_vertical_shift * 50 + 1e-6


def test_proposal_crops_use_cached_proposals(synthetic_root, tmp_path):
    from distill_stubs import prepare_cache
    from wspct3d_tf.config import load_config
    from wspct3d_tf.data.crops import ProposalCropConfig, generate_crops_from_scenes

    cfg = load_config("variant4")
    cfg.distill.max_anchors = 32
    cache = tmp_path / "cache"
    prepare_cache(synthetic_root, cache, cfg, modes=("train",))
    pc = ProposalCropConfig(jitter_per_car=1, offset_per_car=0, partial_per_car=0, context_per_frame=0,
                            proposal_negatives_per_frame=4)
    plain = generate_crops_from_scenes(synthetic_root, tmp_path / "a", split="train", crop_size=16,
                                       show_progress=False, proposal_cfg=pc)
    with_props = generate_crops_from_scenes(synthetic_root, tmp_path / "b", split="train", crop_size=16,
                                            show_progress=False, proposal_cfg=pc, proposal_cache=cache)
    assert len(with_props) > len(plain) and (with_props.cls == 0).sum() > (plain.cls == 0).sum()
    assert np.isfinite(with_props.azimuth[with_props.cls == 1]).all()
    with pytest.raises(MissingDataError):
        generate_crops_from_scenes(synthetic_root, tmp_path / "c", split="train", crop_size=16,
                                   show_progress=False, proposal_cache=tmp_path / "empty")

"""DistillationModel: sampling, loss terms, fit, resume with BackupAndRestore (stand-in models)."""

from __future__ import annotations

import keras
import numpy as np
import pytest
import tensorflow as tf

from distill_stubs import batch_dataset, synthetic_batch, tiny_student, tiny_teacher
from wspct3d_tf.config import Config
from wspct3d_tf.training import losses
from wspct3d_tf.training.distill_model import DistillationModel, hash_uniform, jitter_map_boxes, sample_proposals
from wspct3d_tf.training.schedule import make_optimizer


def _model(cfg=None, teacher=None, num=4):
    cfg = cfg or Config()
    cfg.distill.num_positives = num
    cfg.distill.num_negatives = num
    model = DistillationModel.from_cfg(tiny_student(), cfg, teacher=teacher)
    model.compile(optimizer=make_optimizer(cfg.distill), jit_compile=False)
    return model


def test_sample_proposals_respects_thresholds_and_padding():
    score = np.array([[0.9, 0.95, 0.1, 0.5, 0.2, 0.99, 0.05, 0.8]], np.float32)
    valid = np.array([[1, 1, 1, 1, 1, 1, 1, 0]], np.float32)  # the last (0.8) is padding
    idx, sel = sample_proposals(score, valid, tf.constant([1, 2], tf.int32), num_positives=4,
                                num_negatives=2)
    idx, sel = idx.numpy()[0], sel.numpy()[0]
    pos = set(idx[:4][sel[:4] > 0].tolist())
    assert pos == {0, 1, 5}  # all three real positives, none of the padding
    assert sel[:4].sum() == 3
    neg = idx[4:][sel[4:] > 0]
    assert len(neg) == 2 and set(neg.tolist()) <= {2, 4, 6}
    assert 3 not in idx[sel > 0]  # ambiguous never drawn


def test_sampling_is_seeded():
    score = np.random.default_rng(0).uniform(size=(2, 50)).astype(np.float32)
    valid = np.ones_like(score)
    a = sample_proposals(score, valid, tf.constant([0, 7]), 5, 5)[0].numpy()
    b = sample_proposals(score, valid, tf.constant([0, 7]), 5, 5)[0].numpy()
    c = sample_proposals(score, valid, tf.constant([0, 8]), 5, 5)[0].numpy()
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_sampling_is_uniform_and_the_same_under_xla():
    # An XLA run must draw what a graph-mode run draws (TF's stateless RNG kernels do not).
    score = np.random.default_rng(1).uniform(size=(2, 60)).astype(np.float32)
    valid = np.ones_like(score)
    seed = tf.constant([3, 2048], tf.int32)
    draw = lambda: sample_proposals(score, valid, seed, 6, 6)  # noqa: E731
    graph, xla = tf.function(draw)(), tf.function(draw, jit_compile=True)()
    np.testing.assert_array_equal(graph[0].numpy(), xla[0].numpy())
    u = hash_uniform(tf.constant([400, 250]), tf.constant([0, 1])).numpy()
    assert u.min() >= 0.0 and u.max() < 1.0
    counts = np.histogram(u, bins=10, range=(0, 1))[0]
    assert np.abs(counts - 10000).max() < 400  # ~4 sigma for 100 000 uniform draws
    assert abs(np.corrcoef(u[:, 0], u[:, 1])[0, 1]) < 0.2  # neighbouring counters independent


def test_loss_terms_match_manual_computation(rng):
    batch = synthetic_batch(rng)
    model = _model(num=20)  # more slots than anchors: every positive / negative is drawn
    terms = model.compute_losses({k: tf.constant(v) for k, v in batch.items()})
    # Recompute the class loss by hand over all drawn anchors (order does not matter for a mean).
    s = batch["teacher_score"]
    drawn = (batch["valid"] > 0) & ((s > 0.7) | (s < 0.4))
    out = model.student({"xyz_map": batch["xyz_map"], "boxes": batch["map_boxes"].reshape(-1, 4),
                         "box_indices": np.repeat(np.arange(2), 12).astype(np.int32),
                         "bottom_centers": batch["bottom_centers"].reshape(-1, 3)})
    p = np.clip(out["class_prob"].numpy().reshape(2, 12)[drawn], 1e-7, 1 - 1e-7)
    t = keras.ops.convert_to_numpy(losses.rectify_score(s[drawn]))
    want = np.mean(-(t * np.log(p) + (1 - t) * np.log(1 - p)))
    assert float(terms["class_loss"]) == pytest.approx(want, rel=1e-4)
    total = terms["class_loss"] + 5 * terms["rotation_loss"] + 2 * terms["mask_loss"] + terms["l2_loss"]
    assert float(terms["loss"]) == pytest.approx(float(total), rel=1e-6)
    assert float(terms["positives"]) == pytest.approx(((batch["valid"] > 0) & (s > 0.7)).sum() / 2)


def test_fit_reduces_loss_and_freezes_teacher(rng):
    teacher = tiny_teacher(8)
    before = [w.copy() for w in teacher.get_weights()]
    cfg = Config()
    cfg.distill.learning_rate = 1e-2
    model = _model(cfg, teacher=teacher)
    ds = batch_dataset(synthetic_batch(rng, online_crop=8))
    hist = model.fit(ds, steps_per_epoch=15, epochs=2, verbose=0, shuffle=False)
    losses_ = hist.history["loss"]
    assert losses_[-1] < losses_[0]
    assert int(model.optimizer.iterations.numpy()) == 30
    for a, b in zip(before, teacher.get_weights()):
        np.testing.assert_array_equal(a, b)
    assert all("tiny_teacher" not in v.path for v in model.trainable_variables)


def test_online_teacher_reads_flip_averaged_outputs_when_asked(rng):
    from wspct3d_tf.models.teacher import teacher_forward

    teacher = tiny_teacher(8)
    batch = {k: tf.constant(v) for k, v in synthetic_batch(rng, online_crop=8).items()}
    cfg = Config()
    cfg.distill.teacher_flip = True
    flipped, plain = _model(cfg, teacher=teacher), _model(teacher=teacher)
    crops = batch["teacher_crops"]
    flat = tf.reshape(crops, (-1,) + tuple(crops.shape[2:]))
    ref = teacher_forward(teacher, flat, flip=True)
    score, viewpoint = (keras.ops.convert_to_numpy(t) for t in flipped.teacher_outputs(batch))
    np.testing.assert_allclose(viewpoint.reshape(-1), keras.ops.convert_to_numpy(ref["viewpoint"]), atol=1e-5)
    one_look = keras.ops.convert_to_numpy(plain.teacher_outputs(batch)[1])
    assert np.abs(viewpoint - one_look).max() > 1e-4
    assert DistillationModel.from_config(flipped.get_config()).teacher_flip is True


class _Crash(keras.callbacks.Callback):
    def __init__(self, at_step):
        super().__init__()
        self.at_step = at_step

    def on_train_batch_end(self, batch, logs=None):
        if int(self.model.optimizer.iterations.numpy()) == self.at_step:
            raise RuntimeError("simulated kill")


class _LR(keras.callbacks.Callback):
    def __init__(self):
        super().__init__()
        self.seen = {}

    def on_train_batch_end(self, batch, logs=None):
        opt = self.model.optimizer
        self.seen[int(opt.iterations.numpy())] = float(opt.learning_rate.numpy())


def test_resume_continues_step_and_learning_rate(rng, tmp_path):
    cfg = Config()
    cfg.distill.decay_steps = 3  # the LR changes within the run
    cfg.distill.lr_staircase = True
    batch = synthetic_batch(rng)
    spe, epochs = 2, 4

    def run(backup, callbacks):
        keras.utils.set_random_seed(0)
        model = _model(cfg)
        lr = _LR()
        model.fit(batch_dataset(batch), steps_per_epoch=spe, epochs=epochs, verbose=0, shuffle=False,
                  callbacks=[keras.callbacks.BackupAndRestore(str(backup))] + callbacks + [lr])
        return model, lr.seen

    ref, ref_lr = run(tmp_path / "ref", [])
    with pytest.raises(RuntimeError, match="simulated kill"):
        run(tmp_path / "b", [_Crash(at_step=5)])  # dies in epoch 3, after the epoch-2 backup
    resumed, res_lr = run(tmp_path / "b", [])
    assert int(resumed.optimizer.iterations.numpy()) == int(ref.optimizer.iterations.numpy()) == spe * epochs
    assert min(res_lr) == 2 * spe + 1  # resumed at step 5, not at step 1
    for step, value in res_lr.items():
        assert value == pytest.approx(ref_lr[step])
    assert res_lr[spe * epochs] < res_lr[2 * spe + 1]  # and the schedule did decay


def test_model_config_round_trip():
    model = _model()
    clone = DistillationModel.from_config(model.get_config())
    assert clone.num_positives == model.num_positives
    assert clone.xyz_channels == [0, 1, 2]
    assert len(clone.student.weights) == len(model.student.weights)


def test_crop_jitter_moves_boxes_within_bounds_and_only_in_training(rng):
    boxes = np.tile(np.array([[0.2, 0.4, 0.6, 0.5]], np.float32), (500, 1))  # h 0.4, w 0.1
    out = jitter_map_boxes(tf.constant(boxes), 0.15, tf.constant([3, 4], tf.int32)).numpy()
    h, w = out[:, 2] - out[:, 0], out[:, 3] - out[:, 1]
    cy, cx = (out[:, 0] + out[:, 2]) / 2, (out[:, 1] + out[:, 3]) / 2
    assert np.all(np.abs(cy - 0.4) <= 0.15 * 0.4 + 1e-6) and np.all(np.abs(cx - 0.45) <= 0.15 * 0.1 + 1e-6)
    assert np.all((h >= 0.85 * 0.4 - 1e-6) & (h <= 1.15 * 0.4 + 1e-6))
    assert np.all((w >= 0.85 * 0.1 - 1e-6) & (w <= 1.15 * 0.1 + 1e-6))
    assert np.std(cy) > 0.01 and np.std(w) > 0.003  # really moved, not a no-op
    again = jitter_map_boxes(tf.constant(boxes), 0.15, tf.constant([3, 4], tf.int32)).numpy()
    np.testing.assert_array_equal(out, again)  # seeded
    # In the model: training losses see jittered crops, evaluation losses the stored ones.
    batch = {k: tf.constant(v) for k, v in synthetic_batch(rng).items()}
    cfg = Config()
    cfg.distill.crop_jitter = 0.2
    jittered, plain = _model(cfg, num=20), _model(num=20)
    jittered.student.set_weights(plain.student.get_weights())
    assert float(jittered.compute_losses(batch)["loss"]) == pytest.approx(float(plain.compute_losses(batch)["loss"]))
    assert float(jittered.compute_losses(batch, training=True)["mask_loss"]) != pytest.approx(
        float(plain.compute_losses(batch, training=True)["mask_loss"]), rel=1e-6)
    assert DistillationModel.from_config(jittered.get_config()).crop_jitter == 0.2
    with pytest.raises(ValueError, match="crop_jitter"):
        DistillationModel(tiny_student(), crop_jitter=0.7)


def _fake_cache(tmp_path, synthetic_root, scores):
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.proposals.cache import FrameCache
    from wspct3d_tf.proposals.types import Proposals

    ds = KittiDataset(synthetic_root, split="train")
    fc = FrameCache(tmp_path / "cache")
    n = len(scores)
    for fid in ds.frame_ids:
        fc.save_xyz_map(fid, np.ones((64, 512, 5), np.float32))
        boxes = np.tile(np.array([[0.0, 1.7, 10.0, 1.45, 1.55, 4.0, 0.0]], np.float32), (n, 1))
        boxes[:, 0] = np.arange(n)
        fc.save_proposals("upm", "train", fid, Proposals(
            boxes=boxes, score=np.asarray(scores, np.float32), density=np.ones(n, np.float32),
            image_boxes=np.tile(np.array([[10, 10, 50, 50]], np.float32), (n, 1)),
            map_boxes=np.tile(np.array([[0.1, 0.1, 0.3, 0.2]], np.float32), (n, 1)),
            bottom_centers_velo=boxes[:, [2, 0, 1]]))
    return ds, tmp_path / "cache"


def test_frame_example_selects_pads_and_never_retraces(tmp_path, synthetic_root):
    from wspct3d_tf.training.pipeline import frame_example, make_train_dataset, precompute_teacher_targets

    scores = [0.95, 0.5, 0.99, 0.91, 0.92]  # 0.5 is below the 0.9 training threshold
    ds, cache = _fake_cache(tmp_path, synthetic_root, scores)
    cfg = Config()
    cfg.distill.train_anchors = "proposals"  # the cached-proposals option (ours)
    cfg.distill.max_anchors = 3
    precompute_teacher_targets(tiny_teacher(8), ds, cache, cfg, "upm", show_progress=False)
    ex = frame_example(ds, cache, ds.frame_ids[0], cfg, "upm")
    np.testing.assert_array_equal(ex["valid"], [1, 1, 1])
    np.testing.assert_allclose(ex["boxes"][:, 0], [2, 0, 4])  # top 3 by score: 0.99, 0.95, 0.92
    cfg.distill.max_anchors = 6
    cfg.distill.batch_frames = 2
    with pytest.raises(Exception, match="stale"):  # teacher file was made for the 3-anchor selection
        frame_example(ds, cache, ds.frame_ids[0], cfg, "upm")
    precompute_teacher_targets(tiny_teacher(8), ds, cache, cfg, "upm", show_progress=False)
    ex = frame_example(ds, cache, ds.frame_ids[0], cfg, "upm")
    np.testing.assert_array_equal(ex["valid"], [1, 1, 1, 1, 0, 0])  # 4 above 0.9, padded to 6
    assert np.all(ex["map_boxes"][4:] == 0)
    data = make_train_dataset(cfg, ds, cache, "upm")
    spec = data.element_spec
    assert spec["map_boxes"].shape.as_list() == [2, 6, 4]
    assert spec["xyz_map"].shape.as_list() == [2, 64, 512, 5]
    batch = next(iter(data))
    assert set(batch) == {"xyz_map", "map_boxes", "bottom_centers", "boxes", "valid", "velo_to_rect",
                          "teacher_score", "teacher_viewpoint"}


def test_teacher_cache_records_flip_and_rescores_when_it_changes(tmp_path, synthetic_root):
    from wspct3d_tf.training.pipeline import frame_example, precompute_teacher_targets, teacher_targets_path

    ds, cache = _fake_cache(tmp_path, synthetic_root, [0.95, 0.99, 0.91])
    cfg = Config()
    cfg.distill.train_anchors = "proposals"
    cfg.distill.max_anchors = 4
    teacher = tiny_teacher(8)
    n = len(ds.frame_ids)
    assert precompute_teacher_targets(teacher, ds, cache, cfg, "upm", show_progress=False) == n
    assert precompute_teacher_targets(teacher, ds, cache, cfg, "upm", show_progress=False) == 0  # up to date
    path = teacher_targets_path(cache, "upm", ds.frame_ids[0])
    with np.load(path) as z:
        assert not bool(z["teacher_flip"])
        one_look = z["teacher_viewpoint"].copy()
    cfg.distill.teacher_flip = True  # read another way: every frame is scored again
    assert precompute_teacher_targets(teacher, ds, cache, cfg, "upm", show_progress=False) == n
    assert precompute_teacher_targets(teacher, ds, cache, cfg, "upm", show_progress=False) == 0
    with np.load(path) as z:
        assert bool(z["teacher_flip"])
        assert np.abs(z["teacher_viewpoint"] - one_look).max() > 1e-4
    ex = frame_example(ds, cache, ds.frame_ids[0], cfg, "upm")  # training reads the rescored file
    np.testing.assert_allclose(ex["teacher_viewpoint"][:3], np.load(path)["teacher_viewpoint"], atol=1e-6)


def test_online_teacher_mode_crops_and_trains(tmp_path, synthetic_root):
    from wspct3d_tf.training.pipeline import make_train_dataset

    ds, cache = _fake_cache(tmp_path, synthetic_root, [0.95, 0.99, 0.91])
    cfg = Config()
    cfg.distill.train_anchors = "proposals"  # the fake cache holds proposals, not maps with anchors
    cfg.distill.max_anchors = 4
    cfg.distill.batch_frames = 2
    cfg.teacher.crop_size = 8
    data = make_train_dataset(cfg, ds, cache, "upm", teacher_mode="online")
    assert data.element_spec["teacher_crops"].shape.as_list() == [2, 4, 8, 8, 3]
    batch = next(iter(data))
    crops = batch["teacher_crops"].numpy()
    assert crops[:, :3].max() > 0  # real image pixels (boxes 10..50 px of a rendered frame)
    model = DistillationModel.from_cfg(tiny_student((64, 512, 5)), cfg, teacher=tiny_teacher(8))
    model.compile(optimizer=make_optimizer(cfg.distill), jit_compile=False)
    hist = model.fit(data, steps_per_epoch=1, epochs=1, verbose=0, shuffle=False)
    assert np.isfinite(hist.history["loss"][0])


class _RawWeights(keras.callbacks.Callback):
    """The student's first kernel after every optimizer step (before fit's EMA write-back)."""

    def __init__(self):
        super().__init__()
        self.seen = []

    def on_train_batch_end(self, batch, logs=None):
        self.seen.append(keras.ops.convert_to_numpy(self.model.student.trainable_variables[0]).copy())


def test_ema_student_is_the_moving_average_of_its_steps(rng):
    cfg = Config()
    cfg.distill.learning_rate = 1e-2
    cfg.distill.ema_momentum = 0.6
    model = _model(cfg)
    raw = _RawWeights()
    model.fit(batch_dataset(synthetic_batch(rng)), steps_per_epoch=6, epochs=1, verbose=0, shuffle=False,
              callbacks=[raw])
    expected = raw.seen[0]  # Keras' EMA starts at the first step's weights, then m * avg + (1 - m) * w
    for w in raw.seen[1:]:
        expected = 0.6 * expected + 0.4 * w
    final = keras.ops.convert_to_numpy(model.student.trainable_variables[0])
    np.testing.assert_allclose(final, expected, rtol=1e-5, atol=1e-7)
    assert np.abs(final - raw.seen[-1]).max() > 1e-4  # the average, not the last step's weights


def test_ema_off_keeps_the_last_weights_and_bad_momentum_is_refused(rng):
    model = _model(Config())
    raw = _RawWeights()
    model.fit(batch_dataset(synthetic_batch(rng)), steps_per_epoch=3, epochs=1, verbose=0, shuffle=False,
              callbacks=[raw])
    np.testing.assert_array_equal(keras.ops.convert_to_numpy(model.student.trainable_variables[0]), raw.seen[-1])
    from wspct3d_tf.config import load_config
    from wspct3d_tf.errors import ConfigError

    with pytest.raises(ConfigError, match="ema_momentum"):
        load_config("variant5", {"distill.ema_momentum": 1.0})


def _mirrored_batch(batch: dict) -> dict:
    """The batch's scene reflected in the velodyne x-z plane, built by hand (numpy): the map's
    columns reversed and its y channel negated, boxes x -> 1 - x, velodyne y and camera x negated,
    rotation_y and the teacher's local angle a -> pi - a (synthetic_batch's velo_to_rect maps
    velodyne y to camera -x, so both mirrors are one)."""
    out = {k: np.array(v) for k, v in batch.items()}
    out["xyz_map"] = out["xyz_map"][:, :, ::-1, :].copy()
    out["xyz_map"][..., 1] *= -1
    mb = out["map_boxes"]
    out["map_boxes"] = np.stack([mb[..., 0], 1 - mb[..., 3], mb[..., 2], 1 - mb[..., 1]], -1)
    out["bottom_centers"][..., 1] *= -1
    out["boxes"][..., 0] *= -1
    out["boxes"][..., 6] = np.pi - out["boxes"][..., 6]
    out["teacher_viewpoint"] = np.pi - out["teacher_viewpoint"]
    return {k: tf.constant(v.astype(np.float32)) for k, v in out.items()}


def test_mirror_augment_is_training_on_the_mirrored_scene(rng):
    """distill.mirror_augment = 1 trains on every frame's mirror: the same losses as the plain model
    on the batch mirrored by hand (map, boxes, centres, mask target, rotation target); evaluation
    losses never mirror; at 0.5 about half the frames are mirrored, each exactly or not at all."""
    from wspct3d_tf.models.student_layers import mirror_maps as mirror_frames

    batch = synthetic_batch(rng, frames=2, anchors=12)
    batch["boxes"][..., 6] = rng.uniform(-3, 3, size=batch["boxes"].shape[:2])
    tensors = {k: tf.constant(v) for k, v in batch.items()}
    cfg = Config()
    cfg.distill.mirror_augment = 1.0
    mirror, plain = _model(cfg, num=6), _model(num=6)
    mirror.student.set_weights(plain.student.get_weights())
    got = mirror.compute_losses(tensors, training=True)
    want = plain.compute_losses(_mirrored_batch(batch), training=True)
    unmirrored = plain.compute_losses(tensors, training=True)
    for name in ("class_loss", "rotation_loss", "mask_loss", "loss"):
        assert float(got[name]) == pytest.approx(float(want[name]), rel=1e-4, abs=1e-6), name
    assert abs(float(got["rotation_loss"]) - float(unmirrored["rotation_loss"])) > 1e-4  # it did mirror
    assert abs(float(got["mask_loss"]) - float(unmirrored["mask_loss"])) > 1e-6
    assert float(mirror.compute_losses(tensors)["loss"]) == pytest.approx(float(plain.compute_losses(tensors)["loss"]))
    # at 0.5: per frame, seeded
    cfg.distill.mirror_augment = 0.5
    half = _model(cfg, num=6)
    maps = tf.constant(rng.normal(size=(64, 8, 32, 5)).astype(np.float32))
    boxes = tf.constant(np.tile([[0.1, 0.2, 0.5, 0.3]], (64, 1)).astype(np.float32))
    centers = tf.constant(rng.normal(size=(64, 3)).astype(np.float32))
    m, b, c, flipped = half._mirror_some(maps, boxes, centers, tf.range(64), 64)
    flipped = np.asarray(flipped)
    assert 16 < flipped.sum() < 48
    want_maps = np.where(flipped[:, None, None, None], np.asarray(mirror_frames(maps, 1)), np.asarray(maps))
    np.testing.assert_allclose(np.asarray(m), want_maps)
    np.testing.assert_allclose(np.asarray(b)[flipped], np.tile([[0.1, 0.7, 0.5, 0.8]], (flipped.sum(), 1)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(c)[~flipped], np.asarray(centers)[~flipped])
    np.testing.assert_allclose(np.asarray(c)[flipped, 1], -np.asarray(centers)[flipped, 1])
    again = half._mirror_some(maps, boxes, centers, tf.range(64), 64)[3]
    np.testing.assert_array_equal(np.asarray(again), flipped)  # seeded
    assert DistillationModel.from_config(half.get_config()).mirror_augment == 0.5
    with pytest.raises(ValueError, match="mirror_augment"):
        DistillationModel(tiny_student(), mirror_augment=1.5)


def _turned_batch(batch: dict, shifts, h_res: float) -> dict:
    """The batch's scenes turned about the velodyne z axis by shifts[b] * h_res, built by hand (numpy):
    map cells moved shifts[b] columns to the left (zeros entering), x / y turned, boxes x -> x - k / (W - 1),
    bottom centres turned, the camera boxes turned about the camera's y axis (synthetic_batch's velo_to_rect:
    camera x = -velodyne y, z = velodyne x) with rotation_y - angle; the local angle unchanged."""
    out = {k: np.array(v) for k, v in batch.items()}
    w = out["xyz_map"].shape[2]
    for b, k in enumerate(shifts):
        a = k * h_res
        src = out["xyz_map"][b].copy()
        turned = np.zeros_like(src)
        for j in range(w):
            if 0 <= j + k < w:
                turned[:, j] = src[:, j + k]
        x, y = turned[..., 0].copy(), turned[..., 1].copy()
        turned[..., 0], turned[..., 1] = x * np.cos(a) - y * np.sin(a), x * np.sin(a) + y * np.cos(a)
        out["xyz_map"][b] = turned
        out["map_boxes"][b][:, [1, 3]] -= k / (w - 1)
        cx, cy = out["bottom_centers"][b][:, 0].copy(), out["bottom_centers"][b][:, 1].copy()
        out["bottom_centers"][b][:, 0], out["bottom_centers"][b][:, 1] = cx * np.cos(a) - cy * np.sin(a), \
            cx * np.sin(a) + cy * np.cos(a)
        bx, bz = out["boxes"][b][:, 0].copy(), out["boxes"][b][:, 2].copy()
        out["boxes"][b][:, 0], out["boxes"][b][:, 2] = bx * np.cos(a) - bz * np.sin(a), bx * np.sin(a) + bz * np.cos(a)
        out["boxes"][b][:, 6] -= a
    return {k: tf.constant(v.astype(np.float32)) for k, v in out.items()}


@pytest.mark.parametrize("frame", ["local", "rotation_y"])
def test_world_rotation_is_training_on_the_turned_scene(rng, frame):
    """distill.world_rotation trains each frame on its scene turned about the velodyne z axis by whole map
    columns: the same losses as the plain model on the batch turned by hand (map cells and x / y, boxes,
    centres, the mask target, the rotation target: the local angle unchanged, rotation_y minus the angle);
    evaluation never turns; the drawn angles are seeded, within the bound and of both signs."""
    from wspct3d_tf.models.student_layers import rotate_maps

    batch = synthetic_batch(rng, frames=3, anchors=12)
    batch["map_boxes"][..., 1] = rng.uniform(0.15, 0.65, size=batch["map_boxes"].shape[:2])  # inside after
    batch["map_boxes"][..., 3] = batch["map_boxes"][..., 1] + 0.2  # a turn of up to 3 of the 32 columns
    batch["boxes"][..., 6] = rng.uniform(-3, 3, size=batch["boxes"].shape[:2])
    tensors = {k: tf.constant(v) for k, v in batch.items()}
    cfg = Config()
    h_res = cfg.xyz_map.h_res
    cfg.distill.world_rotation = 3.4 * h_res  # shifts in -3..3 columns
    turn, plain = _model(cfg, num=6), _model(num=6)
    for m in (turn, plain):
        m.student.rotation_frame = frame
        m.rotation_frame = frame
    turn.student.set_weights(plain.student.get_weights())
    angles = np.asarray(turn._rotate_some(tensors["xyz_map"], tf.zeros((3, 4)), tf.zeros((3, 3)), tf.range(3), 3)[3])
    shifts = np.round(angles / h_res).astype(int)
    np.testing.assert_allclose(angles, shifts * h_res, atol=1e-7)  # whole columns
    assert np.any(shifts != 0) and np.all(np.abs(shifts) <= 3)
    got = turn.compute_losses(tensors, training=True)
    want = plain.compute_losses(_turned_batch(batch, shifts, h_res), training=True)
    unturned = plain.compute_losses(tensors, training=True)
    for name in ("class_loss", "rotation_loss", "mask_loss", "loss"):
        assert float(got[name]) == pytest.approx(float(want[name]), rel=1e-4, abs=1e-6), name
    assert abs(float(got["class_loss"]) - float(unturned["class_loss"])) > 1e-6  # it did turn
    assert float(turn.compute_losses(tensors)["loss"]) == pytest.approx(float(unturned["loss"]))
    # the map, boxes and centres of the draw, against the hand-turned batch
    hand = _turned_batch(batch, shifts, h_res)
    m, bx, c, _ = turn._rotate_some(tensors["xyz_map"], tf.reshape(tensors["map_boxes"], (-1, 4)),
                                    tf.reshape(tensors["bottom_centers"], (-1, 3)), tf.repeat(tf.range(3), 12), 3)
    np.testing.assert_allclose(np.asarray(m), np.asarray(hand["xyz_map"]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(bx), np.asarray(hand["map_boxes"]).reshape(-1, 4), atol=1e-6)
    np.testing.assert_allclose(np.asarray(c), np.asarray(hand["bottom_centers"]).reshape(-1, 3), atol=1e-5)
    # many frames: seeded, bounded, both signs; a map without x / y only moves its cells
    many = np.asarray(turn._rotate_some(tf.zeros((64, 2, 32, 5)), tf.zeros((64, 4)), tf.zeros((64, 3)),
                                        tf.range(64), 64)[3]) / h_res
    assert np.all(np.abs(many) <= 3.5) and (many < -0.5).sum() > 8 and (many > 0.5).sum() > 8
    again = turn._rotate_some(tf.zeros((64, 2, 32, 5)), tf.zeros((64, 4)), tf.zeros((64, 3)), tf.range(64), 64)[3]
    np.testing.assert_array_equal(np.asarray(again) / h_res, many)
    plain_map = rng.normal(size=(1, 2, 32, 3)).astype(np.float32)
    moved = np.asarray(rotate_maps(tf.constant(plain_map), tf.constant([2]), tf.constant([2 * h_res]), None))
    np.testing.assert_array_equal(moved[0, :, :30], plain_map[0, :, 2:])
    assert np.all(moved[0, :, 30:] == 0)
    assert DistillationModel.from_config(turn.get_config()).world_rotation == pytest.approx(3.4 * h_res)
    with pytest.raises(ValueError, match="world_rotation"):
        DistillationModel(tiny_student(), world_rotation=2.0)
    from wspct3d_tf.config import load_config
    from wspct3d_tf.errors import ConfigError

    with pytest.raises(ConfigError, match="world_rotation"):
        load_config("variant5", {"distill.world_rotation": -0.1})


def test_turning_a_map_is_the_map_of_the_turned_cloud(rng):
    """rotate_maps against the map builder itself: the map of a cloud turned by k columns' angle about z
    is the cloud's map with its cells moved k columns (x / y turned, empty columns at the edge)."""
    from wspct3d_tf.config import XYZMapConfig
    from wspct3d_tf.models.student_layers import rotate_maps
    from wspct3d_tf.proposals.xyz_map import build_xyz_map

    cfg = XYZMapConfig()
    cfg.dense_fill = False
    n = 60000
    r, az = rng.uniform(3, 60, n), rng.uniform(-0.6, 0.6, n)
    el = rng.uniform(-0.4, 0.05, n)
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el),
                    rng.uniform(0, 1, n)], -1).astype(np.float32)
    for k in (5, -7):
        a = k * cfg.h_res
        turned = pts.copy()
        turned[:, 0] = pts[:, 0] * np.cos(a) - pts[:, 1] * np.sin(a)
        turned[:, 1] = pts[:, 0] * np.sin(a) + pts[:, 1] * np.cos(a)
        want = build_xyz_map(turned, cfg)
        got = np.asarray(rotate_maps(tf.constant(build_xyz_map(pts, cfg)[None]), tf.constant([k]),
                                     tf.constant([a], tf.float32), (0, 1)))[0]
        inner = slice(max(0, -k) + 20, cfg.width - max(0, k) - 20)  # away from the edges (azimuth 0.6 < 0.64)
        same = np.isclose(got[:, inner], want[:, inner], atol=1e-3).all(-1)
        assert same.mean() > 0.99  # cells on a column boundary may round either way
        assert np.all(got[:, cfg.width - k:] == 0) if k > 0 else np.all(got[:, :-k] == 0)


def _proposal_frame_model(cfg_over: dict, num: int = 6):
    """A small real student with `student.crop_frame: proposal` (map_roi off: the crop is its only view)."""
    from wspct3d_tf.config import load_config
    from wspct3d_tf.models.factory import build_student

    cfg = load_config("variant4", {"student.crop_size": 32, "student.sa_grid": 8, "student.mask_size": 4,
                                   "student.sa_channels": 8, "student.fc_units": 16, "student.map_filters": [8, 8],
                                   "student.crop_frame": "proposal", "student.map_roi": False, "student.proposal_axis": "geometric",
                                   "student.attention_dropout": 0.0,  # training-mode losses, compared exactly
                                   "distill.num_positives": num, "distill.num_negatives": num, **cfg_over})
    keras.utils.set_random_seed(0)
    model = DistillationModel.from_cfg(build_student(cfg.student, (8, 32, 5)), cfg)
    model.compile(optimizer=make_optimizer(cfg.distill), jit_compile=False)
    return model


def test_augmentations_carry_the_proposal_axes_with_the_scene(rng):
    """With crop_frame "proposal" the axes input follows each augmentation as the boxes do: a mirrored
    frame's axis a is pi - a, a frame turned by an angle has rotation_y axes minus the angle. Same losses
    as the plain model on the hand-made batch with those axes; with the axes left as they were they differ."""
    batch = synthetic_batch(rng, frames=2, anchors=12)
    batch["boxes"][..., 6] = rng.uniform(-3, 3, size=batch["boxes"].shape[:2])
    batch["proposal_axes"] = (batch["boxes"][..., 6] + rng.normal(0, 0.3, batch["boxes"].shape[:2])).astype(np.float32)
    tensors = {k: tf.constant(v) for k, v in batch.items()}
    plain = _proposal_frame_model({})
    mirror = _proposal_frame_model({"distill.mirror_augment": 1.0})
    mirror.student.set_weights(plain.student.get_weights())
    got = mirror.compute_losses(tensors, training=True)
    hand = _mirrored_batch(batch)
    stale = plain.compute_losses(hand, training=True)  # the axes not mirrored
    hand["proposal_axes"] = tf.constant((np.pi - batch["proposal_axes"]).astype(np.float32))
    want = plain.compute_losses(hand, training=True)
    for name in ("class_loss", "rotation_loss", "loss"):
        assert float(got[name]) == pytest.approx(float(want[name]), rel=1e-4, abs=1e-6), name
    assert abs(float(got["rotation_loss"]) - float(stale["rotation_loss"])) > 1e-5

    h_res = Config().xyz_map.h_res
    batch["map_boxes"][..., 1] = rng.uniform(0.15, 0.65, size=batch["map_boxes"].shape[:2])
    batch["map_boxes"][..., 3] = batch["map_boxes"][..., 1] + 0.2
    tensors = {k: tf.constant(v) for k, v in batch.items()}
    turn = _proposal_frame_model({"distill.world_rotation": 3.4 * h_res})
    turn.student.set_weights(plain.student.get_weights())
    angles = np.asarray(turn._rotate_some(tensors["xyz_map"], tf.zeros((2, 4)), tf.zeros((2, 3)), tf.range(2), 2)[3])
    shifts = np.round(angles / h_res).astype(int)
    assert np.any(shifts != 0)
    got = turn.compute_losses(tensors, training=True)
    hand = _turned_batch(batch, shifts, h_res)
    stale = plain.compute_losses(hand, training=True)
    hand["proposal_axes"] = tf.constant((batch["proposal_axes"] - (shifts * h_res)[:, None]).astype(np.float32))
    want = plain.compute_losses(hand, training=True)
    for name in ("class_loss", "rotation_loss", "loss"):
        assert float(got[name]) == pytest.approx(float(want[name]), rel=1e-4, abs=1e-6), name
    assert abs(float(got["rotation_loss"]) - float(stale["rotation_loss"])) > 1e-5


def test_frame_example_carries_the_proposal_axes_and_cues_a_student_takes(tmp_path, synthetic_root):
    """crop_frame "proposal" / direction_cue: each example holds the selected anchors' geometric axes
    (`proposals.rotation.proposal_axes` on the frame's map) and front / back cues
    (`proposals.direction_cue.proposal_cues`), zeros in the padding, in the signature."""
    from wspct3d_tf.proposals.direction_cue import CUE_SIZE, proposal_cues
    from wspct3d_tf.proposals.rotation import proposal_axes
    from wspct3d_tf.training.pipeline import example_signature, frame_example, precompute_teacher_targets

    from wspct3d_tf.proposals.cache import FrameCache
    from wspct3d_tf.proposals.types import Proposals
    from wspct3d_tf.proposals.xyz_map import build_xyz_map

    ds, cache = _fake_cache(tmp_path, synthetic_root, [0.95, 0.5, 0.99, 0.91])
    cfg = Config()
    fid = ds.frame_ids[0]
    cars = ds.labels(fid).boxes3d()[:3]  # proposals on the first frame's labelled objects (a test, not training)
    xyz = build_xyz_map(ds.points(fid), cfg.xyz_map)
    fc = FrameCache(cache)
    fc.save_xyz_map(fid, xyz)
    n = len(cars)
    fc.save_proposals("upm", "train", fid, Proposals(
        boxes=cars.astype(np.float32), score=np.full(n, 0.95, np.float32), density=np.ones(n, np.float32),
        image_boxes=np.tile(np.array([[10, 10, 50, 50]], np.float32), (n, 1)),
        map_boxes=np.tile(np.array([[0.1, 0.1, 0.3, 0.2]], np.float32), (n, 1)),
        bottom_centers_velo=np.zeros((n, 3), np.float32)))
    cfg.distill.train_anchors = "proposals"
    cfg.distill.max_anchors = 5
    plain = frame_example(ds, cache, ds.frame_ids[0], cfg, "upm", teacher_mode="online")
    assert "proposal_axes" not in plain and "proposal_axes" not in example_signature(cfg)
    assert "direction_cues" not in plain and "direction_cues" not in example_signature(cfg)
    cfg.student.crop_frame = "proposal"
    cfg.student.proposal_axis = "geometric"  # read off the frame's points
    cfg.student.direction_cue = True
    precompute_teacher_targets(tiny_teacher(8), ds, cache, cfg, "upm", show_progress=False)
    ex = frame_example(ds, cache, ds.frame_ids[0], cfg, "upm")
    assert example_signature(cfg)["proposal_axes"].shape.as_list() == [5]
    assert int(ex["valid"].sum()) == n
    want = proposal_axes(xyz, ds.calib(fid), ex["boxes"][:n].copy(), cfg)
    np.testing.assert_allclose(ex["proposal_axes"][:n], want, atol=1e-6)
    off = np.abs((want - ex["boxes"][:n, 6] + np.pi / 2) % np.pi - np.pi / 2)  # off the labels' axes, modulo pi
    assert off.min() < np.radians(10), np.degrees(off)  # read off the frame's points (not all objects are clear)
    assert example_signature(cfg)["direction_cues"].shape.as_list() == [5, CUE_SIZE]
    np.testing.assert_allclose(ex["direction_cues"][:n], proposal_cues(xyz, ds.calib(fid), ex["boxes"][:n], cfg,
                                                                      points=ds.points(fid)), atol=1e-6)
    assert ex["direction_cues"][:n, -1].sum() >= 1 and np.all(ex["direction_cues"][n:] == 0)
    assert np.all(ex["proposal_axes"][n:] == 0)
    assert ex["proposal_axes"].dtype == np.float32
    cfg.student.proposal_axis = "box"  # the boxes' own yaw, modulo pi (not the memoised geometric axes)
    ex = frame_example(ds, cache, ds.frame_ids[0], cfg, "upm")
    np.testing.assert_allclose(ex["proposal_axes"][:n], (cars[:, 6] + np.pi / 2) % np.pi - np.pi / 2, atol=1e-6)
    assert np.abs(ex["proposal_axes"][:n] - want).max() > 1e-3  # the two rules differ on these boxes


def test_cue_head_direction_loss_is_the_teachers_front_back_about_the_axis(rng):
    """`distill.direction_weight` (ours): a cue-head student's direction logit is trained against whether the
    teacher's heading lies within 90 degrees of the proposal's axis pointed away from the sensor (BCE, x s',
    over the drawn anchors), added with its weight; a mirrored frame keeps every term of it."""
    from wspct3d_tf.geometry.angles import local_to_rotation_y
    from wspct3d_tf.models.student import CUE_GAIN, CUE_SIZE

    batch = synthetic_batch(rng, frames=2, anchors=12)
    batch["proposal_axes"] = rng.uniform(-3, 3, size=(2, 12)).astype(np.float32)
    cues = rng.normal(size=(2, 12, CUE_SIZE)).astype(np.float32)
    cues[..., -1] = 1.0
    batch["direction_cues"] = cues
    tensors = {k: tf.constant(v) for k, v in batch.items()}
    over = {"student.direction_cue": True, "student.cue_head": True, "distill.direction_weight": 0.7}
    model = _proposal_frame_model(over, num=20)  # more slots than anchors: every positive / negative is drawn
    w = rng.normal(0, 0.05, size=(CUE_SIZE, 1)).astype(np.float32)
    model.student.get_layer("cue_direction").set_weights([w, np.array([0.02], np.float32)])
    terms = model.compute_losses(tensors)

    s, vp, boxes = batch["teacher_score"], batch["teacher_viewpoint"], batch["boxes"]
    drawn = (batch["valid"] > 0) & ((s > 0.7) | (s < 0.4))
    logit = CUE_GAIN * (cues @ w[:, 0] + 0.02)  # statistics 0 / 1 before training: the cue as it is
    heading = -local_to_rotation_y(vp, boxes[..., 0], boxes[..., 2]) - np.pi / 2  # velodyne heading
    psi = -batch["proposal_axes"] - np.pi / 2
    c = batch["bottom_centers"]
    psi = np.where(np.cos(psi) * c[..., 0] + np.sin(psi) * c[..., 1] < 0, psi + np.pi, psi)  # pointed away
    away = np.cos(heading - psi) > 0
    assert 0 < away[drawn].sum() < drawn.sum()  # both directions in the batch
    p = np.clip(1 / (1 + np.exp(-logit)), 1e-7, 1 - 1e-7)
    bce = -(away * np.log(p) + (1 - away) * np.log(1 - p))
    sp = keras.ops.convert_to_numpy(losses.rectify_score(s))
    assert float(terms["direction_loss"]) == pytest.approx((bce * sp)[drawn].sum() / drawn.sum(), rel=1e-4)
    base = terms["class_loss"] + 5 * terms["rotation_loss"] + 2 * terms["mask_loss"] + terms["l2_loss"]
    assert float(terms["loss"]) == pytest.approx(float(base + 0.7 * terms["direction_loss"]), rel=1e-5)

    mirror = _proposal_frame_model({**over, "distill.mirror_augment": 1.0}, num=20)
    mirror.student.set_weights(model.student.get_weights())
    got = mirror.compute_losses(tensors, training=True)
    want = model.compute_losses(tensors, training=True)
    assert float(got["direction_loss"]) == pytest.approx(float(want["direction_loss"]), rel=1e-5)
    assert "direction_loss" not in _proposal_frame_model({}).compute_losses(tensors)


def test_axis_rotation_target_is_the_teachers_heading_on_the_proposal_axis(rng):
    """`distill.rotation_target: axis` (ours): the rotation target is the proposal's axis pointed within 90
    degrees of the teacher's heading (before any mirror); the losses are the plain model's on the batch with
    that viewpoint in place of the teacher's, except the mask, whose target keeps the teacher's box; other
    than the teacher's target, the rotation loss differs."""
    from wspct3d_tf.config import load_config
    from wspct3d_tf.errors import ConfigError
    from wspct3d_tf.geometry.angles import local_to_rotation_y, rotation_y_to_local

    batch = synthetic_batch(rng, frames=2, anchors=12)
    batch["proposal_axes"] = rng.uniform(-1.6, 1.6, size=(2, 12)).astype(np.float32)
    boxes, vp = batch["boxes"], batch["teacher_viewpoint"]
    ry = local_to_rotation_y(vp, boxes[..., 0], boxes[..., 2])
    axis = batch["proposal_axes"].astype(np.float64)
    pointed = np.where(np.cos(ry - axis) >= 0, axis, axis + np.pi)
    snapped = dict(batch, teacher_viewpoint=np.angle(np.exp(1j * rotation_y_to_local(
        pointed, boxes[..., 0], boxes[..., 2]))).astype(np.float32))
    assert np.abs(np.cos(ry - pointed)).min() > 0 and np.any(np.abs(np.angle(np.exp(1j * (ry - pointed)))) > 0.3)
    model = _proposal_frame_model({"distill.rotation_target": "axis"}, num=20)
    plain = _proposal_frame_model({}, num=20)
    plain.student.set_weights(model.student.get_weights())
    got = model.compute_losses({k: tf.constant(v) for k, v in batch.items()})
    want = plain.compute_losses({k: tf.constant(v) for k, v in snapped.items()})
    teacher = plain.compute_losses({k: tf.constant(v) for k, v in batch.items()})
    for name in ("class_loss", "rotation_loss", "l2_loss"):
        assert float(got[name]) == pytest.approx(float(want[name]), rel=1e-4, abs=1e-7), name
    assert float(got["mask_loss"]) == pytest.approx(float(teacher["mask_loss"]), rel=1e-5)
    assert abs(float(got["rotation_loss"]) - float(teacher["rotation_loss"])) > 1e-5
    mirror = _proposal_frame_model({"distill.rotation_target": "axis", "distill.mirror_augment": 1.0}, num=20)
    mirror.student.set_weights(model.student.get_weights())
    hand = _mirrored_batch(snapped)
    hand["proposal_axes"] = tf.constant((np.pi - batch["proposal_axes"]).astype(np.float32))
    assert float(mirror.compute_losses({k: tf.constant(v) for k, v in batch.items()}, training=True)["rotation_loss"]) \
        == pytest.approx(float(plain.compute_losses(hand, training=True)["rotation_loss"]), rel=1e-4)
    with pytest.raises(ConfigError, match="rotation_target"):
        load_config("variant5", {"distill.rotation_target": "axis"})  # no proposal axes with the velodyne frame


def test_cue_statistics_are_the_training_proposals_cues(tmp_path, synthetic_root):
    """A cue-head student's `CueStandardize` is set from the training split's proposals' cues that hold
    returns (label-free): their per-feature mean and std, the flag's 0 and 1; a student without the layer
    is left alone."""
    from wspct3d_tf.config import load_config
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.models.factory import build_student
    from wspct3d_tf.proposals.cache import FrameCache
    from wspct3d_tf.proposals.direction_cue import CUE_SIZE, proposal_cues
    from wspct3d_tf.proposals.types import Proposals
    from wspct3d_tf.proposals.xyz_map import build_xyz_map
    from wspct3d_tf.training.pipeline import train_cue_statistics
    from wspct3d_tf.training.student_trainer import set_cue_statistics

    cfg = load_config("variant4", {"student.crop_size": 32, "student.sa_grid": 8, "student.mask_size": 4,
                                   "student.sa_channels": 8, "student.fc_units": 16, "student.map_filters": [8, 8],
                                   "student.crop_frame": "proposal", "student.direction_cue": True,
                                   "student.cue_head": True, "distill.train_anchors": "proposals",
                                   "distill.detect_anchors": "proposals"})
    ds = KittiDataset(synthetic_root, split="train")
    fc, rows = FrameCache(tmp_path / "cache"), []
    for fid in ds.frame_ids:  # proposals on each frame's labelled objects (a test, not training)
        boxes = ds.labels(fid).boxes3d().astype(np.float32)
        n = len(boxes)
        xyz = build_xyz_map(ds.points(fid), cfg.xyz_map)
        fc.save_xyz_map(fid, xyz)
        fc.save_proposals("upm", "train", fid, Proposals(
            boxes=boxes, score=np.full(n, 0.95, np.float32), density=np.ones(n, np.float32),
            image_boxes=np.tile(np.array([[10, 10, 50, 50]], np.float32), (n, 1)),
            map_boxes=np.tile(np.array([[0.1, 0.1, 0.3, 0.2]], np.float32), (n, 1)),
            bottom_centers_velo=np.zeros((n, 3), np.float32)))
        cues = proposal_cues(xyz, ds.calib(fid), boxes, cfg, points=ds.points(fid))
        rows.append(cues[cues[:, -1] > 0])
    held = np.concatenate(rows)
    assert len(held) >= 5
    mean, scale = train_cue_statistics(ds, tmp_path / "cache", cfg, "upm")
    assert mean.shape == scale.shape == (CUE_SIZE,) and mean[-1] == 0 and scale[-1] == 1
    np.testing.assert_allclose(mean[:-1], held[:, :-1].mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(scale[:-1], np.maximum(held[:, :-1].std(0), 1e-3), rtol=1e-4, atol=1e-5)
    student = build_student(cfg.student, (cfg.xyz_map.height, cfg.xyz_map.width, len(cfg.xyz_map.channels)))
    assert set_cue_statistics(student, ds, tmp_path / "cache", cfg, "upm")
    layer = student.get_layer("cue_standardize")
    np.testing.assert_allclose(np.asarray(layer.mean), mean, atol=1e-6)
    np.testing.assert_allclose(np.asarray(layer.scale), scale, atol=1e-6)
    assert not set_cue_statistics(tiny_student(), ds, tmp_path / "cache", cfg, "upm")

"""Distillation targets by hand (issue 17) and the student batch of drawn anchors only (issue 13).

A two-box batch with a known, non-trivial velo_to_rect and teacher viewpoints: the mask
target, the rotation / mask / class terms and the online teacher score are recomputed
here in NumPy, independently of the model's code.
"""

from __future__ import annotations

import math

import keras
import numpy as np
import pytest
import tensorflow as tf

from distill_stubs import tiny_student, tiny_teacher
from wspct3d_tf.config import Config, load_config
from wspct3d_tf.geometry.boxes import points_in_boxes
from wspct3d_tf.errors import ConfigError
from wspct3d_tf.training.distill_model import (DistillationModel, compact_slots, fill_slots, mask_target,
                                                 sample_proposals)
from wspct3d_tf.training.precision import resolve_for_xla

H, W, M = 12, 24, 6  # map rows, columns; mask side


def _velo_to_rect():
    """Velodyne -> camera axes, a 0.05 rad yaw and a translation (not the identity, not a pure swap)."""
    a = 0.05
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    swap = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], np.float64)
    t = np.eye(4)
    t[:3, :3] = swap @ rz
    t[:3, 3] = [0.1, -0.2, -0.3]
    return t


BOXES = np.array([[6.0, 1.7, 8.0, 1.45, 1.55, 4.0, 0.0],  # camera frame; ry is ignored (the
                  [-8.0, 1.6, 10.0, 1.45, 1.55, 4.0, 0.0]])  # teacher's yaw is the target's)
VIEWPOINT = np.array([0.4, -2.0])
MAP_BOXES = np.array([[0.0, 0.0, 5 / 11, 11 / 23], [6 / 11, 12 / 23, 1.0, 1.0]], np.float32)  # y1 x1 y2 x2


def _batch(seed=0):
    """[1, H, W, 5] map whose crop of box i holds points scattered around box i."""
    rng = np.random.default_rng(seed)
    t = _velo_to_rect()
    inv = np.linalg.inv(t)
    xyz = np.zeros((1, H, W, 5), np.float32)
    for i, (rows, cols) in enumerate(((slice(0, 6), slice(0, 12)), (slice(6, 12), slice(12, 24)))):
        n = 6 * 12
        cam = BOXES[i, :3] + rng.uniform([-2.5, -2.0, -2.5], [2.5, 0.3, 2.5], size=(n, 3))  # around box i
        velo = cam @ inv[:3, :3].T + inv[:3, 3]
        xyz[0, rows, cols, :3] = velo.reshape(6, 12, 3)
    xyz[..., 3] = np.linalg.norm(xyz[..., :3], axis=-1)
    xyz[..., 4] = rng.uniform(0, 1, size=(1, H, W))
    return {"xyz_map": xyz, "map_boxes": MAP_BOXES[None], "bottom_centers": BOXES[None, :, :3].astype(np.float32),
            "boxes": BOXES[None].astype(np.float32), "valid": np.ones((1, 2), np.float32),
            "velo_to_rect": t[None].astype(np.float32),
            "teacher_score": np.array([[0.9, 0.2]], np.float32),
            "teacher_viewpoint": VIEWPOINT[None].astype(np.float32)}


def _numpy_mask_target(batch, viewpoint=VIEWPOINT, atan_sign=-1.0):
    """crop_and_resize "nearest" written out, the transform, and geometry.boxes.points_in_boxes."""
    t = batch["velo_to_rect"][0].astype(np.float64)
    out = []
    for i in range(2):
        y1, x1, y2, x2 = MAP_BOXES[i]
        rows = np.round(y1 * (H - 1) + np.arange(M) * (y2 - y1) * (H - 1) / (M - 1)).astype(int)
        cols = np.round(x1 * (W - 1) + np.arange(M) * (x2 - x1) * (W - 1) / (M - 1)).astype(int)
        velo = batch["xyz_map"][0][rows[:, None], cols[None, :], :3].reshape(-1, 3).astype(np.float64)
        cam = velo @ t[:3, :3].T + t[:3, 3]
        box = BOXES[i].copy()
        box[6] = viewpoint[i] + math.pi / 2 + atan_sign * math.atan2(box[2], box[0])  # rotation_y from the viewpoint
        out.append(points_in_boxes(cam, box[None])[0].reshape(M, M))
    return np.stack(out).astype(np.float32)


def _model(mask_size=M, num=2, map_shape=(H, W, 5), teacher=None, student=None, student_batch="compact"):
    cfg = Config()
    cfg.distill.student_batch = student_batch
    cfg.distill.num_positives = num
    cfg.distill.num_negatives = num
    model = DistillationModel.from_cfg(student or tiny_student(map_shape, mask_size), cfg, teacher=teacher)
    model.compile(optimizer=keras.optimizers.Adam(1e-3), jit_compile=False)
    return model


def test_mask_target_is_points_in_box_of_transformed_cells():
    batch = _batch()
    got = mask_target(batch["xyz_map"], [0, 1, 2], MAP_BOXES, np.array([0, 0], np.int32), batch["velo_to_rect"],
                      BOXES.astype(np.float32), VIEWPOINT.astype(np.float32), M).numpy()
    want = _numpy_mask_target(batch)
    assert 0 < want.sum() < want.size  # both outcomes occur
    np.testing.assert_array_equal(got, want)
    # the test can tell a wrong rotation or a frame without the translation apart
    assert not np.array_equal(want, _numpy_mask_target(batch, viewpoint=VIEWPOINT + math.pi / 2))
    assert not np.array_equal(want, _numpy_mask_target(batch, atan_sign=1.0))
    shifted = dict(batch, velo_to_rect=batch["velo_to_rect"].copy())
    shifted["velo_to_rect"][0, :3, 3] = 0
    assert not np.array_equal(want, _numpy_mask_target(shifted))


def _bce(p, t):
    p = np.clip(p.astype(np.float64), 1e-7, 1 - 1e-7)
    return -(t * np.log(p) + (1 - t) * np.log(1 - p))


def test_rotation_mask_and_class_terms_equal_numpy_losses_weighted_by_s_prime():
    keras.utils.set_random_seed(1)
    batch = _batch()
    model = _model()
    terms = model.compute_losses({k: tf.constant(v) for k, v in batch.items()})
    out = model.student({"xyz_map": batch["xyz_map"], "boxes": MAP_BOXES, "box_indices": np.zeros(2, np.int32),
                         "bottom_centers": batch["bottom_centers"][0]})
    s = batch["teacher_score"][0].astype(np.float64)
    mu, sigma = 0.70, 0.15
    s_prime = (math.exp(-(1 - mu) / sigma) + 1) / (np.exp(-(s - mu) / sigma) + 1)  # VS3D rectify_scores
    bins = np.arange(-np.pi, np.pi, np.pi / 8)
    d = np.abs(np.angle(np.exp(1j * (VIEWPOINT[:, None] - bins[None]))))
    target = np.exp(-d ** 2 / 0.1)
    target /= target.sum(1, keepdims=True)  # VS3D rot_to_prob
    rot = np.mean(_bce(out["rotation_prob"].numpy(), target).mean(1) * s_prime)
    msk = np.mean(_bce(out["mask_prob"].numpy(), _numpy_mask_target(batch)).mean((1, 2)) * s_prime)
    cls = np.mean(_bce(out["class_prob"].numpy(), s_prime))
    assert float(terms["rotation_loss"]) == pytest.approx(rot, rel=1e-4)
    assert float(terms["mask_loss"]) == pytest.approx(msk, rel=1e-4)
    assert float(terms["class_loss"]) == pytest.approx(cls, rel=1e-4)
    assert abs(s_prime[0] - s_prime[1]) > 0.5  # the weights differ, so an unweighted mean would not pass


def test_a_rotation_y_student_is_distilled_towards_rotation_y():
    """VS3D's rotation target is rotation_y = local + pi/2 - atan2(z, x) at the box (filt_image),
    not the teacher's local angle (what a student with rotation_frame "local" learns)."""
    keras.utils.set_random_seed(1)
    raw = _batch()
    batch = {k: tf.constant(v) for k, v in raw.items()}
    student = tiny_student((H, W, 5), M)
    student.rotation_frame = "rotation_y"
    model = _model(student=student)
    assert model.rotation_frame == "rotation_y"
    terms = model.compute_losses(batch)
    out = student({"xyz_map": raw["xyz_map"], "boxes": MAP_BOXES, "box_indices": np.zeros(2, np.int32),
                   "bottom_centers": raw["bottom_centers"][0]})
    s = raw["teacher_score"][0].astype(np.float64)
    s_prime = (math.exp(-(1 - 0.7) / 0.15) + 1) / (np.exp(-(s - 0.7) / 0.15) + 1)
    bins = np.arange(-np.pi, np.pi, np.pi / 8)

    def loss_towards(angle):
        d = np.abs(np.angle(np.exp(1j * (angle[:, None] - bins[None]))))
        target = np.exp(-d ** 2 / 0.1)
        target /= target.sum(1, keepdims=True)
        return np.mean(_bce(out["rotation_prob"].numpy(), target).mean(1) * s_prime)

    ry = VIEWPOINT + math.pi / 2 - np.arctan2(BOXES[:, 2], BOXES[:, 0])
    assert float(terms["rotation_loss"]) == pytest.approx(loss_towards(ry), rel=1e-4)
    assert loss_towards(ry) != pytest.approx(loss_towards(VIEWPOINT), rel=1e-3)  # the two frames differ here


def test_online_score_is_min_of_class_and_full():
    teacher = tiny_teacher(8)
    kernel, bias = (np.zeros_like(w) for w in teacher.get_weights())  # Dense(mean colour / 255)
    kernel[0, 1], bias[1] = 20.0, -10.0  # car logit from red
    kernel[1, 3], bias[3] = 20.0, -10.0  # whole-object logit from green
    kernel[2, 4:] = np.linspace(-3, 3, 16)  # some viewpoint
    teacher.set_weights([kernel, bias])
    rng = np.random.default_rng(2)
    colours = rng.uniform(0, 255, size=(1, 6, 1, 1, 3))
    crops = np.broadcast_to(colours, (1, 6, 8, 8, 3)).astype(np.float32)
    model = _model(teacher=teacher)
    score, viewpoint = model.teacher_outputs({"teacher_crops": tf.constant(crops)})
    ref = teacher(crops[0], training=False)
    cls, full = ref["class_prob"].numpy()[:, 1], ref["full_prob"].numpy()[:, 1]
    assert np.any(cls < full - 0.05) and np.any(full < cls - 0.05)  # class != full, both ways round
    np.testing.assert_allclose(score.numpy()[0], np.minimum(cls, full), atol=1e-6)
    np.testing.assert_allclose(viewpoint.numpy()[0], ref["viewpoint"].numpy(), atol=1e-6)


def test_fill_slots_hand_values():
    source, first = fill_slots(tf.constant([1, 0, 1, 0, 0, 1], tf.float32))
    np.testing.assert_array_equal(source.numpy(), [0, 2, 5, 0, 2, 5])
    np.testing.assert_array_equal(first.numpy(), [1, 1, 1, 0, 0, 0])
    source, first = fill_slots(tf.constant([0, 0, 0], tf.float32))
    np.testing.assert_array_equal(source.numpy(), [0, 1, 2])
    np.testing.assert_array_equal(first.numpy(), [0, 0, 0])


def test_compact_slots_hand_values():
    source, first = compact_slots(tf.constant([1, 0, 1, 0, 0, 1], tf.float32), 2, 3)
    np.testing.assert_array_equal(source.numpy(), [0, 2, 5])
    np.testing.assert_array_equal(first.numpy(), [1, 1, 1])
    source, first = compact_slots(tf.constant([0, 0, 0, 0, 0, 0], tf.float32), 2, 3)  # none drawn
    np.testing.assert_array_equal(source.numpy(), [0, 3])  # each frame's slot 0, counted by no loss
    np.testing.assert_array_equal(first.numpy(), [0, 0])


def test_compact_and_fixed_batches_give_the_same_losses_at_inference_statistics():
    """The losses count each drawn anchor once in both layouts; only BatchNorm's training-mode
    statistics can tell them apart (next tests)."""
    keras.utils.set_random_seed(1)
    batch = {k: tf.constant(v) for k, v in _batch().items()}
    student = tiny_student((H, W, 5), M)
    compact = _model(num=3, student=student).compute_losses(batch)  # 2 drawn of 6 slots
    fixed = _model(num=3, student=student, student_batch="fixed").compute_losses(batch)
    for name in ("class_loss", "rotation_loss", "mask_loss", "loss"):
        assert float(compact[name]) == pytest.approx(float(fixed[name]), rel=1e-6), name
    assert float(compact["rotation_loss"]) > 0


def test_xla_gets_a_fixed_student_batch_and_a_bad_name_is_a_config_error(tmp_path):
    cfg = Config()
    assert cfg.distill.student_batch == "compact"  # the default
    cfg.performance.jit_compile = True
    assert resolve_for_xla(cfg).distill.student_batch == "fixed"
    path = tmp_path / "c.yaml"
    path.write_text("distill:\n  student_batch: padded\n")
    with pytest.raises(ConfigError, match="student_batch"):
        load_config(path)
    model = _model()
    model.compile(optimizer=keras.optimizers.Adam(1e-3), jit_compile=True)
    with pytest.raises(ValueError, match="XLA"):
        model.compute_losses({k: tf.constant(v) for k, v in _batch().items()})


class _PooledBN(keras.layers.Layer):
    """crop -> per-box channel means -> BatchNorm -> heads: BN statistics are per-box features."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.bn = keras.layers.BatchNormalization(momentum=0.5, name="bn")
        self.cls = keras.layers.Dense(1, name="cls")
        self.rot = keras.layers.Dense(16, name="rot")

    def build(self, input_shape):
        c = input_shape["xyz_map"][-1]
        self.bn.build((None, c))
        self.cls.build((None, c))
        self.rot.build((None, c))

    def call(self, inputs, training=False):
        crops = tf.image.crop_and_resize(inputs["xyz_map"], inputs["boxes"], inputs["box_indices"], [M, M])
        f = self.bn(tf.reduce_mean(crops, axis=(1, 2)), training=training)  # [N, C]
        p = tf.nn.softmax(self.rot(f))
        return {"class_prob": tf.sigmoid(self.cls(f))[:, 0], "rotation_prob": p, "rotation": tf.reduce_sum(p, -1),
                "mask_prob": tf.sigmoid(tf.reduce_mean(crops, -1))}


@pytest.mark.parametrize("student_batch", ["compact", "fixed"])
@pytest.mark.parametrize("drawn", [4, 3])
def test_batchnorm_statistics_come_from_drawn_anchors_only(student_batch, drawn):
    """BatchNorm's batch statistics: the drawn anchors, each once ("compact"), or repeated in order to
    fill the 8 slots ("fixed": with 3 drawn, anchors 0 and 2 count three times, 3 twice); never the
    padding or the undrawn ambiguous anchor."""
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(1, H, W, 5)).astype(np.float32)
    xyz[0, :, 19:] = 100.0  # columns >= 0.8 (W - 1): where the padding and the ambiguous anchor point
    y = rng.uniform(0, 0.5, size=8)
    x = rng.uniform(0, 0.4, size=8)
    map_boxes = np.stack([y, x, y + 0.3, x + 0.3], -1).astype(np.float32)
    map_boxes[4:] = [0.0, 0.8, 1.0, 1.0]  # ambiguous anchor 4, padded slots 5-7: the 100 region
    score = np.array([[0.95, 0.9 if drawn == 4 else 0.5, 0.1, 0.2, 0.5, 0.99, 0.99, 0.99]], np.float32)
    batch = {"xyz_map": xyz, "map_boxes": map_boxes[None], "bottom_centers": np.zeros((1, 8, 3), np.float32),
             "boxes": np.tile(BOXES[:1], (1, 8, 1)).astype(np.float32),
             "valid": np.array([[1, 1, 1, 1, 1, 0, 0, 0]], np.float32),
             "velo_to_rect": _velo_to_rect()[None].astype(np.float32),
             "teacher_score": score, "teacher_viewpoint": np.zeros((1, 8), np.float32)}
    inputs = {"xyz_map": keras.Input((H, W, 5), name="xyz_map"), "boxes": keras.Input((4,), name="boxes"),
              "box_indices": keras.Input((), dtype="int32", name="box_indices"),
              "bottom_centers": keras.Input((3,), name="bottom_centers")}
    student = keras.Model(inputs, _PooledBN(name="head")(inputs))
    model = _model(num=4, student=student, student_batch=student_batch)  # 8 slots
    model.compile(optimizer=keras.optimizers.Adam(1e-3), jit_compile=False)
    idx, sel = sample_proposals(score, batch["valid"], model._seed(), 4, 4)  # the step's own draw
    anchors = idx.numpy()[0][sel.numpy()[0] > 0]  # in slot order: positives, then negatives
    assert sorted(anchors) == ([0, 1, 2, 3] if drawn == 4 else [0, 2, 3])
    model.train_on_batch({k: tf.constant(v) for k, v in batch.items()})
    bn = student.get_layer("head").bn
    feats = tf.reduce_mean(tf.image.crop_and_resize(xyz, map_boxes[anchors], np.zeros(drawn, np.int32), [M, M]),
                           axis=(1, 2)).numpy()
    seen = feats if student_batch == "compact" else feats[np.arange(8) % drawn]  # what BatchNorm averaged
    np.testing.assert_allclose(bn.moving_mean.numpy(), 0.5 * seen.mean(0), atol=1e-5)
    np.testing.assert_allclose(bn.moving_variance.numpy(), 0.5 + 0.5 * seen.var(0), atol=1e-4)
    # copies of anchor 0 in the empty slots (the first build) would have shifted the mean
    old = np.concatenate([feats, np.repeat(feats[:1], 8 - drawn, 0)]).mean(0)
    assert np.abs(0.5 * old - 0.5 * seen.mean(0)).max() > 1e-2
    if drawn == 3:  # the two layouts differ where the slots do not hold every drawn anchor equally often
        assert np.abs(feats.mean(0) - feats[np.arange(8) % 3].mean(0)).max() > 1e-2

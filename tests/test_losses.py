"""Distillation losses against hand-computed values and numpy references."""

from __future__ import annotations

import math

import keras
import numpy as np
import pytest

from wspct3d_tf.config import DistillConfig
from wspct3d_tf.geometry.angles import local_to_rotation_y as np_local_to_ry
from wspct3d_tf.geometry.angles import soft_bin_target as np_soft_bin_target
from wspct3d_tf.geometry.boxes import points_in_boxes
from wspct3d_tf.training import losses
from wspct3d_tf.training.schedule import make_lr_schedule


def _np(x):
    return keras.ops.convert_to_numpy(x)


def test_rectified_score_hand_values():
    mu, sigma = 0.7, 0.15
    alpha = math.exp(-(1 - mu) / sigma) + 1  # = 1 + e^-2
    s = np.array([1.0, 0.7, 0.4, 0.0], np.float32)
    got = _np(losses.rectify_score(s, mu, sigma))
    want = alpha / (np.exp(-(s - mu) / sigma) + 1)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert got[0] == pytest.approx(1.0, abs=1e-6)  # s = 1 -> 1 (DESIGN 7)
    assert got[1] == pytest.approx(alpha / 2, abs=1e-6)
    assert np.all(np.diff(got[::-1]) > 0)  # monotone


def test_class_loss_excludes_ambiguous_and_padding():
    s = np.array([0.95, 0.5, 0.1, 0.9], np.float32)  # second is ambiguous, fourth is padding
    p = np.array([0.8, 0.01, 0.3, 0.0001], np.float32)
    valid = np.array([1, 1, 1, 0], np.float32)
    got = float(_np(losses.class_loss(p, s, valid)))
    t = _np(losses.rectify_score(s[[0, 2]]))
    q = p[[0, 2]]
    want = np.mean(-(t * np.log(q) + (1 - t) * np.log(1 - q)))
    assert got == pytest.approx(want, rel=1e-5)


def test_class_loss_empty_is_zero_not_nan():
    got = float(_np(losses.class_loss(np.array([0.5], np.float32), np.array([0.5], np.float32),
                                      np.array([1.0], np.float32))))
    assert got == 0.0


def test_soft_bin_target_matches_numpy_reference():
    angles = np.array([0.0, 3.1, -3.1, 1.234, -math.pi], np.float32)
    got = _np(losses.soft_bin_target(angles, 16, 0.1))
    want = np_soft_bin_target(angles, 16, 0.1)
    np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_allclose(got.sum(-1), 1.0, atol=1e-5)
    assert got[1].argmax() == 0  # 3.1 rad wraps to the bin at -pi


def _vs3d_target(ang, n=16, var=0.1):
    """VS3D rot_to_prob, written out: bins arange(-pi, pi, pi/8), d the circular distance."""
    bins = np.arange(-np.pi, np.pi, 2 * np.pi / n)[None, :]
    r = np.asarray(ang, np.float64)[:, None]
    d = np.minimum(np.minimum(np.abs(r - bins), np.abs(r - bins - 2 * np.pi)), np.abs(r - bins + 2 * np.pi))
    p = np.exp(-d ** 2 / var)
    return p / p.sum(1, keepdims=True)


def test_vs3d_soft_target_is_rot_to_prob():
    ang = np.array([0.0, 3.1, -3.1, 1.234, -math.pi], np.float32)
    got = _np(losses.soft_bin_target(ang, 16, 0.1, form="vs3d"))
    np.testing.assert_allclose(got, _vs3d_target(ang), atol=1e-5)
    # hand value: at a bin centre the neighbours get exp(-(pi/8)^2 / 0.1) of its weight
    row = _np(losses.soft_bin_target(np.array([0.0], np.float32), 16, 0.1, form="vs3d"))[0]
    assert row[9] / row[8] == pytest.approx(math.exp(-(math.pi / 8) ** 2 / 0.1), rel=1e-5)
    # the ours-before-issue-13 target is twice as wide in variance
    old = _np(losses.soft_bin_target(np.array([0.0], np.float32), 16, 0.1, form="gaussian"))[0]
    assert old[9] / old[8] == pytest.approx(math.exp(-(math.pi / 8) ** 2 / 0.2), rel=1e-5)


def test_rotation_loss_vs3d_mean_over_bins_times_weight():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(3, 16))
    prob = (np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)).astype(np.float32)
    ang = np.array([0.3, -2.0, 1.0], np.float32)
    w = np.array([1.0, 0.5, 0.2], np.float32)
    valid = np.array([1, 1, 0], np.float32)
    got = float(_np(losses.rotation_loss(prob, ang, w, valid, 0.1)))  # default: VS3D
    t = _vs3d_target(ang)
    bce = -(t * np.log(prob) + (1 - t) * np.log(1 - prob)).mean(1)  # utils.cross_entropy, mean over bins
    want = (bce[0] * 1.0 + bce[1] * 0.5) / 2  # x s', reduce_mean over the sampled proposals
    assert got == pytest.approx(want, rel=1e-5)


def test_rotation_loss_categorical_is_the_old_summed_cross_entropy():
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(3, 16))
    prob = (np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)).astype(np.float32)
    ang = np.array([0.3, -2.0, 1.0], np.float32)
    w = np.array([1.0, 0.5, 0.2], np.float32)
    valid = np.array([1, 1, 0], np.float32)
    got = float(_np(losses.rotation_loss(prob, ang, w, valid, 0.1, mode="categorical")))
    t = np_soft_bin_target(ang, 16, 0.1)
    ce = -(t * np.log(prob)).sum(-1)
    want = (ce[0] * 1.0 + ce[1] * 0.5) / 2
    assert got == pytest.approx(want, rel=1e-5)
    with pytest.raises(ValueError, match="rotation loss"):
        losses.rotation_loss(prob, ang, w, valid, 0.1, mode="nope")


def test_rotation_loss_is_minimal_at_target():
    ang = np.array([0.7], np.float32)
    for mode, t in (("vs3d", _vs3d_target(ang)), ("categorical", np_soft_bin_target(ang, 16, 0.1))):
        t = t.astype(np.float32)
        at_target = float(_np(losses.rotation_loss(t, ang, [1.0], [1.0], mode=mode)))
        shifted = float(_np(losses.rotation_loss(np.roll(t, 3, -1), ang, [1.0], [1.0], mode=mode)))
        assert at_target < shifted, mode


def test_mask_loss_hand_value():
    prob = np.array([[[0.9, 0.1], [0.5, 0.5]]], np.float32)  # [1, 2, 2]
    target = np.array([[[1, 0], [1, 0]]], np.float32)
    got = float(_np(losses.mask_loss(prob, target, [0.5], [1.0])))
    want = 0.5 * np.mean([-np.log(0.9), -np.log(0.9), -np.log(0.5), -np.log(0.5)])
    assert got == pytest.approx(want, rel=1e-5)


def test_inside_box_mask_matches_points_in_boxes(rng):
    boxes = np.array([[1.0, 1.6, 10.0, 1.45, 1.55, 4.0, 0.4],
                      [-3.0, 1.7, 20.0, 1.45, 1.55, 4.0, -1.2]])
    pts = boxes[:, None, :3] + rng.uniform(-3, 3, size=(2, 200, 3))  # [2, 200, 3]
    got = _np(losses.inside_box_mask(pts.astype(np.float32), boxes[:, :3].astype(np.float32),
                                     boxes[:, 3:6].astype(np.float32), boxes[:, 6].astype(np.float32)))
    want = np.stack([points_in_boxes(pts[i], boxes[i:i + 1])[0] for i in range(2)])
    assert want.sum() > 10  # the test exercises both outcomes
    np.testing.assert_array_equal(got.astype(bool), want)


def test_local_to_rotation_y_matches_numpy():
    local = np.array([0.1, -2.5, 3.0], np.float32)
    x = np.array([2.0, -5.0, 0.5], np.float32)
    z = np.array([10.0, 30.0, 5.0], np.float32)
    got = _np(losses.local_to_rotation_y(local, x, z))
    np.testing.assert_allclose(got, np_local_to_ry(local, x, z), atol=1e-5)


def test_l2_penalty_counts_every_variable():
    # VS3D: tf.nn.l2_loss over tf.trainable_variables(), biases included
    layer = keras.layers.Dense(2, kernel_initializer="ones", bias_initializer="ones")
    layer.build((None, 3))
    got = float(_np(losses.l2_penalty(layer.weights, 1e-5)))
    assert got == pytest.approx(1e-5 * 0.5 * 8.0)


def test_lr_schedule_default_is_continuous():
    cfg = DistillConfig(decay_steps=10)  # VS3D: exponential_decay(..., staircase=False)
    assert cfg.lr_staircase is False
    assert float(make_lr_schedule(cfg)(5)) == pytest.approx(1e-4 * 0.2 ** 0.5)


def test_lr_schedule_cosine_runs_to_zero_over_the_runs_steps():
    import math

    from wspct3d_tf.errors import ConfigError

    cfg = DistillConfig(learning_rate=3e-4, lr_schedule="cosine", steps=160000)
    sched = make_lr_schedule(cfg, total_steps=600)  # the run's steps, not distill.steps
    assert float(sched(0)) == pytest.approx(3e-4)
    assert float(sched(150)) == pytest.approx(3e-4 * (1 + math.cos(math.pi / 4)) / 2)
    assert float(sched(300)) == pytest.approx(1.5e-4)
    assert float(sched(600)) == pytest.approx(0.0, abs=1e-12) and float(sched(900)) == pytest.approx(0.0, abs=1e-12)
    assert float(make_lr_schedule(cfg)(80000)) == pytest.approx(1.5e-4)  # default T: distill.steps
    with pytest.raises(ConfigError, match="lr_schedule"):
        make_lr_schedule(DistillConfig(lr_schedule="linear"))


def test_lr_schedule_staircase():
    cfg = DistillConfig(learning_rate=1e-4, decay_steps=10, decay_rate=0.2, lr_staircase=True)
    sched = make_lr_schedule(cfg)
    assert float(sched(9)) == pytest.approx(1e-4)
    assert float(sched(10)) == pytest.approx(2e-5)
    cfg.lr_staircase = False
    assert float(make_lr_schedule(cfg)(5)) == pytest.approx(1e-4 * 0.2 ** 0.5)


def test_direction_loss_hand_value():
    """The cue head's front / back loss: BCE of sigmoid(logit) against "the teacher's heading lies within
    90 degrees of the axis pointed away", x s', over the valid proposals' count."""
    logit = np.array([[2.0], [-1.0], [0.5], [3.0]], np.float32)
    teacher = np.array([0.1, 0.2, 3.0, -2.0], np.float32)
    axis = np.array([0.0, np.pi, 0.0, 0.5], np.float32)  # away, opposite, opposite, 2.5 rad off: opposite
    w = np.array([1.0, 0.5, 0.25, 2.0], np.float32)
    valid = np.array([1, 1, 1, 0], np.float32)
    got = float(_np(losses.direction_loss(logit, teacher, axis, w, valid)))
    p = 1 / (1 + np.exp(-logit[:, 0]))
    away = np.array([1.0, 0.0, 0.0, 0.0])
    bce = -(away * np.log(p) + (1 - away) * np.log(1 - p))
    assert got == pytest.approx((bce[0] * 1.0 + bce[1] * 0.5 + bce[2] * 0.25) / 3, rel=1e-5)
    # a confident right logit costs ~0, the same logit against the other direction a lot
    right = float(_np(losses.direction_loss(np.array([8.0], np.float32), [0.0], [0.3], [1.0], [1.0])))
    wrong = float(_np(losses.direction_loss(np.array([8.0], np.float32), [np.pi], [0.3], [1.0], [1.0])))
    assert right < 1e-3 and wrong > 7.0

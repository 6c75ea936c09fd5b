"""Distillation losses (VS3D, kept by WSPCT3D; DESIGN.md section 7), in `keras.ops`.

The teacher's score s = min(class, full probability) is rectified to
`s' = alpha / (exp(-(s - mu) / sigma) + 1)` with `alpha = exp(-(1 - mu) / sigma) + 1`,
so that s = 1 maps to s' = 1. The student is trained with

* a class cross-entropy against s' (proposals with s in the ambiguous band
  [low, high] give no class loss),
* a rotation loss against a soft target centred on the teacher's rotation, weighted
  by s': VS3D's (`rot_to_prob` / `build_loss`) target `exp(-d^2 / 0.1)` over the circular
  distance d to each bin, normalised, and the mean over bins of the element-wise
  binary cross-entropy; or ours before issue 13 ("categorical": target
  `exp(-d^2 / (2 * 0.1))`, cross-entropy summed over bins, about 12x heavier),
* a mask cross-entropy against "cell's point lies inside the aligned box",
  weighted by s'.

Every loss is a weighted mean over the valid proposals (padding has weight 0):
`sum(valid * w * ce) / max(sum(valid), 1)`, so a frame with no positives gives 0,
never NaN.
"""

from __future__ import annotations

import math

import keras
from keras import ops

EPS = 1e-7  # probability clip before log (keras' own epsilon)


def rectify_score(score, mu: float = 0.70, sigma: float = 0.15):
    """Rectified teacher score s' (VS3D). s = 1 -> 1; s = mu -> alpha / 2.

    Args:
        score: [...] teacher score in [0, 1].
        mu: centre (VS3D 0.70).
        sigma: width (VS3D 0.15).

    Returns:
        [...] float32 in (0, 1].
    """
    s = ops.cast(score, "float32")
    alpha = math.exp(-(1.0 - mu) / sigma) + 1.0
    return alpha / (ops.exp(-(s - mu) / sigma) + 1.0)


def _weighted_mean(values, weights, valid):
    """sum(valid * weights * values) / max(sum(valid), 1)."""
    valid = ops.cast(valid, "float32")
    total = ops.sum(valid * ops.cast(weights, "float32") * values)
    return total / ops.maximum(ops.sum(valid), 1.0)


def binary_cross_entropy(prob, target):
    """Element-wise cross-entropy of probability `prob` against soft target `target`."""
    p = ops.clip(ops.cast(prob, "float32"), EPS, 1.0 - EPS)
    t = ops.cast(target, "float32")
    return -(t * ops.log(p) + (1.0 - t) * ops.log(1.0 - p))


@keras.saving.register_keras_serializable(package="wspct3d")
class VS3DViewpointLoss(keras.losses.Loss):
    """VS3D's teacher viewpoint loss (`teacher/trainer.py`): the element-wise binary cross-entropy
    (`binary_cross_entropy`, VS3D's `utils.cross_entropy`) of the softmax bins against the soft
    target, averaged over the bins, then over the car rows only (rows whose target is all zero,
    background, are masked).

    Returned per row as bce * mask * B / (cars + 1e-6), so Keras' mean over the batch gives VS3D's
    masked mean. Call: y_true [B, n] soft targets (zero rows = background), y_pred [B, n] softmax.
    """

    def __init__(self, name: str = "vs3d_viewpoint_loss", **kwargs):
        super().__init__(name=name, **kwargs)

    def call(self, y_true, y_pred):
        t = ops.cast(y_true, "float32")
        bce = ops.mean(binary_cross_entropy(y_pred, t), axis=-1)  # [B]
        mask = ops.cast(ops.sum(t, axis=-1) > 0.0, "float32")  # [B]
        batch = ops.cast(ops.shape(t)[0], "float32")
        return bce * mask * batch / (ops.sum(mask) + 1e-6)


def class_loss(car_prob, teacher_score, valid, mu: float = 0.70, sigma: float = 0.15,
               ambiguous_low: float = 0.4, ambiguous_high: float = 0.7):
    """Class cross-entropy of the student's car probability against s'.

    Args:
        car_prob: [N] student car probability.
        teacher_score: [N] raw teacher score s.
        valid: [N] bool/0-1, False for padding.
        ambiguous_low, ambiguous_high: proposals with low <= s <= high give no loss (paper).

    Returns:
        scalar float32: mean over the valid, unambiguous proposals.
    """
    s = ops.cast(teacher_score, "float32")
    target = rectify_score(s, mu, sigma)
    clear = ops.logical_or(ops.less(s, ambiguous_low), ops.greater(s, ambiguous_high))
    keep = ops.logical_and(ops.cast(valid, "bool"), clear)
    return _weighted_mean(binary_cross_entropy(car_prob, target), ops.ones_like(s), keep)


ROTATION_LOSSES = ("vs3d", "categorical")


def soft_bin_target(angle, num_bins: int = 16, variance: float = 0.1, form: str = "gaussian"):
    """Soft bin target over the circular distance d to each bin centre, normalised.

    Bin k is centred at -pi + k * 2 pi / n (geometry.angles.bin_centers).

    Args:
        angle: [N] angles in radians.
        form: "vs3d": `exp(-d^2 / variance)` (VS3D rot_to_prob); "gaussian":
            `exp(-d^2 / (2 variance))` (geometry.angles.soft_bin_target, the teacher's).

    Returns:
        [N, num_bins] float32 rows summing to 1.
    """
    if form not in ("vs3d", "gaussian"):
        raise ValueError(f"soft_bin_target form must be 'vs3d' or 'gaussian', got {form!r}")
    centers = ops.convert_to_tensor(
        [-math.pi + k * 2.0 * math.pi / num_bins for k in range(num_bins)], "float32")  # [n]
    diff = ops.expand_dims(ops.cast(angle, "float32"), -1) - centers  # [N, n]
    d = ops.arctan2(ops.sin(diff), ops.cos(diff))  # circular distance in (-pi, pi]
    w = ops.exp(-ops.square(d) / (variance if form == "vs3d" else 2.0 * variance))
    return w / ops.sum(w, axis=-1, keepdims=True)


def rotation_loss(rotation_prob, teacher_angle, weight, valid, variance: float = 0.1, mode: str = "vs3d"):
    """Rotation loss of the student's bin distribution against the teacher's soft target.

    Args:
        rotation_prob: [N, n] student bin probabilities (rows sum to 1).
        teacher_angle: [N] teacher rotation (radians, the angle the bins cover).
        weight: [N] per-proposal weight (s').
        valid: [N] bool/0-1.
        mode: "vs3d" (VS3D build_loss): per proposal the mean over bins of
            `-(t log p + (1 - t) log(1 - p))`, t = `soft_bin_target(form="vs3d")`;
            "categorical" (ours before issue 13): `-sum t log p`, t Gaussian with 2 variance.

    Returns:
        scalar float32: the s'-weighted sum over valid proposals / their count (VS3D's
        reduce_mean over the sampled proposals).
    """
    if mode not in ROTATION_LOSSES:
        raise ValueError(f"rotation loss must be one of {ROTATION_LOSSES}, got {mode!r}")
    n = rotation_prob.shape[-1]
    if mode == "vs3d":
        target = soft_bin_target(teacher_angle, n, variance, form="vs3d")  # [N, n]
        ce = ops.mean(binary_cross_entropy(rotation_prob, target), axis=-1)  # [N]
    else:
        target = soft_bin_target(teacher_angle, n, variance, form="gaussian")
        p = ops.clip(ops.cast(rotation_prob, "float32"), EPS, 1.0)
        ce = -ops.sum(target * ops.log(p), axis=-1)  # [N]
    return _weighted_mean(ce, weight, valid)


def direction_loss(direction_logit, teacher_heading, axis_heading, weight, valid):
    """The cue head's front / back loss (`distill.direction_weight`, ours): the binary cross-entropy of
    sigmoid(logit) against whether the teacher's heading lies within 90 degrees of the proposal's axis
    pointed away from the sensor, s'-weighted like the rotation loss. A linear direction unit gets the
    gradient of a classifier instead of the share the folded bins pass on.

    Args:
        direction_logit: [N] or [N, 1] the logit that the car faces along the axis pointed away.
        teacher_heading, axis_heading: [N] headings (radians) in one frame.
        weight: [N] per-proposal weight (s').
        valid: [N] bool/0-1.

    Returns:
        scalar float32: the s'-weighted sum over valid proposals / their count.
    """
    logit = ops.reshape(ops.cast(direction_logit, "float32"), (-1,))
    away = ops.cast(ops.cos(ops.cast(teacher_heading, "float32") - ops.cast(axis_heading, "float32")) > 0, "float32")
    return _weighted_mean(binary_cross_entropy(ops.sigmoid(logit), away), weight, valid)


def mask_loss(mask_prob, mask_target, weight, valid):
    """Per-cell cross-entropy of the student mask against points-inside-box, weighted by s'.

    Args:
        mask_prob: [N, m, m] student foreground probability per cell.
        mask_target: [N, m, m] 1 where the cell's point lies inside the aligned box.
        weight: [N] per-proposal weight (s').
        valid: [N] bool/0-1.

    Returns:
        scalar float32: weighted mean over proposals of the mean over cells.
    """
    ce = binary_cross_entropy(mask_prob, mask_target)  # [N, m, m]
    per_box = ops.mean(ops.reshape(ce, (ops.shape(ce)[0], -1)), axis=-1)  # [N]
    return _weighted_mean(per_box, weight, valid)


def l2_penalty(variables, scale: float = 1e-5):
    """VS3D weight decay: scale * sum(w^2) / 2 over every trainable variable (tf.nn.l2_loss
    over `tf.trainable_variables()`, biases and norm scales included).

    Args:
        variables: iterable of keras Variables (the student's trainable ones).
    """
    total = ops.convert_to_tensor(0.0, "float32")
    for v in variables:
        total = total + ops.sum(ops.square(ops.cast(v, "float32")))
    return scale * 0.5 * total


def inside_box_mask(points_rect, centers, sizes, rotation_y):
    """Which points lie inside their box (the mask target), in `keras.ops`.

    Same convention as geometry.boxes.points_in_boxes, but point set n belongs to box n.

    Args:
        points_rect: [N, K, 3] points in the rectified camera frame.
        centers: [N, 3] box bottom centres (x, y, z).
        sizes: [N, 3] h, w, l.
        rotation_y: [N] yaw around the camera y axis.

    Returns:
        [N, K] float32 (1 inside, 0 outside).
    """
    d = ops.cast(points_rect, "float32") - ops.expand_dims(ops.cast(centers, "float32"), 1)  # [N, K, 3]
    ry = ops.expand_dims(ops.cast(rotation_y, "float32"), 1)  # [N, 1]
    c, s = ops.cos(ry), ops.sin(ry)
    lx = c * d[..., 0] - s * d[..., 2]  # along the length
    lz = s * d[..., 0] + c * d[..., 2]  # along the width
    ly = d[..., 1]  # camera y down: inside means -h <= ly <= 0
    h = ops.expand_dims(sizes[:, 0], 1)
    w = ops.expand_dims(sizes[:, 1], 1)
    ln = ops.expand_dims(sizes[:, 2], 1)
    inside = ((ops.abs(lx) <= ln / 2) & (ops.abs(lz) <= w / 2) & (ly <= 0.0) & (ly >= -h))
    return ops.cast(inside, "float32")


def _wrap_angle(a):
    """Angles wrapped to [-pi, pi) (keras.ops)."""
    return ops.mod(a + math.pi, 2.0 * math.pi) - math.pi


def local_to_rotation_y(local, x, z):
    """keras.ops twin of geometry.angles.local_to_rotation_y (wrapped to [-pi, pi))."""
    return _wrap_angle(local + math.pi / 2 - ops.arctan2(z, x))


def rotation_y_to_local(rotation_y, x, z):
    """keras.ops twin of geometry.angles.rotation_y_to_local (wrapped to [-pi, pi))."""
    return _wrap_angle(rotation_y - math.pi / 2 + ops.arctan2(z, x))


__all__ = ["ROTATION_LOSSES", "rectify_score", "binary_cross_entropy", "VS3DViewpointLoss", "class_loss",
           "soft_bin_target", "rotation_loss", "mask_loss", "l2_penalty", "inside_box_mask", "local_to_rotation_y",
           "rotation_y_to_local"]

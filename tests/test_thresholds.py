"""Every threshold the training and detection code compares against (outside the evaluator),
tested exactly on the value and one float step either side.

Where a value passes through float32 the comparison happens in float32, so "exactly on the
threshold" is float32(threshold); where a float32 value meets a float64 threshold, the test
sets the threshold to a float32-representable value so that "on it" is exact.
"""

from __future__ import annotations

import math

import keras
import numpy as np
import pytest
import tensorflow as tf

from wspct3d_tf.config import Config
from wspct3d_tf.proposals.types import Proposals
from wspct3d_tf.training import losses
from wspct3d_tf.training.distill_model import sample_proposals

F32 = np.float32


def _up(x, dtype=F32):
    return np.nextafter(dtype(x), dtype(2))


def _down(x, dtype=F32):
    return np.nextafter(dtype(x), dtype(-1))


def _proposals(score, density=None) -> Proposals:
    n = len(score)
    boxes = np.tile(np.array([[0.0, 1.7, 10.0, 1.45, 1.55, 4.0, 0.0]], F32), (n, 1))
    boxes[:, 0] = np.arange(n)
    return Proposals(boxes=boxes, score=np.asarray(score, F32),
                     density=np.asarray(density if density is not None else np.ones(n), F32),
                     image_boxes=np.zeros((n, 4), F32), map_boxes=np.zeros((n, 4), F32),
                     bottom_centers_velo=np.zeros((n, 3), F32))


# --------------------------------------------------------------------------- distillation sampling

def test_sampling_positive_above_0_7_negative_below_0_4_exclusive():
    # positives: s > 0.7 (VS3D); negatives: s < 0.4; the values themselves are neither
    score = np.array([[0.7, _up(0.7), _down(0.7), 0.4, _down(0.4), _up(0.4)]], F32)
    idx, sel = sample_proposals(score, np.ones_like(score), tf.constant([0, 1], tf.int32),
                                num_positives=6, num_negatives=6)
    idx, sel = np.asarray(idx)[0], np.asarray(sel)[0]
    assert set(idx[:6][sel[:6] > 0].tolist()) == {1}
    assert set(idx[6:][sel[6:] > 0].tolist()) == {4}


def test_distillation_model_wires_the_sampling_thresholds():
    """Through the model (config 0.7 / 0.4): one positive per frame, the one just above 0.7."""
    from distill_stubs import synthetic_batch, tiny_student
    from wspct3d_tf.training.distill_model import DistillationModel

    cfg = Config()
    cfg.distill.num_positives = cfg.distill.num_negatives = 8
    model = DistillationModel.from_cfg(tiny_student(), cfg)
    model.compile(optimizer="adam", jit_compile=False)
    batch = synthetic_batch(np.random.default_rng(0), frames=2, anchors=6)
    batch["valid"][:] = 1
    batch["teacher_score"] = np.tile(np.array([0.7, _up(0.7), _down(0.7), 0.4, _down(0.4), 0.5], F32), (2, 1))
    terms = model.compute_losses({k: tf.constant(v) for k, v in batch.items()})
    assert float(terms["positives"]) == 1.0


# --------------------------------------------------------------------------- class-loss ambiguity band

def _bce(p, t):
    return -(t * math.log(p) + (1 - t) * math.log(1 - p))


def _rectified(s, mu=0.7, sigma=0.15):
    return (math.exp(-(1 - mu) / sigma) + 1) / (math.exp(-(s - mu) / sigma) + 1)


@pytest.mark.parametrize("s, counts", [(0.4, False), (0.7, False), (_down(0.4), True), (_up(0.7), True),
                                       (0.55, False)])
def test_class_loss_band_includes_0_4_and_0_7(s, counts):
    """Scores with 0.4 <= s <= 0.7 give no class loss (paper); one float step outside they do."""
    p = 0.3
    got = float(keras.ops.convert_to_numpy(
        losses.class_loss(np.array([p], F32), np.array([s], F32), np.ones(1, F32))))
    want = _bce(p, _rectified(float(F32(s)))) if counts else 0.0
    assert got == pytest.approx(want, rel=1e-5, abs=1e-7)
    if counts:
        assert got > 0.1


# --------------------------------------------------------------------------- training-anchor selection

def test_select_train_proposals_keeps_only_scores_above_0_9():
    from wspct3d_tf.training.pipeline import select_train_proposals

    cfg = Config()
    props = _proposals([0.9, _up(0.9), _down(0.9), 0.95])
    out = select_train_proposals(props, cfg, "upm")
    np.testing.assert_array_equal(out.boxes[:, 0], [3, 1])  # 0.95, then 0.9 + 1 ulp; best first


def test_uvpm_pseudo_targets_thresholds():
    from wspct3d_tf.config import UVPMConfig
    from wspct3d_tf.training.uvpm_trainer import pseudo_targets

    cfg = UVPMConfig()
    props = _proposals(np.ones(3), density=[0.3, _up(0.3), _down(0.3)])
    # teacher mode: confident cars are s > 0.7 (VS3D positives)
    t = pseudo_targets(props, cfg, teacher_scores=np.array([0.7, np.nextafter(0.7, 1), np.nextafter(0.7, 0)]))
    np.testing.assert_array_equal(t.centers[:, 0], [1])
    # stand-alone mode: D_c >= standalone_density (set to a float32 value, so "on it" is exact)
    cfg.standalone_density = float(F32(0.3))
    s = pseudo_targets(props, cfg)
    np.testing.assert_array_equal(s.centers[:, 0], [0, 1])


# --------------------------------------------------------------------------- detection floors

def test_detection_score_and_density_floors_are_inclusive():
    """Detections need score >= 0.05 and density >= 0.1 (VS3D), the values themselves pass."""
    from wspct3d_tf.data.calibration import default_calibration
    from wspct3d_tf.inference.detector import decode_detections

    cfg = Config()
    xs = [-12.0, -4.0, 4.0, 12.0]  # 8 m apart: NMS keeps all
    props = _proposals(np.full(4, 0.95), density=np.ones(4))
    props.boxes[:, 0] = xs
    props.boxes[:, 2] = 20.0
    score = np.array([0.05, np.nextafter(0.05, 0), 0.9, 0.9])
    props.density[:] = [1.0, 1.0, 1.0, 1.0]
    realigned_density = np.array([1.0, 1.0, 0.1, np.nextafter(0.1, 0)])

    def realign(boxes):  # float64 densities, so 0.1 is exactly the floor
        return boxes, realigned_density

    out = decode_detections(props, score, np.zeros(4), default_calibration(), (375, 1242), cfg, realign=realign)
    np.testing.assert_allclose(sorted(out.location[:, 0]), [-12.0, 4.0])


# --------------------------------------------------------------------------- NMS IoU threshold

def test_upm_nms_keeps_a_box_exactly_at_the_iou_threshold():
    from wspct3d_tf.proposals.upm import nms_2d

    boxes = np.array([[0, 0, 2, 2], [1, 0, 3, 2]], float)  # IoU exactly 1/3
    np.testing.assert_array_equal(nms_2d(boxes, np.array([1.0, 0.9]), 1 / 3, 10), [0, 1])
    np.testing.assert_array_equal(nms_2d(boxes, np.array([1.0, 0.9]), np.nextafter(1 / 3, 0), 10), [0])

"""Greedy NMS: hand cases for image boxes and rotated BEV boxes."""

from __future__ import annotations

import numpy as np
import pytest

from wspct3d_tf.geometry.nms import nms_2d, nms_2d_tf, nms_bev


def test_nms_2d_hand_case():
    boxes = np.array([
        [0, 0, 10, 10],    # 0: score .9 kept
        [1, 0, 11, 10],    # 1: IoU with 0 = 90/110 = .82 -> suppressed
        [20, 20, 30, 30],  # 2: disjoint -> kept
        [5, 0, 15, 10],    # 3: IoU with 0 = 50/150 = .33 -> kept at 0.5
    ], float)
    scores = np.array([0.9, 0.8, 0.7, 0.95])
    # visit order 3, 0, 1, 2; 0 vs 3: 1/3 <= .5 kept; 1 vs 3: 60/140 = .43, but vs 0: .82 -> suppressed
    np.testing.assert_array_equal(nms_2d(boxes, scores, 0.5), [3, 0, 2])
    # a lower threshold suppresses 0 because of 3 (1/3 > 0.3)
    np.testing.assert_array_equal(nms_2d(boxes, scores, 0.3), [3, 2])
    np.testing.assert_array_equal(nms_2d(boxes, scores, 0.5, max_output=2), [3, 0])
    np.testing.assert_array_equal(nms_2d(boxes, scores, 0.5, score_threshold=0.75), [3, 0])


def test_nms_threshold_is_strict_and_ties_keep_index_order():
    boxes = np.array([[0, 0, 2, 2], [1, 0, 3, 2]], float)  # IoU exactly 1/3
    np.testing.assert_array_equal(nms_2d(boxes, [1.0, 1.0], 1 / 3), [0, 1])
    np.testing.assert_array_equal(nms_2d(boxes, [1.0, 1.0], 0.33), [0])


def test_nms_empty_and_errors():
    assert nms_2d(np.zeros((0, 4)), np.zeros(0), 0.5).shape == (0,)
    assert nms_bev(np.zeros((0, 7)), np.zeros(0), 0.5).shape == (0,)
    with pytest.raises(ValueError):
        nms_2d(np.zeros((3, 4)), np.zeros(2), 0.5)


def test_nms_bev_uses_rotation():
    # two 4x2 rectangles at the same centre, one turned 90 deg: IoU = 4 / 12 = 1/3
    bev = np.array([[0, 0, 4, 2, 0.0], [0, 0, 4, 2, np.pi / 2], [0.1, 0, 4, 2, 0.0]])
    scores = np.array([0.9, 0.8, 0.7])
    # 2 overlaps 0 almost fully (IoU .95) -> suppressed; 1 survives at 0.5, not at 0.3
    np.testing.assert_array_equal(nms_bev(bev, scores, 0.5), [0, 1])
    np.testing.assert_array_equal(nms_bev(bev, scores, 0.3), [0])
    # [N, 7] boxes give the same result as their BEV rectangles
    boxes = np.c_[bev[:, 0], np.ones(3), bev[:, 1], np.full(3, 1.5), bev[:, 3], bev[:, 2], bev[:, 4]]
    np.testing.assert_array_equal(nms_bev(boxes, scores, 0.5), [0, 1])


def test_nms_2d_tf_matches_numpy(rng):
    xy = rng.uniform(0, 100, (30, 2))
    boxes = np.c_[xy, xy + rng.uniform(5, 40, (30, 2))]
    scores = rng.permutation(30) / 30.0  # distinct scores: no tie-order ambiguity
    ref = nms_2d(boxes, scores, 0.5, max_output=10)
    got = np.asarray(nms_2d_tf(boxes, scores, 0.5, 10))
    np.testing.assert_array_equal(got, ref)


def test_nms_row_mode_equals_matrix_mode(rng, monkeypatch):
    import wspct3d_tf.geometry.nms as nms_mod

    xy = rng.uniform(0, 200, (300, 2))
    boxes = np.c_[xy, xy + rng.uniform(5, 40, (300, 2))]
    bev = np.c_[rng.uniform(-20, 20, (300, 2)), rng.uniform(1, 5, (300, 2)), rng.uniform(-np.pi, np.pi, 300)]
    scores = rng.uniform(size=300)
    ref2d, refbev = nms_2d(boxes, scores, 0.3), nms_bev(bev, scores, 0.3)
    monkeypatch.setattr(nms_mod, "MATRIX_MAX_BOXES", 10)
    np.testing.assert_array_equal(nms_2d(boxes, scores, 0.3), ref2d)
    np.testing.assert_array_equal(nms_bev(bev, scores, 0.3), refbev)
    assert 10 < len(ref2d) < 300 and 10 < len(refbev) < 300

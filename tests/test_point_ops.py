"""Point ops (wspct3d_tf.ops) against small numpy references."""

from __future__ import annotations

import numpy as np
import pytest
import tensorflow as tf

from wspct3d_tf.ops import (ball_query, farthest_point_sample, gather_points, group_points,
                            inverse_distance_weights, three_interpolate, three_nn)


def np_fps(xyz, npoint, mask):
    """Reference FPS: one batch item, loops are fine at this size."""
    valid = mask > 0.5
    cur = int(np.argmax(valid))
    min_d = np.where(valid, 1e10, -1.0).astype(np.float32)
    out = []
    for _ in range(npoint):
        out.append(cur)
        d = ((xyz - xyz[cur]) ** 2).sum(-1)
        min_d = np.minimum(min_d, d)
        cur = int(np.argmax(min_d))
    return np.array(out)


def np_ball_query(xyz, q, radius, nsample, mask):
    out = np.zeros((len(q), nsample), np.int64)
    for s, c in enumerate(q):
        found = [i for i in range(len(xyz)) if mask[i] > 0.5 and ((xyz[i] - c) ** 2).sum() < radius ** 2]
        found = found[:nsample]
        row = found + [found[0] if found else 0] * (nsample - len(found))
        out[s] = row
    return out


def test_fps_hand_case():
    # on a line, FPS from 0 picks the far end, then the middle
    xyz = np.array([[[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0]]], np.float32)
    idx = farthest_point_sample(xyz, 3).numpy()
    assert idx.tolist() == [[0, 4, 2]]


@pytest.mark.parametrize("jit", [True, False])
@pytest.mark.parametrize("n,s", [(64, 16), (37, 37)])
def test_fps_matches_numpy_with_mask(rng, n, s, jit):
    """The XLA loop (the default) and the plain graph loop pick the same points as NumPy."""
    xyz = rng.normal(size=(2, n, 3)).astype(np.float32)
    mask = np.ones((2, n), np.float32)
    mask[1, : n // 3] = 0  # first valid point is not index 0
    mask[1, -5:] = 0
    got = farthest_point_sample(xyz, s, mask, jit=jit).numpy()
    for b in range(2):
        np.testing.assert_array_equal(got[b], np_fps(xyz[b], s, mask[b]))
    assert mask[1][got[1]].all()  # never a padded point (enough valid points)


def test_fps_tf_function_dynamic_n(rng):
    f = tf.function(lambda x: farthest_point_sample(x, 8),
                    input_signature=[tf.TensorSpec([None, None, 3], tf.float32)])
    for n in (20, 33):
        xyz = rng.normal(size=(1, n, 3)).astype(np.float32)
        np.testing.assert_array_equal(f(xyz).numpy()[0], np_fps(xyz[0], 8, np.ones(n)))


def test_ball_query_matches_numpy(rng):
    xyz = rng.uniform(0, 2, size=(2, 80, 3)).astype(np.float32)
    q = xyz[:, :13] + 0.01
    mask = np.ones((2, 80), np.float32)
    mask[0, 5:30] = 0
    idx, count = ball_query(xyz, q, 0.6, 6, mask, chunk_size=5)  # chunks not dividing S
    for b in range(2):
        ref = np_ball_query(xyz[b], q[b], 0.6, 6, mask[b])
        np.testing.assert_array_equal(idx.numpy()[b], ref)
    found = np.array([[min(6, int(((mask[b] > 0) & (((xyz[b] - c) ** 2).sum(-1) < 0.36)).sum()))
                       for c in q[b]] for b in range(2)])
    np.testing.assert_array_equal(count.numpy(), found)


def test_ball_query_padding_and_empty():
    xyz = np.array([[[0, 0, 0], [0.1, 0, 0], [5, 0, 0]]], np.float32)
    q = np.array([[[0, 0, 0], [10, 0, 0]]], np.float32)
    idx, count = ball_query(xyz, q, 0.5, 4)  # K > N also works
    assert idx.numpy().tolist() == [[[0, 1, 0, 0], [0, 0, 0, 0]]]
    assert count.numpy().tolist() == [[2, 0]]


def test_ball_query_tf_function_dynamic(rng):
    f = tf.function(lambda x, q: ball_query(x, q, 0.5, 4, chunk_size=3)[0],
                    input_signature=[tf.TensorSpec([None, None, 3], tf.float32)] * 2)
    xyz = rng.uniform(0, 1, size=(1, 30, 3)).astype(np.float32)
    np.testing.assert_array_equal(f(xyz, xyz[:, :7]).numpy()[0],
                                  np_ball_query(xyz[0], xyz[0, :7], 0.5, 4, np.ones(30)))


def test_grouping_gathers_by_batch(rng):
    vals = rng.normal(size=(2, 10, 4)).astype(np.float32)
    idx = np.array([[[1, 2], [3, 3]], [[0, 9], [5, 4]]], np.int32)
    got = group_points(vals, idx).numpy()
    for b in range(2):
        np.testing.assert_array_equal(got[b], vals[b][idx[b]])
    np.testing.assert_array_equal(gather_points(vals, idx[:, :, 0]).numpy()[1], vals[1][[0, 5]])


def test_three_nn_and_interpolation_weights(rng):
    known = rng.normal(size=(2, 12, 3)).astype(np.float32)
    unknown = rng.normal(size=(2, 7, 3)).astype(np.float32)
    kmask = np.ones((2, 12), np.float32)
    kmask[1, :4] = 0
    feats = rng.normal(size=(2, 12, 5)).astype(np.float32)
    dist2, idx = three_nn(unknown, known, kmask, chunk_size=3)
    w = inverse_distance_weights(dist2)
    out = three_interpolate(feats, idx, w).numpy()
    for b in range(2):
        d = ((unknown[b][:, None] - known[b][None]) ** 2).sum(-1)
        d[:, kmask[b] == 0] = np.inf
        ref_idx = np.argsort(d, axis=1, kind="stable")[:, :3]
        np.testing.assert_array_equal(idx.numpy()[b], ref_idx)
        rd = np.take_along_axis(d, ref_idx, 1)
        np.testing.assert_allclose(dist2.numpy()[b], rd, rtol=1e-5)
        ref_w = (1 / rd) / (1 / rd).sum(1, keepdims=True)
        np.testing.assert_allclose(w.numpy()[b], ref_w, rtol=1e-5)
        ref = (feats[b][ref_idx] * ref_w[..., None]).sum(1)
        np.testing.assert_allclose(out[b], ref, rtol=1e-4, atol=1e-5)


def test_interpolation_hand_case():
    # query midway between two known points at distance 1 and a third at distance 2:
    # weights proportional to 1/d^2 = 1, 1, 1/4 -> 4/9, 4/9, 1/9
    known = np.array([[[-1, 0, 0], [1, 0, 0], [0, 2, 0]]], np.float32)
    dist2, idx = three_nn(np.zeros((1, 1, 3), np.float32), known)
    w = inverse_distance_weights(dist2).numpy()[0, 0]
    order = idx.numpy()[0, 0]
    np.testing.assert_allclose(w[np.argsort(order)], [4 / 9, 4 / 9, 1 / 9], rtol=1e-6)


def test_three_nn_fewer_than_three_known():
    known = np.array([[[0, 0, 0], [1, 0, 0]]], np.float32)
    feats = np.array([[[2.0], [4.0]]], np.float32)
    d, i = three_nn(np.array([[[0.5, 0, 0]]], np.float32), known)
    out = three_interpolate(feats, i, inverse_distance_weights(d)).numpy()
    np.testing.assert_allclose(out[0, 0, 0], 3.0, rtol=1e-5)  # the padded third neighbour weighs ~0

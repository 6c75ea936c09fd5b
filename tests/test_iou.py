"""IoU geometry: hand-computed values, properties, and a dense-grid reference for rotated overlap."""

from __future__ import annotations

import numpy as np
import pytest

from wspct3d_tf.geometry.iou import (bev_intersection_pairs, iou_2d, iou_2d_pairs, iou_3d, iou_3d_pairs,
                                     rotated_iou_bev, rotated_iou_bev_pairs)


def _random_bev(rng, n, spread=2.0):
    return np.c_[rng.uniform(-spread, spread, (n, 2)), rng.uniform(0.5, 4.0, (n, 2)), rng.uniform(-np.pi, np.pi, n)]


def _grid_intersection(a, b, half=5.0, cells=1001):
    """Area of a ∩ b by counting cell centres of a dense grid (reference, independent of clipping)."""
    g = np.linspace(-half, half, cells)
    x, z = np.meshgrid(g, g)
    pts = np.c_[x.ravel(), z.ravel()]

    def inside(r):
        c, s = np.cos(r[4]), np.sin(r[4])
        d = pts - r[:2]
        lx, lz = c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]
        return (np.abs(lx) <= r[2] / 2) & (np.abs(lz) <= r[3] / 2)

    return (inside(a) & inside(b)).sum() * (g[1] - g[0]) ** 2


# --------------------------------------------------------------------------- 2D

def test_iou_2d_hand_values():
    a = np.array([[0, 0, 2, 2]], float)
    b = np.array([[0, 0, 2, 2], [5, 5, 6, 6], [1, 0, 3, 2], [2, 0, 4, 2]], float)
    # identical 1; disjoint 0; half overlap: inter 2, union 6 -> 1/3; touching edge: 0
    np.testing.assert_allclose(iou_2d(a, b), [[1.0, 0.0, 1 / 3, 0.0]])


def test_iou_2d_no_plus_one_and_criteria():
    # devkit convention: area = (x2 - x1) * (y2 - y1); a 10x10 box inside a 20x20 one
    a = np.array([[0, 0, 10, 10]], float)
    b = np.array([[0, 0, 20, 20]], float)
    assert iou_2d(a, b)[0, 0] == pytest.approx(100 / 400)
    assert iou_2d(a, b, criterion="a")[0, 0] == pytest.approx(1.0)
    assert iou_2d(a, b, criterion="b")[0, 0] == pytest.approx(0.25)
    np.testing.assert_allclose(iou_2d_pairs(a, b), [0.25])
    with pytest.raises(ValueError):
        iou_2d(a, b, criterion="min")


def test_iou_2d_properties(rng):
    xy = rng.uniform(0, 50, (40, 2))
    a = np.c_[xy, xy + rng.uniform(1, 30, (40, 2))]
    m = iou_2d(a, a[:25])
    assert m.shape == (40, 25)
    assert np.all((m >= 0) & (m <= 1 + 1e-12))
    np.testing.assert_allclose(m[:25], iou_2d(a[:25], a[:25]).T)
    np.testing.assert_allclose(np.diag(m[:25]), 1.0)


# --------------------------------------------------------------------------- rotated BEV

def test_rotated_square_45_degrees():
    a = np.array([[0, 0, 1, 1, 0.0]])
    b = np.array([[0, 0, 1, 1, np.pi / 4]])
    inter = 2 * (np.sqrt(2) - 1)  # regular octagon of the two unit squares
    assert bev_intersection_pairs(a, b)[0] == pytest.approx(inter, rel=1e-12)
    assert rotated_iou_bev(a, b)[0, 0] == pytest.approx(inter / (2 - inter), rel=1e-12)


def test_rotated_hand_cases():
    base = np.array([[0, 0, 4, 2, 0.0]])
    cases = np.array([
        [0, 0, 4, 2, 0.0],        # identical: 1
        [0, 0, 4, 2, np.pi],      # same rectangle turned 180 deg: 1
        [2, 0, 4, 2, 0.0],        # shifted half a length along x: inter 4, union 12
        [10, 10, 4, 2, 0.3],      # far: 0
        [0, 0, 4, 2, np.pi / 2],  # crossed: inter 2 x 2 = 4, union 12
    ])
    np.testing.assert_allclose(rotated_iou_bev(base, cases)[0], [1, 1, 1 / 3, 0, 1 / 3], atol=1e-12)


def test_rotated_matches_dense_grid(rng):
    a, b = _random_bev(rng, 25), _random_bev(rng, 25)
    got = bev_intersection_pairs(a, b)
    ref = np.array([_grid_intersection(a[i], b[i]) for i in range(25)])
    # grid cell 0.01 m: error ~ perimeter x cell, well under 0.01 m^2 here
    np.testing.assert_allclose(got, ref, atol=0.01)
    assert (ref > 0.05).sum() >= 10  # the sample really overlaps


def test_rotated_properties(rng):
    a, b = _random_bev(rng, 60), _random_bev(rng, 50)
    m = rotated_iou_bev(a, b)
    assert np.all((m >= 0) & (m <= 1 + 1e-9))
    np.testing.assert_allclose(m, rotated_iou_bev(b, a).T, atol=1e-12)
    np.testing.assert_allclose(np.diag(rotated_iou_bev(a, a)), 1.0, atol=1e-9)
    np.testing.assert_allclose(rotated_iou_bev_pairs(a[:50], b), np.diag(m[:50]), atol=1e-12)


def test_rotated_invariant_to_rigid_motion(rng):
    a, b = _random_bev(rng, 30), _random_bev(rng, 30)
    ang, t = 0.7, np.array([3.0, -2.0])
    rot = np.array([[np.cos(ang), np.sin(ang)], [-np.sin(ang), np.cos(ang)]])  # camera-yaw convention

    def move(r):
        out = r.copy()
        out[:, :2] = r[:, :2] @ rot.T + t
        out[:, 4] = r[:, 4] + ang
        return out

    np.testing.assert_allclose(rotated_iou_bev_pairs(move(a), move(b)), rotated_iou_bev_pairs(a, b), atol=1e-9)


# --------------------------------------------------------------------------- 3D

def test_iou_3d_height_offset():
    # unit-footprint boxes 2 m tall; the second sits 0.5 m higher (camera y down): overlap 1.5 m
    a = np.array([[0, 1.0, 0, 2.0, 1.0, 1.0, 0.0]])
    b = np.array([[0, 0.5, 0, 2.0, 1.0, 1.0, 0.0]])
    assert iou_3d(a, b)[0, 0] == pytest.approx(1.5 / (2 + 2 - 1.5))
    # no vertical overlap
    c = np.array([[0, -1.5, 0, 2.0, 1.0, 1.0, 0.0]])
    assert iou_3d(a, c)[0, 0] == 0.0


def test_iou_3d_combines_bev_and_height(rng):
    n = 20
    bev_a, bev_b = _random_bev(rng, n), _random_bev(rng, n)
    ya, yb = rng.uniform(1, 2, n), rng.uniform(1, 2, n)
    ha, hb = rng.uniform(1, 2, n), rng.uniform(1, 2, n)
    a = np.c_[bev_a[:, 0], ya, bev_a[:, 1], ha, bev_a[:, 3], bev_a[:, 2], bev_a[:, 4]]
    b = np.c_[bev_b[:, 0], yb, bev_b[:, 1], hb, bev_b[:, 3], bev_b[:, 2], bev_b[:, 4]]
    inter = bev_intersection_pairs(bev_a, bev_b) * np.maximum(0, np.minimum(ya, yb) - np.maximum(ya - ha, yb - hb))
    vol_a = ha * bev_a[:, 2] * bev_a[:, 3]
    vol_b = hb * bev_b[:, 2] * bev_b[:, 3]
    np.testing.assert_allclose(iou_3d_pairs(a, b), inter / (vol_a + vol_b - inter), atol=1e-12)
    np.testing.assert_allclose(np.diag(iou_3d(a, b)), iou_3d_pairs(a, b), atol=1e-12)
    np.testing.assert_allclose(iou_3d_pairs(a, a), 1.0, atol=1e-9)


def test_shape_errors():
    with pytest.raises(ValueError):
        iou_3d(np.zeros((2, 6)), np.zeros((2, 7)))
    with pytest.raises(ValueError):
        rotated_iou_bev_pairs(np.zeros((2, 5)), np.zeros((3, 5)))

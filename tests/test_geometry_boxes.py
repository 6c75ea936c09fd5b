"""Box geometry and angle bins: hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from wspct3d_tf.data.calibration import default_calibration
from wspct3d_tf.geometry.angles import (bin_centers, circular_mean, local_to_rotation_y, rotation_y_to_local,
                                        soft_bin_target)
from wspct3d_tf.geometry.boxes import (Box3D, alpha_from_rotation, bev_corners, boxes_to_bev, corners_3d,
                                       points_in_boxes, project_boxes_to_image, wrap_angle)


def _set(rows: np.ndarray) -> set:
    return {tuple(np.round(r, 9) + 0.0) for r in rows}


def test_corners_axis_aligned_box_hand_computed():
    # bottom centre (1, 2, 10), h=1.5, w=2, l=4, ry=0: length along +x, width along z, top at y=0.5
    box = np.array([1.0, 2.0, 10.0, 1.5, 2.0, 4.0, 0.0])
    c = corners_3d(box)[0]
    expected = np.array([
        [3, 2, 11], [3, 2, 9], [-1, 2, 9], [-1, 2, 11],
        [3, 0.5, 11], [3, 0.5, 9], [-1, 0.5, 9], [-1, 0.5, 11],
    ], np.float64)
    np.testing.assert_allclose(c, expected, atol=1e-12)


def test_rotation_by_half_pi_swaps_extents():
    box = np.array([0.0, 0.0, 0.0, 1.0, 2.0, 4.0, np.pi / 2])
    c = corners_3d(box)[0]
    ext = c.max(0) - c.min(0)
    np.testing.assert_allclose(ext, [2.0, 1.0, 4.0], atol=1e-12)  # x extent = w, z extent = l
    # heading (object +x, corners 0 and 1) points to camera -z for ry = +pi/2
    front = c[[0, 1]].mean(0)
    np.testing.assert_allclose(front, [0.0, 0.0, -2.0], atol=1e-12)


@pytest.mark.parametrize("ry", [0.0, 0.3, -1.2, np.pi / 2, 3.0])
def test_bev_corners_equal_bottom_corners(ry):
    box = np.array([[2.0, 1.6, 15.0, 1.5, 1.7, 4.2, ry]])
    bottom = corners_3d(box)[0, :4][:, [0, 2]]
    bev = bev_corners(boxes_to_bev(box))[0]
    assert _set(bottom) == _set(bev)


def test_points_in_boxes_hand_cases():
    box = np.array([0.0, 0.0, 10.0, 2.0, 2.0, 4.0, 0.0])  # x in [-2, 2], y in [-2, 0], z in [9, 11]
    eps = 1e-3
    pts = np.array([
        [0.0, -1.0, 10.0],         # centre: inside
        [2.0 - eps, -1.0, 10.0],   # inside near +x face
        [2.0 + eps, -1.0, 10.0],   # just outside in x
        [0.0, eps, 10.0],          # just below the bottom (y down): outside
        [0.0, -2.0 - eps, 10.0],   # just above the top: outside
        [0.0, -1.0, 11.0 + eps],   # just outside in z
        [0.0, -1.0, 9.0 - eps],    # just outside in -z
    ])
    np.testing.assert_array_equal(points_in_boxes(pts, box)[0], [True, True, False, False, False, False, False])


def test_points_in_rotated_box():
    box = np.array([0.0, 0.0, 0.0, 2.0, 1.0, 4.0, np.pi / 2])  # length now along z
    pts = np.array([[0.0, -1.0, 1.9], [1.9, -1.0, 0.0], [0.45, -1.0, -1.9], [0.55, -1.0, 0.0]])
    np.testing.assert_array_equal(points_in_boxes(pts, box)[0], [True, False, True, False])


def test_box_straight_ahead_projects_to_principal_point():
    calib = default_calibration()
    P2 = calib.P2
    # put the box centre on the optical axis of P2: X = C + t * (0, 0, 1) with C the camera centre
    c = -np.linalg.solve(P2[:, :3], P2[:, 3])
    h = 1.5
    box = np.array([[c[0], c[1] + h / 2, 20.0, h, 1.6, 1.6, 0.0]])
    b2d, valid = project_boxes_to_image(box, P2)
    assert valid[0]
    centre = np.array([(b2d[0, 0] + b2d[0, 2]) / 2, (b2d[0, 1] + b2d[0, 3]) / 2])
    np.testing.assert_allclose(centre, [P2[0, 2], P2[1, 2]], atol=0.5)


def test_projection_clips_and_flags_boxes_behind():
    P2 = default_calibration().P2
    behind = np.array([[0.0, 1.6, -10.0, 1.5, 1.6, 4.0, 0.0]])
    _, valid = project_boxes_to_image(behind, P2, (375, 1242))
    assert not valid[0]
    big = np.array([[0.0, 1.6, 3.0, 1.5, 1.6, 4.0, 0.0]])  # partly behind: clipped to the image
    b2d, valid = project_boxes_to_image(big, P2, (375, 1242))
    assert valid[0] and b2d[0, 0] >= 0 and b2d[0, 2] <= 1241 and b2d[0, 3] <= 374


def test_alpha_rotation_conversions_round_trip():
    rng = np.random.default_rng(0)
    ry = rng.uniform(-np.pi, np.pi, 50)
    x, z = rng.uniform(-20, 20, 50), rng.uniform(1, 60, 50)
    local = rotation_y_to_local(ry, x, z)
    np.testing.assert_allclose(wrap_angle(local_to_rotation_y(local, x, z) - ry), 0.0, atol=1e-9)
    # the local angle is KITTI's alpha: agrees with alpha_from_rotation
    np.testing.assert_allclose(wrap_angle(local - alpha_from_rotation(ry, x, z)), 0.0, atol=1e-9)
    # hand case: an object straight ahead (x = 0) has alpha = rotation_y
    np.testing.assert_allclose(alpha_from_rotation(0.7, 0.0, 10.0), 0.7)
    # ... and one to the right at 45 deg has alpha = ry - pi/4
    np.testing.assert_allclose(alpha_from_rotation(0.7, 10.0, 10.0), 0.7 - np.pi / 4)


def test_soft_bin_target_sums_to_one_and_peaks_at_bin():
    centres = bin_centers(16)
    np.testing.assert_allclose(centres[[0, 8]], [-np.pi, 0.0])
    t = soft_bin_target(np.array([centres[5], centres[0] + 0.05]), 16, 0.1)
    np.testing.assert_allclose(t.sum(-1), 1.0)
    assert t[0].argmax() == 5 and t[1].argmax() == 0
    # circular: angle pi - 0.01 is next to bin 0 (-pi), so bins 0 and 15 carry the most mass
    w = soft_bin_target(np.pi - 0.01, 16, 0.1)
    assert set(np.argsort(w)[-2:]) == {0, 15}


def test_circular_mean_of_one_hot_recovers_bin_centre():
    for k in (0, 3, 8, 15):
        p = np.zeros(16)
        p[k] = 1.0
        assert abs(wrap_angle(circular_mean(p) - bin_centers(16)[k])) < 1e-9
    # two equal neighbours: halfway between
    p = np.zeros(16)
    p[[8, 9]] = 0.5
    np.testing.assert_allclose(circular_mean(p), np.pi / 16, atol=1e-9)


def test_box_layout_names():
    assert (Box3D.X, Box3D.Y, Box3D.Z, Box3D.H, Box3D.W, Box3D.L, Box3D.RY) == tuple(range(7))

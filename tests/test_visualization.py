"""Drawing helpers: pixels land where hand computation says."""

from __future__ import annotations

import numpy as np

from wspct3d_tf.data.calibration import default_calibration
from wspct3d_tf.data.kitti import parse_labels, read_image
from wspct3d_tf.geometry.boxes import project_boxes_to_image
from wspct3d_tf.visualization import colors
from wspct3d_tf.visualization.bev import bev_shape, draw_bev, to_bev_pixels
from wspct3d_tf.visualization.overlay import (draw_boxes_2d, draw_boxes_on_image, frame_picture, save_picture,
                                              side_by_side, stack_vertical)

RED = (255, 0, 0)


def test_bev_pixel_mapping_hand_values():
    assert bev_shape((-40, 40), (0, 70), 8) == (560, 640)
    np.testing.assert_allclose(to_bev_pixels(0.0, 0.0), [320, 560])   # camera at bottom centre
    np.testing.assert_allclose(to_bev_pixels(-40.0, 70.0), [0, 0])    # far left corner at top left
    np.testing.assert_allclose(to_bev_pixels(10.0, 20.0), [400, 400])


def test_draw_bev_point_colour_and_box():
    calib = default_calibration()
    # one point 20 m ahead in camera coordinates, at road height
    rect = np.array([[5.0, 1.65, 20.0]])
    velo = calib.rect_to_velo_points(rect)
    img = draw_bev(np.c_[velo, [0.5]], calib, point_size=1, legend=False)
    col, row = np.floor(to_bev_pixels(5.0, 20.0)).astype(int)
    expected = colors.height_colors(velo[:, 2], -2.0, 0.8)[0]
    np.testing.assert_array_equal(img[row, col], expected)
    # a box 4 m long along x (ry = 0) centred at (0, 30): its long edges are at z = 30 +- 0.9
    box = np.array([[0.0, 1.65, 30.0, 1.5, 1.8, 4.0, 0.0]])
    img = draw_bev(np.zeros((0, 4)), calib, [(box, RED, "gt")], legend=False)
    c, r = np.round(to_bev_pixels(-1.0, 30.9)).astype(int)  # on the top edge
    assert img[r - 1:r + 2, c, 0].max() > 150
    c0, r0 = np.round(to_bev_pixels(1.8, 30.0)).astype(int)  # heading arrow runs towards +x
    assert (img[r0 - 1:r0 + 2, c0 - 1:c0 + 2, 0] > 200).any()
    c1, r1 = np.round(to_bev_pixels(-1.6, 30.0)).astype(int)  # ... not towards -x
    assert not (img[r1 - 1:r1 + 2, c1 - 1:c1 + 2, 0] > 200).any()


def test_draw_boxes_on_image_hits_projected_corners_and_copies():
    calib = default_calibration()
    img = np.zeros((375, 1242, 3), np.uint8)
    box = np.array([[1.0, 1.65, 15.0, 1.5, 1.6, 3.9, 0.3]])
    out = draw_boxes_on_image(img, box, calib.P2, RED, thickness=1)
    assert img.max() == 0  # input untouched
    x1, y1, x2, y2 = project_boxes_to_image(box, calib.P2)[0][0]
    ys, xs = np.nonzero(out[..., 0] > 0)
    assert abs(xs.min() - x1) <= 2 and abs(xs.max() - x2) <= 2 and abs(ys.min() - y1) <= 2 and abs(ys.max() - y2) <= 2
    # a box behind the camera draws nothing
    assert draw_boxes_on_image(img, box * [1, 1, -1, 1, 1, 1, 1], calib.P2, RED).max() == 0


def test_draw_boxes_2d_and_layout():
    img = draw_boxes_2d(np.zeros((50, 60, 3), np.uint8), [[10, 10, 40, 30]], RED, thickness=1)
    assert img[10, 25, 0] > 150 and img[20, 25, 0] == 0  # edge drawn (anti-aliased), inside empty
    a, b = np.full((10, 20, 3), 1, np.uint8), np.full((30, 5, 3), 2, np.uint8)
    h = side_by_side([a, b], pad=3)
    assert h.shape == (30, 28, 3) and h[0, 0, 0] == 1 and h[0, 23, 0] == 2 and h[20, 0, 0] == 0
    v = stack_vertical([a, b], pad=2)
    assert v.shape == (42, 20, 3) and v[0, 0, 0] == 1 and v[12, 7, 0] == 2 and v[12, 0, 0] == 0


def test_height_colors_run_blue_to_red():
    c = colors.height_colors(np.array([0.0, 1.0]), 0.0, 1.0).astype(int)
    assert c[0, 2] > c[0, 0] and c[1, 0] > c[1, 2]


def test_frame_picture_and_save(tmp_path):
    calib = default_calibration()
    labels = parse_labels("Car 0.00 0 1.55 614.24 181.78 727.31 284.77 1.57 1.73 4.15 1.00 1.75 13.22 1.62\n"
                          "DontCare -1 -1 -10 5.00 229.89 214.12 367.61 -1 -1 -1 -1000 -1000 -1000 -10\n")
    image = np.full((375, 1242, 3), 90, np.uint8)
    pic = frame_picture(np.zeros((0, 4), np.float32), image, calib, labels, width=621)
    assert pic.shape[1] == 621 and pic.shape[0] > 187 + 400
    top = pic[:187]
    assert (np.abs(top.astype(int) - colors.GT).sum(-1) < 60).any()  # the car box is drawn in the image
    path = save_picture(tmp_path / "p.png", pic, color_bits=5)
    back = read_image(path)
    assert back.shape == pic.shape and len(np.unique(back[..., 0] & 0x07)) == 1  # low bits constant


def test_points_on_image_land_on_their_projection():
    from wspct3d_tf.visualization.overlay import draw_points_on_image

    calib = default_calibration()
    rect = np.array([[2.0, 1.0, 10.0], [-3.0, 0.5, -5.0]])  # the second is behind the camera
    velo = calib.rect_to_velo_points(rect)
    out = draw_points_on_image(np.zeros((375, 1242, 3), np.uint8), np.c_[velo, [0.1, 0.1]], calib, point_size=1)
    uv, _ = calib.rect_to_image(rect[:1])
    u, v = np.floor(uv[0]).astype(int)
    assert out[v, u].any() and np.count_nonzero(out.any(-1)) == 1

"""Bird's-eye-view pictures in the rectified camera frame (x right, z forward; far is up).

    img = draw_bev(points_velo, calib, boxes=[(gt_boxes, colors.GT, "GT"), (dets, colors.PREDICTION, "det")])

Pixel of camera (x, z): column (x - x_min) * px_per_m, row (z_max - z) * px_per_m.
"""

from __future__ import annotations

import cv2
import numpy as np

from wspct3d_tf.data.calibration import Calibration
from wspct3d_tf.geometry.boxes import BEV, Box3D, as_boxes, bev_corners, boxes_to_bev
from wspct3d_tf.visualization import colors

DEFAULT_X_RANGE = (-40.0, 40.0)  # m, camera x
DEFAULT_Z_RANGE = (0.0, 70.0)    # m, camera z (VS3D's anchor grid reaches 70 m)
DEFAULT_PX_PER_M = 8.0
HEIGHT_RANGE = (-2.0, 0.8)       # m, velodyne z coloured blue .. red (road at -1.73)


def bev_shape(x_range=DEFAULT_X_RANGE, z_range=DEFAULT_Z_RANGE, px_per_m: float = DEFAULT_PX_PER_M) -> tuple[int, int]:
    """(H, W) of a BEV canvas."""
    return (int(round((z_range[1] - z_range[0]) * px_per_m)), int(round((x_range[1] - x_range[0]) * px_per_m)))


def to_bev_pixels(x: np.ndarray, z: np.ndarray, x_range=DEFAULT_X_RANGE, z_range=DEFAULT_Z_RANGE,
                  px_per_m: float = DEFAULT_PX_PER_M) -> np.ndarray:
    """Camera (x, z) [...] -> [..., 2] float pixel (column, row)."""
    return np.stack([(np.asarray(x) - x_range[0]) * px_per_m, (z_range[1] - np.asarray(z)) * px_per_m], -1)


def bev_canvas(x_range=DEFAULT_X_RANGE, z_range=DEFAULT_Z_RANGE, px_per_m: float = DEFAULT_PX_PER_M,
               grid_m: float = 10.0) -> np.ndarray:
    """[H, W, 3] uint8 dark canvas with range rings every `grid_m` metres and the camera FOV."""
    h, w = bev_shape(x_range, z_range, px_per_m)
    img = np.full((h, w, 3), colors.BEV_BACKGROUND, np.uint8)
    origin = to_bev_pixels(0.0, 0.0, x_range, z_range, px_per_m)
    for r in np.arange(grid_m, max(abs(z_range[1]), abs(x_range[0]), abs(x_range[1])) * 1.5, grid_m):
        cv2.circle(img, tuple(int(v) for v in np.round(origin)), int(round(r * px_per_m)), colors.BEV_GRID, 1,
                   cv2.LINE_AA)
        label = to_bev_pixels(0.0, r, x_range, z_range, px_per_m)
        cv2.putText(img, f"{int(r)}m", (int(label[0]) + 3, int(label[1]) - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    colors.BEV_GRID, 1, cv2.LINE_AA)
    return img


def draw_bev_points(img: np.ndarray, points_rect: np.ndarray, heights: np.ndarray, x_range=DEFAULT_X_RANGE,
                    z_range=DEFAULT_Z_RANGE, px_per_m: float = DEFAULT_PX_PER_M,
                    height_range=HEIGHT_RANGE, point_size: int = 2) -> np.ndarray:
    """Scatter points (camera frame [N, 3]) coloured by `heights` [N]; higher points drawn last. In place.

    Each point is a `point_size` x `point_size` square (vectorised: one assignment per offset).
    """
    h, w = img.shape[:2]
    pix = np.floor(to_bev_pixels(points_rect[:, 0], points_rect[:, 2], x_range, z_range, px_per_m)).astype(np.int64)
    ok = (pix[:, 0] >= 0) & (pix[:, 0] < w) & (pix[:, 1] >= 0) & (pix[:, 1] < h)
    order = np.argsort(heights[ok], kind="stable")
    p = pix[ok][order]
    col = colors.height_colors(heights[ok][order], *height_range)
    for dy in range(point_size):
        for dx in range(point_size):
            img[np.minimum(p[:, 1] + dy, h - 1), np.minimum(p[:, 0] + dx, w - 1)] = col
    return img


def draw_bev_boxes(img: np.ndarray, boxes, color, x_range=DEFAULT_X_RANGE, z_range=DEFAULT_Z_RANGE,
                   px_per_m: float = DEFAULT_PX_PER_M, texts=None, thickness: int = 1) -> np.ndarray:
    """Draw [M, 7] camera-frame boxes as rotated rectangles with a heading arrow. In place.

    The arrow runs from the box centre to the middle of its front face (object +x,
    i.e. along (cos ry, -sin ry) in camera (x, z)).
    """
    b = as_boxes(boxes) if len(boxes) else np.zeros((0, 7))
    if not len(b):
        return img
    bev = boxes_to_bev(b)
    corners = to_bev_pixels(*np.moveaxis(bev_corners(bev), -1, 0), x_range, z_range, px_per_m)  # [M, 4, 2]
    color = tuple(int(c) for c in color)
    for i in range(len(b)):
        cv2.polylines(img, [np.round(corners[i] * 16).astype(np.int32)], True, color, thickness, cv2.LINE_AA, 4)
        cx, cz, ry, half_l = bev[i, BEV.X], bev[i, BEV.Z], bev[i, BEV.RY], bev[i, BEV.L] / 2
        c0 = to_bev_pixels(cx, cz, x_range, z_range, px_per_m)
        c1 = to_bev_pixels(cx + half_l * np.cos(ry), cz - half_l * np.sin(ry), x_range, z_range, px_per_m)
        cv2.arrowedLine(img, tuple(int(v) for v in np.round(c0)), tuple(int(v) for v in np.round(c1)), color,
                        thickness, cv2.LINE_AA, tipLength=0.35)
        if texts is not None and texts[i]:
            top = corners[i][np.argmin(corners[i][:, 1])]
            cv2.putText(img, str(texts[i]), (int(top[0]) + 2, int(top[1]) - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                        color, 1, cv2.LINE_AA)
    return img


def draw_bev(points_velo: np.ndarray, calib: Calibration, boxes=(), x_range=DEFAULT_X_RANGE,
             z_range=DEFAULT_Z_RANGE, px_per_m: float = DEFAULT_PX_PER_M, height_range=HEIGHT_RANGE,
             legend: bool = True, point_size: int = 2) -> np.ndarray:
    """BEV picture: points coloured by height (velodyne z), boxes with heading arrows.

    Args:
        points_velo: [N, >=3] velodyne points.
        calib: frame calibration (velodyne -> camera).
        boxes: iterable of (boxes [M, 7] camera frame, RGB colour, legend label or None)
            or (boxes, colour, label, texts) with per-box texts.
        x_range, z_range: camera-frame extent in metres.
        px_per_m: resolution.
        height_range: velodyne z mapped onto the colour map.
        legend: write the labels in the top-left corner.
        point_size: side in pixels of each point's square.

    Returns:
        [H, W, 3] uint8 RGB.
    """
    img = bev_canvas(x_range, z_range, px_per_m)
    pts = np.asarray(points_velo)[:, :3]
    rect = calib.velo_to_rect_points(pts)
    draw_bev_points(img, rect, pts[:, 2], x_range, z_range, px_per_m, height_range, point_size)
    row = 16
    for entry in boxes:
        b, color, label = entry[0], entry[1], entry[2]
        texts = entry[3] if len(entry) > 3 else None
        draw_bev_boxes(img, np.asarray(b).reshape(-1, Box3D.NDIM), color, x_range, z_range, px_per_m, texts)
        if legend and label:
            cv2.putText(img, str(label), (8, row), cv2.FONT_HERSHEY_SIMPLEX, 0.5, tuple(int(c) for c in color), 1,
                        cv2.LINE_AA)
            row += 18
    return img

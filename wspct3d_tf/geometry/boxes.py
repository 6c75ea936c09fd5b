"""3D boxes in KITTI's rectified camera frame, with named indices.

The one internal box layout is `Box3D`: [..., 7] = (x, y, z, h, w, l, ry), the
bottom centre in the rectified camera frame (x right, y down, z forward), height,
width, length in metres and the yaw `ry` around the camera y axis (KITTI's
`rotation_y`: 0 means the car's length points along +x).

Corner order of `corners_3d` (camera frame, y down)::

        4 -------- 5          top face    (y = y_bottom - h)
       /|         /|
      7 -------- 6 .
      | |        | |
      . 0 -------- 1          bottom face (y = y_bottom)
      |/         |/
      3 -------- 2

    0-1 and 3-2 run along +length (object x), 0-3 along +width (object z);
    corners 0..3 are the bottom face, 4..7 the same corners on top.
"""

from __future__ import annotations

import numpy as np


class Box3D:
    """Named indices of the [..., 7] box layout."""

    X, Y, Z, H, W, L, RY = range(7)
    SIZE = slice(3, 6)
    CENTER = slice(0, 3)
    NDIM = 7


class BEV:
    """Named indices of the [..., 5] bird's-eye-view rotated rectangle (x, z, l, w, ry)."""

    X, Z, L, W, RY = range(5)


def as_boxes(boxes) -> np.ndarray:
    """Validate and return [M, 7] float64 boxes."""
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim == 1 and b.size == Box3D.NDIM:
        b = b[None]
    if b.ndim != 2 or b.shape[1] != Box3D.NDIM:
        raise ValueError(f"boxes must be [M, 7] (x, y, z, h, w, l, ry), got shape {b.shape}")
    return b


def rotation_y_matrix(ry: np.ndarray) -> np.ndarray:
    """[M] yaw -> [M, 3, 3] rotation about the camera y axis (KITTI convention)."""
    c, s = np.cos(ry), np.sin(ry)
    z, o = np.zeros_like(ry), np.ones_like(ry)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


_UNIT_CORNERS = np.array([  # object frame, fractions of (l, h, w); y up is negative
    [0.5, 0, 0.5], [0.5, 0, -0.5], [-0.5, 0, -0.5], [-0.5, 0, 0.5],
    [0.5, -1, 0.5], [0.5, -1, -0.5], [-0.5, -1, -0.5], [-0.5, -1, 0.5],
])


def corners_3d(boxes) -> np.ndarray:
    """[M, 7] boxes -> [M, 8, 3] corners in the camera frame (order in module doc)."""
    b = as_boxes(boxes)
    scale = np.stack([b[:, Box3D.L], b[:, Box3D.H], b[:, Box3D.W]], -1)  # [M, 3]
    local = _UNIT_CORNERS[None] * scale[:, None, :]  # [M, 8, 3]
    rot = rotation_y_matrix(b[:, Box3D.RY])  # [M, 3, 3]
    return np.einsum("mij,mkj->mki", rot, local) + b[:, None, Box3D.CENTER]


def boxes_to_bev(boxes) -> np.ndarray:
    """[M, 7] boxes -> [M, 5] BEV rectangles (x, z, l, w, ry)."""
    b = as_boxes(boxes)
    return b[:, [Box3D.X, Box3D.Z, Box3D.L, Box3D.W, Box3D.RY]]


def bev_corners(bev) -> np.ndarray:
    """[M, 5] BEV rectangles -> [M, 4, 2] corners (x, z), counter-clockwise in (x, z).

    Uses the same yaw convention as `corners_3d`, so the corners equal
    `corners_3d(boxes)[:, :4, [0, 2]]` (in another order).
    """
    r = np.asarray(bev, dtype=np.float64).reshape(-1, 5)
    c, s = np.cos(r[:, BEV.RY]), np.sin(r[:, BEV.RY])
    hl, hw = r[:, BEV.L] / 2, r[:, BEV.W] / 2
    # object (dx along length, dz along width) -> camera x = c*dx + s*dz, z = -s*dx + c*dz
    dx = np.stack([hl, -hl, -hl, hl], -1)  # [M, 4]
    dz = np.stack([-hw, -hw, hw, hw], -1)
    x = r[:, None, BEV.X] + c[:, None] * dx + s[:, None] * dz
    z = r[:, None, BEV.Z] - s[:, None] * dx + c[:, None] * dz
    pts = np.stack([x, z], -1)
    # make counter-clockwise (positive signed area) for polygon clipping
    area = _signed_area(pts)
    flip = area < 0
    pts[flip] = pts[flip][:, ::-1]
    return pts


def _signed_area(poly: np.ndarray) -> np.ndarray:
    x, y = poly[..., 0], poly[..., 1]
    return 0.5 * np.sum(x * np.roll(y, -1, -1) - np.roll(x, -1, -1) * y, axis=-1)


def project_boxes_to_image(boxes, P2: np.ndarray, image_shape: tuple[int, int] | None = None,
                           min_depth: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Project 3D boxes to 2D image boxes (x1, y1, x2, y2), the tight box of the 8 corners.

    Args:
        boxes: [M, 7].
        P2: [3, 4] projection.
        image_shape: (H, W) to clip to; None for no clipping.
        min_depth: corners closer than this are clamped to it, so boxes partly
            behind the camera still give a finite (clipped) box.

    Returns:
        boxes2d: [M, 4] float64.
        valid: [M] bool, False where the box is wholly behind the camera or
            (when clipping) wholly outside the image.
    """
    corners = corners_3d(boxes)  # [M, 8, 3]
    m = len(corners)
    hom = np.concatenate([corners, np.ones((m, 8, 1))], -1) @ np.asarray(P2).T  # [M, 8, 3]
    depth = hom[..., 2]
    valid = (depth > min_depth).any(axis=1)
    d = np.maximum(depth, min_depth)
    uv = hom[..., :2] / d[..., None]
    b2d = np.concatenate([uv.min(1), uv.max(1)], -1)  # [M, 4]
    if image_shape is not None:
        h, w = image_shape
        b2d[:, [0, 2]] = np.clip(b2d[:, [0, 2]], 0, w - 1)
        b2d[:, [1, 3]] = np.clip(b2d[:, [1, 3]], 0, h - 1)
        valid &= (b2d[:, 2] > b2d[:, 0]) & (b2d[:, 3] > b2d[:, 1])
    return b2d, valid


def points_in_boxes(points_rect, boxes) -> np.ndarray:
    """Which points lie inside which boxes.

    Args:
        points_rect: [N, 3] points in the rectified camera frame.
        boxes: [M, 7].

    Returns:
        [M, N] bool mask.
    """
    p = np.asarray(points_rect, dtype=np.float64).reshape(-1, 3)
    b = as_boxes(boxes)
    d = p[None, :, :] - b[:, None, Box3D.CENTER]  # [M, N, 3]
    c, s = np.cos(b[:, Box3D.RY])[:, None], np.sin(b[:, Box3D.RY])[:, None]
    # inverse yaw: object-frame length axis and width axis
    lx = c * d[..., 0] - s * d[..., 2]
    lz = s * d[..., 0] + c * d[..., 2]
    ly = d[..., 1]
    return ((np.abs(lx) <= b[:, None, Box3D.L] / 2) & (np.abs(lz) <= b[:, None, Box3D.W] / 2)
            & (ly <= 0) & (ly >= -b[:, None, Box3D.H]))


def alpha_from_rotation(rotation_y, x, z) -> np.ndarray:
    """KITTI observation angle alpha = rotation_y - atan2(x, z), wrapped to [-pi, pi)."""
    return wrap_angle(np.asarray(rotation_y) - np.arctan2(x, z))


def wrap_angle(a) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi

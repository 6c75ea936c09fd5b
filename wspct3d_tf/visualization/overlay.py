"""Image overlays (3D boxes projected through P2, 2D boxes, LiDAR points) and picture layout.

All functions take and return RGB uint8 arrays; nothing is shown on screen (headless
cv2); `save_picture` writes a file atomically.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from wspct3d_tf.data.calibration import Calibration
from wspct3d_tf.data.kitti import ObjectLabels, write_image
from wspct3d_tf.geometry.boxes import as_boxes, corners_3d
from wspct3d_tf.visualization import colors

# Box edges in the corner order of geometry.boxes (bottom 0-3, top 4-7).
BOX_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))
FRONT_FACE = (0, 1, 5, 4)  # object +x (heading) face, drawn with a cross
NEAR = 0.1  # m, edges are clipped to depth >= NEAR


def _pt(p) -> tuple[int, int]:
    return int(round(float(p[0]) * 16)), int(round(float(p[1]) * 16))


def _project(P2: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = pts @ P2[:, :3].T + P2[:, 3]  # [..., 3]
    return h[..., :2] / np.maximum(h[..., 2:3], 1e-6), h[..., 2]


def draw_boxes_on_image(img: np.ndarray, boxes, P2: np.ndarray, color=colors.GT, thickness: int = 2,
                        texts=None) -> np.ndarray:
    """Draw [M, 7] camera-frame boxes projected through P2 (edges clipped at the near plane).

    The front face (heading) carries a cross. Returns a new image.
    """
    out = np.ascontiguousarray(img).copy()
    b = as_boxes(boxes) if len(boxes) else np.zeros((0, 7))
    color = tuple(int(c) for c in color)
    corners = corners_3d(b) if len(b) else np.zeros((0, 8, 3))  # [M, 8, 3]
    edges = list(BOX_EDGES) + [(FRONT_FACE[0], FRONT_FACE[2]), (FRONT_FACE[1], FRONT_FACE[3])]
    for i in range(len(b)):
        for a, c in edges:
            p, q = corners[i, a], corners[i, c]
            if p[2] < NEAR and q[2] < NEAR:
                continue
            if p[2] < NEAR or q[2] < NEAR:  # clip to the near plane
                f = (NEAR - p[2]) / (q[2] - p[2])
                cut = p + f * (q - p)
                p, q = (cut, q) if p[2] < NEAR else (p, cut)
            uv, _ = _project(P2, np.stack([p, q]))
            if not np.isfinite(uv).all() or np.abs(uv).max() > 1e5:
                continue
            cv2.line(out, _pt(uv[0]), _pt(uv[1]), color, thickness, cv2.LINE_AA, 4)
        if texts is not None and texts[i]:
            uv, depth = _project(P2, corners[i])
            ok = depth > NEAR
            if ok.any():
                x, y = uv[ok, 0].min(), uv[ok, 1].min()
                cv2.putText(out, str(texts[i]), (int(x), int(y) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1,
                            cv2.LINE_AA)
    return out


def draw_boxes_2d(img: np.ndarray, boxes2d, color=colors.DONTCARE, thickness: int = 1, texts=None) -> np.ndarray:
    """Draw [M, 4] image boxes (x1, y1, x2, y2). Returns a new image."""
    out = np.ascontiguousarray(img).copy()
    color = tuple(int(c) for c in color)
    for i, (x1, y1, x2, y2) in enumerate(np.asarray(boxes2d, np.float64).reshape(-1, 4)):
        cv2.rectangle(out, _pt((x1, y1)), _pt((x2, y2)), color, thickness, cv2.LINE_AA, 4)
        if texts is not None and texts[i]:
            cv2.putText(out, str(texts[i]), (int(x1), int(y1) - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, color, 1,
                        cv2.LINE_AA)
    return out


def draw_points_on_image(img: np.ndarray, points_velo: np.ndarray, calib: Calibration, max_depth: float = 70.0,
                         point_size: int = 2) -> np.ndarray:
    """Project LiDAR points into the image as squares coloured by depth (near red .. far blue).

    Far points are drawn first so near ones stay on top. Returns a new image.
    """
    out = np.ascontiguousarray(img).copy()
    h, w = out.shape[:2]
    uv, depth = calib.velo_to_image(np.asarray(points_velo)[:, :3])
    ok = (depth > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    order = np.argsort(-depth[ok], kind="stable")
    px = np.floor(uv[ok][order]).astype(np.int64)
    col = colors.height_colors(max_depth - depth[ok][order], 0.0, max_depth)
    for dy in range(point_size):
        for dx in range(point_size):
            out[np.minimum(px[:, 1] + dy, h - 1), np.minimum(px[:, 0] + dx, w - 1)] = col
    return out


def fit_width(img: np.ndarray, width: int) -> np.ndarray:
    """Resize to `width` keeping the aspect ratio (area interpolation when shrinking)."""
    h, w = img.shape[:2]
    if w == width:
        return img
    interp = cv2.INTER_AREA if width < w else cv2.INTER_LINEAR
    return cv2.resize(img, (int(width), max(1, int(round(h * width / w)))), interpolation=interp)


def side_by_side(imgs, pad: int = 4, background=(0, 0, 0)) -> np.ndarray:
    """Place images left to right, top-aligned, `pad` pixels apart."""
    imgs = [np.ascontiguousarray(i) for i in imgs]
    h = max(i.shape[0] for i in imgs)
    w = sum(i.shape[1] for i in imgs) + pad * (len(imgs) - 1)
    out = np.full((h, w, 3), background, np.uint8)
    x = 0
    for i in imgs:
        out[:i.shape[0], x:x + i.shape[1]] = i
        x += i.shape[1] + pad
    return out


def stack_vertical(imgs, pad: int = 4, background=(0, 0, 0)) -> np.ndarray:
    """Place images top to bottom, horizontally centred, `pad` pixels apart."""
    imgs = [np.ascontiguousarray(i) for i in imgs]
    w = max(i.shape[1] for i in imgs)
    h = sum(i.shape[0] for i in imgs) + pad * (len(imgs) - 1)
    out = np.full((h, w, 3), background, np.uint8)
    y = 0
    for i in imgs:
        x = (w - i.shape[1]) // 2
        out[y:y + i.shape[0], x:x + i.shape[1]] = i
        y += i.shape[0] + pad
    return out


def frame_picture(points_velo: np.ndarray, image: np.ndarray, calib: Calibration,
                  labels: ObjectLabels | None = None, extra_boxes=(), width: int | None = None,
                  x_range=(-40.0, 40.0), z_range=(0.0, 70.0), px_per_m: float = 8.0,
                  points_on_image: bool = False) -> np.ndarray:
    """The camera image with projected 3D boxes above a BEV of the points with the same boxes.

    Args:
        points_velo: [N, >=3] velodyne points.
        image: [H, W, 3] RGB camera image.
        calib: calibration.
        labels: ground truth drawn in class colours (DontCare as grey 2D boxes), or None.
        extra_boxes: more (boxes [M, 7], colour, legend label) entries, e.g. detections.
        width: output width (the image is resized to it; default the image width).
        x_range, z_range, px_per_m: BEV extent and resolution.
        points_on_image: also project the LiDAR points into the image.

    Returns:
        [H', W', 3] uint8 RGB.
    """
    from wspct3d_tf.visualization.bev import draw_bev

    top = draw_points_on_image(image, points_velo, calib) if points_on_image else image.copy()
    bev_entries = []
    if labels is not None and len(labels):
        care = labels.type != "DontCare"
        top = draw_boxes_2d(top, labels.bbox[~care], colors.DONTCARE)
        for name in sorted(set(labels.type[care])):
            sel = labels.select(labels.type == name)
            color = colors.class_color(name)
            top = draw_boxes_on_image(top, sel.boxes3d(), calib.P2, color)
            bev_entries.append((sel.boxes3d(), color, f"{name} ({len(sel)})"))
    for entry in extra_boxes:
        top = draw_boxes_on_image(top, entry[0], calib.P2, entry[1])
        bev_entries.append(entry)
    bev = draw_bev(points_velo, calib, bev_entries, x_range, z_range, px_per_m)
    width = width or image.shape[1]
    top = fit_width(top, width)
    if bev.shape[1] > width:
        bev = fit_width(bev, width)
    return stack_vertical([top, bev])


def save_picture(path: str | Path, img: np.ndarray, color_bits: int = 8) -> Path:
    """Write an RGB picture atomically (format from the suffix).

    Args:
        color_bits: keep this many bits per channel (fewer bits -> much smaller PNGs).
    """
    arr = np.asarray(img, np.uint8)
    if not 1 <= color_bits <= 8:
        raise ValueError(f"color_bits must be in 1..8, got {color_bits}")
    if color_bits < 8:
        mask = np.uint8((0xFF << (8 - color_bits)) & 0xFF)
        arr = (arr & mask) | np.uint8((0xFF >> color_bits) // 2 + 1)  # centre of each kept bin
    write_image(path, arr)
    return Path(path)

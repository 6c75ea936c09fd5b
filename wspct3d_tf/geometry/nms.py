"""Greedy non-maximum suppression: image boxes and rotated bird's-eye-view boxes.

Greedy NMS (the definition `tf.image.non_max_suppression` implements): visit boxes by
decreasing score (ties: lower index first), keep a box unless its IoU with an already kept box
is strictly greater than `iou_threshold`, stop after `max_output` kept boxes.

The numpy versions compute the [N, N] IoU matrix once (vectorised; for more than
`MATRIX_MAX_BOXES` boxes one IoU row per kept box instead, so memory stays O(N)) and then walk
the score order with vectorised row operations: no Python loop over box pairs. `nms_2d_tf` is the graph version for
`tf.data` / `tf.function` code.
"""

from __future__ import annotations

import numpy as np

from wspct3d_tf.geometry.boxes import Box3D
from wspct3d_tf.geometry.iou import iou_2d, rotated_iou_bev


MATRIX_MAX_BOXES = 2048  # above this, IoU rows are computed per kept box (memory O(N), not O(N^2))


def _greedy(iou_rows, n: int, scores: np.ndarray, iou_threshold: float, max_output: int | None,
            score_threshold: float | None) -> np.ndarray:
    """Greedy walk by decreasing score -> kept indices [K] int64.

    Args:
        iou_rows: callable(index array [R]) -> [R, N] IoU of those boxes with all boxes.
        n: number of boxes N.
    """
    order = np.argsort(-scores, kind="stable")                 # [N] best first, ties by index
    if score_threshold is not None:
        order = order[scores[order] > score_threshold]
    limit = n if max_output is None else int(max_output)
    full = iou_rows(np.arange(n)) if n <= MATRIX_MAX_BOXES else None  # [N, N] when small
    suppressed = np.zeros(n, dtype=bool)
    keep = []
    for i in order:
        if len(keep) >= limit:
            break
        if suppressed[i]:
            continue
        keep.append(i)
        row = full[i] if full is not None else iou_rows(np.array([i]))[0]
        suppressed |= row > iou_threshold
    return np.asarray(keep, dtype=np.int64)


def _check(boxes: np.ndarray, scores, width: tuple[int, ...], name: str) -> tuple[np.ndarray, np.ndarray]:
    b = np.asarray(boxes, dtype=np.float64)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if b.ndim != 2 or b.shape[1] not in width:
        raise ValueError(f"{name}: boxes must be [N, {' or '.join(map(str, width))}], got shape {b.shape}")
    if len(s) != len(b):
        raise ValueError(f"{name}: {len(b)} boxes but {len(s)} scores")
    return b, s


def nms_2d(boxes, scores, iou_threshold: float, max_output: int | None = None,
           score_threshold: float | None = None) -> np.ndarray:
    """Greedy NMS of image boxes.

    Args:
        boxes: [N, 4] (x1, y1, x2, y2).
        scores: [N].
        iou_threshold: suppress boxes whose IoU with a kept box is > this.
        max_output: keep at most this many (None: no limit).
        score_threshold: drop boxes with score <= this first (None: keep all).

    Returns:
        [K] int64 indices into `boxes`, by decreasing score.
    """
    b, s = _check(boxes, scores, (4,), "nms_2d")
    if len(b) == 0:
        return np.zeros((0,), np.int64)
    return _greedy(lambda idx: iou_2d(b[idx], b), len(b), s, iou_threshold, max_output, score_threshold)


def nms_bev(boxes, scores, iou_threshold: float, max_output: int | None = None,
            score_threshold: float | None = None) -> np.ndarray:
    """Greedy NMS of rotated bird's-eye-view boxes (exact rotated IoU).

    Args:
        boxes: [N, 5] BEV rectangles (x, z, l, w, ry) or [N, 7] 3D boxes (x, y, z, h, w, l, ry).
        scores: [N].
        iou_threshold: suppress boxes whose BEV IoU with a kept box is > this.
        max_output: keep at most this many (None: no limit).
        score_threshold: drop boxes with score <= this first (None: keep all).

    Returns:
        [K] int64 indices into `boxes`, by decreasing score.
    """
    b, s = _check(boxes, scores, (5, 7), "nms_bev")
    if b.shape[1] == Box3D.NDIM:
        b = b[:, [Box3D.X, Box3D.Z, Box3D.L, Box3D.W, Box3D.RY]]
    if len(b) == 0:
        return np.zeros((0,), np.int64)
    return _greedy(lambda idx: rotated_iou_bev(b[idx], b), len(b), s, iou_threshold, max_output,
                   score_threshold)


def nms_2d_tf(boxes, scores, iou_threshold: float, max_output: int):
    """Graph-compatible greedy NMS of image boxes (`tf.image.non_max_suppression`).

    Args:
        boxes: [N, 4] (x1, y1, x2, y2) tensor.
        scores: [N] tensor.
        iou_threshold: suppress boxes whose IoU with a kept box is > this.
        max_output: keep at most this many.

    Returns:
        [K] int32 tensor of kept indices, by decreasing score.
    """
    import tensorflow as tf  # Keras has no NMS op

    boxes = tf.convert_to_tensor(boxes, tf.float32)
    # TF takes (y1, x1, y2, x2); IoU is symmetric in the axes, but keep the documented layout.
    yx = tf.gather(boxes, [1, 0, 3, 2], axis=1)
    return tf.image.non_max_suppression(yx, tf.convert_to_tensor(scores, tf.float32), max_output,
                                        iou_threshold=iou_threshold)

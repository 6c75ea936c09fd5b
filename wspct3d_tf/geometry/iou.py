"""Box overlaps: axis-aligned 2D IoU, rotated bird's-eye-view IoU and 3D IoU (vectorised numpy).

Conventions follow the official KITTI devkit (`evaluate_object_3d_offline.cpp`):

- 2D image boxes are (x1, y1, x2, y2) and areas are `(x2 - x1) * (y2 - y1)` (no "+1").
- BEV rectangles are (x, z, l, w, ry) (`geometry.boxes.BEV`); the devkit's `toPolygon` builds
  the same rectangle as `geometry.boxes.bev_corners`.
- 3D boxes are (x, y, z, h, w, l, ry) (`geometry.boxes.Box3D`), y the bottom face in the camera
  frame (y down), so a box spans [y - h, y] vertically; 3D IoU is the BEV intersection area times
  the vertical overlap over the union volume.

`criterion` selects the denominator, as the devkit's integer argument does:
"union" (-1, IoU), "a" (0, area of the first box: DontCare regions use it) or "b" (1).

Dense functions return [M, N] matrices; `*_pairs` functions take [N] aligned pairs (for losses
and the evaluator's sparse candidate pairs). Rotated intersections are exact: the rectangle of `a`
is clipped by the four edges of `b` with a Sutherland-Hodgman pass vectorised over all pairs at
once (fixed capacity of 8 vertices, since clipping a convex k-gon by a half-plane adds at most one
vertex). Dense matrices are built from a cheap circumscribed-circle test first, so only pairs that
can overlap are clipped, in chunks that bound memory.
"""

from __future__ import annotations

import numpy as np

from wspct3d_tf.geometry.boxes import BEV, Box3D, bev_corners

_CRITERIA = ("union", "a", "b")
_MAX_VERTS = 8          # 4 + one per clip edge: capacity of the clipped polygon
_INSIDE_EPS = 1e-12     # relative tolerance of the half-plane test (numerical, ours)
PAIR_CHUNK = 1 << 18    # pairs clipped per batch: 262k pairs x 16 candidates ~ 34 MB per array
DENSE_CHUNK = 1 << 22   # entries of an [M, N] block tested at once (~32 MB per float64 array)


def _check_criterion(criterion: str) -> None:
    if criterion not in _CRITERIA:
        raise ValueError(f"criterion must be one of {_CRITERIA}, got {criterion!r}")


def _as2d(x, width: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 1 and a.size == width:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{name} must be [N, {width}], got shape {a.shape}")
    return a


def _ratio(inter: np.ndarray, area_a: np.ndarray, area_b: np.ndarray, criterion: str) -> np.ndarray:
    """inter / denominator with 0 where the denominator is not positive."""
    if criterion == "union":
        den = area_a + area_b - inter
    elif criterion == "a":
        den = np.broadcast_to(area_a, inter.shape)
    else:
        den = np.broadcast_to(area_b, inter.shape)
    out = np.zeros(np.broadcast_shapes(inter.shape, den.shape))
    np.divide(inter, den, out=out, where=den > 0)
    return out


# --------------------------------------------------------------------------- 2D

def iou_2d(a, b, criterion: str = "union") -> np.ndarray:
    """Axis-aligned overlap of image boxes, KITTI devkit `imageBoxOverlap`.

    Args:
        a: [M, 4] boxes (x1, y1, x2, y2).
        b: [N, 4] boxes.
        criterion: "union" (IoU), "a" (intersection / area of a) or "b".

    Returns:
        [M, N] float64 in [0, 1]; 0 where boxes do not overlap (w <= 0 or h <= 0).
    """
    _check_criterion(criterion)
    a, b = _as2d(a, 4, "a"), _as2d(b, 4, "b")
    out = np.zeros((len(a), len(b)))
    rows = max(1, DENSE_CHUNK // max(len(b), 1))
    for s in range(0, len(a), rows):
        out[s:s + rows] = _iou_2d_block(a[s:s + rows, None, :], b[None, :, :], criterion)
    return out


def iou_2d_pairs(a, b, criterion: str = "union") -> np.ndarray:
    """Overlap of aligned pairs: a[i] with b[i]. a, b: [N, 4] -> [N]."""
    _check_criterion(criterion)
    a, b = _as2d(a, 4, "a"), _as2d(b, 4, "b")
    if a.shape != b.shape:
        raise ValueError(f"pairs need equal shapes, got {a.shape} and {b.shape}")
    return _iou_2d_block(a, b, criterion)


def _iou_2d_block(a: np.ndarray, b: np.ndarray, criterion: str) -> np.ndarray:
    w = np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0])  # [..]
    h = np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1])
    inter = np.where((w > 0) & (h > 0), w * h, 0.0)
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return _ratio(inter, area_a, area_b, criterion)


# --------------------------------------------------------------------------- rotated BEV

def _clipped_area(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: area of convex polygons clipped by convex counter-clockwise quadrilaterals.

    Polygons are kept as [P, 8] x and z arrays with a vertex count; slots past the count repeat
    vertex 0, which adds nothing to the shoelace area. Each clip edge keeps, per polygon edge
    (cur -> nxt), the crossing point when the edge crosses the line and `nxt` when it is inside,
    then packs the survivors to the front (cumulative-sum positions).

    Args:
        subject: [P, 4, 2] counter-clockwise corners.
        clip: [P, 4, 2] counter-clockwise corners.

    Returns:
        [P] intersection areas.
    """
    p = len(subject)
    xs = np.empty((p, _MAX_VERTS))
    zs = np.empty((p, _MAX_VERTS))
    xs[:, :4], zs[:, :4] = subject[..., 0], subject[..., 1]
    xs[:, 4:], zs[:, 4:] = subject[:, :1, 0], subject[:, :1, 1]
    count = np.full(p, 4)
    slot = np.arange(_MAX_VERTS)
    scale = np.abs(clip).max(axis=(1, 2)) + np.abs(subject).max(axis=(1, 2)) + 1.0  # [P]
    eps = (_INSIDE_EPS * scale * scale)[:, None]          # cross products scale with length^2
    for e in range(4):
        ex0, ez0 = clip[:, e, 0:1], clip[:, e, 1:2]       # [P, 1]
        edx = clip[:, (e + 1) % 4, 0:1] - ex0
        edz = clip[:, (e + 1) % 4, 1:2] - ez0
        nx, nz = np.roll(xs, -1, axis=1), np.roll(zs, -1, axis=1)  # slot count-1 -> slot count = vertex 0
        d = edx * (zs - ez0) - edz * (xs - ex0)           # [P, 8] > 0: left of the edge (inside)
        dn = np.roll(d, -1, axis=1)
        live = slot < count[:, None]
        in_cur, in_nxt = d >= -eps, dn >= -eps
        den = d - dn
        t = np.clip(np.divide(d, den, out=np.zeros_like(den), where=den != 0), 0.0, 1.0)
        mask = np.empty((p, 2 * _MAX_VERTS), bool)        # per slot: [crossing, nxt]
        mask[:, 0::2] = live & (in_cur != in_nxt)
        mask[:, 1::2] = live & in_nxt
        cx = np.empty((p, 2 * _MAX_VERTS))
        cz = np.empty((p, 2 * _MAX_VERTS))
        cx[:, 0::2], cx[:, 1::2] = xs + t * (nx - xs), nx
        cz[:, 0::2], cz[:, 1::2] = zs + t * (nz - zs), nz
        pos = np.cumsum(mask, axis=1) - 1
        r, c = np.nonzero(mask & (pos < _MAX_VERTS))
        count = np.minimum(mask.sum(axis=1), _MAX_VERTS)
        xs = np.zeros((p, _MAX_VERTS))
        zs = np.zeros((p, _MAX_VERTS))
        xs[r, pos[r, c]] = cx[r, c]
        zs[r, pos[r, c]] = cz[r, c]
        pad = slot >= count[:, None]
        xs = np.where(pad, xs[:, :1], xs)
        zs = np.where(pad, zs[:, :1], zs)
    area = 0.5 * np.sum(xs * np.roll(zs, -1, axis=1) - np.roll(xs, -1, axis=1) * zs, axis=1)
    return np.where(count >= 3, np.abs(area), 0.0)


def bev_intersection_pairs(a, b) -> np.ndarray:
    """Exact intersection area of aligned rotated rectangles.

    Args:
        a: [N, 5] BEV rectangles (x, z, l, w, ry).
        b: [N, 5].

    Returns:
        [N] float64 intersection areas.
    """
    a, b = _as2d(a, 5, "a"), _as2d(b, 5, "b")
    if a.shape != b.shape:
        raise ValueError(f"pairs need equal shapes, got {a.shape} and {b.shape}")
    out = np.zeros(len(a))
    for s in range(0, len(a), PAIR_CHUNK):
        ca, cb = bev_corners(a[s:s + PAIR_CHUNK]), bev_corners(b[s:s + PAIR_CHUNK])  # [P, 4, 2]
        out[s:s + PAIR_CHUNK] = _clipped_area(ca, cb)
    return out


def _may_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[M, 5] x [N, 5] -> [M, N] bool: circumscribed circles intersect (a superset of overlaps)."""
    ra = 0.5 * np.hypot(a[:, BEV.L], a[:, BEV.W])
    rb = 0.5 * np.hypot(b[:, BEV.L], b[:, BEV.W])
    dx = a[:, None, BEV.X] - b[None, :, BEV.X]
    dz = a[:, None, BEV.Z] - b[None, :, BEV.Z]
    return dx * dx + dz * dz <= (ra[:, None] + rb[None, :]) ** 2 * (1 + 1e-9)


def _bev_intersection_dense(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros((len(a), len(b)))
    rows = max(1, DENSE_CHUNK // max(len(b), 1))
    for s in range(0, len(a), rows):
        blk = a[s:s + rows]
        ii, jj = np.nonzero(_may_overlap(blk, b))
        if len(ii):
            out[s + ii, jj] = bev_intersection_pairs(blk[ii], b[jj])
    return out


def rotated_iou_bev(a, b, criterion: str = "union") -> np.ndarray:
    """Rotated bird's-eye-view overlap, KITTI devkit `groundBoxOverlap`.

    Args:
        a: [M, 5] BEV rectangles (x, z, l, w, ry), see `geometry.boxes.BEV`.
        b: [N, 5].
        criterion: "union" (IoU), "a" or "b".

    Returns:
        [M, N] float64 in [0, 1].
    """
    _check_criterion(criterion)
    a, b = _as2d(a, 5, "a"), _as2d(b, 5, "b")
    inter = _bev_intersection_dense(a, b)
    area_a = (a[:, BEV.L] * a[:, BEV.W])[:, None]
    area_b = (b[:, BEV.L] * b[:, BEV.W])[None, :]
    return _ratio(inter, area_a, area_b, criterion)


def rotated_iou_bev_pairs(a, b, criterion: str = "union") -> np.ndarray:
    """Rotated BEV overlap of aligned pairs. a, b: [N, 5] -> [N]."""
    _check_criterion(criterion)
    a, b = _as2d(a, 5, "a"), _as2d(b, 5, "b")
    inter = bev_intersection_pairs(a, b)
    return _ratio(inter, a[:, BEV.L] * a[:, BEV.W], b[:, BEV.L] * b[:, BEV.W], criterion)


# --------------------------------------------------------------------------- 3D

_BEV_OF_BOX = [Box3D.X, Box3D.Z, Box3D.L, Box3D.W, Box3D.RY]


def vertical_overlap(a, b) -> np.ndarray:
    """Height overlap of boxes spanning [y - h, y] (camera y down); broadcasts. -> >= 0."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    top = np.maximum(a[..., Box3D.Y] - a[..., Box3D.H], b[..., Box3D.Y] - b[..., Box3D.H])
    bottom = np.minimum(a[..., Box3D.Y], b[..., Box3D.Y])
    return np.maximum(bottom - top, 0.0)


def iou_3d(a, b, criterion: str = "union") -> np.ndarray:
    """3D overlap, KITTI devkit `box3DOverlap`: BEV intersection x vertical overlap.

    Args:
        a: [M, 7] boxes (x, y, z, h, w, l, ry), see `geometry.boxes.Box3D`.
        b: [N, 7].
        criterion: "union" (IoU), "a" or "b".

    Returns:
        [M, N] float64 in [0, 1].
    """
    _check_criterion(criterion)
    a, b = _as2d(a, 7, "a"), _as2d(b, 7, "b")
    inter = _bev_intersection_dense(a[:, _BEV_OF_BOX], b[:, _BEV_OF_BOX])
    inter = inter * vertical_overlap(a[:, None, :], b[None, :, :])  # [M, N]
    vol_a = np.prod(a[:, Box3D.SIZE], axis=1)[:, None]
    vol_b = np.prod(b[:, Box3D.SIZE], axis=1)[None, :]
    return _ratio(inter, vol_a, vol_b, criterion)


def iou_3d_pairs(a, b, criterion: str = "union") -> np.ndarray:
    """3D overlap of aligned pairs. a, b: [N, 7] -> [N]."""
    _check_criterion(criterion)
    a, b = _as2d(a, 7, "a"), _as2d(b, 7, "b")
    inter = bev_intersection_pairs(a[:, _BEV_OF_BOX], b[:, _BEV_OF_BOX]) * vertical_overlap(a, b)
    return _ratio(inter, np.prod(a[:, Box3D.SIZE], axis=1), np.prod(b[:, Box3D.SIZE], axis=1), criterion)

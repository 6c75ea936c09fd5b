"""Front-view crops of boxes, density D_c, point alignment and rotation alignment.

All functions are vectorised over boxes: a box's front-view crop is a fixed
S x S nearest-neighbour resample of the XYZ map inside the box's map rectangle,
so every box has the same number of crop points ([P, S*S, 3]) and no Python loop
runs over boxes or points.

Box-local coordinates (camera frame, geometry.boxes.Box3D layout)::

    u = along the length axis   (camera (x, z) direction ( cos ry, -sin ry))
    v = along the width axis    (camera (x, z) direction ( sin ry,  cos ry))
    t = height above the box bottom (camera -y)

The same inverse-yaw formula as `geometry.boxes.points_in_boxes`.
"""

from __future__ import annotations

import numpy as np

from wspct3d_tf.config import XYZMapConfig
from wspct3d_tf.geometry.boxes import Box3D
from wspct3d_tf.proposals.xyz_map import affine, extrapolated_mask, map_coords, xyz_channel_indices


# --------------------------------------------------------------------------- per-frame map data

class FrameMap:
    """Per-frame data that every crop reads: camera-frame XYZ, range and normals of the map.

    Args:
        xyz_map: [H, W, C] XYZ map (velodyne x, y, z channels per `map_cfg`).
        calib: `Calibration` of the frame.
        map_cfg: map geometry.
        normal_col_offset: column offset of the central differences for normals.
        normal_max_jump: m; longer row tangents are silhouettes, not faces.

    Attributes:
        xyz_cam: [H * W, 3] float32 camera-frame point of each cell.
        valid: [H * W] bool, the cell holds a real or interpolated point (see xyz_map.extrapolated_mask).
        normal_angle: [H * W] float32 BEV angle atan2(n_z, n_x) of the surface normal.
        normal_valid: [H * W] bool, the cell has a BEV surface normal.
        normal_cos4, normal_sin4: [H * W] float32 cos / sin of 4 x normal_angle.
    """

    def __init__(self, xyz_map: np.ndarray, calib, map_cfg: XYZMapConfig, normal_col_offset: int = 2,
                 normal_max_jump: float = 1.0):
        self.cfg = map_cfg
        self.calib = calib
        h, w = xyz_map.shape[:2]
        self.shape = (h, w)
        velo = xyz_map[..., xyz_channel_indices(map_cfg)].reshape(-1, 3).astype(np.float64)  # [HW, 3]
        # a cell holds a point unless its column is empty or dense fill copied it past a column end
        self.valid = np.any(velo != 0, axis=1) & ~extrapolated_mask(xyz_map).reshape(-1)
        self.xyz_cam = affine(velo, calib.velo_to_rect).astype(np.float32)  # [HW, 3]
        self.xyz_cam[~self.valid] = np.nan  # never inside any box
        self.x, self.y, self.z = (np.ascontiguousarray(self.xyz_cam[:, i]) for i in range(3))  # [HW] each
        self.normal_angle, self.normal_valid = surface_normals(
            self.xyz_cam.reshape(h, w, 3), normal_col_offset, normal_max_jump)
        self.normal_cos4 = np.cos(4 * self.normal_angle).astype(np.float32)  # for circular means mod pi/2
        self.normal_sin4 = np.sin(4 * self.normal_angle).astype(np.float32)


def surface_normals(xyz_cam: np.ndarray, col_offset: int = 2, max_jump: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Bird's-eye-view surface normals of a front-view map (for VS3D rotation_align).

    A scan line (a map row) crossing a vertical face traces that face's outline in
    BEV, so the face normal is the row tangent turned by 90 degrees. The tangent is
    the central difference over +-`col_offset` columns; it is not a normal where it is
    a depth jump (longer than `max_jump`, an object's silhouette), zero (duplicated
    filled cells) or undefined (empty cells). Rows give no help here: at 40 m one
    row spans 0.3 m vertically, so vertical differences mix car, road and background.

    Args:
        xyz_cam: [H, W, 3] camera-frame points (NaN where empty).
        col_offset: half-width of the column difference.
        max_jump: m; longer tangents are silhouettes.

    Returns:
        angle: [H * W] float32 BEV normal angle atan2(n_z, n_x) (defined mod pi).
        valid: [H * W] bool, a normal exists.
    """
    p = np.asarray(xyz_cam, np.float32)
    k = max(int(col_offset), 1)
    dx = np.full(p.shape[:2], np.nan, np.float32)
    dz = np.full(p.shape[:2], np.nan, np.float32)
    dx[:, k:-k] = p[:, 2 * k:, 0] - p[:, :-2 * k, 0]  # [H, W]
    dz[:, k:-k] = p[:, 2 * k:, 2] - p[:, :-2 * k, 2]
    length = np.hypot(dx, dz)
    with np.errstate(invalid="ignore"):
        valid = (length > 1e-3) & (length < max_jump)  # NaN compares False
    angle = np.arctan2(dx, -dz)  # tangent (dx, dz) turned by 90 deg: normal (-dz, dx) -> atan2(dx, -dz)
    angle = np.where(valid, angle, 0.0).astype(np.float32)
    return angle.reshape(-1), valid.reshape(-1)


# --------------------------------------------------------------------------- crops

def box_corners(boxes: np.ndarray) -> np.ndarray:
    """[P, 7] -> [P, 8, 3] corners, the set of `geometry.boxes.corners_3d` (order not kept).

    Plain broadcasting instead of corners_3d's batched 3 x 3 products: this runs a few
    times per frame on ~2000 boxes.
    """
    b = np.asarray(boxes, np.float64)
    c, s = np.cos(b[:, Box3D.RY])[:, None], np.sin(b[:, Box3D.RY])[:, None]
    du = b[:, Box3D.L, None] / 2 * np.array([1.0, 1.0, -1.0, -1.0])  # [P, 4] along length
    dv = b[:, Box3D.W, None] / 2 * np.array([1.0, -1.0, -1.0, 1.0])  # along width
    x = b[:, Box3D.X, None] + c * du + s * dv  # inverse of u = c dx - s dz, v = s dx + c dz
    z = b[:, Box3D.Z, None] - s * du + c * dv
    y0 = np.broadcast_to(b[:, Box3D.Y, None], x.shape)
    y1 = y0 - b[:, Box3D.H, None]
    bottom = np.stack([x, y0, z], -1)
    top = np.stack([x, y1, z], -1)
    return np.concatenate([bottom, top], 1)


def map_rects(boxes: np.ndarray, calib, cfg: XYZMapConfig) -> np.ndarray:
    """[P, 7] boxes -> [P, 4] continuous map rectangles (r1, c1, r2, c2), clipped to the map."""
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    if len(b) == 0:
        return np.zeros((0, 4))
    rows, cols = map_coords(affine(box_corners(b).reshape(-1, 3), calib.rect_to_velo), cfg)
    rows, cols = rows.reshape(-1, 8), cols.reshape(-1, 8)  # [P, 8]
    r = np.stack([rows.min(1), cols.min(1), rows.max(1), cols.max(1)], -1)
    r[:, [0, 2]] = r[:, [0, 2]].clip(0, cfg.height)
    r[:, [1, 3]] = r[:, [1, 3]].clip(0, cfg.width)
    return r


def patch_indices(rects: np.ndarray, size: int, shape: tuple[int, int]) -> np.ndarray:
    """Flat map indices of an S x S nearest-neighbour resample of each rectangle.

    Args:
        rects: [P, 4] continuous (r1, c1, r2, c2).
        size: S.
        shape: (H, W) of the map.

    Returns:
        [P, S * S] int64 flat cell indices (row-major within the patch).
    """
    h, w = shape
    f = (np.arange(size) + 0.5) / size  # [S] sample positions in the rectangle
    r = rects[:, 0:1] + f[None] * (rects[:, 2:3] - rects[:, 0:1])  # [P, S]
    c = rects[:, 1:2] + f[None] * (rects[:, 3:4] - rects[:, 1:2])
    ri = np.floor(r).astype(np.int64).clip(0, h - 1)
    ci = np.floor(c).astype(np.int64).clip(0, w - 1)
    return (ri[:, :, None] * w + ci[:, None, :]).reshape(len(rects), -1)


def to_local(x: np.ndarray, y: np.ndarray, z: np.ndarray, boxes: np.ndarray):
    """Camera points [P, K] (x, y, z) -> box-local (u, v, t), each [P, K] (module doc)."""
    b = np.asarray(boxes, np.float64)
    dx = x - b[:, Box3D.X, None].astype(np.float32)  # [P, K]
    dz = z - b[:, Box3D.Z, None].astype(np.float32)
    c = np.cos(b[:, Box3D.RY])[:, None].astype(np.float32)
    s = np.sin(b[:, Box3D.RY])[:, None].astype(np.float32)
    return c * dx - s * dz, s * dx + c * dz, b[:, Box3D.Y, None].astype(np.float32) - y


def inside_box(local, boxes: np.ndarray, ground_margin: float,
               scale_lw: float = 1.0, scale_h: float = 1.0) -> np.ndarray:
    """Local (u, v, t) [P, K] each -> [P, K] bool inside the box, above `ground_margin`.

    `scale_lw` scales length and width about the centre, `scale_h` the height up
    from the bottom (the bottom stays on the road), for the wholeness check.
    NaN points (empty cells) are never inside.
    """
    u, v, t = local
    b = np.asarray(boxes, np.float64)
    hl = (b[:, Box3D.L] * scale_lw / 2)[:, None].astype(np.float32)
    hw = (b[:, Box3D.W] * scale_lw / 2)[:, None].astype(np.float32)
    top = (b[:, Box3D.H] * scale_h)[:, None].astype(np.float32)
    return (np.abs(u) <= hl) & (np.abs(v) <= hw) & (t >= np.float32(ground_margin)) & (t <= top)


def crop(frame: FrameMap, boxes: np.ndarray, size: int, rects: np.ndarray | None = None):
    """Front-view crop of each box.

    Returns:
        idx: [P, S * S] flat map indices.
        local: (u, v, t), each [P, S * S]: crop points in each box's local frame.
    """
    if rects is None:
        rects = map_rects(boxes, frame.calib, frame.cfg)
    idx = patch_indices(rects, size, frame.shape)
    return idx, to_local(frame.x[idx], frame.y[idx], frame.z[idx], boxes)


# --------------------------------------------------------------------------- density

def density(frame: FrameMap, boxes: np.ndarray, patch_size: int, ground_margin: float) -> np.ndarray:
    """Normalised point-cloud density D_c (paper "Anchor selection alignment").

    The fraction of the cells of the box's S x S front-view patch whose point lies
    inside the box (and more than `ground_margin` above its bottom, so road points
    under the box do not count). Independent of distance since the patch is resampled.

    Args:
        frame: per-frame map data.
        boxes: [P, 7].
        patch_size: S (VS3D: 32).
        ground_margin: m.

    Returns:
        [P] float32 in [0, 1].
    """
    if len(boxes) == 0:
        return np.zeros((0,), np.float32)
    _, local = crop(frame, boxes, patch_size)
    inside = inside_box(local, boxes, ground_margin)
    return (np.count_nonzero(inside, axis=1) / inside.shape[1]).astype(np.float32)


def density_and_fit(frame: FrameMap, boxes: np.ndarray, patch_size: int, ground_margin: float,
                    face_tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """D_c (see `density`) and the face fit of each box, from one front-view crop.

    Face fit (ours, used to rank proposals): the fraction of the points inside the box
    that lie within `face_tolerance` of one of its two sensor-facing faces. LiDAR sees
    only an object's near surfaces, so a well-placed box has its points on its near
    faces; a box shifted into the object has them inside.

    Returns:
        density: [P] float32 D_c.
        fit: [P] float32 in [0, 1] (0 where the box holds no point).
    """
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    if len(b) == 0:
        return np.zeros((0,), np.float32), np.zeros((0,), np.float32)
    _, local = crop(frame, b, patch_size)
    inside = inside_box(local, b, ground_margin)  # [P, K]
    n_in = np.count_nonzero(inside, axis=1)
    c, s = np.cos(b[:, Box3D.RY]), np.sin(b[:, Box3D.RY])
    near_u = np.where(-(c * b[:, Box3D.X] - s * b[:, Box3D.Z]) < 0, -0.5, 0.5) * b[:, Box3D.L]  # near face u
    near_v = np.where(-(s * b[:, Box3D.X] + c * b[:, Box3D.Z]) < 0, -0.5, 0.5) * b[:, Box3D.W]
    tol = np.float32(face_tolerance)
    on_face = ((np.abs(local[0] - near_u[:, None].astype(np.float32)) < tol)
               | (np.abs(local[1] - near_v[:, None].astype(np.float32)) < tol))
    fit = np.count_nonzero(inside & on_face, axis=1) / np.maximum(n_in, 1)
    return (n_in / inside.shape[1]).astype(np.float32), fit.astype(np.float32)


def wholeness_ratio(frame: FrameMap, boxes: np.ndarray, patch_size: int, ground_margin: float,
                    epsilon: float) -> np.ndarray:
    """Points in the (1 + epsilon)-enlarged box over points in the box (paper "wholly identified").

    Both counts come from the same crop (the enlarged box's rectangle), so they are
    proportional to point counts. Length and width grow about the centre, height
    upwards from the road.

    Returns:
        [P] float32 ratio >= 1 (inf where the box holds no point).
    """
    if len(boxes) == 0:
        return np.zeros((0,), np.float32)
    big = np.array(boxes, np.float64)
    big[:, Box3D.SIZE] *= 1.0 + epsilon
    _, local = crop(frame, boxes, patch_size, rects=map_rects(big, frame.calib, frame.cfg))
    n_in = np.count_nonzero(inside_box(local, boxes, ground_margin), axis=1)
    n_big = np.count_nonzero(inside_box(local, boxes, ground_margin, 1.0 + epsilon, 1.0 + epsilon), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(n_in > 0, n_big / np.maximum(n_in, 1), np.inf).astype(np.float32)


# --------------------------------------------------------------------------- point alignment

def point_alignment(frame: FrameMap, boxes: np.ndarray, plane: np.ndarray, patch_size: int,
                    ground_margin: float, search_margin: float) -> np.ndarray:
    """Shift boxes so their sensor-facing faces meet the object's points (VS3D points_alignment).

    Crop points above the road, below the box top and within the footprint grown by
    `search_margin` on every side are the object's candidates (the front-view crop
    also sees the points in front of the box, so a box that sits too far back is
    pulled forward). Along each of the length and width axes the box moves so that
    its face nearer the sensor meets the extreme candidate on that side. Axes with no
    candidate stay put. The bottom is then put back on the road plane.

    Args:
        frame: per-frame map data.
        boxes: [P, 7].
        plane: [4] ground plane (camera frame).
        patch_size: S of the crop.
        ground_margin: m above the bottom below which points are road.
        search_margin: m the footprint grows by when collecting candidates.

    Returns:
        [P, 7] float64 aligned boxes (same size and rotation).
    """
    from wspct3d_tf.proposals.plane import plane_height_at

    b = np.array(boxes, np.float64).reshape(-1, 7)
    if len(b) == 0:
        return b
    grown = b.copy()
    grown[:, Box3D.L] += 2 * search_margin
    grown[:, Box3D.W] += 2 * search_margin
    _, local = crop(frame, b, patch_size, rects=map_rects(grown, frame.calib, frame.cfg))
    cand = inside_box(local, grown, ground_margin)  # [P, K], tops are equal (h unchanged)
    c, s = np.cos(b[:, Box3D.RY]), np.sin(b[:, Box3D.RY])
    # the sensor (camera origin) in box-local coordinates decides which face is nearer
    sensor_u = -(c * b[:, Box3D.X] - s * b[:, Box3D.Z])
    sensor_v = -(s * b[:, Box3D.X] + c * b[:, Box3D.Z])
    any_cand = cand.any(1)
    shift = []
    for axis, sensor, half in ((0, sensor_u, b[:, Box3D.L] / 2), (1, sensor_v, b[:, Box3D.W] / 2)):
        # sign +1: the near face is on the -axis side and meets the smallest coordinate; -1: the largest
        sgn = np.where(sensor < 0, 1.0, -1.0).astype(np.float32)
        extreme = np.where(cand, local[axis] * sgn[:, None], np.float32(np.inf)).min(1)  # [P]
        shift.append(np.where(any_cand, sgn * (extreme + half), 0.0))
    du, dv = shift
    out = b.copy()
    out[:, Box3D.X] += c * du + s * dv
    out[:, Box3D.Z] += -s * du + c * dv
    out[:, Box3D.Y] = plane_height_at(plane, out[:, Box3D.X], out[:, Box3D.Z])
    return out


# --------------------------------------------------------------------------- rotation alignment

def rotation_alignment(frame: FrameMap, boxes: np.ndarray, patch_size: int, ground_margin: float,
                       step: float, steps: int, normal_cos: float) -> np.ndarray:
    """Refine yaw from the crop's surface normals (VS3D rotation_align).

    For each candidate r + k * step, k in -steps..steps, count the inside crop normals
    within cos > `normal_cos` of one of the box's four face normals; the new yaw is the
    count-weighted mean of the candidates (unchanged where nothing counts).

    Because |k * step| + acos(normal_cos) < pi / 4 for VS3D's values, the distance to
    the nearest face normal needs one wrap (period pi / 2) for all k.

    Args:
        frame: per-frame map data.
        boxes: [P, 7].
        patch_size: S of the crop.
        ground_margin: m; road points are not inside.
        step, steps: candidate spacing (rad) and count each side (VS3D: 0.03, 4).
        normal_cos: VS3D: 0.8.

    Returns:
        [P, 7] float64 boxes with refined ry.
    """
    b = np.array(boxes, np.float64).reshape(-1, 7)
    if len(b) == 0:
        return b
    idx, local = crop(frame, b, patch_size)
    use = inside_box(local, b, ground_margin) & frame.normal_valid[idx]  # [P, K]
    beta = frame.normal_angle[idx]  # [P, K]; face normals sit at -ry + m pi/2 in atan2(z, x)
    quarter = np.float32(np.pi / 2)
    d = beta + b[:, Box3D.RY, None].astype(np.float32)
    d0 = d - quarter * np.floor(d / quarter + np.float32(0.5))  # [P, K] wrapped to [-pi/4, pi/4) (np.mod is slow)
    ks = np.arange(-steps, steps + 1, dtype=np.float32) * np.float32(step)  # [2k+1]
    tol = np.float32(np.arccos(normal_cos))
    box_of, cell = np.nonzero(use)  # only the used normals: [U] each
    du = d0[box_of, cell]  # [U]
    counts = np.stack([np.bincount(box_of, weights=np.abs(du + dk) < tol, minlength=len(b)) for dk in ks],
                      -1)  # [P, 2k+1]
    total = counts.sum(1)
    delta = np.where(total > 0, (counts * ks).sum(1) / np.maximum(total, 1), 0.0)
    out = b.copy()
    out[:, Box3D.RY] = ((b[:, Box3D.RY] + delta) + np.pi) % (2 * np.pi) - np.pi
    return out

"""Front-view XYZ map (paper section "XYZ-map", eqs. 1-2; VS3D's 64 x 512 map).

Geometry (the one definition; `xyz_layer.XYZMapEncoder` uses the same constants)::

    azimuth   theta = atan2(y, x)                      (velodyne frame, + = left)
    elevation phi   = atan2(z, sqrt(x^2 + y^2))        (+ = up)
    continuous column  u = center_col - theta / h_res  (grows to the right, like the image)
    continuous row     v = zero_row   - phi   / v_res  (grows downwards, like the image)
    cell (row, col) = (floor(v), floor(u)); cell i spans [i, i + 1) in continuous units.

With VS3D's constants the kept field of view |theta| < 0.64, phi in (-0.42, 0.06) maps
exactly onto 64 x 512 cells: column 256 holds theta in (-1/400, 0] (straight ahead),
row 8 holds phi in (-7.5e-3, 0] (elevation 0). Eq. 1 of the paper writes the column as
floor(theta / dtheta); we mirror it (column = center_col + floor(-theta / dtheta)) so the
map reads left-to-right like the camera image; the row is the paper's eq. 2 flipped so
that rows grow downwards (VS3D's convention, zero_row = 8).

Kept points: 0 < x < max_x, |theta| < max_azimuth, min_elevation < phi < max_elevation.
When several points fall into one cell the nearest (smallest range) wins; exact range
ties go to the lower point index, so numpy and the Keras layer agree bit for bit on
which point a cell holds. Empty cells are then filled by linear interpolation down each
column (nearest filled value above the first / below the last filled cell); columns
with no point at all stay zero.

Channels (config `channels`): x, y, z (velodyne), range (3D, sqrt(x^2 + y^2 + z^2)),
reflectance, height (= z, the paper's name).
"""

from __future__ import annotations

import numpy as np

from wspct3d_tf.config import XYZMapConfig

CHANNEL_NAMES = ("x", "y", "z", "range", "reflectance", "height")
_MARGIN = 1e-3  # rad; pre-filter slack so rounding never drops a point the exact test keeps


def affine(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """[N, 3] points through a [4, 4] (or [3, 4]) affine transform -> [N, 3] float64.

    Written as three broadcast multiply-adds rather than `points @ R.T`: with an inner
    dimension of 3, BLAS threading costs more than it saves (tens of ms on a busy
    machine for 100k points, against ~1 ms here).
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    t = np.asarray(transform, np.float64)
    return p[:, 0:1] * t[:3, 0] + p[:, 1:2] * t[:3, 1] + p[:, 2:3] * t[:3, 2] + t[:3, 3]


GEOMETRY_CHANNELS = ("x", "y", "z", "range")  # what UPM's scoring and alignment read


def stored_channels(cfg: XYZMapConfig) -> list[str]:
    """Channels of the maps that are built and cached: the configured ones first (what the
    student sees: `map[..., :len(cfg.channels)]`), then any geometry channel they lack.

    The paper's [height, range, reflectance] is stored as [height, range, reflectance, x, y]
    ("height" is velodyne z), so UPM keeps its own xyz.
    """
    chans = list(cfg.channels)
    have = set(chans) | ({"z"} if "height" in chans else set())
    return chans + [c for c in GEOMETRY_CHANNELS if c not in have]


def channel_index(cfg: XYZMapConfig, name: str) -> int:
    """Index of channel `name` in maps built with `cfg` (raises KeyError naming the channels)."""
    chans = stored_channels(cfg)
    if name == "height" and "height" not in chans and "z" in chans:
        name = "z"
    if name == "z" and "z" not in chans and "height" in chans:
        name = "height"
    if name not in chans:
        raise KeyError(f"XYZ map channel {name!r} not in config channels {chans}")
    return chans.index(name)


def xyz_channel_indices(cfg: XYZMapConfig) -> list[int]:
    """Indices of the x, y, z channels (required by UPM's density and alignment steps)."""
    return [channel_index(cfg, "x"), channel_index(cfg, "y"), channel_index(cfg, "z")]


def map_coords(xyz_velo: np.ndarray, cfg: XYZMapConfig) -> tuple[np.ndarray, np.ndarray]:
    """Continuous map coordinates of velodyne points (module doc for the convention).

    Args:
        xyz_velo: [N, 3] velodyne-frame points.
        cfg: map geometry.

    Returns:
        rows: [N] float64 continuous row v (cell = floor(v)).
        cols: [N] float64 continuous column u (cell = floor(u)).
    """
    p = np.asarray(xyz_velo, dtype=np.float64).reshape(-1, 3)
    theta = np.arctan2(p[:, 1], p[:, 0])  # [N]
    phi = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))  # [N]
    return cfg.zero_row - phi / cfg.v_res, cfg.center_col - theta / cfg.h_res


def _keep_and_cells(points: np.ndarray, cfg: XYZMapConfig):
    """Filter points to the map's field of view and compute their cells.

    Returns:
        pts: [M, 4] float32 kept points; rng: [M] float32 range; row, col: [M] int64.
    """
    x, y = points[:, 0], points[:, 1]
    # cheap pre-filters without trig, a hair looser than the exact tests below
    pts = points[(x > 0) & (x < cfg.max_x) & (np.abs(y) < x * np.tan(cfg.max_azimuth + _MARGIN))]
    rxy = np.sqrt(pts[:, 0] ** 2 + pts[:, 1] ** 2)  # [M0]
    z = pts[:, 2]
    ok = (z > rxy * np.tan(cfg.min_elevation - _MARGIN)) & (z < rxy * np.tan(cfg.max_elevation + _MARGIN))
    pts, rxy = pts[ok], rxy[ok]
    theta = np.arctan2(pts[:, 1], pts[:, 0])
    phi = np.arctan2(pts[:, 2], rxy)
    keep = ((np.abs(theta) < cfg.max_azimuth) & (phi > cfg.min_elevation) & (phi < cfg.max_elevation))
    pts, theta, phi, rxy = pts[keep], theta[keep], phi[keep], rxy[keep]
    row = cfg.zero_row + np.floor(-phi / cfg.v_res).astype(np.int64)
    col = cfg.center_col + np.floor(-theta / cfg.h_res).astype(np.int64)
    inside = (row >= 0) & (row < cfg.height) & (col >= 0) & (col < cfg.width)
    pts, row, col, rxy = pts[inside], row[inside], col[inside], rxy[inside]
    rng = np.sqrt(rxy * rxy + pts[:, 2] * pts[:, 2]).astype(np.float32)
    return pts, rng, row, col


def _channels(pts: np.ndarray, rng: np.ndarray, cfg: XYZMapConfig) -> np.ndarray:
    """[M, 4] points + [M] range -> [M, C] channel values in config order."""
    src = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "height": pts[:, 2],
           "range": rng, "reflectance": pts[:, 3]}
    return np.stack([src[c] for c in stored_channels(cfg)], axis=-1).astype(np.float32)


def dense_fill(values: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """Fill empty cells by linear interpolation down each column (VS3D).

    Cells above the first / below the last filled cell of a column take that cell's
    value; columns with no filled cell keep `values` (zeros when built by
    `build_xyz_map`).

    Args:
        values: [H, W, C] map, meaningful where `filled`.
        filled: [H, W] bool.

    Returns:
        [H, W, C] float32 dense map.
    """
    h = values.shape[0]
    rows = np.arange(h)[:, None]  # [H, 1]
    prev = np.maximum.accumulate(np.where(filled, rows, -1), axis=0)  # [H, W], -1 = none above
    nxt = np.minimum.accumulate(np.where(filled, rows, h)[::-1], axis=0)[::-1]  # [H, W], h = none
    has_prev, has_next = prev >= 0, nxt < h
    p = np.where(has_prev, prev, nxt).clip(0, h - 1)  # ends: nearest filled value
    n = np.where(has_next, nxt, prev).clip(0, h - 1)
    w = values.shape[1]
    cols = np.arange(w)[None, :]
    flat = values.reshape(h * w, -1)
    vp = np.take(flat, p * w + cols, axis=0)  # [H, W, C]; np.take: much faster than values[p, cols]
    vn = np.take(flat, n * w + cols, axis=0)
    span = (n - p).astype(np.float32)
    t = np.where(span > 0, (rows - p) / np.maximum(span, 1), 0.0).astype(np.float32)  # [H, W]
    out = vp + (vn - vp) * t[..., None]
    any_col = filled.any(axis=0)[None, :, None]
    return np.where(any_col, out, values).astype(np.float32)


def extrapolated_mask(xyz_map: np.ndarray) -> np.ndarray:
    """Cells that dense fill copied above a column's first or below its last real point.

    Dense fill gives those cells the value of the nearest real cell, so they repeat
    it exactly; such a cell is not a surface (above the top return there is sky or
    nothing within range), and UPM does not probe or count it. Recovered from the
    map alone (the maximal run of rows equal to their neighbour at each column end),
    so cached maps need no extra channel.

    Args:
        xyz_map: [H, W, C] dense map.

    Returns:
        [H, W] bool.
    """
    m = np.asarray(xyz_map)
    same = np.all(m[1:] == m[:-1], axis=-1)  # [H-1, W]: row r equals row r+1
    top = np.zeros(m.shape[:2], bool)
    bottom = np.zeros(m.shape[:2], bool)
    top[:-1] = np.cumprod(same, axis=0).astype(bool)  # rows 0..r all equal to the row below
    bottom[1:] = np.cumprod(same[::-1], axis=0)[::-1].astype(bool)  # rows r..H-1 equal to the row above
    return top | bottom


def build_xyz_map_with_mask(points: np.ndarray, cfg: XYZMapConfig) -> tuple[np.ndarray, np.ndarray]:
    """Like `build_xyz_map`, also returning which cells hold a real (not filled) point.

    Returns:
        xyz_map: [H, W, C] float32.
        occupied: [H, W] bool, True where a point fell into the cell.
    """
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] < 4:
        raise ValueError(f"points must be [N, 4] (x, y, z, reflectance), got shape {points.shape}")
    h, w = cfg.height, cfg.width
    pts, rng, row, col = _keep_and_cells(points, cfg)
    flat = row * w + col  # [M]
    # one float64 key: cell first, then range (< 1000 m); stable sort -> lower index wins ties
    order = np.argsort(flat * 1000.0 + rng.astype(np.float64), kind="stable")
    flat_sorted = flat[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = flat_sorted[1:] != flat_sorted[:-1]
    winner = order[first]  # [K] nearest point of each occupied cell
    values = np.zeros((h * w, len(stored_channels(cfg))), dtype=np.float32)
    values[flat[winner]] = _channels(pts[winner], rng[winner], cfg)
    occupied = np.zeros(h * w, dtype=bool)
    occupied[flat[winner]] = True
    values = values.reshape(h, w, -1)
    occupied = occupied.reshape(h, w)
    if cfg.dense_fill:
        values = dense_fill(values, occupied)
    return values, occupied


def build_xyz_map(points: np.ndarray, cfg: XYZMapConfig) -> np.ndarray:
    """Build the front-view XYZ map of one velodyne scan (eqs. 1-2, VS3D).

    Args:
        points: [N, 4] velodyne points (x, y, z, reflectance).
        cfg: map geometry and channels.

    Returns:
        [H, W, C] float32 map (64 x 512 x 5 by default), dense when `cfg.dense_fill`; its
        channels are `stored_channels(cfg)` (the configured ones first).
    """
    return build_xyz_map_with_mask(points, cfg)[0]


def to_crop_and_resize(rows: np.ndarray, cols: np.ndarray, cfg: XYZMapConfig) -> tuple[np.ndarray, np.ndarray]:
    """Continuous map coordinates -> `tf.image.crop_and_resize` normalised coordinates.

    crop_and_resize puts 0 at the centre of the first cell and 1 at the centre of the
    last one; cell i's centre is at continuous coordinate i + 0.5.
    """
    return (rows - 0.5) / max(cfg.height - 1, 1), (cols - 0.5) / max(cfg.width - 1, 1)


def boxes_to_map_boxes(boxes: np.ndarray, calib, cfg: XYZMapConfig) -> np.ndarray:
    """3D boxes -> their rectangles in the XYZ map, for `tf.image.crop_and_resize`.

    The 8 corners are moved to the velodyne frame (`calib.rect_to_velo`), put
    through `map_coords`, and the tight rectangle is clipped to the map.

    Args:
        boxes: [P, 7] camera-frame boxes (geometry.boxes.Box3D layout).
        calib: `Calibration` of the frame.
        cfg: map geometry.

    Returns:
        [P, 4] float32 normalised (y1, x1, y2, x2), clipped to [0, 1].
    """
    from wspct3d_tf.geometry.boxes import corners_3d

    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if len(b) == 0:
        return np.zeros((0, 4), np.float32)
    corners = corners_3d(b).reshape(-1, 3)  # [P * 8, 3]
    rows, cols = map_coords(affine(corners, calib.rect_to_velo), cfg)
    ny, nx = to_crop_and_resize(rows, cols, cfg)
    ny, nx = ny.reshape(-1, 8), nx.reshape(-1, 8)  # [P, 8]
    out = np.stack([ny.min(1), nx.min(1), ny.max(1), nx.max(1)], axis=-1)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def bilinear_sample(image: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear sample a [H, W] or [H, W, C] map at continuous coordinates.

    Equivalent to `tf.image.crop_and_resize` with a 1 x 1 crop at the point (cell
    centres at i + 0.5); coordinates outside the centres are clamped to the edge.

    Returns:
        values: [N] or [N, C] samples.
        corners: [N, 4] int64 flat indices of the four neighbour cells (for validity checks).
    """
    h, w = image.shape[:2]
    y = np.clip(np.asarray(rows, np.float64) - 0.5, 0, h - 1)
    x = np.clip(np.asarray(cols, np.float64) - 0.5, 0, w - 1)
    y0 = np.floor(y).astype(np.int64).clip(0, max(h - 2, 0))
    x0 = np.floor(x).astype(np.int64).clip(0, max(w - 2, 0))
    y1, x1 = np.minimum(y0 + 1, h - 1), np.minimum(x0 + 1, w - 1)
    fy, fx = (y - y0), (x - x0)
    flat = image.reshape(h * w, -1)
    i00, i01, i10, i11 = y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1
    if image.ndim == 2:
        fy_, fx_ = fy, fx
        flat = flat[:, 0]
    else:
        fy_, fx_ = fy[:, None], fx[:, None]
    top = flat[i00] * (1 - fx_) + flat[i01] * fx_
    bot = flat[i10] * (1 - fx_) + flat[i11] * fx_
    return top * (1 - fy_) + bot * fy_, np.stack([i00, i01, i10, i11], axis=-1)

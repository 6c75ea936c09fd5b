"""A Velodyne HDL-64E simulated by vectorised ray casting (slab method, numpy).

Rays: 64 beams (upper block of 32 lasers from +2 to -8.33 deg, lower block of 32
from -8.83 to -24.9 deg, as on the HDL-64E) x ~2100 azimuth columns (0.17 deg), cast
from the sensor origin in the rectified camera frame against the road plane and
every box part of the scene.

Speed: a ray is tested only against parts whose azimuth/elevation window contains
it. The (part, ray) candidate pairs are built without a Python loop (repeat +
arange over each part's window of rows x columns) and slab-tested in one pass,
chunked to bound memory; the nearest hit per ray wins (`np.minimum.at`).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from wspct3d_tf.config import SyntheticConfig
from wspct3d_tf.data.calibration import Calibration
from wspct3d_tf.data.synthetic.scene import STYLE_CABIN, STYLE_FOLIAGE, Scene
from wspct3d_tf.geometry.boxes import Box3D, corners_3d

PAIR_CHUNK = 1 << 20  # (part, ray) pairs slab-tested at once: ~100 MB of temporaries

# Road surface classes shared with the camera renderer.
SURF_ASPHALT, SURF_MARKING, SURF_SIDEWALK, SURF_GRASS = range(4)
SURFACE_REFLECTANCE = np.array([0.22, 0.6, 0.3, 0.12])  # asphalt, paint, concrete, vegetation


@dataclasses.dataclass(frozen=True)
class RayGrid:
    """The sensor's rays.

    Attributes:
        elevation: [B] beam elevations (rad), descending (row 0 = top beam).
        azimuth: [C] column azimuths (rad) in [-pi, pi), ascending.
        dirs_velo: [B * C, 3] unit directions in the velodyne frame, row-major (beam, column).
    """

    elevation: np.ndarray
    azimuth: np.ndarray
    dirs_velo: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.elevation), len(self.azimuth)


def beam_elevations(cfg: SyntheticConfig) -> np.ndarray:
    """[num_beams] HDL-64E elevations (rad), descending: two blocks of equal halves."""
    top, bottom = cfg.vertical_fov
    n_up = cfg.num_beams // 2
    upper = np.linspace(top, cfg.upper_block_bottom_deg, n_up)
    lower = np.linspace(cfg.lower_block_top_deg, bottom, cfg.num_beams - n_up)
    return np.deg2rad(np.concatenate([upper, lower]))


@functools.lru_cache(maxsize=4)
def _ray_grid(num_beams, top, bottom, up_bottom, low_top, az_step) -> RayGrid:
    cfg = SyntheticConfig(num_beams=num_beams, vertical_fov=[top, bottom], upper_block_bottom_deg=up_bottom,
                          lower_block_top_deg=low_top, azimuth_step_deg=az_step)
    elev = beam_elevations(cfg)
    n_cols = int(round(360.0 / az_step))
    step = 2 * np.pi / n_cols
    az = -np.pi + (np.arange(n_cols) + 0.5) * step
    ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
    dirs = np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None], np.broadcast_to(se, (len(elev), n_cols))], -1)
    return RayGrid(elev, az, dirs.reshape(-1, 3))


def ray_grid(cfg: SyntheticConfig) -> RayGrid:
    """The (cached) ray grid of the configured sensor."""
    return _ray_grid(cfg.num_beams, float(cfg.vertical_fov[0]), float(cfg.vertical_fov[1]),
                     cfg.upper_block_bottom_deg, cfg.lower_block_top_deg, cfg.azimuth_step_deg)


def road_surface(scene: Scene, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """[N] surface class (SURF_*) of the ground at camera (x, z)."""
    road = scene.road
    x, z = scene.to_street(x, z)
    surf = np.full(x.shape, SURF_GRASS, np.int8)
    side = (x >= road.sidewalk_edges[0]) & (x <= road.sidewalk_edges[1])
    surf[side] = SURF_SIDEWALK
    on_road = (x >= road.road_edges[0]) & (x <= road.road_edges[1])
    surf[on_road] = SURF_ASPHALT
    mark = np.zeros(x.shape, bool)
    for e in road.edge_lines:
        mark |= np.abs(x - e) < 0.08
    dashed = np.mod(z + road.dash_phase, 12.0) < 4.0
    for ln in road.lane_lines:
        mark |= (np.abs(x - ln) < 0.06) & dashed
    surf[mark & on_road] = SURF_MARKING
    return surf


def _part_windows(parts_velo: np.ndarray, grid: RayGrid):
    """Rows/columns of the ray grid each part may intersect (conservative).

    Args:
        parts_velo: [P, 8, 3] part corners in the velodyne frame.

    Returns:
        r0, r1: [P] first/last row (inclusive; r1 < r0 = empty).
        c0, n_c: [P] first column and column count (wraps modulo C).
    """
    n_rows, n_cols = grid.shape
    step = 2 * np.pi / n_cols
    xy = parts_velo[..., :2]  # [P, 8, 2]
    center = xy.mean(1)  # [P, 2]
    az_c = np.arctan2(center[:, 1], center[:, 0])
    az = np.arctan2(xy[..., 1], xy[..., 0])
    rel = (az - az_c[:, None] + np.pi) % (2 * np.pi) - np.pi  # [P, 8]
    a0, a1 = az_c + rel.min(1), az_c + rel.max(1)
    d_c = np.linalg.norm(center, axis=1)
    half_diag = np.linalg.norm(xy - center[:, None], axis=-1).max(1)
    d_min = np.maximum(d_c - half_diag, 0.05)
    d_max = d_c + half_diag
    inside = d_c - half_diag <= 0.05  # sensor inside the footprint: every column
    c0 = np.floor((a0 + np.pi) / step - 0.5).astype(np.int64) - 1
    c1 = np.ceil((a1 + np.pi) / step - 0.5).astype(np.int64) + 1
    n_c = np.where(inside, n_cols, np.minimum(c1 - c0 + 1, n_cols))
    c0 = np.where(inside, 0, c0 % n_cols)
    top = parts_velo[..., 2].max(1)
    bot = parts_velo[..., 2].min(1)
    e_hi = np.maximum(np.arctan2(top, d_min), np.arctan2(top, d_max))
    e_lo = np.minimum(np.arctan2(bot, d_min), np.arctan2(bot, d_max))
    asc = grid.elevation[::-1]  # ascending
    margin = 1e-4
    lo_idx = np.searchsorted(asc, e_lo - margin, side="left")  # first ascending index >= e_lo
    hi_idx = np.searchsorted(asc, e_hi + margin, side="right") - 1
    r0 = n_rows - 1 - hi_idx  # convert to descending rows
    r1 = n_rows - 1 - lo_idx
    return r0, r1, c0, n_c


def cast_rays(origin: np.ndarray, dirs: np.ndarray, parts: np.ndarray, grid: RayGrid,
              parts_velo: np.ndarray, plane: np.ndarray, max_range: float):
    """Nearest intersection of every ray with the road plane or a part.

    Args:
        origin: [3] ray origin (rect camera frame).
        dirs: [R, 3] unit ray directions (rect), R = rows * cols of `grid`.
        parts: [P, 7] part boxes (rect, Box3D layout).
        grid: the ray grid (for culling).
        parts_velo: [P, 8, 3] part corners in the velodyne frame (for culling).
        plane: [4] road plane (rect).
        max_range: rays hitting nothing closer return nothing.

    Returns:
        t: [R] hit distance (inf = no return).
        hit: [R] int: part index, P for the road, -1 for none.
        cos_inc: [R] |cos| of the incidence angle on the hit surface.
        axis: [R] int8 hit face axis of a part in its own frame (0 length, 1 height, 2 width; -1 road/none).
    """
    n_rays = len(dirs)
    n_parts = len(parts)
    normal, d = plane[:3], plane[3]
    denom = dirs @ normal  # [R]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_road = -(normal @ origin + d) / denom
    t_road = np.where((t_road > 0) & np.isfinite(t_road), t_road, np.inf)
    t = np.full(n_rays, np.inf)
    hit = np.full(n_rays, -1, np.int64)
    cos_inc = np.zeros(n_rays)
    axis = np.full(n_rays, -1, np.int8)
    if n_parts:
        _, n_cols = grid.shape
        r0, r1, c0, n_c = _part_windows(parts_velo, grid)
        n_r = np.maximum(r1 - r0 + 1, 0)
        counts = n_r * n_c  # [P]
        starts = np.cumsum(counts) - counts
        total = int(counts.sum())
        # per-part frame: volume centre, yaw, half extents
        ctr = parts[:, Box3D.CENTER].copy()
        ctr[:, 1] -= parts[:, Box3D.H] / 2
        cy, sy = np.cos(parts[:, Box3D.RY]), np.sin(parts[:, Box3D.RY])
        half = np.stack([parts[:, Box3D.L], parts[:, Box3D.H], parts[:, Box3D.W]], 1) / 2  # [P, 3]
        rel = origin[None] - ctr  # [P, 3]
        o_loc = np.stack([cy * rel[:, 0] - sy * rel[:, 2], rel[:, 1], sy * rel[:, 0] + cy * rel[:, 2]], 1)
        pair_t, pair_ray, pair_part, pair_cos, pair_axis = [], [], [], [], []
        for s in range(0, total, PAIR_CHUNK):
            idx = np.arange(s, min(total, s + PAIR_CHUNK))
            pid = np.searchsorted(starts, idx, side="right") - 1  # [K]
            local = idx - starts[pid]
            row = r0[pid] + local // n_c[pid]
            col = (c0[pid] + local % n_c[pid]) % n_cols
            ray = row * n_cols + col
            dv = dirs[ray]  # [K, 3]
            c, sn = cy[pid], sy[pid]
            dl = np.stack([c * dv[:, 0] - sn * dv[:, 2], dv[:, 1], sn * dv[:, 0] + c * dv[:, 2]], 1)  # [K, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / dl
                ta = (-half[pid] - o_loc[pid]) * inv
                tb = (half[pid] - o_loc[pid]) * inv
            tmin = np.minimum(ta, tb)
            tmax = np.maximum(ta, tb)
            t_near = tmin.max(1)
            t_far = tmax.min(1)
            ok = (t_near <= t_far) & (t_near > 0) & (t_near < max_range)
            if not ok.any():
                continue
            ax = tmin[ok].argmax(1)
            pair_t.append(t_near[ok])
            pair_ray.append(ray[ok])
            pair_part.append(pid[ok])
            pair_cos.append(np.abs(np.take_along_axis(dl[ok], ax[:, None], 1)[:, 0]))
            pair_axis.append(ax.astype(np.int8))
        if pair_t:
            pt, pr, pp = np.concatenate(pair_t), np.concatenate(pair_ray), np.concatenate(pair_part)
            pc, pa = np.concatenate(pair_cos), np.concatenate(pair_axis)
            np.minimum.at(t, pr, pt)
            win = pt == t[pr]
            hit[pr[win]] = pp[win]
            cos_inc[pr[win]] = pc[win]
            axis[pr[win]] = pa[win]
    road_wins = t_road < t
    t = np.where(road_wins, t_road, t)
    hit[road_wins] = n_parts
    cos_inc[road_wins] = np.abs(denom[road_wins])
    axis[road_wins] = -1
    far = t > max_range
    t[far] = np.inf
    hit[far] = -1
    return t, hit, cos_inc, axis


@dataclasses.dataclass
class LidarScan:
    """Returns of one simulated sweep.

    Attributes:
        points_velo: [N, 4] float32 x, y, z, reflectance (velodyne frame), ordered by (beam, column).
        points_rect: [N, 3] float64 the same points in the rect camera frame.
        object_index: [N] index into `scene.objects` of the hit object, -1 for the ground.
    """

    points_velo: np.ndarray
    points_rect: np.ndarray
    object_index: np.ndarray


_DIRS_CACHE: dict = {}


def _rect_dirs(grid: RayGrid, rot_bytes: bytes) -> np.ndarray:
    """[R, 3] unit ray directions in the rect frame (cached per grid and calibration)."""
    key = (id(grid), rot_bytes)
    if key not in _DIRS_CACHE:
        rot = np.frombuffer(rot_bytes).reshape(3, 3)
        dirs = grid.dirs_velo @ rot.T
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        if len(_DIRS_CACHE) > 4:
            _DIRS_CACHE.clear()
        _DIRS_CACHE[key] = dirs
    return _DIRS_CACHE[key]


def simulate_lidar(scene: Scene, calib: Calibration, cfg: SyntheticConfig, rng: np.random.Generator) -> LidarScan:
    """Cast the HDL-64E's rays into `scene`; add range noise, drop-outs and reflectance.

    Args:
        scene: the scene (camera frame).
        calib: calibration: places the sensor (velodyne origin) in the camera frame.
        cfg: sensor config.
        rng: the frame's generator.

    Returns:
        A `LidarScan` (typically 100-130k returns for a street scene).
    """
    grid = ray_grid(cfg)
    v2r = calib.velo_to_rect
    origin = v2r[:3, 3].copy()  # velodyne origin in the rect frame
    dirs = _rect_dirs(grid, np.ascontiguousarray(v2r[:3, :3]).tobytes())  # [R, 3]
    objects = scene.objects
    if objects:
        parts = np.concatenate([o.parts for o in objects])  # [P, 7]
        part_obj = np.concatenate([np.full(len(o.parts), i) for i, o in enumerate(objects)])
        part_style = np.concatenate([o.styles for o in objects])
        part_refl = np.array([objects[i].reflectance for i in part_obj])
    else:
        parts = np.zeros((0, 7))
        part_obj = part_style = np.zeros((0,), np.int64)
        part_refl = np.zeros((0,))
    parts_velo = calib.rect_to_velo_points(corners_3d(parts).reshape(-1, 3)).reshape(-1, 8, 3) if len(parts) \
        else np.zeros((0, 8, 3))
    t, hit, cos_inc, axis = cast_rays(origin, dirs, parts, grid, parts_velo, scene.plane, cfg.max_range)
    n_parts = len(parts)
    n_rays = len(t)
    keep = np.isfinite(t) & (t >= cfg.min_range)
    # drop-outs: random, much more on car glass (cabin side and front/back faces) and foliage
    p_drop = np.full(n_rays, cfg.dropout)
    is_part = (hit >= 0) & (hit < n_parts)
    glass = np.zeros(n_rays, bool)
    glass[is_part] = (part_style[hit[is_part]] == STYLE_CABIN) & (axis[is_part] != 1)
    p_drop[glass] = 1.0 - (1.0 - cfg.dropout) * (1.0 - cfg.glass_dropout)
    leaves = np.zeros(n_rays, bool)
    leaves[is_part] = part_style[hit[is_part]] == STYLE_FOLIAGE
    p_drop[leaves] = 1.0 - (1.0 - cfg.dropout) * (1.0 - cfg.foliage_dropout)
    u_drop = rng.random(n_rays)
    noise = rng.normal(0.0, cfg.range_noise, n_rays)
    u_refl = rng.normal(0.0, cfg.reflectance_noise, n_rays)
    keep &= u_drop >= p_drop
    idx = np.nonzero(keep)[0]
    tk = t[idx] + noise[idx]
    pts = origin[None] + tk[:, None] * dirs[idx]  # [N, 3] rect
    hk = hit[idx]
    refl = np.empty(len(idx))
    on_road = hk == n_parts
    surf = road_surface(scene, pts[on_road, 0], pts[on_road, 2])
    refl[on_road] = SURFACE_REFLECTANCE[surf]
    on_part = ~on_road
    refl[on_part] = part_refl[hk[on_part]] * np.where(glass[idx][on_part], 0.3, 1.0)
    refl = refl * (0.35 + 0.65 * cos_inc[idx]) + u_refl[idx]
    refl = np.clip(refl, 0.0, 0.99)
    obj = np.full(len(idx), -1, np.int64)
    obj[on_part] = part_obj[hk[on_part]]
    velo = calib.rect_to_velo_points(pts)
    points = np.concatenate([velo, refl[:, None]], 1).astype(np.float32)
    return LidarScan(points_velo=points, points_rect=pts, object_index=obj)

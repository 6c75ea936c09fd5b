"""The anchor pseudo point cloud of UVPM: selected anchors + 58 features from the real points.

WSPCT3D (section "Unsupervised Voting Proposal Module") feeds the anchors that pass the
density threshold to PointNet++ as a pseudo point cloud (N x 3) with per-anchor features;
the paper gives their number (58) but not their definition. The paper's motivation is that
UPM's virtual points lose the geometry of the real cloud, so every channel here is measured
on the real scan, through the front-view XYZ map (each cell holds the real velodyne point
that fell into it; empty cells are VS3D's column interpolation of real points).

Per anchor (bottom centre `a` on the road, camera frame) a *probe box* is built: the car
box's height, a square footprint of side max(l, w) (4 m: it contains the car box at any
rotation) centred on `a`. Its 8 corners are projected into the map and a G x G grid
(G = `feature_patch_size`, 8) of map cells is read inside the projected rectangle, so the
patch has a fixed size whatever the distance (like D_c's 32 x 32 crop). Each sample s gives
a real point p_s (camera frame), its height above the road h_s (signed distance to the
plane), its object-frame offset (dx_s, dz_s) = p_s - a (x, z), range and reflectance.
"In footprint" F_s: |dx_s| < L/2 and |dz_s| < L/2 (L = max(l, w)) and 0.2 < h_s < box h
(above the road band, below the car's top).
"Valid" samples have range > 0 (columns with no point stay zero in the map).

Channels (index, name, definition):

    ==  ====================  =============================================================
    0   upm_score             UPM density score of the anchor (max over lifts; input)
    1   score_lift_0.2        exp(-(r_map + 1.5 - r_anchor)^2 / (2 * 0.5^2)) at lift 0.2 m
    2   score_lift_0.4        ... at lift 0.4 m (VS3D's lift)
    3   score_lift_0.6        ... at lift 0.6 m
    4   resid_lift_0.2        r_map - r_anchor (m) at lift 0.2 m (map range bilinear)
    5   resid_lift_0.4        ... at lift 0.4 m
    6   resid_lift_0.6        ... at lift 0.6 m
    7   anchor_range          |a| (m), distance of the bottom centre from the camera
    8   anchor_azimuth        atan2(a_x, a_z) (rad)
    9   dc_rot_0              D_c: fraction of valid patch samples inside the car box
                              (h, w, l at `a`, above the 0.2 m road band) with rotation_y = 0
    10  dc_rot_45             ... rotation pi/4
    11  dc_rot_90             ... rotation pi/2
    12  dc_rot_135            ... rotation 3 pi/4 (a box is symmetric under pi)
    13  dc_big_rot_0          same with the box enlarged by (1 + epsilon) (wholeness check)
    14  dc_big_rot_45
    15  dc_big_rot_90
    16  dc_big_rot_135
    17  dc_max                max of channels 9-12
    18  dc_best_cos2          cos(2 r*) of the rotation r* maximising 9-12
    19  dc_best_sin2          sin(2 r*)
    20  fp_fraction           fraction of valid samples in the footprint F
    21  height_min            min h_s over F (m; 0 when F is empty, also for 22-32)
    22  height_max            max h_s over F
    23  height_mean           mean h_s over F
    24  height_std            std h_s over F
    25  range_mean_rel        mean(range_s) - r_anchor over F (m)
    26  range_std             std(range_s) over F
    27  range_min_rel         min(range_s) - r_anchor over F
    28  range_max_rel         max(range_s) - r_anchor over F
    29  refl_mean             mean reflectance over F
    30  refl_std              std reflectance over F
    31  refl_max              max reflectance over F
    32  refl_min              min reflectance over F
    33-48 bev_occ_{i}{j}      4 x 4 BEV occupancy: fraction of valid samples in F whose
                              (dx, dz) falls in cell (i, j) of the footprint split 4 x 4,
                              i along x (left to right), j along z (near to far); index 33 + 4 i + j
    49  hist_h_0.2_0.5        fraction of F samples with h in [0.2, 0.5) m
    50  hist_h_0.5_1.0        ... [0.5, 1.0)
    51  hist_h_1.0_1.5        ... [1.0, 1.5)
    52  hist_h_1.5_up         ... [1.5, box h)
    53-56 normal_{k}          BEV normal orientation histogram: of F samples with a
                              near-vertical surface (|n_y| < 0.8, n from the cross product of
                              the patch's row and column differences), the fraction whose
                              normal yaw atan2(n_x, n_z) mod pi falls in bin k of 4 centred at
                              k pi / 4 (bin 0: faces seen head-on along z, bin 2: along x)
    57  road_fraction         fraction of valid samples with |h| < 0.2 m (road)
    ==  ====================  =============================================================

Everything is vectorised over anchors and samples (A x G x G arrays); no Python loop over
anchors. Memory ~ A * G^2 * 40 bytes (2,000 anchors: ~20 MB).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from wspct3d_tf.config import UPMConfig, UVPMConfig, XYZMapConfig
from wspct3d_tf.errors import ConfigError

NUM_FEATURES = 58
FEATURE_NAMES = (
    ["upm_score", "score_lift_0.2", "score_lift_0.4", "score_lift_0.6",
     "resid_lift_0.2", "resid_lift_0.4", "resid_lift_0.6", "anchor_range", "anchor_azimuth",
     "dc_rot_0", "dc_rot_45", "dc_rot_90", "dc_rot_135",
     "dc_big_rot_0", "dc_big_rot_45", "dc_big_rot_90", "dc_big_rot_135",
     "dc_max", "dc_best_cos2", "dc_best_sin2", "fp_fraction",
     "height_min", "height_max", "height_mean", "height_std",
     "range_mean_rel", "range_std", "range_min_rel", "range_max_rel",
     "refl_mean", "refl_std", "refl_max", "refl_min"]
    + [f"bev_occ_{i}{j}" for i in range(4) for j in range(4)]
    + ["hist_h_0.2_0.5", "hist_h_0.5_1.0", "hist_h_1.0_1.5", "hist_h_1.5_up"]
    + [f"normal_{k}" for k in range(4)]
    + ["road_fraction"])
assert len(FEATURE_NAMES) == NUM_FEATURES
FEATURE_INDEX = {n: i for i, n in enumerate(FEATURE_NAMES)}

_ROTATIONS = np.array([0.0, np.pi / 4, np.pi / 2, 3 * np.pi / 4])  # box symmetric under pi
_HEIGHT_BINS = (0.2, 0.5, 1.0, 1.5)  # m, lower edges; the last bin ends at the box height
_ROAD_BAND = 0.2  # m, |h| below this counts as road
_NORMAL_MAX_NY = 0.8  # |n_y| below: near-vertical surface (VS3D's cos 0.8 face test)


@dataclasses.dataclass
class PseudoCloud:
    """One frame's anchor pseudo point cloud, padded to N.

    Attributes:
        xyz: [N, 3] float32 anchor bottom centres, camera frame (zeros where padded).
        features: [N, 58] float32 (channel table in the module doc).
        mask: [N] float32, 1 = real anchor.
        anchor_index: [N] int64 index into the input anchors (-1 where padded).
    """

    xyz: np.ndarray
    features: np.ndarray
    mask: np.ndarray
    anchor_index: np.ndarray

    def as_inputs(self) -> dict:
        """Batch-of-one model inputs {"xyz" [1, N, 3], "features" [1, N, 58], "mask" [1, N]}."""
        return {"xyz": self.xyz[None], "features": self.features[None], "mask": self.mask[None]}


def _channel(cfg: XYZMapConfig, name: str) -> int:
    chans = list(cfg.channels)
    if name not in chans:
        raise ConfigError(f"UVPM features need XYZ-map channel {name!r}; xyz_map.channels = {chans}")
    return chans.index(name)


def _plane_height(plane: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Signed height above the road plane (m), positive up (camera y points down)."""
    p = np.asarray(plane, dtype=np.float64)
    p = p / np.linalg.norm(p[:3])
    if p[1] > 0:
        p = -p
    return pts @ p[:3] + p[3]


def _map_coords(xyz_velo: np.ndarray, cfg: XYZMapConfig) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (row, col) of velodyne points (the XYZ-map convention of proposals.xyz_map)."""
    theta = np.arctan2(xyz_velo[..., 1], xyz_velo[..., 0])
    phi = np.arctan2(xyz_velo[..., 2], np.hypot(xyz_velo[..., 0], xyz_velo[..., 1]))
    return cfg.zero_row - phi / cfg.v_res, cfg.center_col - theta / cfg.h_res


def _bilinear(img: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """[H, W] map sampled at continuous coords (cell centres at i + 0.5), edge-clamped."""
    h, w = img.shape
    y = np.clip(rows - 0.5, 0, h - 1)
    x = np.clip(cols - 0.5, 0, w - 1)
    y0 = np.floor(y).astype(np.int64).clip(0, max(h - 2, 0))
    x0 = np.floor(x).astype(np.int64).clip(0, max(w - 2, 0))
    y1, x1 = np.minimum(y0 + 1, h - 1), np.minimum(x0 + 1, w - 1)
    fy, fx = y - y0, x - x0
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bot = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return top * (1 - fy) + bot * fy


def _masked_stats(v: np.ndarray, m: np.ndarray):
    """Per-row (min, max, mean, std) of v [A, S] over mask m [A, S]; zeros for empty rows."""
    cnt = m.sum(1)
    safe = np.maximum(cnt, 1)
    mean = np.where(m, v, 0).sum(1) / safe
    var = np.where(m, (v - mean[:, None]) ** 2, 0).sum(1) / safe
    vmin = np.where(m, v, np.inf).min(1)
    vmax = np.where(m, v, -np.inf).max(1)
    empty = cnt == 0
    return (np.where(empty, 0, vmin), np.where(empty, 0, vmax), np.where(empty, 0, mean),
            np.where(empty, 0, np.sqrt(var)))


def anchor_features(xyz_map: np.ndarray, anchors: np.ndarray, anchor_scores: np.ndarray,
                    plane: np.ndarray, calib, map_cfg: XYZMapConfig, upm_cfg: UPMConfig,
                    cfg: UVPMConfig) -> np.ndarray:
    """The 58 per-anchor features (channel table in the module doc).

    Args:
        xyz_map: [H, W, C] front-view map with x, y, z, range, reflectance channels.
        anchors: [A, 3] anchor bottom centres on the road, camera frame.
        anchor_scores: [A] UPM density scores.
        plane: [4] road plane (a, b, c, d), camera frame.
        calib: the frame's `Calibration`.
        map_cfg, upm_cfg, cfg: geometry of the map, the car box / density score, the patch.

    Returns:
        [A, 58] float32, finite.
    """
    if len(cfg.feature_lifts) != 3 or cfg.feature_channels != NUM_FEATURES:
        raise ConfigError(f"uvpm: the feature table has 3 lifts and {NUM_FEATURES} channels, got "
                          f"feature_lifts={cfg.feature_lifts}, feature_channels={cfg.feature_channels}")
    a = np.asarray(anchors, dtype=np.float64).reshape(-1, 3)  # [A, 3]
    n_a = len(a)
    if n_a == 0:
        return np.zeros((0, NUM_FEATURES), np.float32)
    ix, iy, iz = _channel(map_cfg, "x"), _channel(map_cfg, "y"), _channel(map_cfg, "z")
    ir, il = _channel(map_cfg, "range"), _channel(map_cfg, "reflectance")
    box_h, box_w, box_l = (float(v) for v in upm_cfg.box_size)
    side = max(box_l, box_w)
    g = int(cfg.feature_patch_size)
    feats = np.zeros((n_a, NUM_FEATURES), np.float64)
    feats[:, 0] = anchor_scores

    # ---- density score / range residual at three lifts (VS3D's probe, recomputed per lift)
    up = _up_vector(plane)  # [3] camera-frame unit up
    range_map = xyz_map[..., ir].astype(np.float64)
    for k, lift in enumerate(cfg.feature_lifts):
        probe = a + lift * up  # [A, 3]
        velo = calib.rect_to_velo_points(probe)
        rows, cols = _map_coords(velo, map_cfg)
        r_anchor = np.linalg.norm(velo, axis=1)
        resid = _bilinear(range_map, rows, cols) - r_anchor
        feats[:, 1 + k] = np.exp(-(resid + upm_cfg.range_offset) ** 2 / (2 * upm_cfg.range_sigma ** 2))
        feats[:, 4 + k] = resid
    r_a = np.linalg.norm(a, axis=1)
    feats[:, 7] = r_a
    feats[:, 8] = np.arctan2(a[:, 0], a[:, 2])

    # ---- the G x G patch of the probe box's projection
    corners = _probe_corners(a, side, box_h, up)  # [A, 8, 3]
    rows, cols = _map_coords(calib.rect_to_velo_points(corners.reshape(-1, 3)).reshape(n_a, 8, 3), map_cfg)
    r1, r2 = rows.min(1), rows.max(1)  # [A]
    c1, c2 = cols.min(1), cols.max(1)
    t = (np.arange(g) + 0.5) / g  # [G]
    pr = np.floor(r1[:, None] + t[None] * (r2 - r1)[:, None]).astype(np.int64).clip(0, map_cfg.height - 1)
    pc = np.floor(c1[:, None] + t[None] * (c2 - c1)[:, None]).astype(np.int64).clip(0, map_cfg.width - 1)
    cells = xyz_map[pr[:, :, None], pc[:, None, :]].astype(np.float64)  # [A, G, G, C]
    velo_pts = cells[..., [ix, iy, iz]]  # [A, G, G, 3]
    rng_s = cells[..., ir]
    refl = cells[..., il]
    valid = rng_s > 1e-3  # [A, G, G]
    cam = calib.velo_to_rect_points(velo_pts.reshape(-1, 3)).reshape(n_a, g, g, 3)
    h_s = _plane_height(plane, cam.reshape(-1, 3)).reshape(n_a, g, g)
    d = cam - a[:, None, None, :]  # [A, G, G, 3]
    dx, dz = d[..., 0], d[..., 2]
    n_valid = np.maximum(valid.reshape(n_a, -1).sum(1), 1)  # [A]

    # ---- D_c at four rotations, plain and enlarged
    above = (h_s > _ROAD_BAND) & (h_s < box_h)
    for k, ry in enumerate(_ROTATIONS):
        c, s = np.cos(ry), np.sin(ry)
        lx = c * dx - s * dz  # object length axis (geometry.boxes.points_in_boxes convention)
        lz = s * dx + c * dz
        for j, scale in enumerate((1.0, 1.0 + upm_cfg.wholeness_epsilon)):
            inside = (valid & (np.abs(lx) <= scale * box_l / 2) & (np.abs(lz) <= scale * box_w / 2)
                      & (h_s > _ROAD_BAND) & (h_s < scale * box_h))
            feats[:, 9 + 4 * j + k] = inside.reshape(n_a, -1).sum(1) / n_valid
    dc = feats[:, 9:13]
    best = _ROTATIONS[np.argmax(dc, axis=1)]
    feats[:, 17] = dc.max(1)
    feats[:, 18] = np.cos(2 * best)
    feats[:, 19] = np.sin(2 * best)

    # ---- footprint statistics
    fp = valid & above & (np.abs(dx) < side / 2) & (np.abs(dz) < side / 2)  # [A, G, G]
    fpf = fp.reshape(n_a, -1)
    n_fp = fpf.sum(1)
    feats[:, 20] = n_fp / n_valid
    feats[:, 21:25] = np.stack(_masked_stats(h_s.reshape(n_a, -1), fpf), 1)
    rmin, rmax, rmean, rstd = _masked_stats(rng_s.reshape(n_a, -1), fpf)
    has = n_fp > 0
    feats[:, 25] = np.where(has, rmean - r_a, 0)
    feats[:, 26] = rstd
    feats[:, 27] = np.where(has, rmin - r_a, 0)
    feats[:, 28] = np.where(has, rmax - r_a, 0)
    fmin, fmax, fmean, fstd = _masked_stats(refl.reshape(n_a, -1), fpf)
    feats[:, 29:33] = np.stack([fmean, fstd, fmax, fmin], 1)

    # ---- 4 x 4 BEV occupancy of the footprint
    ci = np.clip(np.floor((dx / side + 0.5) * 4), 0, 3).astype(np.int64)
    cj = np.clip(np.floor((dz / side + 0.5) * 4), 0, 3).astype(np.int64)
    cell = (ci * 4 + cj).reshape(n_a, -1)
    onehot = (cell[..., None] == np.arange(16)) & fpf[..., None]  # [A, G*G, 16]
    feats[:, 33:49] = onehot.sum(1) / n_valid[:, None]

    # ---- height histogram over the footprint
    edges = list(_HEIGHT_BINS) + [box_h]
    hf = h_s.reshape(n_a, -1)
    for k in range(4):
        feats[:, 49 + k] = ((hf >= edges[k]) & (hf < edges[k + 1]) & fpf).sum(1) / np.maximum(n_fp, 1)

    # ---- BEV normal orientation histogram (normals from the patch's grid differences)
    dr = np.zeros_like(cam)
    dc_ = np.zeros_like(cam)
    dr[:, :-1] = cam[:, 1:] - cam[:, :-1]
    dc_[:, :, :-1] = cam[:, :, 1:] - cam[:, :, :-1]
    nrm = np.cross(dr, dc_)  # [A, G, G, 3]
    nlen = np.linalg.norm(nrm, axis=-1)
    nvalid = valid & (nlen > 1e-9)
    nvalid[:, -1, :] = False
    nvalid[:, :, -1] = False
    nvalid &= np.roll(valid, -1, axis=1) & np.roll(valid, -1, axis=2)
    unit = nrm / np.maximum(nlen, 1e-9)[..., None]
    vertical = nvalid & fp & (np.abs(unit[..., 1]) < _NORMAL_MAX_NY)
    yaw = np.mod(np.arctan2(unit[..., 0], unit[..., 2]), np.pi)
    nb = (np.floor((yaw + np.pi / 8) / (np.pi / 4)).astype(np.int64) % 4).reshape(n_a, -1)
    vf = vertical.reshape(n_a, -1)
    n_vert = np.maximum(vf.sum(1), 1)
    for k in range(4):
        feats[:, 53 + k] = ((nb == k) & vf).sum(1) / n_vert

    # ---- road fraction
    feats[:, 57] = (valid & (np.abs(h_s) < _ROAD_BAND)).reshape(n_a, -1).sum(1) / n_valid
    return np.nan_to_num(feats, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)


def _up_vector(plane: np.ndarray) -> np.ndarray:
    """Unit camera-frame up vector of the road plane (normal with negative y)."""
    n = np.asarray(plane, dtype=np.float64)[:3]
    n = n / np.linalg.norm(n)
    return -n if n[1] > 0 else n


def _probe_corners(a: np.ndarray, side: float, height: float, up: np.ndarray) -> np.ndarray:
    """[A, 3] bottom centres -> [A, 8, 3] corners of the square-footprint probe box."""
    half = side / 2
    offs = np.array([[sx * half, 0.0, sz * half] for sx in (-1, 1) for sz in (-1, 1)])  # [4, 3]
    bottom = a[:, None, :] + offs[None]  # [A, 4, 3]
    top = bottom + height * up
    return np.concatenate([bottom, top], axis=1)


def select_anchors(anchors: np.ndarray, scores: np.ndarray, threshold: float,
                   max_points: int, grid_step: float = 0.2) -> np.ndarray:
    """Indices of anchors scoring > threshold (ascending).

    When more than `max_points` pass, the cloud is thinned evenly first: only anchors on
    the grid of twice the step (every other anchor along x and z) are kept, so every
    object keeps a quarter of its anchors (a top-score cut would drop whole cars: scores
    saturate near 1 and ties fall in index = x order). If still too many, the
    highest-scoring `max_points` (ties by index, deterministic).
    """
    s = np.asarray(scores, dtype=np.float64)
    idx = np.flatnonzero(s > threshold)
    if len(idx) > max_points:
        xz = np.asarray(anchors, np.float64).reshape(-1, 3)[idx][:, [0, 2]]
        cell = np.round(xz / grid_step).astype(np.int64)
        idx = idx[(cell[:, 0] % 2 == 0) & (cell[:, 1] % 2 == 0)]
    if len(idx) > max_points:
        order = np.argsort(-s[idx], kind="stable")[:max_points]
        idx = np.sort(idx[order])
    return idx


def build_pseudo_cloud(xyz_map: np.ndarray, anchors: np.ndarray, anchor_scores: np.ndarray,
                       plane: np.ndarray, calib, map_cfg: XYZMapConfig, upm_cfg: UPMConfig,
                       cfg: UVPMConfig, training: bool = False) -> PseudoCloud:
    """Select the anchors passing the density threshold and pack the padded pseudo cloud.

    Args:
        xyz_map: [H, W, C] XYZ map.
        anchors: [A, 3] anchor bottom centres (camera frame), e.g. UPM's whole grid.
        anchor_scores: [A] UPM density scores.
        plane, calib: the frame's road plane and calibration.
        map_cfg, upm_cfg, cfg: config sections.
        training: threshold > upm.train_score_threshold (0.9) instead of the test one (0.8).

    Returns:
        PseudoCloud padded to cfg.num_input_points (thinned if more, `select_anchors`).
    """
    thr = upm_cfg.train_score_threshold if training else upm_cfg.test_score_threshold
    n = int(cfg.num_input_points)
    idx = select_anchors(anchors, anchor_scores, thr, n, upm_cfg.grid_step)
    sel = np.asarray(anchors, np.float64).reshape(-1, 3)[idx]
    feats = anchor_features(xyz_map, sel, np.asarray(anchor_scores)[idx], plane, calib, map_cfg, upm_cfg, cfg)
    xyz = np.zeros((n, 3), np.float32)
    f = np.zeros((n, NUM_FEATURES), np.float32)
    mask = np.zeros((n,), np.float32)
    aidx = np.full((n,), -1, np.int64)
    k = len(idx)
    xyz[:k], f[:k], mask[:k], aidx[:k] = sel, feats, 1.0, idx
    return PseudoCloud(xyz, f, mask, aidx)

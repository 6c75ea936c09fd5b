"""A label-free front / back cue of a proposal: where its points and its cabin's lie along its axis.

Seven numbers of the returns in a proposal's box (grown by GROW_M), along the box's length axis
pointed away from the sensor, in car lengths from the box centre: where the returns end, where
the cabin's (above CABIN_HEIGHT of the box height) begin and end, and the cabin's share. A car's
cabin sits behind its centre, so these tell front from back. Read by the diagnosis's linear
probe (`evaluation.direction_probe`).

A student with `student.direction_cue` (ours) reads `proposal_cues`: those seven, the returns'
profile along the axis (`profile_features`: per slice of PROFILE_BINS, the share of the returns,
their top and the cabin's share, and how far the cabin's ends lie inside the returns' ends) and a
flag, of the frame's LiDAR returns (`student.cue_points: lidar`) or of the XYZ map's cells ("map"),
the same rule in training and at test. A linear probe on the profile and the seven, fit on the
labels of a demo's 24 training frames, told 78-85% of the unseen cars' front from back on the LiDAR
returns against 59-75% for the seven on the map's cells (three seeds; docs/results.md, issue 13).
"""

from __future__ import annotations

import numpy as np

from wspct3d_tf.config import CUE_POINTS  # student.cue_points: the frame's LiDAR returns or the XYZ map's cells
from wspct3d_tf.geometry.boxes import Box3D, points_in_boxes

# Positions along the axis are in car lengths from the box centre (+ = away from the sensor);
# the cabin returns are those above CABIN_HEIGHT of the box height.
FEATURE_NAMES = ("near end", "far end", "mean", "cabin near end", "cabin far end",
                 "cabin centre - span centre", "cabin share")
CABIN_HEIGHT = 0.62   # share of the box height above which a car's returns are its cabin
GROW_M = 0.3          # the box is grown by this much on every side before the points are taken
MIN_POINTS = 30
MIN_CABIN_POINTS = 3


def heading_vector(rotation_y: float) -> np.ndarray:
    """[2] unit (x, z) a KITTI object with this rotation_y faces."""
    return np.array([np.cos(rotation_y), -np.sin(rotation_y)])


def axis_away(box) -> np.ndarray:
    """[2] unit (x, z) of the box's length axis, signed to point away from the sensor (camera origin)."""
    b = np.asarray(box, np.float64)
    axis = heading_vector(b[Box3D.RY])
    return axis if axis @ b[[Box3D.X, Box3D.Z]] >= 0 else -axis


def box_returns(points_rect: np.ndarray, box) -> tuple[np.ndarray, np.ndarray] | None:
    """(u, height) of the returns in `box` grown by GROW_M, or None (fewer than MIN_POINTS): u along the
    axis pointed away from the sensor in car lengths from the box centre, height above the box's bottom
    in box heights.

    Args:
        points_rect: [N, 3] points in the rectified camera frame.
        box: [7] proposal box (Box3D layout).
    """
    b = np.asarray(box, np.float64)
    grown = b.copy()
    grown[[Box3D.H, Box3D.W, Box3D.L]] += (GROW_M, 2 * GROW_M, 2 * GROW_M)
    p = np.asarray(points_rect, np.float64).reshape(-1, 3)
    p = p[points_in_boxes(p, grown[None])[0]]
    if len(p) < MIN_POINTS:
        return None
    u = (p[:, [0, 2]] - b[[Box3D.X, Box3D.Z]]) @ axis_away(b) / b[Box3D.L]
    return u, (b[Box3D.Y] - p[:, 1]) / b[Box3D.H]  # camera y points down


def direction_features(points_rect: np.ndarray, box) -> np.ndarray | None:
    """[len(FEATURE_NAMES)] features of the returns in `box` grown by GROW_M, or None (too few points).

    Args:
        points_rect: [N, 3] points in the rectified camera frame.
        box: [7] proposal box (Box3D layout).
    """
    r = box_returns(points_rect, box)
    return None if r is None else _direction_of_returns(*r)


def _direction_of_returns(u: np.ndarray, height: np.ndarray) -> np.ndarray:
    """`direction_features` of a box's `box_returns`."""
    cabin = height > CABIN_HEIGHT
    f = [u.min(), u.max(), u.mean()]
    if cabin.sum() >= MIN_CABIN_POINTS:
        f += [u[cabin].min(), u[cabin].max(), u[cabin].mean() - 0.5 * (u.min() + u.max())]
    else:
        f += [0.0, 0.0, 0.0]
    return np.array(f + [cabin.mean()], np.float64)


PROFILE_BINS = 6     # slices of the profile along the axis
PROFILE_SPAN = 0.6   # the slices cover -PROFILE_SPAN..PROFILE_SPAN car lengths (the grown box's length)
PROFILE_NAMES = tuple(f"slice {k} {what}" for what in ("share", "top", "cabin share") for k in range(PROFILE_BINS)) \
    + ("cabin near end inside", "cabin far end inside")
PROFILE_SIZE = len(PROFILE_NAMES)


def profile_features(points_rect: np.ndarray, box) -> np.ndarray | None:
    """[PROFILE_SIZE] the returns' profile along the box's axis pointed away from the sensor, or None.

    Per slice (PROFILE_BINS equal slices of -PROFILE_SPAN..PROFILE_SPAN car lengths, near to far): the
    share of the box's returns in it, their top (box heights above the bottom; 0 when empty) and the
    share of them above CABIN_HEIGHT; then how far the cabin's near and far ends lie inside the returns'
    (car lengths; 0, 0 with fewer than MIN_CABIN_POINTS cabin returns). The cabin sits behind a car's
    centre, so its set-back from the near end tells a car seen from behind from one seen from the front
    without knowing where the box's centre is.
    """
    r = box_returns(points_rect, box)
    return None if r is None else _profile_of_returns(*r)


def _profile_of_returns(u: np.ndarray, height: np.ndarray) -> np.ndarray:
    """`profile_features` of a box's `box_returns`."""
    cabin = height > CABIN_HEIGHT
    slot = np.clip(np.floor((u + PROFILE_SPAN) / (2 * PROFILE_SPAN) * PROFILE_BINS), 0, PROFILE_BINS - 1).astype(int)
    count = np.bincount(slot, minlength=PROFILE_BINS).astype(np.float64)
    top = np.zeros(PROFILE_BINS)
    np.maximum.at(top, slot, np.maximum(height, 0.0))
    cabin_share = np.bincount(slot, weights=cabin, minlength=PROFILE_BINS) / np.maximum(count, 1.0)
    inside = [u[cabin].min() - u.min(), u.max() - u[cabin].max()] if cabin.sum() >= MIN_CABIN_POINTS else [0.0, 0.0]
    return np.concatenate([count / len(u), top, cabin_share, inside])


CUE_FEATURE_NAMES = FEATURE_NAMES + PROFILE_NAMES
# the features, the profile and a flag: 1 where the box held enough returns, else all 0
CUE_SIZE = len(CUE_FEATURE_NAMES) + 1


def cue_features(points_rect: np.ndarray, box) -> np.ndarray | None:
    """[CUE_SIZE - 1] `direction_features` then `profile_features` of one box, or None (too few points)."""
    r = box_returns(points_rect, box)  # the box's returns picked once for both
    return None if r is None else np.concatenate([_direction_of_returns(*r), _profile_of_returns(*r)])


def proposal_cues(xyz_map: np.ndarray, calib, boxes: np.ndarray, cfg, frame=None, axes=None,
                  points=None) -> np.ndarray:
    """[P, CUE_SIZE] float32 the student's `direction_cues` (`student.direction_cue`, ours): each box turned
    to its geometric axis (`proposals.rotation.proposal_axes`), its `cue_features` on the frame's LiDAR
    returns (`student.cue_points: lidar`) or the map's valid cells ("map"), and a last entry 1; all zeros
    where the box holds too few.

    Args:
        xyz_map: [H, W, C] the frame's stored XYZ map; calib: its `Calibration`;
        boxes: [P, 7] camera-frame boxes; cfg: the full `Config`; frame: a `FrameMap` of this map, if built;
        axes: [P] their `proposal_axes`, if already measured; points: [N, >= 3] the frame's velodyne
        points (`KittiDataset.points`), needed with `cue_points: lidar`.
    """
    from wspct3d_tf.proposals.alignment import FrameMap
    from wspct3d_tf.proposals.rotation import proposal_axes

    source = cfg.student.cue_points
    if source not in CUE_POINTS:
        raise ValueError(f"student.cue_points must be one of {list(CUE_POINTS)}, got {source!r}")
    if source == "lidar" and points is None:
        raise ValueError("proposal_cues: student.cue_points 'lidar' needs the frame's velodyne points (points=)")
    b = np.asarray(boxes, np.float64).reshape(-1, 7).copy()
    out = np.zeros((len(b), CUE_SIZE), np.float32)
    if not len(b):
        return out
    if frame is None:
        frame = FrameMap(xyz_map, calib, cfg.xyz_map, cfg.upm.normal_col_offset, cfg.upm.normal_max_jump)
    b[:, Box3D.RY] = proposal_axes(xyz_map, calib, b, cfg, frame=frame) if axes is None else axes
    if source == "lidar":
        velo = np.asarray(points, np.float64)[:, :3]
        returns = calib.velo_to_rect_points(velo[np.isfinite(velo).all(1)])
    else:
        returns = frame.xyz_cam[frame.valid]
    for k, box in enumerate(b):
        f = cue_features(returns, box)
        if f is not None:
            out[k, :-1], out[k, -1] = f, 1.0
    return out

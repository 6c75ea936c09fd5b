"""A label-free front / back cue of a proposal: where its points and its cabin's lie along its axis.

Seven numbers of the returns in a proposal's box (grown by GROW_M), along the box's length axis
pointed away from the sensor, in car lengths from the box centre: where the returns end, where
the cabin's (above CABIN_HEIGHT of the box height) begin and end, and the cabin's share. A car's
cabin sits behind its centre, so these tell front from back. Read by the diagnosis's linear
probe (`evaluation.direction_probe`) and, as `proposal_cues`, by a student with
`student.direction_cue` (ours), on the XYZ map's own cells, the same rule in training and at test.
"""

from __future__ import annotations

import numpy as np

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


def direction_features(points_rect: np.ndarray, box) -> np.ndarray | None:
    """[len(FEATURE_NAMES)] features of the returns in `box` grown by GROW_M, or None (too few points).

    Args:
        points_rect: [N, 3] points in the rectified camera frame.
        box: [7] proposal box (Box3D layout).
    """
    b = np.asarray(box, np.float64)
    length, height = b[Box3D.L], b[Box3D.H]
    grown = b.copy()
    grown[[Box3D.H, Box3D.W, Box3D.L]] += (GROW_M, 2 * GROW_M, 2 * GROW_M)
    p = np.asarray(points_rect, np.float64).reshape(-1, 3)
    p = p[points_in_boxes(p, grown[None])[0]]
    if len(p) < MIN_POINTS:
        return None
    u = (p[:, [0, 2]] - b[[Box3D.X, Box3D.Z]]) @ axis_away(b) / length
    cabin = (b[Box3D.Y] - p[:, 1]) > CABIN_HEIGHT * height  # camera y points down
    f = [u.min(), u.max(), u.mean()]
    if cabin.sum() >= MIN_CABIN_POINTS:
        f += [u[cabin].min(), u[cabin].max(), u[cabin].mean() - 0.5 * (u.min() + u.max())]
    else:
        f += [0.0, 0.0, 0.0]
    return np.array(f + [cabin.mean()], np.float64)


CUE_SIZE = len(FEATURE_NAMES) + 1  # the features and a flag: 1 where the box held enough returns, else all 0


def proposal_cues(xyz_map: np.ndarray, calib, boxes: np.ndarray, cfg, frame=None, axes=None) -> np.ndarray:
    """[P, CUE_SIZE] float32 the student's `direction_cues` (`student.direction_cue`, ours): each box turned
    to its geometric axis (`proposals.rotation.proposal_axes`), its `direction_features` on the map's
    valid cells, and a last entry 1; all zeros where the box holds too few cells.

    Args:
        xyz_map: [H, W, C] the frame's stored XYZ map; calib: its `Calibration`;
        boxes: [P, 7] camera-frame boxes; cfg: the full `Config`; frame: a `FrameMap` of this map, if built;
        axes: [P] their `proposal_axes`, if already measured.
    """
    from wspct3d_tf.proposals.alignment import FrameMap
    from wspct3d_tf.proposals.rotation import proposal_axes

    b = np.asarray(boxes, np.float64).reshape(-1, 7).copy()
    out = np.zeros((len(b), CUE_SIZE), np.float32)
    if not len(b):
        return out
    if frame is None:
        frame = FrameMap(xyz_map, calib, cfg.xyz_map, cfg.upm.normal_col_offset, cfg.upm.normal_max_jump)
    b[:, Box3D.RY] = proposal_axes(xyz_map, calib, b, cfg, frame=frame) if axes is None else axes
    points = frame.xyz_cam[frame.valid]
    for k, box in enumerate(b):
        f = direction_features(points, box)
        if f is not None:
            out[k, :-1], out[k, -1] = f, 1.0
    return out

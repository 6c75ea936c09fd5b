"""Rotation providers: where a proposal's initial yaw comes from.

A provider is any callable with the signature of `RotationProvider.__call__`:
it gets the frame's image (or None), the proposals' image boxes and 3D boxes, and
returns each proposal's local angle (KITTI alpha, the teacher's viewpoint). UPM
turns it into rotation_y with `geometry.angles.local_to_rotation_y` (DESIGN.md 4.1).

`GeometricRotation` (the default) needs no teacher, so UPM runs stand-alone; the
teacher module provides its own provider (`TeacherRotation`) with the same call.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from wspct3d_tf.config import UPMConfig
from wspct3d_tf.geometry.angles import rotation_y_to_local
from wspct3d_tf.geometry.boxes import Box3D
from wspct3d_tf.proposals.alignment import FrameMap, crop, inside_box


@runtime_checkable
class RotationProvider(Protocol):
    def __call__(self, image: np.ndarray | None, image_boxes: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """Local angles of P proposals.

        Args:
            image: [H, W, 3] uint8 RGB frame image, or None when not loaded.
            image_boxes: [P, 4] x1, y1, x2, y2 pixel boxes (the teacher's crops).
            boxes: [P, 7] camera-frame boxes (geometry.boxes.Box3D layout).

        Returns:
            [P] local angle (alpha) in radians.
        """
        ...


class GeometricRotation:
    """Yaw from the dominant surface-normal direction of the points around each box.

    The crop is a square footprint of side `cfg.box_size` length (a car's length, so
    a side face fits whatever the yaw) around the box's bottom centre, the box height
    high. Horizontal normals of the inside points give the face direction modulo
    pi / 2 by the circular mean of 4 * angle. Which of the two axes is the car's
    length: the points' spread along the two axes; if the larger spread exceeds
    `cfg.short_face_std` (longer than a car's rear), the length runs along it (a side
    is visible), else the one visible face is a rear or front and the length runs
    across it. Heading (r vs r + pi) is not observable this way; r is in [-pi/2, pi/2).

    Args:
        frame: per-frame map data (`alignment.FrameMap`).
        cfg: UPM settings.
    """

    def __init__(self, frame: FrameMap, cfg: UPMConfig):
        self.frame = frame
        self.cfg = cfg

    def rotation_y(self, boxes: np.ndarray) -> np.ndarray:
        """[P, 7] boxes -> [P] rotation_y estimate (ignores the boxes' own ry and size)."""
        cfg = self.cfg
        b = np.array(boxes, np.float64).reshape(-1, 7)
        if len(b) == 0:
            return np.zeros((0,), np.float64)
        sq = b.copy()
        sq[:, Box3D.H] = cfg.box_size[0]
        sq[:, Box3D.W] = sq[:, Box3D.L] = cfg.box_size[2]
        sq[:, Box3D.RY] = 0.0
        idx, local = crop(self.frame, sq, cfg.align_patch_size)
        inside = inside_box(local, sq, cfg.ground_margin)  # [P, K]
        use = inside & self.frame.normal_valid[idx]
        # circular mean of 4 beta: face directions modulo pi / 2 (cos / sin 4 beta precomputed per cell)
        c4 = np.where(use, self.frame.normal_cos4[idx], np.float32(0)).sum(1)
        s4 = np.where(use, self.frame.normal_sin4[idx], np.float32(0)).sum(1)
        face = np.arctan2(s4, c4) / 4  # [P] a face-normal angle in atan2(z, x), mod pi/2
        r0 = -face  # face normals sit at -ry + m pi/2
        # point spread along the two candidate length axes, r0 and r0 + pi/2
        n = np.maximum(inside.sum(1), 1).astype(np.float32)
        c, s = np.cos(r0)[:, None].astype(np.float32), np.sin(r0)[:, None].astype(np.float32)
        u0 = np.where(inside, local[0], np.float32(0))
        v0 = np.where(inside, local[1], np.float32(0))
        wa = c * u0 - s * v0  # along the r0 length axis (sq has ry = 0); 0 outside
        wb = s * u0 + c * v0
        std_a = np.sqrt(np.maximum((wa * wa).sum(1) / n - (wa.sum(1) / n) ** 2, 0))
        std_b = np.sqrt(np.maximum((wb * wb).sum(1) / n - (wb.sum(1) / n) ** 2, 0))
        long_a = std_a >= std_b
        side_visible = np.maximum(std_a, std_b) > cfg.short_face_std
        along_a = np.where(side_visible, long_a, ~long_a)
        ry = np.where(along_a, r0, r0 + np.pi / 2)
        ry = np.where(use.any(1), ry, cfg.default_rotation_y)
        return axis_of_yaw(ry)

    def __call__(self, image, image_boxes, boxes) -> np.ndarray:
        b = np.asarray(boxes, np.float64).reshape(-1, 7)
        return rotation_y_to_local(self.rotation_y(b), b[:, Box3D.X], b[:, Box3D.Z])


def proposal_axes(xyz_map: np.ndarray, calib, boxes: np.ndarray, cfg, frame: FrameMap | None = None) -> np.ndarray:
    """[P] float32 the student's `proposal_axes` (`crop_frame: proposal`, ours): each proposal's
    length axis as a camera rotation_y in [-pi/2, pi/2) (modulo pi; label-free, the same rule in
    training and at test).

    `cfg.student.proposal_axis` "box": the box's own rotation_y (UPM's rotation alignment fitted it
    to the points); "geometric": `GeometricRotation` again at the box's bottom centre, its square
    crop a car's length wide (no fit: a quarter turn off where the spread of a partly seen car's
    points misleads it).

    Args:
        xyz_map: [H, W, C] the frame's stored XYZ map; calib: its `Calibration`;
        boxes: [P, 7] camera-frame boxes;
        cfg: the full `Config`; frame: a `FrameMap` of this map already built, if any.
    """
    if cfg.student.proposal_axis == "box":
        return axis_of_yaw(np.asarray(boxes, np.float64).reshape(-1, 7)[:, Box3D.RY]).astype(np.float32)
    if frame is None:
        frame = FrameMap(xyz_map, calib, cfg.xyz_map, cfg.upm.normal_col_offset, cfg.upm.normal_max_jump)
    return GeometricRotation(frame, cfg.upm).rotation_y(boxes).astype(np.float32)


def axis_of_yaw(ry):
    """rotation_y -> the same axis in [-pi/2, pi/2) (numpy or a tensor: `%` is a floor modulo in both)."""
    return (ry + np.pi / 2) % np.pi - np.pi / 2

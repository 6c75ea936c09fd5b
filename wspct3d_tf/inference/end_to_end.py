"""The whole detector as one TensorFlow graph: raw points + calibration -> 3D boxes.

`EndToEndDetector` is a `tf.Module` whose `detect` (a `tf.function` with a fixed
input signature) runs, in graph ops only, what `inference.detector.Detector` runs in
numpy with UPM proposals (DESIGN.md 4.1, 6):

1. drop non-finite points; XYZ map (`proposals.xyz_layer.XYZMapEncoder`);
2. ground plane: the `plane` input, or VS3D's fallback (velodyne z = -1.73 m) when
   the plane input is all zeros (no RANSAC in the graph);
3. anchor grid on the plane, density score by bilinear sampling of the map's range
   at three lifts, threshold (> 0.8, test mode);
4. initial yaw from map surface normals (`proposals.rotation.GeometricRotation`),
   point alignment, merge of boxes moved onto the same spot with their votes
   (`UPM.dedupe`), rotation alignment, D_c and face fit, the wholeness check,
   image-box NMS ordered by votes * D_c * face fit (`tf.image.non_max_suppression`,
   IoU 0.3, at most 128);
5. the student on every proposal; rotation_y from its bins (its `rotation_frame`); re-alignment at
   that rotation (point + rotation alignment, D_c); score >= 0.05, D_c >= 0.1,
   final image-box NMS.

Each step mirrors the numpy function named in its docstring operation by operation,
in the same dtypes (float64 box geometry, float32 crops and map values), so the two
paths agree to float rounding. Ties in NMS are broken by index as in
`geometry.nms.nms_2d` (scores are turned into ranks first).

Serving signature (SavedModel endpoint `detect`, and `detect_default_plane` without
the plane input)::

    points          [N, 4] float32   velodyne x, y, z, reflectance
    P2              [3, 4] float64   KITTI calib
    R0_rect         [3, 3] float64
    Tr_velo_to_cam  [3, 4] float64
    image_shape     [2] int32        (H, W) of the camera image (boxes are clipped to it)
    plane           [4] float64      road plane a, b, c, d (camera frame); zeros = fallback
  ->
    boxes           [K, 7] float32   x, y, z (bottom centre, camera frame), h, w, l, ry
    scores          [K] float32      student car probability, decreasing
    boxes_2d        [K, 4] float32   x1, y1, x2, y2 pixels
    alpha           [K] float32      KITTI observation angle

The SavedModel needs TensorFlow only (not this package); `export_end_to_end` writes it.
"""

from __future__ import annotations

import contextlib
import math
import shutil
import tempfile
from pathlib import Path

import keras
import numpy as np
import tensorflow as tf

from wspct3d_tf.config import Config
from wspct3d_tf.models.student import student_feed, takes_direction_cues, takes_proposal_axes
from wspct3d_tf.models.student_layers import decode_rotation, student_rotation_frame
from wspct3d_tf.proposals.rotation import axis_of_yaw
from wspct3d_tf.proposals.xyz_layer import XYZMapEncoder
from wspct3d_tf.proposals.xyz_map import channel_index, xyz_channel_indices

F32, F64 = tf.float32, tf.float64
SAVED_MODEL_NAME = "end_to_end"  # folder name under the export directory
# box corner order of geometry.boxes.corners_3d: fractions of (l, h, w), y up is negative
UNIT_CORNERS = np.array([[0.5, 0, 0.5], [0.5, 0, -0.5], [-0.5, 0, -0.5], [-0.5, 0, 0.5],
                         [0.5, -1, 0.5], [0.5, -1, -0.5], [-0.5, -1, -0.5], [-0.5, -1, 0.5]])
KEY_BITS = 20  # bits per coordinate of the packed dedupe cell keys (|cell| < 2^19: far beyond the grid)


def input_signature(with_plane: bool = True) -> list:
    """The `detect` endpoint's `tf.TensorSpec`s (module doc)."""
    sig = [tf.TensorSpec([None, 4], F32, name="points"), tf.TensorSpec([3, 4], F64, name="P2"),
           tf.TensorSpec([3, 3], F64, name="R0_rect"), tf.TensorSpec([3, 4], F64, name="Tr_velo_to_cam"),
           tf.TensorSpec([2], tf.int32, name="image_shape")]
    return sig + [tf.TensorSpec([4], F64, name="plane")] if with_plane else sig


# --------------------------------------------------------------------------- small geometry

def _wrap(a):
    """Angles to [-pi, pi) (geometry.boxes.wrap_angle; floormod has numpy's sign rule)."""
    return tf.math.floormod(a + math.pi, 2 * math.pi) - math.pi


def affine(points, t):
    """[N, 3] float64 through a [4, 4] transform (proposals.xyz_map.affine, same operation order)."""
    return (points[:, 0:1] * t[None, :3, 0] + points[:, 1:2] * t[None, :3, 1] + points[:, 2:3] * t[None, :3, 2]
            + t[None, :3, 3])


def plane_height_at(plane, x, z):
    """Camera y of the plane at (x, z) (proposals.plane.plane_height_at)."""
    return -(plane[0] * x + plane[2] * z + plane[3]) / plane[1]


def corners_3d(boxes):
    """[M, 7] float64 boxes -> [M, 8, 3] corners (geometry.boxes.corners_3d)."""
    scale = tf.stack([boxes[:, 5], boxes[:, 3], boxes[:, 4]], -1)  # [M, 3] l, h, w
    local = tf.constant(UNIT_CORNERS, F64)[None] * scale[:, None, :]  # [M, 8, 3]
    c, s = tf.cos(boxes[:, 6]), tf.sin(boxes[:, 6])
    # rot = [[c, 0, s], [0, 1, 0], [-s, 0, c]] applied to each corner
    x = c[:, None] * local[..., 0] + s[:, None] * local[..., 2]
    z = -s[:, None] * local[..., 0] + c[:, None] * local[..., 2]
    return tf.stack([x, local[..., 1], z], -1) + boxes[:, None, 0:3]


def project_boxes(boxes, P2, image_shape, min_depth: float = 0.1):
    """[M, 7] -> ([M, 4] float64 clipped image boxes, [M] visible) (geometry.boxes.project_boxes_to_image)."""
    corners = corners_3d(boxes)  # [M, 8, 3]
    hom = tf.concat([corners, tf.ones_like(corners[..., :1])], -1)  # [M, 8, 4]
    proj = tf.einsum("mkj,ij->mki", hom, P2)  # [M, 8, 3]
    depth = proj[..., 2]
    valid = tf.reduce_any(depth > min_depth, axis=1)
    uv = proj[..., :2] / tf.maximum(depth, min_depth)[..., None]
    lo, hi = tf.reduce_min(uv, 1), tf.reduce_max(uv, 1)  # [M, 2]
    h = tf.cast(image_shape[0], F64)
    w = tf.cast(image_shape[1], F64)
    x1, x2 = tf.clip_by_value(lo[:, 0], 0.0, w - 1), tf.clip_by_value(hi[:, 0], 0.0, w - 1)
    y1, y2 = tf.clip_by_value(lo[:, 1], 0.0, h - 1), tf.clip_by_value(hi[:, 1], 0.0, h - 1)
    valid &= (x2 > x1) & (y2 > y1)
    return tf.stack([x1, y1, x2, y2], -1), valid


def greedy_nms(boxes, scores, iou_threshold: float, max_output: int):
    """Greedy image-box NMS, best first, ties by lower index (geometry.nms.nms_2d).

    The scores are replaced by their stable ranks, so `tf.image.non_max_suppression`
    visits the boxes in exactly numpy's order.
    """
    n = tf.shape(scores)[0]
    order = tf.argsort(-scores, stable=True)  # [N]
    rank_score = tf.cast(n - tf.range(n), F32)  # strictly decreasing along `order`
    yx = tf.gather(tf.cast(tf.gather(boxes, order), F32), [1, 0, 3, 2], axis=1)
    kept = tf.image.non_max_suppression(yx, rank_score, max_output, iou_threshold=iou_threshold)
    return tf.gather(order, kept)


# --------------------------------------------------------------------------- per-frame map data

class FrameTensors:
    """Graph twin of `proposals.alignment.FrameMap`: camera-frame cells and BEV normals.

    Attributes:
        x, y, z: [H * W] float32 camera-frame cell points (NaN where no real point).
        normal_angle: [H * W] float32; normal_valid: [H * W] bool.
        r2v, v2r: [4, 4] float64 transforms.
    """

    def __init__(self, xyz_map, v2r, r2v, map_cfg, col_offset: int, max_jump: float):
        h, w = map_cfg.height, map_cfg.width
        self.h, self.w, self.cfg = h, w, map_cfg
        self.v2r, self.r2v = v2r, r2v
        velo = tf.cast(tf.reshape(tf.gather(xyz_map, xyz_channel_indices(map_cfg), axis=-1), [-1, 3]), F64)
        valid = tf.reduce_any(velo != 0, axis=1) & ~tf.reshape(extrapolated_mask(xyz_map), [-1])
        cam = tf.cast(affine(velo, v2r), F32)  # [HW, 3]
        cam = tf.where(valid[:, None], cam, tf.constant(np.nan, F32))
        self.x, self.y, self.z = cam[:, 0], cam[:, 1], cam[:, 2]
        self.normal_angle, self.normal_valid = surface_normals(tf.reshape(cam, [h, w, 3]), col_offset, max_jump)


def extrapolated_mask(xyz_map):
    """[H, W] cells dense fill copied past a column's end (proposals.xyz_map.extrapolated_mask)."""
    same = tf.cast(tf.reduce_all(xyz_map[1:] == xyz_map[:-1], axis=-1), tf.int32)  # [H-1, W]
    top = tf.cast(tf.math.cumprod(same, axis=0), tf.bool)
    bottom = tf.cast(tf.math.cumprod(same, axis=0, reverse=True), tf.bool)
    row = tf.zeros_like(top[:1])
    return tf.concat([top, row], 0) | tf.concat([row, bottom], 0)


def surface_normals(cam, col_offset: int, max_jump: float):
    """BEV normals from row tangents (proposals.alignment.surface_normals) -> ([HW] angle, [HW] valid)."""
    k = max(int(col_offset), 1)
    dx = cam[:, 2 * k:, 0] - cam[:, :-2 * k, 0]  # [H, W - 2k]
    dz = cam[:, 2 * k:, 2] - cam[:, :-2 * k, 2]
    pad = [[0, 0], [k, k]]
    dx = tf.pad(dx, pad, constant_values=np.nan)
    dz = tf.pad(dz, pad, constant_values=np.nan)
    length = tf.sqrt(dx * dx + dz * dz)
    valid = (length > 1e-3) & (length < max_jump)  # NaN compares False
    angle = tf.where(valid, tf.atan2(dx, -dz), 0.0)
    return tf.reshape(angle, [-1]), tf.reshape(valid, [-1])


# --------------------------------------------------------------------------- crops

def map_rects(frame: FrameTensors, boxes):
    """[P, 7] -> [P, 4] continuous map rectangles r1, c1, r2, c2 (proposals.alignment.map_rects)."""
    mc = frame.cfg
    rc = map_corner_coords(frame, boxes)  # [P, 8, 2]
    lo, hi = tf.reduce_min(rc, 1), tf.reduce_max(rc, 1)
    return tf.stack([tf.clip_by_value(lo[:, 0], 0.0, mc.height), tf.clip_by_value(lo[:, 1], 0.0, mc.width),
                     tf.clip_by_value(hi[:, 0], 0.0, mc.height), tf.clip_by_value(hi[:, 1], 0.0, mc.width)], -1)


def map_corner_coords(frame: FrameTensors, boxes):
    """[P, 7] -> [P, 8, 2] continuous (row, col) of the box corners in the map (proposals.xyz_map.map_coords)."""
    mc = frame.cfg
    v = affine(tf.reshape(corners_3d(boxes), [-1, 3]), frame.r2v)  # [P * 8, 3]
    theta = tf.atan2(v[:, 1], v[:, 0])
    phi = tf.atan2(v[:, 2], tf.sqrt(tf.square(v[:, 0]) + tf.square(v[:, 1])))
    return tf.reshape(tf.stack([mc.zero_row - phi / mc.v_res, mc.center_col - theta / mc.h_res], -1), [-1, 8, 2])


def patch_indices(frame: FrameTensors, rects, size: int):
    """[P, S * S] flat cell indices of an S x S nearest resample (proposals.alignment.patch_indices)."""
    f = tf.constant((np.arange(size) + 0.5) / size, F64)[None]  # [1, S]
    r = rects[:, 0:1] + f * (rects[:, 2:3] - rects[:, 0:1])  # [P, S]
    c = rects[:, 1:2] + f * (rects[:, 3:4] - rects[:, 1:2])
    ri = tf.clip_by_value(tf.cast(tf.floor(r), tf.int32), 0, frame.h - 1)
    ci = tf.clip_by_value(tf.cast(tf.floor(c), tf.int32), 0, frame.w - 1)
    return tf.reshape(ri[:, :, None] * frame.w + ci[:, None, :], [tf.shape(rects)[0], -1])


def to_local(frame: FrameTensors, idx, boxes):
    """Cells idx [P, K] -> box-local (u, v, t) float32 (proposals.alignment.to_local)."""
    x, y, z = tf.gather(frame.x, idx), tf.gather(frame.y, idx), tf.gather(frame.z, idx)
    dx = x - tf.cast(boxes[:, 0:1], F32)
    dz = z - tf.cast(boxes[:, 2:3], F32)
    c = tf.cast(tf.cos(boxes[:, 6:7]), F32)
    s = tf.cast(tf.sin(boxes[:, 6:7]), F32)
    return c * dx - s * dz, s * dx + c * dz, tf.cast(boxes[:, 1:2], F32) - y


def inside_box(local, boxes, ground_margin: float, scale_lw: float = 1.0, scale_h: float = 1.0):
    """[P, K] bool inside the box and above the road margin (proposals.alignment.inside_box)."""
    u, v, t = local
    hl = tf.cast(boxes[:, 5:6] * scale_lw / 2, F32)
    hw = tf.cast(boxes[:, 4:5] * scale_lw / 2, F32)
    top = tf.cast(boxes[:, 3:4] * scale_h, F32)
    return (tf.abs(u) <= hl) & (tf.abs(v) <= hw) & (t >= np.float32(ground_margin)) & (t <= top)


def crop(frame: FrameTensors, boxes, size: int, rect_boxes=None):
    """(idx [P, S*S], local (u, v, t)) of each box's crop (proposals.alignment.crop)."""
    idx = patch_indices(frame, map_rects(frame, boxes if rect_boxes is None else rect_boxes), size)
    return idx, to_local(frame, idx, boxes)


def _with_size(boxes, h=None, w=None, l=None, ry=None, scale=None):  # noqa: E741  (KITTI's l)
    cols = tf.unstack(boxes, axis=1)
    if scale is not None:
        cols[3], cols[4], cols[5] = cols[3] * scale, cols[4] * scale, cols[5] * scale
    for i, v in ((3, h), (4, w), (5, l), (6, ry)):
        if v is not None:
            cols[i] = v if isinstance(v, tf.Tensor) else tf.fill(tf.shape(cols[0]), tf.constant(v, F64))
    return tf.stack(cols, 1)


# --------------------------------------------------------------------------- the detector

class EndToEndDetector(tf.Module):
    """Points + calibration -> detections, in one graph (module doc).

    Args:
        student: the trained student keras.Model (inputs xyz_map, boxes, box_indices,
            bottom_centers; outputs class_prob, rotation).
        cfg: the run's config (xyz_map, plane, upm sections; UPM proposals).
    """

    def __init__(self, student: keras.Model, cfg: Config, name: str = "end_to_end_detector"):
        super().__init__(name=name)
        if takes_direction_cues(student):
            from wspct3d_tf.errors import ConfigError

            raise ConfigError("the end-to-end graph has no front / back cue (student.direction_cue, a numpy probe "
                              "of ours); export the Keras student (tools/export.py) and run the Python Detector")
        self.student = student
        self.map_cfg = cfg.xyz_map
        self.upm = cfg.upm
        self.fallback_height = float(cfg.plane.fallback_height)
        self.rotation_decode = cfg.distill.rotation_decode  # as Detector (VS3D's circular mean by default)
        self.rotation_frame = student_rotation_frame(student)  # the bins' yaw: rotation_y (VS3D) or local
        self.proposal_axis = cfg.student.proposal_axis  # a crop_frame "proposal" student's axis
        self.encoder = XYZMapEncoder.from_map_config(cfg.xyz_map)
        u = cfg.upm
        gx = np.arange(u.x_range[0], u.x_range[1] - 1e-9, u.grid_step)
        gz = np.arange(u.z_range[0], u.z_range[1] - 1e-9, u.grid_step)
        mx, mz = np.meshgrid(gx, gz, indexing="ij")
        self._grid_x = tf.constant(mx.ravel(), F64)  # [A] the UPM anchor grid
        self._grid_z = tf.constant(mz.ravel(), F64)
        self.detect = tf.function(self._detect, input_signature=input_signature(True), autograph=False)
        self.detect_default_plane = tf.function(self._detect_default_plane, input_signature=input_signature(False),
                                                autograph=False)
        # (detections, proposals): for diagnostics and the parity test; not exported
        self.detect_with_proposals = tf.function(self._detect_with_proposals, input_signature=input_signature(True),
                                                 autograph=False)

    # ------------------------------------------------------------------ endpoints
    def _detect(self, points, P2, R0_rect, Tr_velo_to_cam, image_shape, plane):
        return self.run(points, P2, R0_rect, Tr_velo_to_cam, image_shape, plane)

    def _detect_with_proposals(self, points, P2, R0_rect, Tr_velo_to_cam, image_shape, plane):
        return self.run(points, P2, R0_rect, Tr_velo_to_cam, image_shape, plane, return_proposals=True)

    def _detect_default_plane(self, points, P2, R0_rect, Tr_velo_to_cam, image_shape):
        return self.run(points, P2, R0_rect, Tr_velo_to_cam, image_shape, tf.zeros([4], F64))

    def run(self, points, P2, R0_rect, Tr_velo_to_cam, image_shape, plane, return_proposals: bool = False):
        """The whole pipeline (module doc); with `return_proposals` also the proposal tensors."""
        points = tf.boolean_mask(points, tf.reduce_all(tf.math.is_finite(points), axis=1))
        xyz_map = self.encoder(points)  # [H, W, C]
        last = tf.constant([[0.0, 0.0, 0.0, 1.0]], F64)
        r0 = tf.concat([tf.pad(R0_rect, [[0, 0], [0, 1]]), last], 0)  # [4, 4]
        v2r = r0 @ tf.concat([Tr_velo_to_cam, last], 0)  # Calibration.velo_to_rect
        r2v = tf.linalg.inv(v2r)
        plane = self.resolve_plane(plane, v2r)
        frame = FrameTensors(xyz_map, v2r, r2v, self.map_cfg, self.upm.normal_col_offset, self.upm.normal_max_jump)
        props = self.proposals(xyz_map, frame, plane, P2, image_shape)
        dets = self.decode(xyz_map, frame, plane, P2, image_shape, props)
        return (dets, props) if return_proposals else dets

    def resolve_plane(self, plane, v2r):
        """The input plane, or VS3D's fallback (proposals.plane.fallback_plane) when it is all zeros."""
        n_cam = v2r[:3, 2]  # rotation of the velodyne z axis
        p_cam = v2r[:3, :3] @ tf.constant([[0.0], [0.0], [-self.fallback_height]], F64) + v2r[:3, 3:4]
        fb = tf.concat([n_cam, -tf.reduce_sum(n_cam * p_cam[:, 0], keepdims=True)], 0)
        fb = fb / tf.norm(fb[:3])
        fb = tf.where(fb[1] > 0, -fb, fb)
        return tf.where(tf.reduce_all(plane == 0), fb, plane)

    # ------------------------------------------------------------------ UPM, test mode
    def score_anchors(self, xyz_map, frame: FrameTensors, plane):
        """[A, 3] anchor bottom centres and [A] density scores (proposals.upm.UPM.score_anchors)."""
        u, mc = self.upm, self.map_cfg
        centers = tf.stack([self._grid_x, plane_height_at(plane, self._grid_x, self._grid_z), self._grid_z], -1)
        velo = affine(centers, frame.r2v)  # [A, 3]
        up = -frame.r2v[:3, 1]  # camera "up" (0, -1, 0) in the velodyne frame
        fov = (velo[:, 0] > 0) & (tf.abs(velo[:, 1]) < velo[:, 0] * math.tan(mc.max_azimuth))
        v = tf.cast(velo, F32)
        rmap = xyz_map[..., channel_index(mc, "range")]
        h, w = mc.height, mc.width
        flat = tf.reshape(rmap, [-1])
        real = tf.reshape((rmap > 0) & ~extrapolated_mask(xyz_map), [-1])
        best = tf.zeros_like(v[:, 0])
        inv_2s2 = np.float32(1.0 / (2 * u.range_sigma ** 2))
        for lift in (u.anchor_lift - u.lift_jitter, u.anchor_lift, u.anchor_lift + u.lift_jitter):
            p = v + tf.cast(lift * up, F32)[None]
            rxy = tf.sqrt(tf.square(p[:, 0]) + tf.square(p[:, 1]))
            r_anchor = tf.sqrt(tf.square(rxy) + tf.square(p[:, 2]))
            rows = mc.zero_row - tf.atan2(p[:, 2], rxy) / np.float32(mc.v_res)
            cols = mc.center_col - tf.atan2(p[:, 1], p[:, 0]) / np.float32(mc.h_res)
            inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
            y = tf.clip_by_value(rows - 0.5, 0.0, h - 1.0)
            x = tf.clip_by_value(cols - 0.5, 0.0, w - 1.0)
            y0 = tf.minimum(tf.cast(y, tf.int32), h - 2)
            x0 = tf.minimum(tf.cast(x, tf.int32), w - 2)
            fy, fx = y - tf.cast(y0, F32), x - tf.cast(x0, F32)
            i0 = y0 * w + x0
            v00, v01 = tf.gather(flat, i0), tf.gather(flat, i0 + 1)  # the 4 cells around the sample
            v10, v11 = tf.gather(flat, i0 + w), tf.gather(flat, i0 + w + 1)
            top = v00 * (1 - fx) + v01 * fx
            bot = v10 * (1 - fx) + v11 * fx
            r_map = top * (1 - fy) + bot * fy
            ok = tf.gather(real, i0) & tf.gather(real, i0 + 1) & tf.gather(real, i0 + w) & tf.gather(real, i0 + w + 1)
            s = tf.exp(-tf.square(r_map + np.float32(u.range_offset) - r_anchor) * inv_2s2)
            best = tf.maximum(best, tf.where(inside & ok, s, 0.0))
        return centers, tf.where(fov, best, 0.0)

    def geometric_rotation(self, frame: FrameTensors, boxes):
        """[P] rotation_y from the crop's surface normals (proposals.rotation.GeometricRotation)."""
        u = self.upm
        sq = _with_size(boxes, h=u.box_size[0], w=u.box_size[2], l=u.box_size[2], ry=0.0)
        idx, local = crop(frame, sq, u.align_patch_size)
        inside = inside_box(local, sq, u.ground_margin)  # [P, K]
        use = inside & tf.gather(frame.normal_valid, idx)
        beta = tf.cast(tf.gather(frame.normal_angle, idx), F64)
        wgt = tf.cast(use, F64)
        face = tf.atan2(tf.reduce_sum(wgt * tf.sin(4 * beta), 1), tf.reduce_sum(wgt * tf.cos(4 * beta), 1)) / 4
        r0 = -face
        n = tf.cast(tf.maximum(tf.reduce_sum(tf.cast(inside, tf.int32), 1), 1), F64)
        u0, v0 = tf.cast(local[0], F64), tf.cast(local[1], F64)
        c, s = tf.cos(r0)[:, None], tf.sin(r0)[:, None]
        wa = tf.where(inside, c * u0 - s * v0, 0.0)
        wb = tf.where(inside, s * u0 + c * v0, 0.0)
        std_a = tf.sqrt(tf.maximum(tf.reduce_sum(tf.square(wa), 1) / n - tf.square(tf.reduce_sum(wa, 1) / n), 0.0))
        std_b = tf.sqrt(tf.maximum(tf.reduce_sum(tf.square(wb), 1) / n - tf.square(tf.reduce_sum(wb, 1) / n), 0.0))
        long_a = std_a >= std_b
        along_a = tf.where(tf.maximum(std_a, std_b) > u.short_face_std, long_a, ~long_a)
        ry = tf.where(along_a, r0, r0 + math.pi / 2)
        ry = tf.where(tf.reduce_any(use, 1), ry, tf.constant(u.default_rotation_y, F64))
        return tf.math.floormod(ry + math.pi / 2, math.pi) - math.pi / 2

    def point_align(self, frame: FrameTensors, boxes, plane):
        """Shift boxes onto the object's points (proposals.alignment.point_alignment), `align_iterations` passes."""
        u = self.upm
        for _ in range(u.align_iterations):
            grown = tf.stack([boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3],
                              boxes[:, 4] + 2 * u.align_search_margin, boxes[:, 5] + 2 * u.align_search_margin,
                              boxes[:, 6]], 1)
            _, local = crop(frame, boxes, u.align_patch_size, rect_boxes=grown)
            cand = inside_box(local, grown, u.ground_margin)
            has = tf.reduce_any(cand, 1)
            c, s = tf.cos(boxes[:, 6]), tf.sin(boxes[:, 6])
            sensor_u = -(c * boxes[:, 0] - s * boxes[:, 2])
            sensor_v = -(s * boxes[:, 0] + c * boxes[:, 2])
            shifts = []
            for coord, sensor, half in ((local[0], sensor_u, boxes[:, 5] / 2), (local[1], sensor_v, boxes[:, 4] / 2)):
                lo = tf.cast(tf.reduce_min(tf.where(cand, coord, np.float32(np.inf)), 1), F64)
                hi = tf.cast(tf.reduce_max(tf.where(cand, coord, np.float32(-np.inf)), 1), F64)
                sh = tf.where(sensor < 0, lo + half, hi - half)
                shifts.append(tf.where(has, sh, 0.0))
            du, dv = shifts
            x = boxes[:, 0] + (c * du + s * dv)
            z = boxes[:, 2] + (-s * du + c * dv)
            boxes = tf.stack([x, plane_height_at(plane, x, z), z, boxes[:, 3], boxes[:, 4], boxes[:, 5],
                              boxes[:, 6]], 1)
        return boxes

    def dedupe(self, boxes, scores):
        """(kept indices ascending, their votes) of boxes moved onto the same spot (proposals.upm.UPM.dedupe)."""
        u = self.upm
        off = 1 << (KEY_BITS - 1)

        def keys(step):
            cells = tf.cast(tf.round(tf.stack([boxes[:, 0] / step, boxes[:, 2] / step, boxes[:, 6] / u.dedupe_angle],
                                              -1)), tf.int64) + off
            return cells[:, 0] * (1 << (2 * KEY_BITS)) + cells[:, 1] * (1 << KEY_BITS) + cells[:, 2]

        vcells, vidx = tf.unique(keys(u.vote_step))
        counts = tf.math.unsorted_segment_sum(tf.ones_like(vidx), vidx, tf.size(vcells))
        votes = tf.gather(counts, vidx)
        order = tf.argsort(-scores, stable=True)
        dcells, didx = tf.unique(tf.gather(keys(u.dedupe_step), order))
        first = tf.math.unsorted_segment_min(tf.range(tf.shape(order)[0]), didx, tf.size(dcells))
        keep = tf.sort(tf.gather(order, first))
        return keep, tf.gather(votes, keep)

    def rotation_align(self, frame: FrameTensors, boxes):
        """Yaw refinement from crop normals (proposals.alignment.rotation_alignment)."""
        u = self.upm
        idx, local = crop(frame, boxes, u.align_patch_size)
        use = inside_box(local, boxes, u.ground_margin) & tf.gather(frame.normal_valid, idx)
        beta = tf.gather(frame.normal_angle, idx)
        quarter = np.float32(np.pi / 2)
        d0 = tf.math.floormod(beta + tf.cast(boxes[:, 6:7], F32) + quarter / 2, quarter) - quarter / 2
        ks = np.arange(-u.rotation_steps, u.rotation_steps + 1, dtype=np.float32) * np.float32(u.rotation_step)
        tol = np.float32(np.arccos(u.normal_cos))
        counts = tf.stack([tf.reduce_sum(tf.cast(use & (tf.abs(d0 + dk) < tol), tf.int64), 1) for dk in ks], -1)
        total = tf.reduce_sum(counts, 1)
        weighted = tf.reduce_sum(tf.cast(counts, F64) * tf.constant(ks.astype(np.float64), F64)[None], 1)
        delta = tf.where(total > 0, weighted / tf.cast(tf.maximum(total, 1), F64), 0.0)
        ry = tf.math.floormod(boxes[:, 6] + delta + math.pi, 2 * math.pi) - math.pi
        return _with_size(boxes, ry=ry)

    def density(self, frame: FrameTensors, boxes):
        """[P] float32 D_c (proposals.alignment.density)."""
        _, local = crop(frame, boxes, self.upm.patch_size)
        return tf.cast(tf.reduce_mean(tf.cast(inside_box(local, boxes, self.upm.ground_margin), F64), 1), F32)

    def density_and_fit(self, frame: FrameTensors, boxes):
        """([P] float32 D_c, [P] float32 face fit) from one crop (proposals.alignment.density_and_fit)."""
        u = self.upm
        _, local = crop(frame, boxes, u.patch_size)
        inside = inside_box(local, boxes, u.ground_margin)  # [P, K]
        n_in = tf.reduce_sum(tf.cast(inside, F64), 1)
        c, s = tf.cos(boxes[:, 6]), tf.sin(boxes[:, 6])
        half = tf.constant(0.5, F64)
        near_u = tf.where(-(c * boxes[:, 0] - s * boxes[:, 2]) < 0, -half, half) * boxes[:, 5]
        near_v = tf.where(-(s * boxes[:, 0] + c * boxes[:, 2]) < 0, -half, half) * boxes[:, 4]
        tol = np.float32(u.face_tolerance)
        on_face = ((tf.abs(local[0] - tf.cast(near_u, F32)[:, None]) < tol)
                   | (tf.abs(local[1] - tf.cast(near_v, F32)[:, None]) < tol))
        fit = tf.reduce_sum(tf.cast(inside & on_face, F64), 1) / tf.maximum(n_in, 1.0)
        k = tf.cast(tf.shape(inside)[1], F64)
        return tf.cast(n_in / k, F32), tf.cast(fit, F32)

    def wholeness_ratio(self, frame: FrameTensors, boxes):
        """[P] points in the enlarged box over points in the box (proposals.alignment.wholeness_ratio)."""
        u = self.upm
        e = 1.0 + u.wholeness_epsilon
        _, local = crop(frame, boxes, u.align_patch_size, rect_boxes=_with_size(boxes, scale=e))
        n_in = tf.reduce_sum(tf.cast(inside_box(local, boxes, u.ground_margin), F64), 1)
        n_big = tf.reduce_sum(tf.cast(inside_box(local, boxes, u.ground_margin, e, e), F64), 1)
        return tf.where(n_in > 0, n_big / tf.maximum(n_in, 1.0), np.inf)

    def map_boxes(self, frame: FrameTensors, boxes):
        """[P, 4] normalised y1, x1, y2, x2 map boxes (proposals.xyz_map.boxes_to_map_boxes)."""
        mc = frame.cfg
        r = map_corner_coords(frame, boxes)  # [P, 8, 2]
        ny = (r[..., 0] - 0.5) / max(mc.height - 1, 1)
        nx = (r[..., 1] - 0.5) / max(mc.width - 1, 1)
        out = tf.stack([tf.reduce_min(ny, 1), tf.reduce_min(nx, 1), tf.reduce_max(ny, 1), tf.reduce_max(nx, 1)], -1)
        return tf.cast(tf.clip_by_value(out, 0.0, 1.0), F32)

    def proposals(self, xyz_map, frame: FrameTensors, plane, P2, image_shape) -> dict:
        """Test-mode UPM proposals (proposals.upm.UPM.propose, training=False) as a dict of tensors."""
        u = self.upm
        centers, scores = self.score_anchors(xyz_map, frame, plane)
        keep = tf.where(scores > u.test_score_threshold)[:, 0]
        centers, scores = tf.gather(centers, keep), tf.gather(scores, keep)
        first = _with_size(tf.concat([centers, tf.zeros_like(centers), tf.zeros_like(centers[:, :1])], 1),
                           h=u.first_crop_size[0], w=u.first_crop_size[1], l=u.first_crop_size[2], ry=0.0)
        ry = self.geometric_rotation(frame, first)
        local = _wrap(ry - math.pi / 2 + tf.atan2(centers[:, 2], centers[:, 0]))  # provider's local angle
        ry = _wrap(local + math.pi / 2 - tf.atan2(centers[:, 2], centers[:, 0]))  # UPM: back to rotation_y
        boxes = _with_size(first, h=u.box_size[0], w=u.box_size[1], l=u.box_size[2], ry=ry)
        boxes = self.point_align(frame, boxes, plane)
        sel, votes = self.dedupe(boxes, scores)
        boxes, scores = tf.gather(boxes, sel), tf.gather(scores, sel)
        boxes = self.rotation_align(frame, boxes)
        dens, fit = self.density_and_fit(frame, boxes)
        ok = dens >= u.density_threshold
        ok &= ~(self.wholeness_ratio(frame, boxes) > u.wholeness_ratio)
        img, visible = project_boxes(boxes, P2, image_shape)
        ok &= visible
        idx = tf.where(ok)[:, 0]
        rank = tf.gather(tf.cast(votes, F64) * tf.cast(dens, F64) * tf.cast(fit, F64), idx)  # UPM's NMS order
        boxes, scores, dens, img = (tf.gather(t, idx) for t in (boxes, scores, dens, img))
        order = greedy_nms(img, rank, u.nms_iou, u.max_proposals)
        boxes, scores, dens, img = (tf.gather(t, order) for t in (boxes, scores, dens, img))
        boxes32 = tf.cast(boxes, F32)  # Proposals hold float32 (proposals.types)
        return {"boxes": boxes32, "score": scores, "density": dens, "image_boxes": tf.cast(img, F32),
                "map_boxes": self.map_boxes(frame, boxes),
                "bottom_centers_velo": tf.cast(affine(boxes[:, 0:3], frame.r2v), F32)}

    # ------------------------------------------------------------------ student + decoding
    def student_outputs(self, xyz_map, props: dict, frame: FrameTensors | None = None):
        """Student car probability [P] and rotation [P] in its `rotation_frame` (Detector.predict),
        with one dummy box appended so an empty frame still has a batch. `frame` gives the
        proposals' geometric axes to a student that takes them (`crop_frame: proposal`)."""
        boxes = tf.concat([props["map_boxes"], tf.constant([[0.0, 0.0, 0.1, 0.1]], F32)], 0)
        centers = tf.concat([props["bottom_centers_velo"], tf.zeros([1, 3], F32)], 0)
        axes = None
        if takes_proposal_axes(self.student):
            if frame is None:
                raise ValueError("student_outputs: this student takes the proposals' axes; give the frame")
            b = tf.cast(props["boxes"], F64)  # proposals.rotation.proposal_axes
            geo = axis_of_yaw(b[:, 6]) if self.proposal_axis == "box" else self.geometric_rotation(frame, b)
            axes = tf.concat([tf.cast(geo, F32), tf.zeros([1], F32)], 0)
        out = self.student(student_feed(self.student, xyz_map[None], boxes, tf.zeros([tf.shape(boxes)[0]], tf.int32),
                                        centers, axes), training=False)
        rot = decode_rotation(out["rotation_prob"], self.rotation_decode)
        return tf.reshape(out["class_prob"], [-1])[:-1], tf.reshape(rot, [-1])[:-1]

    def decode(self, xyz_map, frame: FrameTensors, plane, P2, image_shape, props: dict) -> dict:
        """Final detections (inference.detector.decode_detections with re-alignment)."""
        u = self.upm
        prob, rot = self.student_outputs(xyz_map, props, frame)
        b = tf.cast(props["boxes"], F64)
        ry = _wrap(tf.cast(rot, F64)) if self.rotation_frame == "rotation_y" else \
            _wrap(tf.cast(rot, F64) + math.pi / 2 - tf.atan2(b[:, 2], b[:, 0]))
        boxes = _with_size(b, h=u.box_size[0], w=u.box_size[1], l=u.box_size[2], ry=ry)
        boxes = self.rotation_align(frame, self.point_align(frame, boxes, plane))
        dens = self.density(frame, boxes)
        score = tf.cast(prob, F64)
        img, visible = project_boxes(boxes, P2, image_shape)
        keep = tf.where((score >= u.min_score) & (dens >= u.min_density) & visible)[:, 0]
        sel = tf.gather(keep, greedy_nms(tf.gather(img, keep), tf.gather(score, keep), u.nms_iou, u.max_proposals))
        boxes = tf.gather(boxes, sel)
        alpha = _wrap(boxes[:, 6] - tf.atan2(boxes[:, 0], boxes[:, 2]))
        return {"boxes": tf.cast(boxes, F32), "scores": tf.cast(tf.gather(score, sel), F32),
                "boxes_2d": tf.cast(tf.gather(img, sel), F32), "alpha": tf.cast(alpha, F32)}


# --------------------------------------------------------------------------- export

def export_end_to_end(student: keras.Model, cfg: Config, out_dir: str | Path) -> Path:
    """Write the end-to-end SavedModel to OUT/end_to_end/ (atomically: staged, then moved in).

    Endpoints: `detect(points, P2, R0_rect, Tr_velo_to_cam, image_shape, plane)` and
    `detect_default_plane(...)` without the plane (module doc). Serve it with
    `tf.saved_model.load(path).detect(...)`, no wspct3d_tf import needed.

    Returns:
        the SavedModel folder.
    """
    if cfg.student.proposals != "upm":
        from wspct3d_tf.errors import ConfigError

        raise ConfigError(f"the end-to-end export runs UPM proposals in the graph; student.proposals is "
                          f"{cfg.student.proposals!r} (export a UPM variant, 1-4, or pass --set student.proposals=upm)")
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    target = out / SAVED_MODEL_NAME
    module = EndToEndDetector(student, cfg)
    tmp = Path(tempfile.mkdtemp(prefix=".end_to_end.", dir=out))
    try:
        staged = tmp / SAVED_MODEL_NAME
        archive = keras.export.ExportArchive()
        archive.track(student)
        archive.add_endpoint("detect", module.detect, input_signature=input_signature(True))
        archive.add_endpoint("detect_default_plane", module.detect_default_plane,
                             input_signature=input_signature(False))
        archive.write_out(str(staged), verbose=False)
        if target.exists():
            old = tmp / "previous"
            target.rename(old)
        staged.rename(target)
    finally:
        with contextlib.suppress(FileNotFoundError):
            shutil.rmtree(tmp)
    return target


def calib_inputs(calib) -> dict:
    """The calibration tensors of the `detect` signature from a `Calibration`."""
    return {"P2": tf.constant(calib.P2, F64), "R0_rect": tf.constant(calib.R0_rect, F64),
            "Tr_velo_to_cam": tf.constant(calib.Tr_velo_to_cam, F64)}

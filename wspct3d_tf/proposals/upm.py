"""UPM: VS3D's unsupervised proposal module (DESIGN.md 4.1).

Pipeline of `UPM.propose` for one frame:

1. `anchor_grid`: bottom centres on a 0.2 m grid over camera x in [-35, 35),
   z in [0, 70) (122,500 anchors), y on the ground plane.
2. `score_anchors`: lift each anchor 0.2 / 0.4 / 0.6 m above the road, bilinear
   sample the map's range where it projects, score
   exp(-(r_map + 1.5 - r_anchor)^2 / (2 * 0.5^2)) (max over lifts). Only anchors
   inside the map's field of view are probed, and only where all four bilinear
   neighbours are real surfaces (not cells dense fill copied past a column's first
   or last return, `xyz_map.extrapolated_mask`); the others score 0.
3. Keep score > 0.9 (training) or > 0.8 (test); in training at most `max_anchors`.
4. Initial yaw from the rotation provider (teacher, or `GeometricRotation`), on
   the first crop cube (1.5 x 2.5 x 2.5 m at rotation 0).
5. Car box (1.45, 1.55, 4.00), point alignment (`align_iterations` passes of VS3D
   points_alignment with a `align_search_margin` reach), merge of boxes aligned onto
   the same spot (`UPM.dedupe`), rotation alignment (VS3D rotation_align).
6. Density D_c; drop D_c < delta and boxes whose (1 + epsilon) enlargement holds
   more than `wholeness_ratio` times the points (partial objects).
7. Test only: NMS on the projected image boxes (IoU 0.3), at most 128.
   The NMS order is votes * D_c * face fit (ours): votes = how many anchors point
   alignment moved onto (nearly) the same box (`UPM.dedupe`), D_c = how much of the
   box the object fills, face fit = the share of its inside points that lie on its
   sensor-facing faces (`alignment.density_and_fit`). The density score itself is ~1
   for hundreds of anchors per frame and cannot tell a well-aligned box from its
   neighbours. (Synthetic val, near cars: recall at BEV IoU 0.3 0.914 with D_c alone,
   0.931 with votes * D_c, 0.949 with the face fit.)
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from wspct3d_tf.config import UPMConfig, XYZMapConfig
from wspct3d_tf.geometry.angles import local_to_rotation_y
from wspct3d_tf.geometry.boxes import Box3D, project_boxes_to_image
from wspct3d_tf.proposals.alignment import (FrameMap, density, density_and_fit, point_alignment,
                                            rotation_alignment, wholeness_ratio)
from wspct3d_tf.proposals.plane import plane_height_at
from wspct3d_tf.proposals.rotation import GeometricRotation
from wspct3d_tf.proposals.types import Proposals
from wspct3d_tf.proposals.xyz_map import affine, boxes_to_map_boxes, channel_index, extrapolated_mask


@dataclasses.dataclass
class AnchorSet:
    """Scored anchors.

    Attributes:
        centers: [A, 3] float64 bottom centres (camera frame).
        scores: [A] float32 density score in [0, 1].
    """

    centers: np.ndarray
    scores: np.ndarray


@dataclasses.dataclass
class AlignedBoxes:
    """One frame's aligned, merged, checked boxes before ranking and NMS (`UPM.aligned_boxes`).

    Attributes:
        boxes: [P, 7] float64; scores: [P] anchor density scores; votes: [P] anchors merged
        onto each box (`UPM.dedupe`); density: [P] D_c; fit: [P] face fit; ok: [P] bool, the
        box passes D_c >= delta, wholeness and lies in the image; image_boxes: [P, 4].
    """

    boxes: np.ndarray
    scores: np.ndarray
    votes: np.ndarray
    density: np.ndarray
    fit: np.ndarray
    ok: np.ndarray
    image_boxes: np.ndarray


def nms_2d(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float, max_out: int) -> np.ndarray:
    """Greedy NMS on [P, 4] x1, y1, x2, y2 boxes; returns kept indices, best first.

    Uses `geometry.nms.nms_2d` when the project provides it.
    """
    try:
        from wspct3d_tf.geometry.nms import nms_2d as _nms  # type: ignore[attr-defined]
    except ImportError:
        _nms = None
    if _nms is not None:
        return np.asarray(_nms(boxes, scores, iou_threshold, max_out), dtype=np.int64)
    b = np.asarray(boxes, np.float64)
    order = np.argsort(-np.asarray(scores), kind="stable")
    area = np.maximum(b[:, 2] - b[:, 0], 0) * np.maximum(b[:, 3] - b[:, 1], 0)
    keep = []
    while len(order) and len(keep) < max_out:
        i = order[0]
        keep.append(i)
        rest = order[1:]
        w = np.maximum(np.minimum(b[i, 2], b[rest, 2]) - np.maximum(b[i, 0], b[rest, 0]), 0)
        h = np.maximum(np.minimum(b[i, 3], b[rest, 3]) - np.maximum(b[i, 1], b[rest, 1]), 0)
        inter = w * h
        iou = inter / np.maximum(area[i] + area[rest] - inter, 1e-9)
        order = rest[iou <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


class UPM:
    """The unsupervised proposal module.

    Args:
        cfg: UPM settings (VS3D defaults).
        map_cfg: XYZ map geometry the maps were built with.
    """

    def __init__(self, cfg: UPMConfig, map_cfg: XYZMapConfig):
        self.cfg = cfg
        self.map_cfg = map_cfg
        x = np.arange(cfg.x_range[0], cfg.x_range[1] - 1e-9, cfg.grid_step)  # [350]
        z = np.arange(cfg.z_range[0], cfg.z_range[1] - 1e-9, cfg.grid_step)  # [350]
        gx, gz = np.meshgrid(x, z, indexing="ij")
        self._grid_xz = np.stack([gx.ravel(), gz.ravel()], -1)  # [A, 2]

    # ------------------------------------------------------------------ anchors
    def anchor_grid(self, plane: np.ndarray) -> np.ndarray:
        """[A, 3] anchor bottom centres (camera frame) on the plane (122,500 by default)."""
        x, z = self._grid_xz[:, 0], self._grid_xz[:, 1]
        return np.stack([x, plane_height_at(plane, x, z), z], -1)

    def score_anchors(self, xyz_map: np.ndarray, plane: np.ndarray, calib) -> AnchorSet:
        """Density score of every anchor (VS3D), see module doc step 2.

        Args:
            xyz_map: [H, W, C] dense XYZ map.
            plane: [4] ground plane.
            calib: `Calibration`.

        Returns:
            `AnchorSet` over the full grid (scores 0 outside the map's field of view).
        """
        cfg, mc = self.cfg, self.map_cfg
        centers = self.anchor_grid(plane)  # [A, 3]
        scores = np.zeros(len(centers), np.float32)
        t = calib.rect_to_velo  # [4, 4]
        velo = affine(centers, t)  # [A, 3]
        up = t[:3, :3] @ np.array([0.0, -1.0, 0.0])  # camera "up" in the velodyne frame
        # cheap field-of-view pre-filter on azimuth (no trig): x > 0, |y| < x tan(max_azimuth)
        fov = (velo[:, 0] > 0) & (np.abs(velo[:, 1]) < velo[:, 0] * np.tan(mc.max_azimuth))
        idx = np.nonzero(fov)[0]
        vx, vy, vz = (np.ascontiguousarray(velo[idx, i], dtype=np.float32) for i in range(3))  # [A'] each
        range_map = np.ascontiguousarray(xyz_map[..., channel_index(mc, "range")], dtype=np.float32)
        h, w = range_map.shape
        flat = range_map.reshape(-1)
        real = ((range_map > 0) & ~extrapolated_mask(xyz_map)).reshape(-1)  # probe only real surfaces
        best = np.zeros(len(idx), np.float32)
        inv_2s2 = np.float32(1.0 / (2 * cfg.range_sigma ** 2))
        f32 = np.float32
        for lift in (cfg.anchor_lift - cfg.lift_jitter, cfg.anchor_lift, cfg.anchor_lift + cfg.lift_jitter):
            ux, uy, uz = (f32(lift * u) for u in up)
            px, py, pz = vx + ux, vy + uy, vz + uz  # [A'] probe point
            rxy2 = px * px + py * py
            r_anchor = np.sqrt(rxy2 + pz * pz)
            rows = f32(mc.zero_row) - np.arctan2(pz, np.sqrt(rxy2)) * f32(1.0 / mc.v_res)  # map_coords
            cols = f32(mc.center_col) - np.arctan2(py, px) * f32(1.0 / mc.h_res)
            inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
            # bilinear between cell centres (i + 0.5), as crop_and_resize with a 1 x 1 crop
            y = np.clip(rows - f32(0.5), 0, h - 1)
            x = np.clip(cols - f32(0.5), 0, w - 1)
            y0 = np.minimum(y.astype(np.intp), h - 2)
            x0 = np.minimum(x.astype(np.intp), w - 2)
            fy, fx = y - y0.astype(np.float32), x - x0.astype(np.float32)
            i0 = y0 * w + x0
            top = flat[i0] * (1 - fx) + flat[i0 + 1] * fx
            bot = flat[i0 + w] * (1 - fx) + flat[i0 + w + 1] * fx
            r_map = top * (1 - fy) + bot * fy
            inside &= real[i0] & real[i0 + 1] & real[i0 + w] & real[i0 + w + 1]
            e = r_map + f32(cfg.range_offset) - r_anchor
            s = np.exp(-(e * e) * inv_2s2)
            best = np.maximum(best, np.where(inside, s, f32(0)))
        scores[idx] = best
        return AnchorSet(centers, scores)

    # ------------------------------------------------------------------ boxes
    def frame_map(self, xyz_map: np.ndarray, calib) -> FrameMap:
        """Per-frame crop data (camera-frame XYZ and normals) for the alignment steps."""
        return FrameMap(xyz_map, calib, self.map_cfg, self.cfg.normal_col_offset, self.cfg.normal_max_jump)

    def initial_boxes(self, centers: np.ndarray, size) -> np.ndarray:
        """[P, 3] bottom centres -> [P, 7] boxes of `size` (h, w, l) at rotation 0."""
        n = len(centers)
        return np.concatenate([centers, np.tile(np.asarray(size, np.float64), (n, 1)), np.zeros((n, 1))], 1)

    def point_align(self, frame: FrameMap, boxes: np.ndarray, plane: np.ndarray) -> np.ndarray:
        """Point alignment of [P, 7] boxes (VS3D points_alignment), `align_iterations` passes."""
        cfg = self.cfg
        for _ in range(cfg.align_iterations):
            boxes = point_alignment(frame, boxes, plane, cfg.align_patch_size, cfg.ground_margin,
                                    cfg.align_search_margin)
        return boxes

    def rotation_align(self, frame: FrameMap, boxes: np.ndarray) -> np.ndarray:
        """Rotation alignment of [P, 7] boxes (VS3D rotation_align)."""
        cfg = self.cfg
        return rotation_alignment(frame, boxes, cfg.align_patch_size, cfg.ground_margin, cfg.rotation_step,
                                  cfg.rotation_steps, cfg.normal_cos)

    def box_checks(self, frame: FrameMap, boxes: np.ndarray, calib, image_shape: tuple[int, int]):
        """D_c [P], face fit [P], ok [P] (D_c >= delta, wholly identified, in the image) and
        the projected image boxes [P, 4] of aligned boxes (shared with UVPM)."""
        cfg = self.cfg
        dens, fit = density_and_fit(frame, boxes, cfg.patch_size, cfg.ground_margin, cfg.face_tolerance)
        ok = dens >= cfg.density_threshold
        ratio = wholeness_ratio(frame, boxes[ok], cfg.align_patch_size, cfg.ground_margin, cfg.wholeness_epsilon)
        ok[np.nonzero(ok)[0][ratio > cfg.wholeness_ratio]] = False
        img_boxes, valid = project_boxes_to_image(boxes, calib.P2, image_shape)
        return dens, fit, ok & valid, img_boxes

    def dedupe(self, boxes: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Merge boxes that alignment moved onto the same spot, and count each spot's votes.

        Boxes whose (x, z) agree within `dedupe_step` and yaw within `dedupe_angle` cells
        are one box; the survivor is the best scoring (ties: lower index). Its votes are
        the number of anchors whose aligned box falls into its coarser `vote_step` cell:
        point alignment pulls the anchors all around an object onto the same box, so a
        well-aligned box collects many votes.

        Returns:
            keep: [K] indices into `boxes`, ascending.
            votes: [K] int64 votes of the kept boxes.
        """
        cfg = self.cfg
        b = np.asarray(boxes, np.float64)

        def cells(step):
            return np.stack([np.round(b[:, Box3D.X] / step), np.round(b[:, Box3D.Z] / step),
                             np.round(b[:, Box3D.RY] / cfg.dedupe_angle)], -1).astype(np.int64)

        _, inv, counts = np.unique(cells(cfg.vote_step), axis=0, return_inverse=True, return_counts=True)
        votes = counts[inv.reshape(-1)]
        order = np.argsort(-np.asarray(scores), kind="stable")
        _, first = np.unique(cells(cfg.dedupe_step)[order], axis=0, return_index=True)
        keep = np.sort(order[first])
        return keep, votes[keep]

    def density(self, xyz_map: np.ndarray, boxes: np.ndarray, calib, frame: FrameMap | None = None) -> np.ndarray:
        """Normalised density D_c of [P, 7] boxes ([P] in [0, 1]); see alignment.density."""
        frame = frame or self.frame_map(xyz_map, calib)
        return density(frame, np.asarray(boxes, np.float64).reshape(-1, 7), self.cfg.patch_size,
                       self.cfg.ground_margin)

    # ------------------------------------------------------------------ proposals
    def aligned_boxes(self, xyz_map: np.ndarray, plane: np.ndarray, calib, image_shape: tuple[int, int],
                      image=None, rotation_provider=None, training: bool = False,
                      rng: np.random.Generator | None = None, max_anchors: int = 1024,
                      lap=lambda name: None, anchors: AnchorSet | None = None) -> "AlignedBoxes":
        """Steps 1-6 of the module doc (everything before the NMS) for one frame; `propose`
        ranks and suppresses these, UVPM's "anchors" candidates re-rank them (shared).

        `lap(name)` is called after the "score", "rotation" and "align" stages (timings);
        `anchors`: this frame's `score_anchors`, when the caller has them already.
        """
        cfg = self.cfg
        anchors = anchors if anchors is not None else self.score_anchors(xyz_map, plane, calib)
        thr = cfg.train_score_threshold if training else cfg.test_score_threshold
        passed = anchors.scores > thr
        stride = max(int(cfg.test_anchor_stride), 1)
        if not training and stride > 1:  # keep every stride-th grid anchor along x and z (speed)
            n_z = len(np.arange(cfg.z_range[0], cfg.z_range[1] - 1e-9, cfg.grid_step))
            i_x, i_z = np.divmod(np.arange(len(passed)), n_z)
            passed &= (i_x % stride == 0) & (i_z % stride == 0)
        keep = np.nonzero(passed)[0]
        if training and len(keep) > max_anchors:
            if rng is not None:
                keep = np.sort(rng.choice(keep, max_anchors, replace=False))
            else:
                keep = keep[np.argsort(-anchors.scores[keep], kind="stable")[:max_anchors]]
        centers, scores = anchors.centers[keep], anchors.scores[keep]
        lap("score")
        frame = self.frame_map(xyz_map, calib)
        first = self.initial_boxes(centers, cfg.first_crop_size)
        first_img, _ = project_boxes_to_image(first, calib.P2, image_shape)
        provider = rotation_provider if rotation_provider is not None else GeometricRotation(frame, cfg)
        local = np.asarray(provider(image, first_img.astype(np.float32), first), np.float64).reshape(-1)
        boxes = self.initial_boxes(centers, cfg.box_size)
        boxes[:, Box3D.RY] = local_to_rotation_y(local, centers[:, 0], centers[:, 2])
        lap("rotation")
        boxes = self.point_align(frame, boxes, plane)
        sel, votes = self.dedupe(boxes, scores)
        boxes, scores = boxes[sel], scores[sel]
        boxes = self.rotation_align(frame, boxes)
        lap("align")
        dens, fit, ok, img_boxes = self.box_checks(frame, boxes, calib, image_shape)
        return AlignedBoxes(boxes, scores, votes, dens, fit, ok, img_boxes)

    def propose(self, xyz_map: np.ndarray, plane: np.ndarray, calib, image_shape: tuple[int, int],
                image: np.ndarray | None = None, rotation_provider=None, training: bool = False,
                rng: np.random.Generator | None = None, max_anchors: int = 1024,
                timings: dict | None = None, clock=time.perf_counter) -> Proposals:
        """Proposals of one frame (module doc).

        Args:
            xyz_map: [H, W, C] dense XYZ map.
            plane: [4] ground plane (camera frame).
            calib: `Calibration`.
            image_shape: (H, W) of the camera image (image boxes are clipped to it).
            image: [H, W, 3] RGB image for a teacher provider, or None.
            rotation_provider: see rotation.RotationProvider; None = `GeometricRotation`.
            training: True -> score > 0.9, at most `max_anchors`, no NMS;
                False -> score > 0.8, NMS IoU 0.3, at most `max_proposals`.
            rng: when given and more than `max_anchors` anchors pass in training, a
                random subset is kept (else the best scoring).
            max_anchors: DistillConfig.max_anchors (VS3D: 1024).
            timings: optional dict that receives per-stage seconds.
            clock: the timer for `timings` (benchmarks pass `time.process_time` on busy machines).

        Returns:
            `Proposals` (possibly empty).
        """
        cfg = self.cfg
        tick = clock()
        stamp = {}

        def lap(name):
            nonlocal tick
            now = clock()
            stamp[name] = now - tick
            tick = now

        chain = self.aligned_boxes(xyz_map, plane, calib, image_shape, image, rotation_provider, training,
                                   rng, max_anchors, lap)
        ok = chain.ok
        rank = (chain.votes * chain.density * chain.fit)[ok]
        boxes, scores, dens, img_boxes = chain.boxes[ok], chain.scores[ok], chain.density[ok], chain.image_boxes[ok]
        lap("density")
        if not training and len(boxes):
            sel = nms_2d(img_boxes, rank, cfg.nms_iou, cfg.max_proposals)
            boxes, scores, dens, img_boxes = boxes[sel], scores[sel], dens[sel], img_boxes[sel]
        lap("nms")
        if timings is not None:
            timings.update(stamp)
        if len(boxes) == 0:
            return Proposals.empty()
        f = np.float32
        return Proposals(
            boxes=boxes.astype(f), score=scores.astype(f), density=dens.astype(f),
            image_boxes=img_boxes.astype(f), map_boxes=boxes_to_map_boxes(boxes, calib, self.map_cfg),
            bottom_centers_velo=affine(boxes[:, Box3D.CENTER], calib.rect_to_velo).astype(f))


def benchmark_upm(dataset, frame_ids, cfg, repeats: int = 3, clock: str = "wall") -> dict:
    """Median per-stage times (ms) of map building and UPM on real frames.

    Args:
        dataset: `KittiDataset`.
        frame_ids: frames to time.
        cfg: the project `Config` (uses `xyz_map`, `plane`, `upm`, `distill.max_anchors`).
        repeats: runs per frame.
        clock: "wall" (`time.perf_counter`) or "cpu" (`time.process_time`: this process's CPU
            time, the fairer number on a machine shared with other jobs; the code is single-threaded).

    Returns:
        {"xyz_map_ms", "plane_ms", "score_ms", "rotation_ms", "align_ms", "density_ms",
         "nms_ms", "score_align_ms" (anchor scoring + rotation + alignment), "upm_test_ms"
         (score to NMS), "upm_train_ms", "points", "proposals"}:
        medians over frames x repeats.
    """
    from wspct3d_tf.proposals.plane import fit_ground_plane
    from wspct3d_tf.proposals.xyz_map import build_xyz_map

    if clock not in ("wall", "cpu"):
        raise ValueError(f"clock must be 'wall' or 'cpu', got {clock!r}")
    now = time.perf_counter if clock == "wall" else time.process_time
    upm = UPM(cfg.upm, cfg.xyz_map)
    rec: dict[str, list] = {}

    def add(k, v):
        rec.setdefault(k, []).append(v)

    for fid in frame_ids:
        pts, calib = dataset.points(fid), dataset.calib(fid)
        shape = dataset.image_shape(fid) if (dataset.dir / "image_2").is_dir() else (375, 1242)
        for _ in range(repeats):
            t = now()
            m = build_xyz_map(pts, cfg.xyz_map)
            add("xyz_map_ms", 1e3 * (now() - t))
            t = now()
            plane = dataset.plane(fid)
            if plane is None:
                plane = fit_ground_plane(pts, calib, cfg.plane).plane
            add("plane_ms", 1e3 * (now() - t))
            tim: dict = {}
            t = now()
            props = upm.propose(m, plane, calib, shape, training=False, timings=tim, clock=now)
            add("upm_test_ms", 1e3 * (now() - t))
            for k, v in tim.items():
                add(f"{k}_ms", 1e3 * v)
            add("score_align_ms", 1e3 * (tim["score"] + tim["rotation"] + tim["align"]))
            t = now()
            upm.propose(m, plane, calib, shape, training=True, max_anchors=cfg.distill.max_anchors)
            add("upm_train_ms", 1e3 * (now() - t))
            add("points", len(pts))
            add("proposals", len(props))
    return {k: float(np.median(v)) for k, v in rec.items()}

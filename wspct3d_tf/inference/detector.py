"""`Detector`: proposals + student -> final KITTI detections (DESIGN.md sections 4.1 and 6).

Per frame:

1. the XYZ map (cached `xyz_map/ID.npy`, else built from the scan) and the ground plane;
2. what the student looks at (`DistillConfig.detect_anchors`, UPM only): "all" (VS3D
   main.py) every anchor with density score > 0.8, unaligned, cropped as the
   1.5 x 2.5 x 2.5 m cube at yaw 0 (as in training with `train_anchors: all`), then the
   image-box NMS (IoU 0.3, at most 128) of the car boxes at the student's yaw ranked by
   the student's score, then point alignment of the survivors at that yaw, score >= 0.05
   and density >= 0.1 (`detect_anchors_frame`); or "proposals" (ours, and UVPM's):
   test-mode proposals (cached `proposals_{module}_test/ID.npz`, else the proposer's
   `propose(..., training=False)`: score > 0.8, pre-pruned by votes x D_c x fit, NMS 0.3,
   at most 128), and steps 3-5;
3. the student on every proposal: car probability, rotation (local angle; from its bins by
   VS3D's circular mean, or the axial decode, `DistillConfig.rotation_decode`);
4. rotation_y = local + pi/2 - atan2(z, x); the box (fixed car size) is re-aligned with
   UPM's point and rotation alignment at the student's rotation (VS3D), and its
   density D_c recomputed. Other yaw sources (`DistillConfig.detect_rotation`):
   "snapped" takes the face direction (geometric yaw + k * 2 pi / n, `snap_directions`
   n; around the proposal's own yaw, or the yaw recomputed from the points at the box,
   `snap_reference`; "auto": UPM's own (geometric, aligned), for UVPM the points'
   since its yaw comes from its rotation head) nearest to the student's rotation, i.e. VS3D's
   rotation alignment with a search over every face instead of +-0.12 rad;
   "geometric" takes the geometric yaw alone; "proposal" keeps the proposal box;
5. score = the student's car probability; keep score >= 0.05 and density >= 0.1 (VS3D);
   NMS on the projected image boxes (IoU 0.3, at most 128);
6. `ObjectLabels` ("Car", truncated / occluded -1, alpha from rotation_y and the
   location, 2D box projected and clipped to the image) that `write_results` turns
   into 16-field KITTI result lines the official devkit reads.
"""

from __future__ import annotations

import logging
from pathlib import Path

import keras
import numpy as np
import tensorflow as tf

from wspct3d_tf.config import Config
from wspct3d_tf.data.dataset import KittiDataset
from wspct3d_tf.data.kitti import ObjectLabels, validate_frame_id
from wspct3d_tf.geometry.angles import local_to_rotation_y, rotation_y_to_local
from wspct3d_tf.geometry.boxes import Box3D, alpha_from_rotation, project_boxes_to_image
from wspct3d_tf.models.student import student_feed, takes_direction_cues, takes_proposal_axes
from wspct3d_tf.proposals.direction_cue import CUE_SIZE, proposal_cues
from wspct3d_tf.proposals.rotation import proposal_axes
from wspct3d_tf.proposals.types import Proposals
from wspct3d_tf.utils.io import atomic_write_text
from wspct3d_tf.utils.progress import progress

log = logging.getLogger(__name__)

CLASS_NAME = "Car"
UNKNOWN = -1  # truncated / occluded of detections: unknown (the devkit ignores them)


def mirror_student_inputs(xyz_map: np.ndarray, boxes: np.ndarray, bottom_centers: np.ndarray,
                          channels) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The student's inputs seen in a mirror: the scene reflected in the velodyne x-z plane
    (`models.student_layers.mirror_maps` / `mirror_map_boxes`, as the distillation's
    `mirror_augment`); the lateral velodyne y (a "y" channel, the bottom centres' y) changes
    sign, every other channel (x, z, range, reflectance, height) is unchanged. A heading a maps
    to pi - a in the camera and the local frame alike (`models.teacher.mirror_bin_order`).

    Args:
        xyz_map: [B, H, W, C] student channels; boxes: [P, 4] normalised (y1, x1, y2, x2);
        bottom_centers: [P, 3] velodyne; channels: the C channel names.
    """
    from wspct3d_tf.models.student_layers import mirror_bottom_centers, mirror_map_boxes, mirror_maps

    names = list(channels)
    m = np.asarray(mirror_maps(np.asarray(xyz_map, np.float32), names.index("y") if "y" in names else None))
    b = np.asarray(mirror_map_boxes(np.asarray(boxes, np.float32).reshape(-1, 4)), np.float32)
    c = np.asarray(mirror_bottom_centers(np.asarray(bottom_centers, np.float32).reshape(-1, 3)), np.float32)
    return m.astype(np.float32), b, c


def decode_detections(proposals: Proposals, class_prob: np.ndarray, rotation: np.ndarray, calib,
                      image_shape: tuple[int, int], cfg: Config, realign=None,
                      score_override: np.ndarray | None = None) -> ObjectLabels:
    """Student outputs on P proposals -> final detections of one frame.

    Args:
        proposals: the frame's test proposals (P).
        class_prob: [P] student car probability (the detection score).
        rotation: [P] student rotation, local angle (KITTI alpha convention).
        calib: `Calibration` (P2 for the image boxes).
        image_shape: (H, W) to clip image boxes to.
        cfg: config (upm.box_size, min_score, min_density, nms_iou, max_proposals).
        realign: optional callable([P, 7] boxes) -> ([P, 7] aligned boxes, [P] density);
            None keeps the proposal centres and densities.
        score_override: [P] scores to use instead of `class_prob` (baselines).

    Returns:
        `ObjectLabels` sorted by decreasing score.
    """
    from wspct3d_tf.geometry.nms import nms_2d

    u = cfg.upm
    n = len(proposals)
    if n == 0:
        return ObjectLabels.empty()
    boxes = np.asarray(proposals.boxes, np.float64).copy()  # [P, 7]
    boxes[:, Box3D.SIZE] = np.asarray(u.box_size, np.float64)  # h, w, l car cube (VS3D)
    boxes[:, Box3D.RY] = local_to_rotation_y(np.asarray(rotation, np.float64), boxes[:, Box3D.X],
                                             boxes[:, Box3D.Z])
    density = np.asarray(proposals.density, np.float64)
    if realign is not None:
        boxes, density = realign(boxes)
        boxes, density = np.asarray(boxes, np.float64), np.asarray(density, np.float64)
    score = np.asarray(class_prob if score_override is None else score_override, np.float64).reshape(-1)
    bbox, visible = project_boxes_to_image(boxes, calib.P2, image_shape)
    keep = np.nonzero((score >= u.min_score) & (density >= u.min_density) & visible)[0]
    if len(keep) == 0:
        return ObjectLabels.empty()
    sel = keep[nms_2d(bbox[keep], score[keep], u.nms_iou, u.max_proposals)]
    return _to_labels(boxes[sel], bbox[sel], score[sel])


def _to_labels(b: np.ndarray, bbox: np.ndarray, score: np.ndarray) -> ObjectLabels:
    """[M, 7] boxes, [M, 4] image boxes, [M] scores -> Car `ObjectLabels`."""
    m = len(b)
    return ObjectLabels(
        type=np.full(m, CLASS_NAME, dtype="<U16"), truncated=np.full(m, float(UNKNOWN)),
        occluded=np.full(m, UNKNOWN, np.int64),
        alpha=alpha_from_rotation(b[:, Box3D.RY], b[:, Box3D.X], b[:, Box3D.Z]),
        bbox=bbox, dimensions=b[:, Box3D.SIZE], location=b[:, Box3D.CENTER],
        rotation_y=b[:, Box3D.RY], score=score)


ROTATION_MODES = ("student", "snapped", "geometric", "proposal")
ANCHOR_MODES = ("all", "proposals")


def snap_rotation(student_ry: np.ndarray, geometric_ry: np.ndarray, directions: int = 4) -> np.ndarray:
    """The face direction nearest to the student's yaw (rotation alignment over every face).

    Candidates are `geometric_ry + k * 2 pi / directions`, k = 0 .. directions - 1 (4: the
    four faces of the box the points show; 2: the geometric axis, heading from the student).

    Args:
        student_ry: [P] the student's rotation_y.
        geometric_ry: [P] the points' face direction (`GeometricRotation.rotation_y`).
        directions: number of candidate directions (>= 1).

    Returns:
        [P] float64 rotation_y in [-pi, pi).
    """
    s = np.asarray(student_ry, np.float64).reshape(-1, 1)  # [P, 1]
    cand = np.asarray(geometric_ry, np.float64).reshape(-1, 1) + np.arange(int(directions)) * (
        2 * np.pi / int(directions))  # [P, n]
    gap = np.abs(np.angle(np.exp(1j * (cand - s))))  # circular distance
    best = cand[np.arange(len(cand)), gap.argmin(1)]
    return (best + np.pi) % (2 * np.pi) - np.pi


def _realign_turned(realign, proposal_boxes: np.ndarray, proposal_density: np.ndarray):
    """Re-align only boxes turned off the proposal's axis; the others keep the proposal box.

    A box whose yaw is the proposal's (or its reverse: the car cube is symmetric) is the
    proposal box, already point- and rotation-aligned; one turned by pi / 2 needs the
    alignment at its new yaw.
    """
    def wrapped(boxes):
        aligned, density = realign(boxes)
        aligned, density = np.array(aligned, np.float64), np.array(density, np.float64)
        same = np.abs(np.angle(np.exp(2j * (boxes[:, Box3D.RY] - proposal_boxes[:, Box3D.RY])))) < 1e-6  # [P]
        aligned[same, Box3D.CENTER] = proposal_boxes[same, Box3D.CENTER]
        aligned[same, Box3D.RY] = boxes[same, Box3D.RY]  # the snapped heading
        density[same] = proposal_density[same]
        return aligned, density

    return wrapped


def write_results(out_dir: str | Path, frame_id: str, labels: ObjectLabels) -> Path:
    """Write one frame's detections as KITTI result lines (16 fields), atomically."""
    path = Path(out_dir) / f"{validate_frame_id(frame_id)}.txt"
    atomic_write_text(path, labels.to_text(with_score=True))
    return path


class Detector:
    """Proposals + student -> detections, frame by frame.

    Args:
        student: the trained student keras.Model (or a `.keras` path).
        cfg: the run's config.
        proposer: object with UPM's `propose(...)` (UPM or UVPMProposer) for frames
            without cached test proposals; None builds the config's (UPM for "upm").
        cache_dir: derived-data folder (maps, planes, proposals); None = no cache.
        realign: re-run UPM's point / rotation alignment with the student's rotation.
        chunk: proposals per student call (padded, so the graph is traced once).
        rotation: None = `cfg.distill.detect_rotation`; "student" (VS3D: the student's
            rotation, then re-alignment), "snapped" (the student's rotation snapped to the
            nearest geometric face direction, then re-alignment), "geometric" (the
            geometric yaw, then re-alignment; the student only scores) or "proposal" (keep
            the proposal's own yaw and alignment; a diagnostic that separates the
            student's scoring from its rotation head).
        predictions: a dict to share the student's outputs per frame with other Detectors of
            the same student, config and cache (only the yaw source and decode may differ);
            None = no sharing.
        decode: None = `cfg.distill.rotation_decode`; how the student's rotation bins become
            its yaw: "mean" (VS3D's circular mean) or "axial" (ours; `decode_rotation`).
        flip: None = `cfg.distill.student_flip`; True (ours) averages the student's outputs on
            the map and on its mirror (`mirror_student_inputs`), the mirror's rotation bins read
            back in the map's frame; False (VS3D) reads the map once.
    """

    def __init__(self, student, cfg: Config, proposer=None, cache_dir: str | Path | None = None,
                 realign: bool = True, chunk: int | None = None, rotation: str | None = None,
                 predictions: dict | None = None, decode: str | None = None, flip: bool | None = None):
        from wspct3d_tf.models.student_layers import ROTATION_DECODES

        rotation = cfg.distill.detect_rotation if rotation is None else rotation
        decode = cfg.distill.rotation_decode if decode is None else decode
        if decode not in ROTATION_DECODES:
            raise ValueError(f"decode must be one of {ROTATION_DECODES}, got {decode!r}")
        self.decode = decode
        self.flip = bool(cfg.distill.student_flip if flip is None else flip)
        if rotation not in ROTATION_MODES:
            raise ValueError(f"rotation must be one of {ROTATION_MODES}, got {rotation!r}")
        if cfg.distill.snap_reference not in ("auto", "proposal", "points"):
            raise ValueError(f"distill.snap_reference must be auto, proposal or points, "
                             f"got {cfg.distill.snap_reference!r}")
        if int(cfg.distill.snap_directions) < 1:
            raise ValueError(f"distill.snap_directions must be >= 1, got {cfg.distill.snap_directions}")
        self.rotation = rotation
        if cfg.distill.detect_anchors not in ANCHOR_MODES:
            raise ValueError(f"distill.detect_anchors must be one of {ANCHOR_MODES}, got {cfg.distill.detect_anchors!r}")
        # "all" anchors is UPM's (VS3D's) test path: UVPM's proposals are its own, and the
        # "proposal" diagnostic keeps the proposal boxes by definition
        self.anchors = cfg.distill.detect_anchors if cfg.student.proposals == "upm" and rotation != "proposal" \
            else "proposals"
        if isinstance(student, (str, Path)):
            student = load_student(student)
        self.student = student
        self.cfg = cfg
        self.module = cfg.student.proposals
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self._cache = None  # the FrameCache bound to the last dataset (its source checks done once a frame)
        self._proposer = proposer
        self.realign = realign
        self.chunk = int(chunk or cfg.upm.max_proposals)
        self._upm = None
        self._forward = tf.function(self._student_call, reduce_retracing=True)
        # {(anchor mode, frame id): (prob, rotation_prob)} shared by Detectors of one student that
        # differ only in the yaw source or decode (ablation.rotation_rows): the student's outputs
        # do not depend on them
        self.predictions = predictions

    # ------------------------------------------------------------------ pieces
    @property
    def upm(self):
        if self._upm is None:
            from wspct3d_tf.proposals.upm import UPM

            self._upm = UPM(self.cfg.upm, self.cfg.xyz_map)
        return self._upm

    @property
    def proposer(self):
        if self._proposer is None:
            if self.module == "upm":
                self._proposer = self.upm
            else:
                from wspct3d_tf.errors import MissingDataError

                raise MissingDataError(
                    f"no cached UVPM test proposals under {self.cache_dir} and no UVPM model: pass "
                    "--uvpm-model PATH (a trained uvpm.keras; uvpm.model_path in the config), cache them "
                    "with tools/train_uvpm.py --write-proposals, or use --proposals upm")
        return self._proposer

    def xyz_map(self, dataset: KittiDataset, frame_id: str) -> np.ndarray:
        if self.cache_dir is not None:
            m = self.cfg.xyz_map
            from wspct3d_tf.proposals.xyz_map import stored_channels

            cached = self._frame_cache(dataset).load_xyz_map(frame_id, (m.height, m.width, len(stored_channels(m))))
            if cached is not None:  # None: absent, or damaged (removed with a warning) and rebuilt below
                return cached
        from wspct3d_tf.proposals.xyz_map import build_xyz_map

        return build_xyz_map(dataset.points(frame_id), self.cfg.xyz_map)

    def plane(self, dataset: KittiDataset, frame_id: str) -> np.ndarray:
        from wspct3d_tf.proposals.plane import ground_plane

        return ground_plane(dataset, frame_id, self.cfg.plane, cache=self._frame_cache(dataset))

    def _frame_cache(self, dataset: KittiDataset):
        from wspct3d_tf.proposals.cache import FrameCache

        if self.cache_dir is None:
            return None
        if self._cache is None or self._cache.source is not dataset:  # map, plane, proposals: one check a frame
            self._cache = FrameCache(self.cache_dir, source=dataset)
        return self._cache

    def proposals(self, dataset: KittiDataset, frame_id: str, xyz_map: np.ndarray, calib,
                  image_shape) -> Proposals:
        """Test-mode proposals: cached, else from the proposer."""
        if self.cache_dir is not None:
            cached = self._frame_cache(dataset).load_proposals(self.module, "test", frame_id)
            if cached is not None:  # None: absent, or damaged (removed with a warning)
                return cached
        plane = self.plane(dataset, frame_id)
        image = dataset.image(frame_id) if (dataset.dir / "image_2").is_dir() else None
        return self.proposer.propose(xyz_map, plane, calib, image_shape, image=image, training=False)

    def student_view(self, props: Proposals, calib) -> Proposals:
        """The crops the student was trained on: with `train_anchors: all` (UPM) the first cube
        at yaw 0 around each box's bottom centre, else the proposal's own map box."""
        if self.module != "upm" or self.cfg.distill.train_anchors != "all" or not len(props):
            return props
        from wspct3d_tf.proposals.xyz_map import boxes_to_map_boxes
        from wspct3d_tf.training.pipeline import anchor_boxes

        first = anchor_boxes(props.boxes[:, :3], self.cfg.upm.first_crop_size)
        out = props.select(np.arange(len(props)))
        out.map_boxes = boxes_to_map_boxes(first, calib, self.cfg.xyz_map)
        return out

    def test_anchors(self, xyz_map: np.ndarray, plane: np.ndarray, calib, image_shape) -> Proposals:
        """Every UPM anchor scoring > 0.8 (every `test_anchor_stride`-th), unaligned (VS3D)."""
        from wspct3d_tf.training.pipeline import anchors_as_proposals

        u = self.cfg.upm
        anchors = self.upm.score_anchors(xyz_map, plane, calib)
        passed = anchors.scores > u.test_score_threshold
        stride = max(int(u.test_anchor_stride), 1)
        if stride > 1:
            n_z = len(np.arange(u.z_range[0], u.z_range[1] - 1e-9, u.grid_step))
            i_x, i_z = np.divmod(np.arange(len(passed)), n_z)
            passed &= (i_x % stride == 0) & (i_z % stride == 0)
        keep = np.nonzero(passed)[0]
        return anchors_as_proposals(anchors.centers[keep], anchors.scores[keep], calib, image_shape, self.cfg)

    def detect_anchors_frame(self, dataset: KittiDataset, frame_id: str, return_proposals: bool = False):
        """VS3D's test path (module doc, step 2 "all"): detections from every anchor > 0.8."""
        from wspct3d_tf.geometry.nms import nms_2d

        u = self.cfg.upm
        calib = dataset.calib(frame_id)
        image_shape = dataset.image_shape(frame_id)
        xyz = self.xyz_map(dataset, frame_id)
        plane = self.plane(dataset, frame_id)
        props = self.test_anchors(xyz, plane, calib, image_shape)
        if not len(props):
            return (ObjectLabels.empty(), props) if return_proposals else ObjectLabels.empty()
        prob, rot = self._shared_predict(frame_id, xyz, props, calib, self.cue_points(dataset, frame_id))
        boxes = np.asarray(props.boxes, np.float64).copy()  # car cube at the anchor
        ry = local_to_rotation_y(np.asarray(rot, np.float64), boxes[:, Box3D.X], boxes[:, Box3D.Z])
        if self.rotation in ("geometric", "snapped"):
            from wspct3d_tf.proposals.rotation import GeometricRotation

            geo = GeometricRotation(self.upm.frame_map(xyz, calib), u).rotation_y(boxes)  # [P]
            ry = geo if self.rotation == "geometric" else snap_rotation(ry, geo, self.cfg.distill.snap_directions)
        boxes[:, Box3D.RY] = ry
        score = np.asarray(prob, np.float64).reshape(-1)
        bbox, visible = project_boxes_to_image(boxes, calib.P2, image_shape)
        cand = np.nonzero(visible)[0]
        sel = cand[nms_2d(bbox[cand], score[cand], u.nms_iou, u.max_proposals)]  # VS3D: NMS before alignment
        boxes, score = boxes[sel], score[sel]
        frame = self.upm.frame_map(xyz, calib)
        if self.realign and len(boxes):  # VS3D points_alignment at the student's yaw (no rotation_align)
            boxes = np.asarray(self.upm.point_align(frame, boxes, plane), np.float64)
        density = self.upm.density(xyz, boxes, calib, frame) if len(boxes) else np.zeros(0)
        bbox, visible = project_boxes_to_image(boxes, calib.P2, image_shape)
        ok = (score >= u.min_score) & (density >= u.min_density) & visible
        order = np.argsort(-score[ok], kind="stable")
        labels = _to_labels(boxes[ok][order], bbox[ok][order], score[ok][order])
        return (labels, props) if return_proposals else labels

    def _student_call(self, xyz_map, boxes, box_indices, bottom_centers, axes, cues):
        out = self.student(student_feed(self.student, xyz_map, boxes, box_indices, bottom_centers, axes, cues),
                           training=False)
        return out["class_prob"], out["rotation_prob"]

    def cue_points(self, dataset: KittiDataset, frame_id: str) -> np.ndarray | None:
        """The frame's velodyne points where this student's cue reads them (`student.cue_points: lidar`), else None."""
        if takes_direction_cues(self.student) and self.cfg.student.cue_points == "lidar":
            return dataset.points(frame_id)
        return None

    def _shared_predict(self, frame_id: str, xyz_map: np.ndarray, proposals: Proposals, calib=None, points=None):
        """`predict`, through the shared `predictions` dict when there is one."""
        if self.predictions is None:
            return self.predict(xyz_map, proposals, calib, points)
        key = (self.anchors, self.flip, frame_id)
        if key not in self.predictions:
            self.predictions[key] = self.predict_distribution(xyz_map, proposals, calib, points)
        prob, rotation_prob = self.predictions[key]
        return prob, self.decode_rotation(rotation_prob, proposals.boxes)

    def decode_rotation(self, rotation_prob: np.ndarray, boxes: np.ndarray,
                        decode: str | None = None) -> np.ndarray:
        """[P, n] rotation bins -> [P] local rotation (this Detector's decode, or `decode`).

        `boxes` [P, 7] (camera frame) turn a "rotation_y" student's yaw into the local angle that
        the rest of the detector takes (exact: both decodes commute with a rotation of the bins).
        """
        from wspct3d_tf.models.student_layers import decode_rotation, student_rotation_frame

        if not len(rotation_prob):
            return np.zeros((0,), np.float32)
        rot = np.asarray(decode_rotation(np.asarray(rotation_prob, np.float32), decode or self.decode))
        if student_rotation_frame(self.student) == "local":
            return rot
        b = np.asarray(boxes, np.float64).reshape(-1, 7)
        return rotation_y_to_local(rot.astype(np.float64), b[:, Box3D.X], b[:, Box3D.Z]).astype(np.float32)

    def predict(self, xyz_map: np.ndarray, proposals: Proposals, calib=None,
                points=None) -> tuple[np.ndarray, np.ndarray]:
        """Student car probability [P] and local rotation [P] (this Detector's decode)."""
        prob, rotation_prob = self.predict_distribution(xyz_map, proposals, calib, points)
        return prob, self.decode_rotation(rotation_prob, proposals.boxes)

    def predict_distribution(self, xyz_map: np.ndarray, proposals: Proposals,
                             calib=None, points=None) -> tuple[np.ndarray, np.ndarray]:
        """Student car probability [P] and rotation bin probabilities [P, n], in padded chunks.

        `calib` (the frame's `Calibration`) is needed by students that take the proposals' axes
        (`crop_frame: proposal`) or cues (`direction_cue`): they are measured here, the cues on the
        frame's velodyne `points` (`cue_points`; `student.cue_points: lidar`) or on the map."""
        p = len(proposals)
        if p == 0:
            return np.zeros((0,), np.float32), np.zeros((0, int(self.cfg.student.rotation_bins)), np.float32)
        c = self.chunk
        total = -(-p // c) * c
        boxes = np.zeros((total, 4), np.float32)
        boxes[:p] = proposals.map_boxes
        boxes[p:] = [0.0, 0.0, 0.1, 0.1]  # any valid box; outputs dropped
        centers = np.zeros((total, 3), np.float32)
        centers[:p] = proposals.bottom_centers_velo
        axes = np.zeros((total,), np.float32)
        cues = np.zeros((total, CUE_SIZE), np.float32)
        if takes_proposal_axes(self.student) or takes_direction_cues(self.student):
            if calib is None:
                raise ValueError("Detector.predict_distribution: this student takes the proposals' axes "
                                 "(crop_frame 'proposal') or cues (direction_cue); give the frame's calib")
            frame = self.upm.frame_map(xyz_map, calib)
            if takes_proposal_axes(self.student):
                axes[:p] = proposal_axes(xyz_map, calib, proposals.boxes, self.cfg, frame=frame)
            if takes_direction_cues(self.student):  # the axes measured once when the student takes both
                cues[:p] = proposal_cues(xyz_map, calib, proposals.boxes, self.cfg, frame=frame,
                                         axes=axes[:p] if takes_proposal_axes(self.student) else None, points=points)
        channels = list(self.cfg.xyz_map.channels)
        m = np.asarray(xyz_map, np.float32)[None, ..., : len(channels)]  # student channels
        prob, rot = self._forward_chunks(m, boxes, centers, axes, cues)
        if self.flip:  # ours (distill.student_flip): the mirror's outputs, its bins read back
            from wspct3d_tf.models.teacher import mirror_bin_order

            # a heading a is pi - a in the mirror (the axes are camera rotation_y); the cues, measured
            # along the axis pointed away, are the mirror's too
            m_prob, m_rot = self._forward_chunks(*mirror_student_inputs(m, boxes, centers, channels),
                                                 np.float32(np.pi) - axes, cues)
            prob = 0.5 * (prob + m_prob)
            rot = 0.5 * (rot + m_rot[:, mirror_bin_order(rot.shape[-1])])
        return prob[:p].reshape(-1), rot[:p]

    def _forward_chunks(self, m: np.ndarray, boxes: np.ndarray, centers: np.ndarray, axes: np.ndarray,
                        cues: np.ndarray):
        """The student on a padded list of boxes, `chunk` at a time -> [total], [total, n]."""
        m = tf.constant(m)
        c = self.chunk
        probs, rots = [], []
        for s in range(0, len(boxes), c):
            cp, rot = self._forward(m, tf.constant(boxes[s:s + c]), tf.zeros([c], tf.int32),
                                    tf.constant(centers[s:s + c]), tf.constant(axes[s:s + c]),
                                    tf.constant(cues[s:s + c]))
            probs.append(cp.numpy())
            rots.append(rot.numpy())
        return np.concatenate(probs).reshape(-1), np.concatenate(rots)

    def _realigner(self, xyz_map: np.ndarray, calib, plane: np.ndarray):
        frame = self.upm.frame_map(xyz_map, calib)

        def realign(boxes):
            aligned = self.upm.point_align(frame, boxes, plane)  # centre at the student's rotation
            aligned = self.upm.rotation_align(frame, aligned)  # then VS3D's yaw refinement
            return aligned, self.upm.density(xyz_map, aligned, calib, frame)

        return realign

    # ------------------------------------------------------------------ frames
    def detect_frame(self, dataset: KittiDataset, frame_id: str, return_proposals: bool = False):
        """Detections of one frame (`ObjectLabels`); with the proposals when asked."""
        if self.anchors == "all":
            return self.detect_anchors_frame(dataset, frame_id, return_proposals)
        calib = dataset.calib(frame_id)
        image_shape = dataset.image_shape(frame_id)
        xyz = self.xyz_map(dataset, frame_id)
        props = self.proposals(dataset, frame_id, xyz, calib, image_shape)
        prob, rot = self._shared_predict(frame_id, xyz, self.student_view(props, calib), calib,
                                         self.cue_points(dataset, frame_id))
        realign = self._realigner(xyz, calib, self.plane(dataset, frame_id)) if self.realign and len(props) else None
        b = np.asarray(props.boxes, np.float64).reshape(-1, 7)
        if self.rotation == "proposal" and len(props):  # the proposal boxes as they are, scored by the student
            rot = rotation_y_to_local(b[:, Box3D.RY], b[:, Box3D.X], b[:, Box3D.Z])
            realign = None
        elif self.rotation == "geometric" and len(props):
            from wspct3d_tf.proposals.rotation import GeometricRotation

            geo = GeometricRotation(self.upm.frame_map(xyz, calib), self.cfg.upm).rotation_y(b)  # [P]
            rot = rotation_y_to_local(geo, b[:, Box3D.X], b[:, Box3D.Z])
        elif self.rotation == "snapped" and len(props):
            d = self.cfg.distill
            reference = d.snap_reference
            if reference == "auto":  # UPM's proposal yaw is geometric and aligned; UVPM's is its rotation head's
                reference = "proposal" if self.module == "upm" else "points"
            if reference == "points":
                from wspct3d_tf.proposals.rotation import GeometricRotation

                ref = GeometricRotation(self.upm.frame_map(xyz, calib), self.cfg.upm).rotation_y(b)  # [P]
            else:  # the proposal's own yaw: UPM's geometric, point- and rotation-aligned one
                ref = b[:, Box3D.RY]
            ry = snap_rotation(local_to_rotation_y(np.asarray(rot, np.float64), b[:, Box3D.X], b[:, Box3D.Z]),
                               ref, d.snap_directions)
            rot = rotation_y_to_local(ry, b[:, Box3D.X], b[:, Box3D.Z])
            if realign is not None and reference == "proposal":
                realign = _realign_turned(realign, b, np.asarray(props.density, np.float64))
        labels = decode_detections(props, prob, rot, calib, image_shape, self.cfg, realign=realign)
        return (labels, props) if return_proposals else labels

    def detect(self, dataset: KittiDataset, frame_ids=None, out_dir: str | Path | None = None,
               show_progress: bool = True) -> dict:
        """Detections of many frames {frame_id: ObjectLabels}; result files when `out_dir`."""
        ids = list(frame_ids if frame_ids is not None else dataset.frame_ids)
        results = {}
        it = progress(ids, desc="detect") if show_progress else ids
        for fid in it:
            results[fid] = self.detect_frame(dataset, fid)
            if out_dir is not None:
                write_results(out_dir, fid, results[fid])
        return results


def proposal_detections(dataset: KittiDataset, frame_id: str, cfg: Config, cache_dir: str | Path,
                        module: str = "upm") -> ObjectLabels:
    """Baseline "raw proposals": the cached test proposals as detections, score = density score.

    Boxes keep the proposal's own rotation and alignment; the same score / density
    thresholds and NMS as the detector apply.
    """
    from wspct3d_tf.training.pipeline import load_proposals

    props = load_proposals(Path(cache_dir), module, "test", frame_id)
    calib = dataset.calib(frame_id)
    b = props.boxes.astype(np.float64)
    local = rotation_y_to_local(b[:, Box3D.RY], b[:, Box3D.X], b[:, Box3D.Z]) if len(props) else np.zeros(0)
    return decode_detections(props, props.score, local, calib, dataset.image_shape(frame_id), cfg,
                             score_override=props.score)


def load_student(path: str | Path) -> keras.Model:
    """Load a saved student (`.keras`, safe_mode=True); CheckpointError names the file."""
    import wspct3d_tf.models.factory  # noqa: F401  (registers the student layers)
    import wspct3d_tf.models.teacher  # noqa: F401  (and the teachers', so a teacher given here is named as one)
    import wspct3d_tf.models.teacher_vs3d  # noqa: F401
    from wspct3d_tf.errors import CheckpointError
    from wspct3d_tf.models.loading import load_model_file, model_input_names

    p = Path(path)
    model = load_model_file(p, "student")
    names = model_input_names(model)
    if not {"xyz_map", "boxes", "box_indices", "bottom_centers"} <= set(names):  # e.g. the teacher
        raise CheckpointError(f"{p}: not a student model (inputs {names or type(model).__name__}); "
                              "give the student.keras that tools/train_student.py wrote")
    return model


# --------------------------------------------------------------------------- evaluation

def flatten_ap(results: dict, difficulties=("easy", "moderate", "hard")) -> dict:
    """{CLASS: {IOU: {METRIC: {kind: [E, M, H]}}}} -> {"AP3D_R11_0.5_moderate": value, ...}.

    Kinds bbox / bev / 3d / aos become AP2D / APBEV / AP3D / AOS. Values in percent.
    """
    names = {"bbox": "AP2D", "bev": "APBEV", "3d": "AP3D", "aos": "AOS"}
    flat = {}
    for _cls, by_iou in results.items():
        if by_iou is None:  # class not trained / no ground truth
            continue
        for iou, by_metric in by_iou.items():
            for metric, by_kind in by_metric.items():
                for kind, values in by_kind.items():
                    for d, v in zip(difficulties, values or ()):
                        if v is not None:  # None: no ground truth at that difficulty
                            flat[f"{names.get(kind, kind)}_{metric}_{float(iou):g}_{d}"] = float(v)
    return flat


def evaluate_detections(dataset: KittiDataset, detections: dict, cfg: Config) -> dict:
    """KITTI AP of {frame_id: ObjectLabels} against the frames' labels (evaluation only)."""
    from wspct3d_tf.evaluation.kitti_eval import evaluate

    ids = list(detections)
    gt = [dataset.labels(fid) for fid in ids]
    dt = [detections[fid] for fid in ids]
    return evaluate(gt, dt, classes=list(cfg.eval.classes), iou_thresholds=list(cfg.eval.iou_thresholds),
                    metrics=list(cfg.eval.metrics), kinds=["bbox", "bev", "3d"])


def evaluate_student(student, cfg: Config, data_root: str | Path, cache_dir: str | Path | None,
                     split: str | None = None, max_frames: int | None = None, proposer=None,
                     out_dir: str | Path | None = None) -> tuple[dict, dict]:
    """Detect on a split and evaluate: (nested AP results, flat {name: AP})."""
    ds = KittiDataset(data_root, split=split or cfg.data.val_split)
    ids = ds.frame_ids[:max_frames] if max_frames else ds.frame_ids
    det = Detector(student, cfg, proposer=proposer, cache_dir=cache_dir)
    dets = det.detect(ds, ids, out_dir=out_dir, show_progress=False)
    results = evaluate_detections(ds, dets, cfg)
    return results, flatten_ap(results)

"""`DistillationModel`: the frozen teacher and the trainable student (DESIGN.md section 7).

One training step on a batch of B frames, each with up to A anchors (padded, `valid` mask):

1. Teacher outputs per anchor: read from the batch (`teacher_score`, `teacher_viewpoint`,
   precomputed once because the teacher is frozen; the default) or computed here from
   `teacher_crops` (online mode).
2. Sampling per frame (VS3D): up to 64 positives (teacher > 0.7) and 64 negatives
   (teacher < 0.4), drawn uniformly by a counter hash (`hash_uniform`) seeded by
   (config seed, `optimizer.iterations`, replica id): reproducible, resumable, and the
   same draw with and without XLA (TF's stateless RNG kernels differ under XLA).
3. The student's batch holds drawn anchors only (`distill.student_batch`). "compact" (the
   default): the n drawn anchors of the whole batch, each once, a batch of varying size as
   VS3D's balanced set (`compact_slots`); a frame short of positives costs less. "fixed"
   (ours; what XLA needs, `precision.resolve_for_xla` sets it): B x (P + N) slots, the n
   drawn anchors repeated in order to fill them (`fill_slots`; no retracing). Padding and
   undrawn slots never reach BatchNorm statistics; the losses count each drawn anchor once
   (its first copy). With no anchor drawn in the batch the student sees each frame's
   anchor 0 (a real anchor: empty frames are dropped by the pipeline) and every loss but
   L2 is 0.
4. Student forward; mask targets from the XYZ map: the velodyne x, y, z channels are
   cropped at the mask resolution (nearest cell) over the student's own crop box, moved
   to the camera frame and tested against `boxes` (the aligned box) turned to the
   teacher's rotation. The student sees the map's first `student_channels` channels
   (the configured ones, proposals.xyz_map.stored_channels).
5. Loss = 1 * class + 5 * rotation + 2 * mask + L2 (losses.py), one Adam step. The rotation
   target is the teacher's local angle (the student's `rotation_frame` "local", the default), or
   that angle turned into rotation_y at the box, as VS3D's filt_image does ("rotation_y").
6. Mirror augmentation (`distill.mirror_augment`, ours; 0 = VS3D): in training, each frame is
   seen in a mirror (the velodyne x-z plane) with that probability: map columns reversed and
   its lateral y negated, the crop boxes x -> 1 - x, the bottom centres' y negated, the mask
   target mirrored with its crop, the rotation target a -> pi - a. The teacher's score is
   unchanged (a mirrored car is a car).
7. World rotation (`distill.world_rotation`, ours; 0 = VS3D): in training, each frame's scene is
   turned about the velodyne z axis by an angle drawn uniformly within +-that many radians,
   rounded to whole map columns (h_res each): the map's cells move by as many columns (empty
   columns enter at the edge), its x, y channels and the bottom centres turn with it, the crop
   boxes shift. The local angle (the teacher's viewpoint, the default target) does not change;
   a rotation_y target turns by minus the angle. The mask target is the unturned crop's.
8. Direction loss (`distill.direction_weight`, ours; only students with `cue_head`): their direction
   logit against whether the teacher's heading lies within 90 degrees of the proposal's axis pointed
   away from the sensor (binary cross-entropy, s'-weighted), added to the loss with that weight.
9. Rotation target (`distill.rotation_target`, ours; "teacher" = VS3D): "axis" (students with
   `crop_frame: proposal`) replaces the teacher's heading by the proposal's axis pointed within 90
   degrees of it, before the mirror / turn: the student learns the teacher's front / back and the
   proposal box's axis, not the teacher's axis error.

Batch layout (what `pipeline.make_train_dataset` yields)::

    xyz_map          [B, H, W, C] float32   stored map (student channels first, velodyne xyz inside)
    map_boxes        [B, A, 4]    float32   normalised y1, x1, y2, x2 in the map
    bottom_centers   [B, A, 3]    float32   velodyne frame
    boxes            [B, A, 7]    float32   mask-target boxes, camera frame (Box3D layout; aligned)
    valid            [B, A]       float32   1 for real anchors, 0 for padding
    velo_to_rect     [B, 4, 4]    float32   homogeneous velodyne -> rectified camera
    teacher_score    [B, A]       float32   (cached mode) min(class, full) probability
    teacher_viewpoint[B, A]       float32   (cached mode) local angle, radians
    teacher_crops    [B, A, S, S, 3]        (online mode) RGB 0..255 crops
    proposal_axes    [B, A]       float32   (student.crop_frame "proposal") geometric axis, camera rotation_y
    direction_cues   [B, A, 8]    float32   (student.direction_cue) front / back cue, proposals/direction_cue.py
"""

from __future__ import annotations

import math

import keras
import tensorflow as tf
from keras import ops

from wspct3d_tf.config import ROTATION_TARGETS
from wspct3d_tf.geometry.boxes import Box3D
from wspct3d_tf.models.student_layers import (away_heading, mirror_bottom_centers, mirror_map_boxes, mirror_maps,
                                              nearest_crop, rotate_bottom_centers, rotate_maps, shift_map_boxes,
                                              student_rotation_frame)
from wspct3d_tf.models.student import student_feed
from wspct3d_tf.models.teacher import teacher_forward, wrap_angle_tf
from wspct3d_tf.training import losses

LOSS_NAMES = ("loss", "class_loss", "rotation_loss", "mask_loss", "l2_loss")
STUDENT_BATCHES = ("compact", "fixed")  # DistillConfig.student_batch (module docstring, item 3)
DIRECTION_LOSS = "direction_loss"  # logged too where the student has a cue head (student.cue_head)


_MASK32 = 0xFFFFFFFF


def _mix32(x):
    """One integer hash round on int64 values, taken mod 2^32 first (multipliers < 2^31: no overflow)."""
    x = tf.bitwise.bitwise_and(x, _MASK32)
    x = tf.bitwise.bitwise_xor(x, tf.bitwise.right_shift(x, 16))
    x = tf.bitwise.bitwise_and(x * 0x7FEB352D, _MASK32)
    x = tf.bitwise.bitwise_xor(x, tf.bitwise.right_shift(x, 15))
    x = tf.bitwise.bitwise_and(x * 0x6C8E9CF5, _MASK32)
    return tf.bitwise.bitwise_xor(x, tf.bitwise.right_shift(x, 16))


def hash_uniform(shape, seed):
    """Uniform [0, 1) values from a hash of (element counter, seed): plain integer ops, so
    graph mode, eager and XLA give the same bits (TF's stateless RNG does not under XLA)."""
    seed = tf.cast(seed, "int64")  # `seed + constant` may pass 2^32: `_mix32` reduces it
    x = tf.range(tf.cast(tf.reduce_prod(shape), "int64"), dtype="int64")
    x = _mix32(tf.bitwise.bitwise_xor(x, _mix32(seed[0] + 0x3C6EF372)))
    x = _mix32(tf.bitwise.bitwise_xor(x, _mix32(seed[1] + 0x1B873593)))
    u = tf.cast(tf.bitwise.right_shift(x, 8), "float32") * (1.0 / (1 << 24))  # 24 bits: exact
    return tf.reshape(u, shape)


def sample_proposals(score, valid, seed, num_positives: int = 64, num_negatives: int = 64,
                     positive_threshold: float = 0.7, negative_threshold: float = 0.4):
    """Draw up to `num_positives` positives and `num_negatives` negatives per frame.

    Args:
        score: [B, A] teacher scores.
        valid: [B, A] 1 for real anchors.
        seed: [2] int32 stateless seed.

    Returns:
        index: [B, S] int32 anchor indices, S = num_positives + num_negatives
            (positives first; unused slots point at anchor 0).
        selected: [B, S] float32, 1 where the slot holds a drawn anchor.
    """
    score = ops.cast(score, "float32")
    real = ops.cast(valid, "bool")
    u = hash_uniform(ops.shape(score), seed)  # [B, A] in [0, 1)
    a = score.shape[1]
    picks, flags = [], []
    for mask, k in ((real & (score > positive_threshold), num_positives),
                    (real & (score < negative_threshold), num_negatives)):
        k_eff = min(k, a) if a is not None else k
        priority = ops.where(mask, u, -1.0)  # [B, A]
        top, idx = ops.top_k(priority, k_eff)  # [B, k]
        sel = ops.cast(top >= 0.0, "float32")
        if k_eff < k:  # fewer anchors than slots: pad the slots
            pad = k - k_eff
            idx = ops.pad(idx, [[0, 0], [0, pad]])
            sel = ops.pad(sel, [[0, 0], [0, pad]])
        picks.append(ops.where(sel > 0, idx, 0))
        flags.append(sel)
    return ops.cast(ops.concatenate(picks, 1), "int32"), ops.concatenate(flags, 1)


def fill_slots(selected):
    """Slot sources of a fixed-size student batch that holds drawn anchors only.

    Args:
        selected: [N] float32, 1 where slot j holds a drawn anchor.

    Returns:
        source: [N] int32, slot j takes the anchor of slot `source[j]`: the n drawn slots
            in order, repeated (`drawn[j mod n]`); all slots as they are when n = 0.
        first: [N] float32, 1 for j < n: each drawn anchor's one copy that the losses count.
    """
    sel = ops.cast(selected, "float32")
    count = ops.shape(sel)[0]
    n = ops.cast(ops.sum(sel), "int32")
    drawn = ops.cast(tf.argsort(1.0 - sel, stable=True), "int32")  # drawn slots first, in order
    j = ops.arange(count, dtype="int32")
    source = ops.where(n > 0, ops.take(drawn, ops.mod(j, ops.maximum(n, 1))), j)
    return source, ops.cast(j < n, "float32")


def compact_slots(selected, frames, slots_per_frame: int):
    """Slot sources of a student batch of the drawn anchors, each once (`student_batch: compact`).

    Args:
        selected: [B * S] float32, 1 where slot j holds a drawn anchor (S = `slots_per_frame`).
        frames: B, the frames of the batch.

    Returns:
        source: [n] int32, the drawn slots in order; [B] (each frame's slot 0) when none is drawn.
        first: [n] float32 ones (each drawn anchor counted once); [B] zeros when none is drawn.
    """
    sel = ops.cast(selected, "float32")
    drawn = ops.cast(tf.reshape(tf.where(sel > 0), (-1,)), "int32")
    anchor0 = ops.arange(frames, dtype="int32") * slots_per_frame
    return tf.cond(ops.equal(ops.shape(drawn)[0], 0),
                   lambda: (anchor0, ops.zeros_like(anchor0, "float32")),
                   lambda: (drawn, ops.ones_like(drawn, "float32")))


def snap_to_axis(local, axis_ry, boxes):
    """[N] local angles (the teacher's viewpoint) -> the proposals' axes [N] (camera rotation_y, either
    sign) pointed within 90 degrees of them, as local angles at the boxes [N, 7] (`rotation_target: axis`)."""
    x, z = boxes[:, Box3D.X], boxes[:, Box3D.Z]
    ry = losses.local_to_rotation_y(local, x, z)
    axis = ops.cast(axis_ry, "float32")
    pointed = ops.where(ops.cos(ry - axis) >= 0.0, axis, axis + math.pi)
    return losses.rotation_y_to_local(pointed, x, z)


def mask_target(xyz_map, xyz_channels, map_boxes, box_indices, velo_to_rect, boxes, viewpoint, mask_size: int):
    """Mask target: which cells of each box's crop hold a point inside the box (VS3D instance_mask).

    The velodyne x, y, z channels are cropped over `map_boxes` at the mask resolution
    (nearest cell), moved to the camera frame with the frame's `velo_to_rect` and tested
    against `boxes` turned to the teacher's yaw `local + pi/2 - atan2(z, x)`.

    Args:
        xyz_map: [B, H, W, C] stored map; xyz_channels: indices of x, y, z in it.
        map_boxes: [N, 4] crop boxes; box_indices: [N] frame of each.
        velo_to_rect: [B, 4, 4]; boxes: [N, 7] camera-frame boxes; viewpoint: [N] local angle.

    Returns:
        [N, m, m] float32 0/1 (no gradient).
    """
    m = int(mask_size)
    xyz = ops.take(ops.cast(xyz_map, "float32"), xyz_channels, axis=-1)  # [B, H, W, 3] velodyne
    cells = nearest_crop(xyz, map_boxes, box_indices, m)  # [N, m, m, 3] (crop_and_resize nearest; XLA-able)
    tr = ops.take(ops.cast(velo_to_rect, "float32"), box_indices, axis=0)  # [N, 4, 4]
    pts = ops.reshape(cells, (-1, m * m, 3))  # [N, K, 3]
    pts_rect = ops.einsum("nij,nkj->nki", tr[:, :3, :3], pts) + ops.expand_dims(tr[:, :3, 3], 1)
    ry = losses.local_to_rotation_y(viewpoint, boxes[:, Box3D.X], boxes[:, Box3D.Z])
    inside = losses.inside_box_mask(pts_rect, boxes[:, Box3D.CENTER], boxes[:, Box3D.SIZE], ry)
    return ops.stop_gradient(ops.reshape(inside, (-1, m, m)))


def _flatten(x):
    """[B, S, ...] -> [B * S, ...]."""
    return ops.reshape(x, (-1,) + tuple(x.shape[2:]))


def _gather(x, idx):
    """x [B, A, ...], idx [B, S] -> [B, S, ...]."""
    return tf.gather(x, idx, batch_dims=1)


def jitter_map_boxes(map_boxes, jitter: float, seed):
    """[N, 4] map boxes (y1, x1, y2, x2) shifted by up to +-`jitter` of their size and scaled by
    1 +- `jitter` per axis (ours; training only): the student sees each training car through
    ever new crops, as VS3D's unaligned anchors vary, instead of the same few fixed boxes."""
    n = ops.shape(map_boxes)[0]
    u = tf.random.stateless_uniform((n, 4), seed, -jitter, jitter)  # dy, dx, sy, sx
    y1, x1, y2, x2 = (map_boxes[:, k] for k in range(4))
    cy, cx, h, w = (y1 + y2) / 2, (x1 + x2) / 2, y2 - y1, x2 - x1
    cy, cx = cy + u[:, 0] * h, cx + u[:, 1] * w
    h, w = h * (1 + u[:, 2]), w * (1 + u[:, 3])
    return ops.stack([cy - h / 2, cx - w / 2, cy + h / 2, cx + w / 2], axis=-1)


@keras.saving.register_keras_serializable(package="wspct3d")
class DistillationModel(keras.Model):
    """Frozen teacher + student, trained with the VS3D distillation losses.

    Args:
        student: keras.Model, inputs {"xyz_map", "boxes", "box_indices", "bottom_centers"},
            outputs {"class_prob" [N], "rotation_prob" [N, n], "rotation" [N], "mask_prob" [N, m, m]}.
        teacher: keras.Model on [B, S, S, 3] RGB crops -> {"class_prob", "full_prob",
            "viewpoint_prob", "viewpoint"}; None when teacher outputs come with the batch.
        xyz_channels: indices of the velodyne x, y, z channels in the (stored) XYZ map.
        seed: sampling seed (config `seed`).
        student_channels: the student sees `xyz_map[..., :student_channels]` (None: all).
        rotation_loss: "vs3d" or "categorical" (losses.rotation_loss).
        Remaining arguments: DistillConfig fields (DESIGN.md section 7).
    """

    def __init__(self, student, teacher=None, xyz_channels=(0, 1, 2), seed: int = 0,
                 student_channels: int | None = None, rotation_loss: str = "vs3d",
                 score_mu: float = 0.70, score_sigma: float = 0.15, ambiguous_low: float = 0.4,
                 ambiguous_high: float = 0.7, class_weight: float = 1.0, rotation_weight: float = 5.0,
                 mask_weight: float = 2.0, l2: float = 1e-5, rotation_variance: float = 0.1,
                 num_positives: int = 64, num_negatives: int = 64, crop_jitter: float = 0.0,
                 teacher_flip: bool = False, mirror_augment: float = 0.0, world_rotation: float = 0.0,
                 azimuth_resolution: float = 1.0 / 400.0, direction_weight: float = 1.0,
                 rotation_target: str = "teacher", student_batch: str = "compact", **kwargs):
        super().__init__(**kwargs)
        self.student = student
        self.teacher = teacher
        if teacher is not None:
            teacher.trainable = False
        self.xyz_channels = [int(c) for c in xyz_channels]
        self.student_channels = None if student_channels is None else int(student_channels)
        if rotation_loss not in losses.ROTATION_LOSSES:
            raise ValueError(f"rotation_loss must be one of {losses.ROTATION_LOSSES}, got {rotation_loss!r}")
        self.rotation_loss = rotation_loss
        self.seed = int(seed)
        self.score_mu = score_mu
        self.score_sigma = score_sigma
        self.ambiguous_low = ambiguous_low
        self.ambiguous_high = ambiguous_high
        self.class_weight = class_weight
        self.rotation_weight = rotation_weight
        self.mask_weight = mask_weight
        self.l2 = l2
        self.rotation_variance = rotation_variance
        self.num_positives = int(num_positives)
        self.num_negatives = int(num_negatives)
        if not 0.0 <= float(crop_jitter) < 0.5:
            raise ValueError(f"crop_jitter must be in [0, 0.5), got {crop_jitter!r}")
        self.crop_jitter = float(crop_jitter)
        self.teacher_flip = bool(teacher_flip)  # online teacher: flip-averaged looks (ours)
        if not 0.0 <= float(mirror_augment) <= 1.0:
            raise ValueError(f"mirror_augment must be in [0, 1], got {mirror_augment!r}")
        self.mirror_augment = float(mirror_augment)  # share of training frames mirrored (ours)
        if not 0.0 <= float(world_rotation) < math.pi / 2:
            raise ValueError(f"world_rotation must be in [0, pi/2) rad, got {world_rotation!r}")
        self.world_rotation = float(world_rotation)  # +- max turn of a training frame's scene (ours)
        if not float(direction_weight) >= 0.0:
            raise ValueError(f"direction_weight must be >= 0, got {direction_weight!r}")
        self.direction_weight = float(direction_weight)  # the cue head's own front / back loss (ours)
        if rotation_target not in ROTATION_TARGETS:
            raise ValueError(f"rotation_target must be one of {ROTATION_TARGETS}, got {rotation_target!r}")
        self.rotation_target = rotation_target  # "axis": the teacher's heading snapped to the proposal axis (ours)
        if student_batch not in STUDENT_BATCHES:
            raise ValueError(f"student_batch must be one of {STUDENT_BATCHES}, got {student_batch!r}")
        self.student_batch = student_batch  # "compact": the drawn anchors once; "fixed": repeated to B x (P + N)
        self.azimuth_resolution = float(azimuth_resolution)  # rad per map column (xyz_map.h_res)
        self.rotation_frame = student_rotation_frame(student)  # what the rotation target is (VS3D: rotation_y)
        self.trackers = {name: keras.metrics.Mean(name=name) for name in self._loss_names()}
        self.positives_tracker = keras.metrics.Mean(name="positives")
        self.built = True  # sub-models are built; BackupAndRestore needs a built model

    @classmethod
    def from_cfg(cls, student, cfg, teacher=None) -> "DistillationModel":
        """Build from a full `Config` (distill section + xyz_map channels + seed)."""
        from wspct3d_tf.proposals.xyz_map import xyz_channel_indices

        d = cfg.distill
        return cls(student, teacher, xyz_channels=xyz_channel_indices(cfg.xyz_map), seed=cfg.seed,
                   student_channels=len(cfg.xyz_map.channels), rotation_loss=d.rotation_loss,
                   score_mu=d.score_mu, score_sigma=d.score_sigma, ambiguous_low=d.ambiguous_low,
                   ambiguous_high=d.ambiguous_high, class_weight=d.class_weight,
                   rotation_weight=d.rotation_weight, mask_weight=d.mask_weight, l2=d.l2,
                   rotation_variance=d.rotation_variance, num_positives=d.num_positives,
                   num_negatives=d.num_negatives, crop_jitter=d.crop_jitter, teacher_flip=d.teacher_flip,
                   mirror_augment=d.mirror_augment, world_rotation=d.world_rotation,
                   azimuth_resolution=cfg.xyz_map.h_res, direction_weight=d.direction_weight,
                   rotation_target=d.rotation_target, student_batch=d.student_batch)

    # ------------------------------------------------------------------ keras API

    def call(self, inputs, training=False):
        """Inference is the student's: student inputs dict -> student outputs dict."""
        return self.student(inputs, training=training)

    @property
    def metrics(self):
        return list(self.trackers.values()) + [self.positives_tracker]

    def get_config(self):
        config = super().get_config()
        config.update({
            "student": keras.saving.serialize_keras_object(self.student),
            "teacher": (keras.saving.serialize_keras_object(self.teacher)
                        if self.teacher is not None else None),
            "xyz_channels": self.xyz_channels, "seed": self.seed, "student_channels": self.student_channels,
            "rotation_loss": self.rotation_loss, "score_mu": self.score_mu,
            "score_sigma": self.score_sigma, "ambiguous_low": self.ambiguous_low,
            "ambiguous_high": self.ambiguous_high, "class_weight": self.class_weight,
            "rotation_weight": self.rotation_weight, "mask_weight": self.mask_weight, "l2": self.l2,
            "rotation_variance": self.rotation_variance, "num_positives": self.num_positives,
            "num_negatives": self.num_negatives, "crop_jitter": self.crop_jitter,
            "teacher_flip": self.teacher_flip, "mirror_augment": self.mirror_augment,
            "world_rotation": self.world_rotation, "azimuth_resolution": self.azimuth_resolution,
            "direction_weight": self.direction_weight, "rotation_target": self.rotation_target,
            "student_batch": self.student_batch})
        return config

    @classmethod
    def from_config(cls, config):
        config = dict(config)
        config["student"] = keras.saving.deserialize_keras_object(config["student"])
        if config.get("teacher") is not None:
            config["teacher"] = keras.saving.deserialize_keras_object(config["teacher"])
        return cls(**config)

    # ------------------------------------------------------------------ steps

    def teacher_outputs(self, data):
        """[B, A] teacher score and viewpoint, from the batch or from the teacher."""
        if "teacher_score" in data:
            return ops.cast(data["teacher_score"], "float32"), ops.cast(data["teacher_viewpoint"], "float32")
        if self.teacher is None:
            raise ValueError("batch has no teacher_score and the model holds no teacher")
        crops = data["teacher_crops"]  # [B, A, S, S, 3]
        b, a = ops.shape(crops)[0], ops.shape(crops)[1]
        flat = ops.reshape(crops, (-1,) + tuple(crops.shape[2:]))  # [B*A, S, S, 3]
        out = teacher_forward(self.teacher, ops.cast(flat, "float32"), self.teacher_flip)
        score = ops.minimum(out["class_prob"][:, 1], out["full_prob"][:, 1])
        return (ops.stop_gradient(ops.reshape(score, (b, a))),
                ops.stop_gradient(ops.reshape(out["viewpoint"], (b, a))))

    def _seed(self):
        step = ops.cast(self.optimizer.iterations if self.optimizer is not None else 0, "int32")
        ctx = tf.distribute.get_replica_context()
        replica = ctx.replica_id_in_sync_group if ctx is not None else 0
        return ops.stack([ops.convert_to_tensor(self.seed, "int32"),
                          step * 1024 + ops.cast(replica, "int32")])

    def compute_losses(self, data, training: bool = False) -> dict:
        """All loss terms of one batch (per replica). See the module docstring for `data`."""
        xyz_map = ops.cast(data["xyz_map"], "float32")  # [B, H, W, C]
        score, viewpoint = self.teacher_outputs(data)  # [B, A]
        idx, sel = sample_proposals(score, data["valid"], self._seed(), self.num_positives,
                                    self.num_negatives, self.ambiguous_high, self.ambiguous_low)
        b = ops.shape(idx)[0]
        s_count = idx.shape[1]
        # The student's batch: drawn anchors only, never padding (module docstring, item 3).
        if self.student_batch == "compact":
            if getattr(self, "_jit_compile", None):
                raise ValueError("student_batch 'compact' varies the batch size, which XLA cannot compile: "
                                 "use 'fixed' with jit_compile (precision.resolve_for_xla does)")
            source, counted = compact_slots(ops.reshape(sel, (-1,)), b, s_count)  # [n]
        else:
            source, counted = fill_slots(ops.reshape(sel, (-1,)))  # [B * S]

        def pick(x):  # [B, A, ...] -> [N, ...] at the slots' sources
            return ops.take(_flatten(_gather(ops.cast(x, "float32"), idx)), source, axis=0)

        map_boxes = pick(data["map_boxes"])  # [N, 4]
        if training and self.crop_jitter > 0:
            map_boxes = jitter_map_boxes(map_boxes, self.crop_jitter, self._seed())
        centers_velo = pick(data["bottom_centers"])  # [N, 3]
        boxes = pick(data["boxes"])  # [N, 7]
        s = ops.reshape(pick(ops.expand_dims(score, -1)), (-1,))  # [N]
        vp = ops.reshape(pick(ops.expand_dims(viewpoint, -1)), (-1,))  # [N]
        box_indices = ops.floor_divide(source, s_count)  # [N] frame of each slot

        student_map = xyz_map if self.student_channels is None else xyz_map[..., : self.student_channels]
        student_boxes, student_centers = map_boxes, centers_velo
        mirrored = None
        if training and self.mirror_augment > 0:  # ours: some frames seen in a mirror (module doc)
            student_map, student_boxes, student_centers, mirrored = self._mirror_some(
                student_map, map_boxes, centers_velo, box_indices, b)
        turned = None
        if training and self.world_rotation > 0:  # ours: each frame's scene turned about z (module doc)
            student_map, student_boxes, student_centers, turned = self._rotate_some(
                student_map, student_boxes, student_centers, box_indices, b)
        axes, target_vp = None, vp  # target_vp: the rotation target's local angle (the mask keeps vp)
        if "proposal_axes" in data:  # crop_frame "proposal" (ours): the axes as camera rotation_y
            axes = ops.reshape(pick(ops.expand_dims(data["proposal_axes"], -1)), (-1,))  # [N]
            if self.rotation_target == "axis":  # ours: the teacher's heading on the (unmirrored) axis
                target_vp = snap_to_axis(vp, axes, boxes)
            if mirrored is not None:  # a heading a is pi - a in the mirror
                axes = ops.where(mirrored, math.pi - axes, axes)
            if turned is not None:  # rotation_y turns by minus the scene's angle
                axes = axes - turned
        # student.direction_cue (ours): measured along the axis pointed away, so a mirror or a turn keeps them
        cues = pick(data["direction_cues"]) if "direction_cues" in data else None  # [N, 8]
        out = self.student(student_feed(self.student, student_map, student_boxes, box_indices, student_centers, axes,
                                        cues), training=training)

        # the mask target of the unmirrored crop; a mirrored crop's target is its mirror image
        target = mask_target(xyz_map, self.xyz_channels, map_boxes, box_indices, data["velo_to_rect"], boxes, vp,
                             out["mask_prob"].shape[-1])
        if mirrored is not None:
            target = ops.where(mirrored[:, None, None], ops.flip(target, axis=2), target)

        weight = losses.rectify_score(s, self.score_mu, self.score_sigma)  # s'
        cls = losses.class_loss(out["class_prob"], s, counted, self.score_mu, self.score_sigma,
                                self.ambiguous_low, self.ambiguous_high)
        # VS3D's target is rotation_y (filt_image: local + pi/2 - atan2(z, x) at the anchor); the local
        # angle (ours, the default) learned better at the demo's 400 steps (docs/results.md, tenth session).
        rot_target = target_vp if self.rotation_frame == "local" else \
            losses.local_to_rotation_y(target_vp, boxes[:, Box3D.X], boxes[:, Box3D.Z])
        if mirrored is not None:  # a heading a is pi - a in the mirror (camera and local frame alike)
            rot_target = ops.where(mirrored, math.pi - rot_target, rot_target)
        if turned is not None and self.rotation_frame != "local":  # the local angle does not turn
            rot_target = wrap_angle_tf(rot_target - turned)
        rot = losses.rotation_loss(out["rotation_prob"], rot_target, weight, counted, self.rotation_variance,
                                   self.rotation_loss)
        msk = losses.mask_loss(out["mask_prob"], target, weight, counted)
        l2 = losses.l2_penalty(self.student.trainable_variables, self.l2)
        total = self.class_weight * cls + self.rotation_weight * rot + self.mask_weight * msk + l2
        positives = ops.sum(sel[:, : self.num_positives]) / ops.cast(b, "float32")  # per frame
        terms = {"loss": total, "class_loss": cls, "rotation_loss": rot, "mask_loss": msk, "l2_loss": l2,
                 "positives": positives}
        if "direction_logit" in out:  # student.cue_head (ours): front / back as a classifier of its own
            # the teacher's heading as a camera rotation_y at the box, mirrored / turned with the scene
            heading = losses.local_to_rotation_y(target_vp, boxes[:, Box3D.X], boxes[:, Box3D.Z])
            if mirrored is not None:
                heading = ops.where(mirrored, math.pi - heading, heading)
            if turned is not None:
                heading = heading - turned
            # both as velodyne headings (-ry - pi/2), the axis pointed away from the sensor as the model does
            direction = losses.direction_loss(out["direction_logit"], -heading - 0.5 * math.pi,
                                              away_heading(axes, student_centers), weight, counted)
            terms[DIRECTION_LOSS] = direction
            terms["loss"] = total + self.direction_weight * direction
        return terms

    def _mirror_some(self, student_map, map_boxes, centers_velo, box_indices, frames):
        """Mirror each frame with probability `mirror_augment` (seeded hash per step and frame):
        -> the student's map, boxes and bottom centres, and [N] bool, which slots are mirrored."""
        seed = ops.cast(self._seed(), "int64") + ops.convert_to_tensor([0x2545F491, 0], "int64")
        flip = hash_uniform(ops.reshape(frames, (1,)), seed) < self.mirror_augment  # [B]
        lateral = self.xyz_channels[1] if self.xyz_channels[1] < int(student_map.shape[-1]) else None
        student_map = ops.where(flip[:, None, None, None], mirror_maps(student_map, lateral), student_map)
        mirrored = ops.take(flip, box_indices, axis=0)  # [N]
        boxes = ops.where(mirrored[:, None], mirror_map_boxes(map_boxes), map_boxes)
        centers = ops.where(mirrored[:, None], mirror_bottom_centers(centers_velo), centers_velo)
        return student_map, boxes, centers, mirrored

    def _rotate_some(self, student_map, map_boxes, centers_velo, box_indices, frames):
        """Turn each frame's scene about the velodyne z axis by a seeded angle within +-`world_rotation`,
        in whole map columns -> the student's map, boxes and bottom centres, and [N] each slot's angle."""
        seed = ops.cast(self._seed(), "int64") + ops.convert_to_tensor([0x68E31DA4, 0], "int64")
        u = hash_uniform(ops.reshape(frames, (1,)), seed)  # [B] in [0, 1)
        shifts = ops.cast(ops.round((2.0 * u - 1.0) * self.world_rotation / self.azimuth_resolution), "int32")
        angles = ops.cast(shifts, "float32") * self.azimuth_resolution  # [B]
        student_map = rotate_maps(student_map, shifts, angles, self._student_xy(int(student_map.shape[-1])))
        box_angles = ops.take(angles, box_indices, axis=0)  # [N]
        boxes = shift_map_boxes(map_boxes, ops.take(shifts, box_indices, axis=0), int(student_map.shape[2]))
        return student_map, boxes, rotate_bottom_centers(centers_velo, box_angles), box_angles

    def _student_xy(self, channels: int):
        """(x, y) channel indices in the student's map, None when it has neither (the paper's
        [height, range, reflectance]: nothing in it turns with the scene)."""
        ix, iy = self.xyz_channels[0], self.xyz_channels[1]
        if ix < channels and iy < channels:
            return ix, iy
        if ix < channels or iy < channels:
            raise ValueError("world_rotation: the student's map holds only one of the velodyne x, y channels")
        return None

    def _loss_names(self) -> tuple:
        return LOSS_NAMES + ((DIRECTION_LOSS,) if getattr(self.student, "cue_head", False) else ())

    def _update_metrics(self, terms):
        for name in self._loss_names():
            self.trackers[name].update_state(terms[name])
        self.positives_tracker.update_state(terms["positives"])
        logs = {m.name: m.result() for m in self.metrics}
        if self.optimizer is not None:
            logs["learning_rate"] = ops.convert_to_tensor(self.optimizer.learning_rate)
        if _multi_worker(self.distribute_strategy):
            # keras 3.16 reduces logs with reduce("MEAN", v, axis=0) across workers, which
            # needs an axis: give each scalar one (the reduction returns a scalar again).
            logs = {k: ops.reshape(v, (1,)) for k, v in logs.items()}
        return logs

    def _maybe_symbolic_build(self, iterator=None, data_batch=None):
        # Keras' TF trainer would reduce one dict batch over replicas to build the model
        # symbolically, which MultiWorkerMirroredStrategy cannot do for nested batches
        # (keras 3.16). This model is built at construction and uses no compiled losses
        # or metrics, so only the optimizer's slots need creating, under the scope.
        with self.distribute_strategy.scope():
            if self.optimizer is not None and not self.optimizer.built:
                self.optimizer.build(self.student.trainable_variables)

    def train_step(self, data):
        if isinstance(data, tuple):  # train_on_batch(x) passes (x, None, None)
            data = data[0]
        with tf.GradientTape() as tape:
            terms = self.compute_losses(data, training=True)
            # Gradients are summed over replicas: scale so that they average.
            scaled = _scale_for_replicas(terms["loss"])
            scaled = self.optimizer.scale_loss(scaled)  # loss scale of mixed_float16 (else unchanged)
        variables = self.student.trainable_variables
        grads = tape.gradient(scaled, variables)
        self.optimizer.apply_gradients(zip(grads, variables))
        return self._update_metrics(terms)

    def test_step(self, data):
        return self._update_metrics(self.compute_losses(data, training=False))


def _multi_worker(strategy) -> bool:
    """True under MultiWorkerMirroredStrategy with more than one worker."""
    ext = getattr(strategy, "extended", None)
    return (isinstance(strategy, tf.distribute.MultiWorkerMirroredStrategy)
            and bool(getattr(ext, "_in_multi_worker_mode", lambda: False)()))


def _scale_for_replicas(loss):
    """loss / num_replicas_in_sync (gradients are summed by the optimizer's all-reduce)."""
    n = tf.distribute.get_strategy().num_replicas_in_sync
    return loss / float(n) if n > 1 else loss

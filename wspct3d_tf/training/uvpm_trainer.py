"""Self-training of UVPM without 3D labels: pseudo targets from the UPM path.

Scheme (DESIGN.md 4.2; the paper says only "pseudo targets from the UPM path"; the exact
rules are ours and all thresholds are `UVPMConfig` values):

* Pseudo targets of a frame come from UPM's test-mode proposals (aligned, NMS'ed, at
  most 128) of that frame:
    - teacher mode (the default of tools/train_uvpm.py, the source measured right most
      often): the proposals the teacher scores as confident cars, teacher score
      s > `teacher_threshold` (0.7, VS3D's positives) whose D_c >= `teacher_min_density`
      (0.3); objectness target = the rectified
      score s' = alpha / (exp(-(s - mu) / sigma) + 1) (VS3D, mu 0.7, sigma 0.15); rotation
      target from the teacher's viewpoint (rotation_y = local + pi/2 - atan2(z, x)).
    - stand-alone mode (no teacher): the proposals with normalised density
      D_c >= `standalone_density` (0.3: about a third of the car box's patch filled with
      points inside the box); objectness target 1; rotation target = UPM's aligned yaw.
  At most `max_targets` (64) per frame, highest target score first, padded with a mask.
* Vote loss (VoteNet): seeds within `positive_distance` (BEV) of a target regress their
  vote to its centre (L1, averaged over those seeds); other seeds give no vote loss.
* Vote score (the 4th channel of the (2048, 4) voting output): BCE, label = seed within
  `positive_distance` of a target.
* Objectness: clusters whose (vote) centre lies within `near_distance` of a target are
  positive with target s', beyond `far_distance` negative (target 0), between: ignored.
* Ambiguous proposals (teacher mode, ours): proposals the teacher scores s >= `ignore_low`
  (0.4, VS3D's ambiguous band 0.4-0.7) that are not targets are neither: clusters within
  `far_distance` of one and seeds within `positive_distance` of one get no objectness /
  vote-score loss (unless positive). Without it every car the teacher is unsure of was a
  negative: 62% of the near cars of 40 synthetic train frames lay > 2 m from every target,
  and 46 of the 68 with a proposal had s in 0.4-0.7 (labels read for that count only).
* Centre: positive clusters regress the predicted centre to the nearest target (Huber).
* Rotation: positive clusters, cross-entropy against the soft 16-bin target of the
  target's rotation (geometry.angles.soft_bin_target, exp(-d^2 / (2 * 0.1)); ours: VS3D's rot_to_prob
  is exp(-d^2 / 0.1)), weighted by s'.

No code here reads `label_2`: frames are read through `KittiDataset.points / calib /
image / plane` only (a test trains on a root whose label_2 folder is removed).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import keras
import numpy as np
import tensorflow as tf
from keras import ops

from wspct3d_tf.config import Config, UVPMConfig
from wspct3d_tf.errors import CheckpointError, DataFormatError
from wspct3d_tf.geometry.angles import local_to_rotation_y, soft_bin_target
from wspct3d_tf.geometry.boxes import Box3D
from wspct3d_tf.proposals.types import Proposals
from wspct3d_tf.training.seeding import seed_run, use_deterministic_ops

log = logging.getLogger(__name__)

TARGET_KEYS = ("center", "rotation_bins", "score", "mask", "ignore_center", "ignore_mask")
INPUT_KEYS = ("xyz", "features", "mask")


# --------------------------------------------------------------------------- pseudo targets

def rectify_score(s, mu: float = 0.70, sigma: float = 0.15) -> np.ndarray:
    """VS3D's rectified teacher score s' = alpha / (exp(-(s - mu) / sigma) + 1), s = 1 -> 1."""
    s = np.asarray(s, np.float64)
    alpha = np.exp(-(1.0 - mu) / sigma) + 1.0
    return alpha / (np.exp(-(s - mu) / sigma) + 1.0)


@dataclasses.dataclass
class PseudoTargets:
    """One frame's pseudo targets (T of them, unpadded).

    Attributes:
        centers: [T, 3] float32 aligned bottom centres (camera frame).
        rotations: [T] float32 rotation_y.
        scores: [T] float32 objectness targets in [0, 1].
        ignore_centers: [I, 3] float32 centres of ambiguous proposals (neither positive nor
            negative; module doc), empty by default.
    """

    centers: np.ndarray
    rotations: np.ndarray
    scores: np.ndarray
    ignore_centers: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3), np.float32))

    def __len__(self) -> int:
        return len(self.centers)

    def padded(self, max_targets: int, bins: int = 16, variance: float = 0.1) -> dict:
        """Fixed-shape arrays {"center" [T', 3], "rotation_bins" [T', n], "score" [T'],
        "mask" [T'], "ignore_center" [T', 3], "ignore_mask" [T']} with T' = max_targets (the
        highest-scoring targets if more; the first T' ambiguous centres)."""
        order = np.argsort(-self.scores, kind="stable")[:max_targets]
        k = len(order)
        out = {"center": np.zeros((max_targets, 3), np.float32),
               "rotation_bins": np.zeros((max_targets, bins), np.float32),
               "score": np.zeros((max_targets,), np.float32), "mask": np.zeros((max_targets,), np.float32)}
        out["center"][:k] = self.centers[order]
        out["rotation_bins"][:k] = soft_bin_target(self.rotations[order], bins, variance)
        out["score"][:k] = self.scores[order]
        out["mask"][:k] = 1.0
        ign = np.asarray(self.ignore_centers, np.float32).reshape(-1, 3)[:max_targets]
        out["ignore_center"] = np.zeros((max_targets, 3), np.float32)
        out["ignore_center"][:len(ign)] = ign
        out["ignore_mask"] = (np.arange(max_targets) < len(ign)).astype(np.float32)
        return out


def pseudo_targets(proposals: Proposals, cfg: UVPMConfig, teacher_scores=None,
                   teacher_local=None) -> PseudoTargets:
    """Pseudo targets from a frame's (cached) UPM proposals and optional teacher outputs.

    This is the function the distillation trainer calls too.

    Args:
        proposals: the frame's UPM proposals (test mode: aligned, NMS'ed).
        cfg: UVPM config (thresholds, rectification).
        teacher_scores: [P] teacher score s per proposal, or None (stand-alone mode).
        teacher_local: [P] teacher local angle (viewpoint) per proposal, or None to keep
            the proposals' own rotation.

    Returns:
        PseudoTargets (module doc for the rules).
    """
    boxes = np.asarray(proposals.boxes, np.float64).reshape(-1, 7)
    if teacher_scores is not None:
        s = np.asarray(teacher_scores, np.float64).reshape(-1)
        if len(s) != len(boxes):
            raise ValueError(f"teacher_scores has {len(s)} entries for {len(boxes)} proposals")
        # D_c as well: on synthetic train the teacher alone was right (within 1 m of a car) for
        # 58% of its confident proposals, together with D_c >= 0.3 for 76% (issue 14)
        keep = (s > cfg.teacher_threshold) & (np.asarray(proposals.density, np.float64) >= cfg.teacher_min_density)
        score = rectify_score(s, cfg.score_mu, cfg.score_sigma)
        ignore = ~keep & (s >= cfg.ignore_low)
    else:
        keep = np.asarray(proposals.density, np.float64) >= cfg.standalone_density
        score = np.ones(len(boxes))
        ignore = np.zeros(len(boxes), bool)
    rot = boxes[:, Box3D.RY].copy()
    if teacher_local is not None:
        loc = np.asarray(teacher_local, np.float64).reshape(-1)
        rot = local_to_rotation_y(loc, boxes[:, Box3D.X], boxes[:, Box3D.Z])
    f = np.float32
    return PseudoTargets(boxes[keep][:, Box3D.CENTER].astype(f), rot[keep].astype(f),
                         np.clip(score[keep], 0, 1).astype(f), boxes[ignore][:, Box3D.CENTER].astype(f))


# --------------------------------------------------------------------------- losses

def _bev_sq_dist(points, centers, tmask):
    """[B, P, T] squared BEV distances of points [B, P, 3] to centres [B, T, 3]; 1e10 where
    tmask [B, T] is 0 (padding)."""
    dx = points[:, :, None, 0] - centers[:, None, :, 0]
    dz = points[:, :, None, 2] - centers[:, None, :, 2]
    return ops.where(tmask[:, None, :] > 0.5, dx * dx + dz * dz, 1e10)


def _nearest_distance(points, centers, tmask):
    """[B, P] BEV distance of each point to its nearest centre (1e5 when there is none)."""
    return ops.sqrt(ops.min(_bev_sq_dist(points, centers, tmask), axis=-1))


def _nearest_target(points, centers, tmask):
    """BEV nearest target of each point.

    Args:
        points [B, P, 3]; centers [B, T, 3]; tmask [B, T].

    Returns:
        dist [B, P] BEV distance (1e5 when the frame has no target), onehot [B, P, T].
    """
    d2 = _bev_sq_dist(points, centers, tmask)  # [B, P, T]
    idx = ops.argmin(d2, axis=-1)  # [B, P]
    onehot = ops.one_hot(idx, ops.shape(centers)[1])  # [B, P, T]
    return ops.sqrt(ops.min(d2, axis=-1)), onehot


def _bce(labels, logits):
    """Elementwise binary cross-entropy with logits (soft labels allowed)."""
    return ops.relu(logits) - logits * labels + ops.log1p(ops.exp(-ops.abs(logits)))


def uvpm_losses(y_pred: dict, y: dict, cfg: UVPMConfig) -> dict:
    """The UVPM self-training loss terms (module doc).

    Args:
        y_pred: the network's output dict (models/uvpm.py).
        y: padded targets {"center" [B, T, 3], "rotation_bins" [B, T, n], "score" [B, T],
            "mask" [B, T]}, optionally "ignore_center" [B, I, 3] / "ignore_mask" [B, I]
            (ambiguous proposals: no objectness / vote-score loss near them unless positive).
        cfg: weights and distances.

    Returns:
        {"vote", "vote_score", "objectness", "center", "rotation", "total"} scalars.
    """
    tc, tbins = ops.cast(y["center"], "float32"), ops.cast(y["rotation_bins"], "float32")
    tscore, tmask = ops.cast(y["score"], "float32"), ops.cast(y["mask"], "float32")

    # seeds and votes
    seed_xyz, seed_mask = y_pred["seed_xyz"], y_pred["seed_mask"]  # [B, M, 3], [B, M]
    d_seed, oh_seed = _nearest_target(seed_xyz, tc, tmask)
    pos_seed = ops.cast(d_seed < cfg.positive_distance, "float32") * seed_mask  # [B, M]
    seed_target = ops.einsum("bmt,btc->bmc", oh_seed, tc)  # [B, M, 3]
    vote_l1 = ops.sum(ops.abs(y_pred["vote_xyz"] - seed_target), axis=-1)  # [B, M]
    vote = ops.sum(vote_l1 * pos_seed) / ops.maximum(ops.sum(pos_seed), 1.0)
    # ambiguous proposals (module doc): [B, I, 3] centres and their mask, or None
    ignore = ((ops.cast(y["ignore_center"], "float32"), ops.cast(y["ignore_mask"], "float32"))
              if "ignore_mask" in y else None)
    seed_w = seed_mask
    if ignore is not None:
        far_from_ignored = ops.cast(_nearest_distance(seed_xyz, *ignore) >= cfg.positive_distance, "float32")
        seed_w = seed_mask * ops.maximum(pos_seed, far_from_ignored)
    vs = _bce(pos_seed, y_pred["vote_score_logits"])
    vote_score = ops.sum(vs * seed_w) / ops.maximum(ops.sum(seed_w), 1.0)

    # clusters
    cxyz, cmask = y_pred["cluster_xyz"], y_pred["cluster_mask"]  # [B, K, 3], [B, K]
    d_cl, oh_cl = _nearest_target(cxyz, tc, tmask)
    pos = ops.cast(d_cl < cfg.near_distance, "float32") * cmask
    neg = ops.cast(d_cl > cfg.far_distance, "float32") * cmask
    if ignore is not None:
        neg = neg * ops.cast(_nearest_distance(cxyz, *ignore) > cfg.far_distance, "float32")
    cl_score = ops.einsum("bkt,bt->bk", oh_cl, tscore)  # [B, K]
    obj = _bce(pos * cl_score, y_pred["objectness_logits"])
    objectness = ops.sum(obj * (pos + neg)) / ops.maximum(ops.sum(pos + neg), 1.0)
    npos = ops.maximum(ops.sum(pos), 1.0)
    cl_center = ops.einsum("bkt,btc->bkc", oh_cl, tc)
    err = ops.abs(y_pred["center"] - cl_center)
    huber = ops.sum(ops.where(err < 1.0, 0.5 * err * err, err - 0.5), axis=-1)  # delta 1 m
    center = ops.sum(huber * pos) / npos
    cl_bins = ops.einsum("bkt,btn->bkn", oh_cl, tbins)
    logp = ops.log_softmax(y_pred["rotation_logits"], axis=-1)
    ce = -ops.sum(cl_bins * logp, axis=-1)  # [B, K]
    rotation = ops.sum(ce * pos * cl_score) / npos

    total = (cfg.vote_weight * vote + cfg.seed_score_weight * vote_score
             + cfg.objectness_weight * objectness + cfg.center_weight * center
             + cfg.rotation_weight * rotation)
    return {"vote": vote, "vote_score": vote_score, "objectness": objectness, "center": center,
            "rotation": rotation, "total": total}


@keras.saving.register_keras_serializable(package="wspct3d")
class UVPMTrainer(keras.Model):
    """Wraps the UVPM network for `model.fit`: `compute_loss` holds the self-training loss.

    Args:
        network: the functional UVPM model (`build_uvpm`).
        uvpm_config: dict of UVPMConfig fields (weights and distances of the loss).

    fit() data: (x, y) with x = {"xyz", "features", "mask"} and y = the padded pseudo
    targets {"center", "rotation_bins", "score", "mask"} (`PseudoTargets.padded`).
    """

    def __init__(self, network: keras.Model, uvpm_config: dict | None = None, **kwargs):
        super().__init__(**kwargs)
        self.network = network
        self.uvpm_config = dict(uvpm_config or {})
        self.cfg = UVPMConfig(**self.uvpm_config)
        self._trackers = {k: keras.metrics.Mean(name=f"{k}_loss")
                          for k in ("vote", "vote_score", "objectness", "center", "rotation")}
        # the functional network is built at construction; mark the wrapper built so that
        # BackupAndRestore / ModelCheckpoint can see its weights before the first step
        self.built = bool(network.built)

    def call(self, inputs, training=False):
        return self.network(inputs, training=training)

    def compute_loss(self, x=None, y=None, y_pred=None, sample_weight=None, training=True):
        terms = uvpm_losses(y_pred, y, self.cfg)
        for k, tr in self._trackers.items():
            tr.update_state(terms[k])
        return terms["total"] + ops.sum(self.losses) if self.losses else terms["total"]

    @property
    def metrics(self):
        return super().metrics + list(self._trackers.values())

    def get_config(self):
        return {"network": keras.saving.serialize_keras_object(self.network),
                "uvpm_config": self.uvpm_config, "name": self.name}

    @classmethod
    def from_config(cls, config):
        config = dict(config)
        config["network"] = keras.saving.deserialize_keras_object(config["network"])
        return cls(**config)


# --------------------------------------------------------------------------- frame preparation

def _frame_cache_path(cache_dir: str | Path | None, frame_id: str, tag: str) -> Path | None:
    return None if not cache_dir else Path(cache_dir) / f"uvpm_{tag}" / f"{frame_id}.npz"


def prepare_frame(dataset, frame_id: str, cfg: Config, upm=None, teacher=None,
                  cache_dir: str | Path | None = None, frame_cache=None) -> dict:
    """One frame's training example: padded pseudo cloud + padded pseudo targets.

    Reads velodyne, calib, planes (optional) and, with a teacher, image_2; never label_2.

    Args:
        dataset: `KittiDataset`.
        frame_id: frame id.
        cfg: project config (xyz_map, plane, upm, uvpm sections).
        upm: a `proposals.upm.UPM` (built from cfg when None).
        teacher: a `models.teacher.TeacherRotation` (teacher mode) or None (stand-alone).
        cache_dir: when given, the example is cached as `cache_dir/uvpm_{mode}/ID.npz`
            (delete it after changing the UPM / UVPM config).
        frame_cache: optional `proposals.cache.FrameCache` of tools/prepare_data.py: its
            XYZ map, plane and UPM test proposals (`proposals_upm_test`) are used when there.

    Returns:
        {"xyz" [N, 3], "features" [N, 58], "mask" [N], "t_center" [T, 3],
         "t_rotation_bins" [T, n], "t_score" [T], "t_mask" [T], "t_ignore_center" [T, 3],
        "t_ignore_mask" [T]} float32, plus "num_targets" (int).
    """
    from wspct3d_tf.proposals.plane import ground_plane
    from wspct3d_tf.proposals.upm import UPM
    from wspct3d_tf.proposals.uvpm_features import build_pseudo_cloud
    from wspct3d_tf.proposals.xyz_map import build_xyz_map, stored_channels
    from wspct3d_tf.utils.io import atomic_save_npz

    tag = "teacher" if teacher is not None else "standalone"
    path = _frame_cache_path(cache_dir, frame_id, tag)
    if path is not None and path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                ex = {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise DataFormatError(path, f"corrupt UVPM frame cache ({e}); delete it to rebuild") from None
        if all(f"t_{k}" in ex for k in TARGET_KEYS) and float(ex.get("ignore_low", -1)) == _ignore_low_tag(cfg):
            return ex
        log.info("rebuilding the UVPM frame cache of %s (older target format or uvpm.ignore_low)", frame_id)
    upm = upm or UPM(cfg.upm, cfg.xyz_map)
    u = cfg.uvpm
    calib = dataset.calib(frame_id)
    mc = cfg.xyz_map
    xyz_map = points = None
    if frame_cache is not None:
        xyz_map = frame_cache.load_xyz_map(frame_id, (mc.height, mc.width, len(stored_channels(mc))))
    if xyz_map is None:
        points = dataset.points(frame_id)
        xyz_map = build_xyz_map(points, mc)
    plane = ground_plane(dataset, frame_id, cfg.plane, cache=frame_cache, points=points, calib=calib)
    anchors = upm.score_anchors(xyz_map, plane, calib)
    cloud = build_pseudo_cloud(xyz_map, anchors.centers, anchors.scores, plane, calib, cfg.xyz_map,
                               cfg.upm, u, training=True)
    image = dataset.image(frame_id) if teacher is not None else None
    shape = image.shape[:2] if image is not None else _image_shape(dataset, frame_id)
    props = frame_cache.load_proposals("upm", "test", frame_id) if frame_cache is not None else None
    if props is None:
        props = upm.propose(xyz_map, plane, calib, shape, image=image, rotation_provider=teacher,
                            training=False)
    if teacher is not None and len(props):
        out = teacher.predict(image, props.image_boxes)
        from wspct3d_tf.models.teacher import teacher_score

        targets = pseudo_targets(props, u, teacher_score(out), out["viewpoint"])
    else:
        targets = pseudo_targets(props, u)
    pad = targets.padded(u.max_targets, u.rotation_bins, u.rotation_variance)
    ex = {"xyz": cloud.xyz, "features": cloud.features, "mask": cloud.mask,
          "t_center": pad["center"], "t_rotation_bins": pad["rotation_bins"], "t_score": pad["score"],
          "t_mask": pad["mask"], "t_ignore_center": pad["ignore_center"], "t_ignore_mask": pad["ignore_mask"],
          "num_targets": np.int64(len(targets)), "ignore_low": np.float32(_ignore_low_tag(cfg))}
    if path is not None:
        atomic_save_npz(path, **ex)
    return ex


def _ignore_low_tag(cfg: Config) -> float:
    """The `uvpm.ignore_low` a cached example was made with (float32, as stored)."""
    return float(np.float32(cfg.uvpm.ignore_low))


KITTI_IMAGE_SHAPE = (375, 1242)  # (H, W) of KITTI's colour images, used when image_2 is absent


def _image_shape(dataset, frame_id: str) -> tuple[int, int]:
    """The frame's image (H, W); KITTI's size without image_2 (boxes are only clipped to it)."""
    if dataset.path("image_2", frame_id, ".png").is_file():
        return dataset.image_shape(frame_id)
    return KITTI_IMAGE_SHAPE


def make_uvpm_dataset(examples: list[dict], batch_size: int, shuffle: bool = True, seed: int = 0,
                      shuffle_buffer: int = 64) -> tf.data.Dataset:
    """tf.data pipeline of (x, y) from prepared frames (fixed shapes, seeded shuffle)."""
    if not examples:
        raise ValueError("no frames to train on")
    x = {k: np.stack([e[k] for e in examples]).astype(np.float32) for k in INPUT_KEYS}
    y = {k: np.stack([e[f"t_{k}"] for e in examples]).astype(np.float32) for k in TARGET_KEYS}
    ds = tf.data.Dataset.from_tensor_slices((x, y))
    if shuffle:
        ds = ds.shuffle(min(shuffle_buffer, len(examples)), seed=seed, reshuffle_each_iteration=True)
    return ds.batch(batch_size).prefetch(tf.data.AUTOTUNE)


# --------------------------------------------------------------------------- objectness calibration

def calibrate_objectness(network: keras.Model, examples: list[dict], cfg: UVPMConfig,
                         batch_size: int = 4) -> dict:
    """Objectness threshold from the training frames, label-free.

    The network runs on the training frames' pseudo clouds; the box candidates
    (`uvpm_module.candidates`: clusters, and seed votes by default) within `near_distance`
    (BEV) of one of the frame's pseudo targets are the ones self-training called objects,
    and the threshold is the `objectness_quantile` quantile of their objectness (0.1: 90%
    of them pass). No label and no val frame is read: `examples` are
    `prepare_frame` outputs of the training split.

    Returns:
        {"objectness_threshold", "positive_clusters", "frames", "quantile"}.
    """
    from wspct3d_tf.proposals.uvpm_module import candidates

    vals = []
    # graph mode: the point ops' while loops are slow eagerly (a stand-in callable runs as is)
    forward = tf.function(lambda x: network(x, training=False)) if isinstance(network, keras.Model) else network
    for i in range(0, len(examples), batch_size):
        chunk = examples[i:i + batch_size]
        x = {k: np.stack([e[k] for e in chunk]).astype(np.float32) for k in INPUT_KEYS}
        out = forward(x)
        out = {k: np.asarray(v) for k, v in out.items()}
        for j, e in enumerate(chunk):
            t = e["t_center"][e["t_mask"] > 0.5]
            c, o, _ = candidates({k: v[j] for k, v in out.items()}, cfg.candidates)
            if len(t) == 0 or len(c) == 0:
                continue
            d = np.hypot(c[:, None, 0] - t[None, :, 0], c[:, None, 2] - t[None, :, 2]).min(1)
            vals.append(o[d < cfg.near_distance])
    v = np.concatenate(vals) if vals else np.zeros(0)
    thr = float(np.quantile(v, cfg.objectness_quantile)) if len(v) else 0.0
    return {"objectness_threshold": thr, "positive_clusters": int(len(v)), "frames": len(examples),
            "quantile": float(cfg.objectness_quantile)}


# --------------------------------------------------------------------------- training

def train_uvpm(cfg: Config, data_root: str | Path, out_dir: str | Path, split: str = "train",
               teacher_path: str | Path | None = None, epochs: int | None = None,
               cache_dir: str | Path | None = None, frame_ids: list[str] | None = None,
               verbose: int = 1, proposal_cache: str | Path | None = None) -> dict:
    """Prepare pseudo clouds + targets, train UVPM with model.fit, save `uvpm.keras`.

    Output folder: `config.yaml` (resolved config), `checkpoints/uvpm.weights.h5`
    (ModelCheckpoint, every epoch), `backup/` (BackupAndRestore: an interrupted run
    resumes), `uvpm.keras` (the network, written atomically), `uvpm.calibration.json`
    (objectness threshold from the training frames, `calibrate_objectness`), `history.json`.

    Args:
        cfg: project config; cfg.seed seeds weights and shuffling.
        data_root: KITTI-format root (label_2 not needed and never read).
        out_dir: run folder.
        split: ImageSets split name.
        teacher_path: a saved teacher `.keras`, or None for stand-alone pseudo targets.
        epochs: overrides cfg.uvpm.epochs.
        cache_dir: per-frame example cache (default out_dir/cache).
        frame_ids: explicit frames (overrides split).
        verbose: keras fit verbosity.
        proposal_cache: tools/prepare_data.py's cache folder (XYZ maps, planes, UPM test
            proposals); default DATA_ROOT/cache (or data.cache_dir) when it exists.

    Returns:
        {"model_path", "history" (dict of lists), "frames", "targets_per_frame"}.
    """
    from wspct3d_tf.config import save_config
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.models.uvpm import build_uvpm
    from wspct3d_tf.proposals.upm import UPM
    from wspct3d_tf.utils.io import atomic_write_json
    from wspct3d_tf.utils.progress import progress

    use_deterministic_ops(cfg)  # before the teacher loads: TF fixes its thread count when it starts
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.yaml")
    u = cfg.uvpm
    ds = KittiDataset(data_root, split=split, frame_ids=frame_ids, require_images=teacher_path is not None)
    teacher = None
    if teacher_path:
        from wspct3d_tf.models.teacher import TeacherRotation

        teacher = TeacherRotation(teacher_path)
    upm = UPM(cfg.upm, cfg.xyz_map)
    cache = cache_dir if cache_dir is not None else out / "cache"
    from wspct3d_tf.proposals.cache import FrameCache, default_cache_dir

    pdir = default_cache_dir(data_root, proposal_cache or cfg.data.cache_dir)
    frame_cache = FrameCache(pdir, source=ds) if (proposal_cache or pdir.is_dir()) else None
    examples = [prepare_frame(ds, fid, cfg, upm, teacher, cache, frame_cache)
                for fid in progress(ds.frame_ids, desc="uvpm frames")]
    n_targets = [int(e["num_targets"]) for e in examples]
    if sum(n_targets) == 0:
        log.warning("no pseudo targets in %d frames: UVPM only learns 'no object' (check the UPM "
                    "proposals, uvpm.standalone_density or the teacher)", len(examples))
    else:
        log.info("%d frames, %.1f pseudo targets per frame", len(examples), sum(n_targets) / len(examples))
    seed_run(cfg)  # the config's seed (the initial weights, the shuffling)
    network = build_uvpm(u)
    trainer = UVPMTrainer(network, dataclasses.asdict(u))
    trainer.compile(optimizer=keras.optimizers.Adam(u.learning_rate))
    data = make_uvpm_dataset(examples, u.batch_size, True, cfg.seed, u.shuffle_buffer)
    ckpt = out / "checkpoints"
    ckpt.mkdir(exist_ok=True)
    callbacks = [keras.callbacks.ModelCheckpoint(str(ckpt / "uvpm.weights.h5"), save_weights_only=True),
                 keras.callbacks.BackupAndRestore(str(out / "backup"))]
    hist = trainer.fit(data, epochs=int(epochs if epochs is not None else u.epochs), callbacks=callbacks,
                       shuffle=False, verbose=verbose)  # the tf.data pipeline shuffles (seeded)
    model_path = out / "uvpm.keras"
    save_network(network, model_path)
    from wspct3d_tf.proposals.uvpm_module import calibration_path

    calib = calibrate_objectness(network, examples, u)
    atomic_write_json(calibration_path(model_path), calib)
    log.info("objectness threshold %.4f (calibrated on %d training frames)", calib["objectness_threshold"],
             len(examples))
    history = {k: [float(v) for v in vals] for k, vals in hist.history.items()}
    atomic_write_json(out / "history.json", {"history": history, "frames": len(examples),
                                              "targets_per_frame": n_targets})
    return {"model_path": str(model_path), "history": history, "frames": len(examples),
            "targets_per_frame": n_targets, "calibration": calib}


def save_network(network: keras.Model, path: str | Path) -> None:
    """Save the UVPM network as `.keras` atomically (`utils.io.atomic_path`: a unique temporary name,
    so two runs saving into one folder never share a temporary file)."""
    from wspct3d_tf.utils.io import atomic_path

    with atomic_path(path) as tmp:
        network.save(str(tmp))


def load_uvpm(path: str | Path) -> keras.Model:
    """Load a saved UVPM network (`safe_mode=True`).

    Raises:
        CheckpointError: missing or unreadable file, or not a UVPM network.
    """
    import wspct3d_tf.models.uvpm  # noqa: F401  (registers the layers)
    from wspct3d_tf.models.loading import load_model_file

    p = Path(path)
    model = load_model_file(p, "UVPM")
    names = set(model.output.keys()) if isinstance(model.output, dict) else set()
    if not {"center", "objectness", "rotation_prob"} <= names:
        raise CheckpointError(f"{p}: not a UVPM network: outputs {sorted(names)}")
    return model

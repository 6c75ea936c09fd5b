"""`tf.data` input pipeline of the student's distillation (DESIGN.md section 7).

Per frame, from the cache written by `tools/prepare_data.py`:

* the XYZ map (`xyz_map/ID.npy`),
* the training anchors. UPM with `distill.train_anchors: all` (VS3D main.py): every
  anchor with density score > 0.9, unaligned, at most `max_anchors` (1024; a seeded
  random subset of the frame when more pass), cached once in `anchors_upm_train/ID.npz`
  (`train_anchors`); the student crops the 1.5 x 2.5 x 2.5 m cube at yaw 0 around each
  (VS3D's filt_lidar box) and the 64 + 64 samples are drawn from them every step.
  Otherwise (`proposals`, ours before issue 13; and always for UVPM) the cached
  training proposals (`proposals_{module}_train/ID.npz`), top `max_anchors` by score,
* the calibration (velodyne -> camera transform, for the mask targets),
* the teacher's outputs per anchor: by default precomputed once
  (`teacher_{module}_train/ID.npz`, see `precompute_teacher_targets`), which is exact
  because the teacher is frozen and the anchors are fixed; with "all" anchors also the
  mask-target box (the anchor's car box turned to the teacher's yaw and point-aligned,
  VS3D's instance_mask box). In "online" mode the 64x64 image crops instead, scored by
  the teacher inside the train step (with "all" anchors: one stage, on the first cube,
  and the mask target on the unaligned box, since alignment is numpy).

Every tensor is padded to `max_anchors` with a `valid` mask so that the train step's
graph never retraces; frames without any anchor are left out. Frames are shuffled with
a seeded `tf.data` shuffle. No label file is ever opened here.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import tensorflow as tf

from wspct3d_tf.config import Config
from wspct3d_tf.data.dataset import KittiDataset
from wspct3d_tf.data.kitti import validate_frame_id
from wspct3d_tf.errors import MissingDataError
from wspct3d_tf.proposals.cache import FrameCache
from wspct3d_tf.proposals.direction_cue import CUE_SIZE
from wspct3d_tf.proposals.types import Proposals
from wspct3d_tf.utils.io import atomic_save_npz
from wspct3d_tf.utils.progress import progress

log = logging.getLogger(__name__)

TEACHER_KEYS = ("teacher_score", "teacher_viewpoint")


# --------------------------------------------------------------------------- cache layout

def cache_dir_for(cfg: Config, data_root: str | Path | None = None, cache_dir: str | Path | None = None) -> Path:
    """The derived-data folder: explicit, else `cfg.data.cache_dir`, else ROOT/cache."""
    if cache_dir:
        return Path(cache_dir)
    if cfg.data.cache_dir:
        return Path(cfg.data.cache_dir)
    return Path(data_root or cfg.data.root) / "cache"


def xyz_map_path(cache: Path, frame_id: str) -> Path:
    return FrameCache(cache).xyz_map_path(frame_id)


def proposals_path(cache: Path, module: str, mode: str, frame_id: str) -> Path:
    """`proposals_{module}_{train|test}/ID.npz` (module "upm" or "uvpm")."""
    return FrameCache(cache).proposals_path(module, mode, frame_id)


def teacher_targets_path(cache: Path, module: str, frame_id: str) -> Path:
    return Path(cache) / f"teacher_{module}_train" / f"{validate_frame_id(frame_id)}.npz"


def train_anchors_path(cache: Path, frame_id: str) -> Path:
    """`anchors_upm_train/ID.npz`: the frame's VS3D training anchors (`train_anchors`)."""
    return Path(cache) / "anchors_upm_train" / f"{validate_frame_id(frame_id)}.npz"


def uses_all_anchors(cfg: Config, module: str) -> bool:
    """VS3D's training anchors (every UPM anchor > 0.9) rather than cached proposals."""
    return module == "upm" and cfg.distill.train_anchors == "all"


def map_channels(cfg: Config) -> int:
    """Channels of the cached maps (proposals.xyz_map.stored_channels)."""
    from wspct3d_tf.proposals.xyz_map import stored_channels

    return len(stored_channels(cfg.xyz_map))


def load_xyz_map(cache: Path, frame_id: str, cfg: Config) -> np.ndarray:
    """[H, W, C] float32 cached map (MissingDataError when absent; shape checked against cfg)."""
    m = cfg.xyz_map
    out = FrameCache(cache).load_xyz_map(frame_id, (m.height, m.width, map_channels(cfg)))
    if out is None:
        raise MissingDataError(f"XYZ map not cached: {xyz_map_path(cache, frame_id)} (run tools/prepare_data.py)")
    return out


def load_proposals(cache: Path, module: str, mode: str, frame_id: str) -> Proposals:
    """Cached proposals (MissingDataError naming the file and the tool when absent)."""
    props = FrameCache(cache).load_proposals(module, mode, frame_id)
    if props is None:
        raise MissingDataError(f"proposals not cached: {proposals_path(cache, module, mode, frame_id)} "
                               f"(run tools/prepare_data.py{' and tools/train_uvpm.py' if module == 'uvpm' else ''})")
    return props


def select_train_proposals(props: Proposals, cfg: Config, module: str) -> Proposals:
    """Training anchors: UPM density score > 0.9 (VS3D), then the top `max_anchors` by score."""
    keep = np.arange(len(props))
    if module == "upm":
        keep = keep[props.score > cfg.upm.train_score_threshold]
    order = np.argsort(-props.score[keep], kind="stable")[: cfg.distill.max_anchors]
    return props.select(keep[order])


def anchor_boxes(centers: np.ndarray, size, rotation_y=None) -> np.ndarray:
    """[P, 3] bottom centres (camera) -> [P, 7] boxes of `size` (h, w, l), yaw 0 unless given."""
    c = np.asarray(centers, np.float64).reshape(-1, 3)
    ry = np.zeros(len(c)) if rotation_y is None else np.asarray(rotation_y, np.float64).reshape(-1)
    return np.concatenate([c, np.tile(np.asarray(size, np.float64), (len(c), 1)), ry[:, None]], 1)


def anchors_as_proposals(centers: np.ndarray, scores: np.ndarray, calib, image_shape, cfg: Config) -> Proposals:
    """Unaligned anchors in the `Proposals` layout the student and teacher read (VS3D filt_lidar).

    `map_boxes` / `image_boxes` are those of the first cube (1.5 x 2.5 x 2.5 m at yaw 0: VS3D
    crops it for the student and for the teacher's first look); `boxes` is the car box at yaw 0
    (the detector turns it to the student's yaw). Anchors whose cube leaves the image are dropped.
    """
    from wspct3d_tf.geometry.boxes import project_boxes_to_image
    from wspct3d_tf.proposals.xyz_map import affine, boxes_to_map_boxes

    first = anchor_boxes(centers, cfg.upm.first_crop_size)
    img, ok = project_boxes_to_image(first, calib.P2, image_shape)
    if not ok.any():
        return Proposals.empty()
    f = np.float32
    c = np.asarray(centers, np.float64)[ok]
    return Proposals(boxes=anchor_boxes(c, cfg.upm.box_size).astype(f), score=np.asarray(scores, f)[ok],
                     density=np.zeros(len(c), f), image_boxes=img[ok].astype(f),
                     map_boxes=boxes_to_map_boxes(first[ok], calib, cfg.xyz_map),
                     bottom_centers_velo=affine(c, calib.rect_to_velo).astype(f))


def compute_train_anchors(xyz_map: np.ndarray, plane: np.ndarray, calib, image_shape, cfg: Config,
                          rng: np.random.Generator) -> Proposals:
    """Every UPM anchor scoring > 0.9 (VS3D), at most `max_anchors` (random subset when more)."""
    from wspct3d_tf.proposals.upm import UPM

    anchors = UPM(cfg.upm, cfg.xyz_map).score_anchors(xyz_map, plane, calib)
    keep = np.nonzero(anchors.scores > cfg.upm.train_score_threshold)[0]
    if len(keep) > cfg.distill.max_anchors:  # VS3D random_keep draws ~1024 of them
        keep = np.sort(rng.choice(keep, cfg.distill.max_anchors, replace=False))
    return anchors_as_proposals(anchors.centers[keep], anchors.scores[keep], calib, image_shape, cfg)


def ensure_train_anchors(dataset: KittiDataset, cache: str | Path, cfg: Config, show_progress: bool = False) -> int:
    """Cache every frame's VS3D training anchors (`anchors_upm_train/ID.npz`) that is missing.

    Reads the cached maps and planes (tools/prepare_data.py). Returns frames computed.
    """
    from wspct3d_tf.proposals.plane import ground_plane
    from wspct3d_tf.proposals.prepare import frame_rng

    cache = Path(cache)
    fc = FrameCache(cache, source=dataset)
    done = 0
    for fid in progress(list(dataset.frame_ids), desc="train anchors",
                        stream=None if show_progress else _NullStream()):
        path = train_anchors_path(cache, fid)
        if path.is_file():
            continue
        calib = dataset.calib(fid)
        plane = ground_plane(dataset, fid, cfg.plane, cache=fc, calib=calib)
        props = compute_train_anchors(load_xyz_map(cache, fid, cfg), plane, calib, dataset.image_shape(fid), cfg,
                                      frame_rng(cfg.seed, fid))
        props.save(path)
        done += 1
    return done


def load_train_anchors(cache: Path, frame_id: str) -> Proposals:
    p = train_anchors_path(cache, frame_id)
    if not p.is_file():
        raise MissingDataError(f"training anchors not cached: {p} (pipeline.ensure_train_anchors)")
    return Proposals.load(p)


def frame_train_proposals(cache: Path, cfg: Config, module: str, frame_id: str) -> Proposals:
    """The anchors the student trains on (VS3D's all anchors, or the selected proposals)."""
    if uses_all_anchors(cfg, module):
        return load_train_anchors(cache, frame_id)
    return select_train_proposals(load_proposals(cache, module, "train", frame_id), cfg, module)


# --------------------------------------------------------------------------- teacher outputs

def precompute_teacher_targets(teacher, dataset: KittiDataset, cache: str | Path, cfg: Config, module: str,
                               overwrite: bool = False, show_progress: bool = True) -> int:
    """Score every frame's training anchors with the frozen teacher, once; cache the outputs.

    Writes `teacher_{module}_train/ID.npz` with `teacher_score` [P] (min of class and
    full probability) and `teacher_viewpoint` [P] (local angle), P = the training anchors
    (`frame_train_proposals`), plus `image_boxes` to detect stale files. With "all"
    anchors (VS3D filt_image): the teacher looks at the first cube's crop, its viewpoint
    gives the yaw, and (`teacher_stages` 2) its outputs on the car box at that yaw are the
    targets; `target_boxes` [P, 7] is that car box point-aligned (the mask target).

    Returns:
        number of frames scored (frames already cached and matching are skipped).
    """
    from wspct3d_tf.models.teacher import TeacherRotation, teacher_score

    cache = Path(cache)
    all_anchors = uses_all_anchors(cfg, module)
    if all_anchors:
        ensure_train_anchors(dataset, cache, cfg, show_progress)
    flip = bool(cfg.distill.teacher_flip)
    provider = TeacherRotation(teacher, batch_size=cfg.distill.teacher_batch, flip=flip)
    done = 0
    for fid in progress(list(dataset.frame_ids), desc=f"teacher scores ({module})",
                        stream=None if show_progress else _NullStream()):
        props = frame_train_proposals(cache, cfg, module, fid)
        out_path = teacher_targets_path(cache, module, fid)
        if not overwrite and _teacher_file_matches(out_path, props, flip):
            continue
        extra = {}
        if not len(props):
            viewpoint = score = np.zeros((0,), np.float32)
            if all_anchors:
                extra["target_boxes"] = np.zeros((0, 7), np.float32)
        elif all_anchors:
            score, viewpoint, extra["target_boxes"] = _teacher_on_anchors(provider, teacher_score, dataset, cache,
                                                                          cfg, fid, props)
        else:
            viewpoint = provider(dataset.image(fid), props.image_boxes)
            score = provider.last_scores
        atomic_save_npz(out_path, teacher_score=score.astype(np.float32),
                        teacher_viewpoint=viewpoint.astype(np.float32),
                        image_boxes=props.image_boxes.astype(np.float32),
                        teacher_flip=np.asarray(flip), **extra)
        done += 1
    return done


def _teacher_on_anchors(provider, teacher_score, dataset: KittiDataset, cache: Path, cfg: Config, frame_id: str,
                        props: Proposals):
    """VS3D's two looks of the teacher at unaligned anchors, and the aligned mask-target boxes."""
    from wspct3d_tf.geometry.angles import local_to_rotation_y
    from wspct3d_tf.geometry.boxes import project_boxes_to_image

    image, calib = dataset.image(frame_id), dataset.calib(frame_id)
    centers = props.boxes[:, :3].astype(np.float64)
    out = provider.predict(image, props.image_boxes)  # first cube, yaw 0
    ry = local_to_rotation_y(out["viewpoint"].astype(np.float64), centers[:, 0], centers[:, 2])
    if cfg.distill.teacher_stages == 2:
        car_img, ok = project_boxes_to_image(anchor_boxes(centers, cfg.upm.box_size, ry), calib.P2, image.shape[:2])
        second = np.where(ok[:, None], car_img, props.image_boxes).astype(np.float32)
        out = provider.predict(image, second)
        ry = local_to_rotation_y(out["viewpoint"].astype(np.float64), centers[:, 0], centers[:, 2])
    aligned = aligned_target_boxes(dataset, cache, cfg, frame_id, centers, ry)
    return (np.asarray(teacher_score(out), np.float32), out["viewpoint"].astype(np.float32),
            aligned.astype(np.float32))


def aligned_target_boxes(dataset: KittiDataset, cache: Path, cfg: Config, frame_id: str, centers: np.ndarray,
                         rotation_y: np.ndarray) -> np.ndarray:
    """The mask-target boxes of "all" anchors: the car box at `rotation_y`, point-aligned (VS3D)."""
    from wspct3d_tf.proposals.plane import ground_plane
    from wspct3d_tf.proposals.upm import UPM

    calib = dataset.calib(frame_id)
    upm = UPM(cfg.upm, cfg.xyz_map)
    xyz = load_xyz_map(cache, frame_id, cfg)
    plane = ground_plane(dataset, frame_id, cfg.plane, cache=FrameCache(cache, source=dataset), calib=calib)
    return upm.point_align(upm.frame_map(xyz, calib), anchor_boxes(centers, cfg.upm.box_size, rotation_y), plane)


def _teacher_file_matches(path: Path, props: Proposals, flip: bool | None = None) -> bool:
    """The cached outputs are of these proposals (and, unless `flip` is None, read that way:
    one look a crop or flip-averaged, `distill.teacher_flip`)."""
    if not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            same_boxes = z["image_boxes"].shape == props.image_boxes.shape and np.allclose(
                z["image_boxes"], props.image_boxes)
            return same_boxes and (flip is None or _read_flipped(z) == bool(flip))
    except (ValueError, OSError, KeyError):
        return False


def _read_flipped(z) -> bool:
    """An open teacher file's `teacher_flip` flag; files written before it existed hold one look."""
    return bool(z["teacher_flip"]) if "teacher_flip" in z.files else False


def teacher_targets_flipped(cache: Path, module: str, frame_id: str) -> bool:
    """Whether a frame's cached teacher outputs are flip-averaged (`distill.teacher_flip`)."""
    with np.load(teacher_targets_path(cache, module, frame_id), allow_pickle=False) as z:
        return _read_flipped(z)


def load_teacher_targets(cache: Path, module: str, frame_id: str, props: Proposals) -> dict:
    """TEACHER_KEYS arrays, plus `target_boxes` when the file has them."""
    p = teacher_targets_path(cache, module, frame_id)
    if not _teacher_file_matches(p, props):
        raise MissingDataError(f"teacher outputs missing or stale: {p} (precompute_teacher_targets)")
    with np.load(p, allow_pickle=False) as z:
        keys = list(TEACHER_KEYS) + (["target_boxes"] if "target_boxes" in z.files else [])
        return {k: z[k].astype(np.float32) for k in keys}


class _NullStream:
    def write(self, _):
        pass

    def flush(self):
        pass


# --------------------------------------------------------------------------- per-frame example

def frame_example(dataset: KittiDataset, cache: Path, frame_id: str, cfg: Config, module: str,
                  teacher_mode: str = "cached") -> dict:
    """One frame's padded arrays (numpy), the layout of `DistillationModel`'s batch.

    Returns:
        dict with xyz_map [H, W, C], map_boxes [A, 4], bottom_centers [A, 3], boxes [A, 7],
        valid [A], velo_to_rect [4, 4], and teacher_score / teacher_viewpoint [A]
        (cached mode) or image_boxes [A, 4] (online mode; crops are cut in TF); with
        `student.crop_frame: proposal` also proposal_axes [A] (`proposals.rotation.proposal_axes`), with
        `student.direction_cue` direction_cues [A, 28] (`proposals.direction_cue.proposal_cues`).
    """
    a = cfg.distill.max_anchors
    xyz = load_xyz_map(cache, frame_id, cfg)
    props = frame_train_proposals(cache, cfg, module, frame_id)
    n = len(props)

    def pad(x, width):
        out = np.zeros((a,) + tuple(width), np.float32)
        out[:n] = x
        return out

    ex = {"xyz_map": xyz, "map_boxes": pad(props.map_boxes, (4,)),
          "bottom_centers": pad(props.bottom_centers_velo, (3,)), "boxes": pad(props.boxes, (7,)),
          "valid": pad(np.ones(n), ()),
          "velo_to_rect": dataset.calib(frame_id).velo_to_rect.astype(np.float32)}
    if teacher_mode == "cached":
        t = load_teacher_targets(cache, module, frame_id, props)
        if "target_boxes" in t:  # the aligned box of VS3D's mask target ("all" anchors)
            ex["boxes"] = pad(t.pop("target_boxes"), (7,))
        ex.update({k: pad(v, ()) for k, v in t.items()})
    else:
        ex["image_boxes"] = pad(props.image_boxes, (4,))
    if cfg.student.crop_frame == "proposal":
        ex["proposal_axes"] = pad(_train_geometry("proposal_axes", dataset, cache, frame_id, cfg, module, xyz, props),
                                  ())
    if cfg.student.direction_cue:
        ex["direction_cues"] = pad(_train_geometry("direction_cues", dataset, cache, frame_id, cfg, module, xyz,
                                                   props), (CUE_SIZE,))
    return ex


_GEOMETRY_MEMO: dict = {}  # (what, cache, module, frame, anchors) -> array: a frame's map does not change in a run


def _train_geometry(what: str, dataset: KittiDataset, cache: Path, frame_id: str, cfg: Config, module: str,
                    xyz: np.ndarray, props: Proposals) -> np.ndarray:
    """The training proposals' geometric axes [n] ("proposal_axes") or front / back cues [n, CUE_SIZE]
    ("direction_cues"), student inputs of ours, label-free; once per frame and process."""
    from wspct3d_tf.proposals.direction_cue import proposal_cues
    from wspct3d_tf.proposals.rotation import proposal_axes

    points_of = cfg.student.cue_points if what == "direction_cues" else None  # the axes do not depend on it
    key = (what, points_of, cfg.student.proposal_axis, str(cache), module, frame_id, len(props),
           props.boxes.tobytes())
    if key not in _GEOMETRY_MEMO:
        calib = dataset.calib(frame_id)
        if what == "proposal_axes":
            _GEOMETRY_MEMO[key] = proposal_axes(xyz, calib, props.boxes, cfg)
        else:  # on the memoised axes; the frame's LiDAR returns unless student.cue_points is "map"
            axes = _train_geometry("proposal_axes", dataset, cache, frame_id, cfg, module, xyz, props)
            points = dataset.points(frame_id) if cfg.student.cue_points == "lidar" else None
            _GEOMETRY_MEMO[key] = proposal_cues(xyz, calib, props.boxes, cfg, axes=axes, points=points)
    return _GEOMETRY_MEMO[key]


def train_cue_statistics(dataset: KittiDataset, cache: Path, cfg: Config, module: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean and scale [CUE_SIZE] of the training proposals' cues that hold returns (flag 1),
    the flag's own 0 and 1: what a cue-head student's `CueStandardize` reads (label-free; the cues are
    memoised, so the training that follows reads them again for free)."""
    rows = []
    for fid in dataset.frame_ids:
        props = frame_train_proposals(cache, cfg, module, fid)
        if len(props):
            xyz = load_xyz_map(cache, fid, cfg)
            cues = _train_geometry("direction_cues", dataset, cache, fid, cfg, module, xyz, props)
            rows.append(cues[cues[:, -1] > 0])
    held = np.concatenate(rows) if rows else np.zeros((0, CUE_SIZE), np.float32)
    mean, scale = np.zeros(CUE_SIZE, np.float32), np.ones(CUE_SIZE, np.float32)
    if len(held) >= 2:
        mean[:-1] = held[:, :-1].mean(0)
        scale[:-1] = np.maximum(held[:, :-1].std(0), 1e-3)  # a feature constant over the split stays as it is
    return mean, scale


def example_signature(cfg: Config, teacher_mode: str = "cached") -> dict:
    """tf.TensorSpec of each field of `frame_example` (fixed shapes, no retracing)."""
    a = cfg.distill.max_anchors
    m = cfg.xyz_map
    sig = {"xyz_map": (m.height, m.width, map_channels(cfg)), "map_boxes": (a, 4), "bottom_centers": (a, 3),
           "boxes": (a, 7), "valid": (a,), "velo_to_rect": (4, 4)}
    if teacher_mode == "cached":
        sig.update({k: (a,) for k in TEACHER_KEYS})
    else:
        sig["image_boxes"] = (a, 4)
    if cfg.student.crop_frame == "proposal":
        sig["proposal_axes"] = (a,)
    if cfg.student.direction_cue:
        sig["direction_cues"] = (a, CUE_SIZE)
    return {k: tf.TensorSpec(v, tf.float32) for k, v in sig.items()}


def check_train_cache(dataset: KittiDataset, cache: Path, cfg: Config, module: str,
                      teacher_mode: str = "cached") -> None:
    """Fail early, naming the first missing file or a cache of other data, instead of inside a tf.data worker."""
    FrameCache(cache, source=dataset).check_sources(dataset.frame_ids)
    if uses_all_anchors(cfg, module):
        ensure_train_anchors(dataset, cache, cfg)
    for fid in dataset.frame_ids:
        frame_example(dataset, cache, fid, cfg, module, teacher_mode)
        break
    missing = [fid for fid in dataset.frame_ids
               if not xyz_map_path(cache, fid).is_file() or not proposals_path(cache, module, "train", fid).is_file()
               or (teacher_mode == "cached"
                   and not teacher_targets_path(cache, module, fid).is_file())]
    if missing:
        raise MissingDataError(f"{len(missing)} frame(s) lack cached data under {cache}, e.g. {missing[0]} "
                               "(run tools/prepare_data.py and precompute the teacher outputs)")


def train_frame_ids(dataset: KittiDataset, cache: Path, cfg: Config, module: str) -> list[str]:
    """The frames that have at least one training anchor (a frame without any is left out)."""
    ids = [fid for fid in dataset.frame_ids if len(frame_train_proposals(cache, cfg, module, fid))]
    if not ids:
        raise MissingDataError(f"no training frame under {cache} has any training anchor")
    if len(ids) < len(dataset):
        log.info("%d of %d training frames have no anchor and are left out", len(dataset) - len(ids), len(dataset))
    return ids


def make_train_dataset(cfg: Config, dataset: KittiDataset, cache: str | Path, module: str | None = None,
                       teacher_mode: str | None = None, repeat: bool = True) -> tf.data.Dataset:
    """Endless, shuffled, batched per-frame examples for `DistillationModel.fit`.

    Args:
        cfg: full config (distill, xyz_map, upm, teacher crop size, seed).
        dataset: training frames (labels are never read).
        cache: derived-data folder.
        module: "upm" or "uvpm" (default: cfg.student.proposals).
        teacher_mode: "cached" (default: cfg.distill.teacher_mode) or "online".

    Returns:
        tf.data.Dataset of dicts, batch `cfg.distill.batch_frames` (see distill_model).
    """
    cache = Path(cache)
    module = module or cfg.student.proposals
    teacher_mode = teacher_mode or cfg.distill.teacher_mode
    if teacher_mode not in ("cached", "online"):
        raise ValueError(f"distill.teacher_mode must be 'cached' or 'online', got {teacher_mode!r}")
    if len(dataset) == 0:
        raise MissingDataError(f"no training frames in {dataset.root}")
    check_train_cache(dataset, cache, cfg, module, teacher_mode)
    sig = example_signature(cfg, teacher_mode)
    keys = list(sig)
    ids = train_frame_ids(dataset, cache, cfg, module)

    def load(index):
        ex = frame_example(dataset, cache, ids[int(index)], cfg, module, teacher_mode)
        return [ex[k] for k in keys]

    def to_example(index):
        values = tf.numpy_function(load, [index], [tf.float32] * len(keys), stateful=False)
        ex = {k: tf.ensure_shape(v, sig[k].shape) for k, v in zip(keys, values)}
        if teacher_mode == "online":
            ex = _add_online_crops(ex, dataset, ids, index, cfg)
        return ex

    ds = tf.data.Dataset.range(len(ids))
    if repeat:
        ds = ds.repeat()
    ds = ds.shuffle(min(cfg.distill.shuffle_buffer, len(ids)) or 1, seed=cfg.seed, reshuffle_each_iteration=True)
    ds = ds.map(to_example, num_parallel_calls=tf.data.AUTOTUNE, deterministic=True)
    ds = ds.batch(cfg.distill.batch_frames, drop_remainder=True).prefetch(tf.data.AUTOTUNE)
    options = tf.data.Options()
    options.experimental_distribute.auto_shard_policy = tf.data.experimental.AutoShardPolicy.DATA
    return ds.with_options(options)


def _add_online_crops(ex: dict, dataset: KittiDataset, ids: list, index, cfg: Config) -> dict:
    """Cut the teacher's 64x64 crops of every (padded) proposal from the frame's image."""
    from wspct3d_tf.data.crops import crop_proposals

    def read(i):
        return dataset.image(ids[int(i)])

    image = tf.numpy_function(read, [index], tf.uint8, stateful=False)
    image = tf.ensure_shape(image, [None, None, 3])
    ex = dict(ex)
    boxes = ex.pop("image_boxes")  # [A, 4]
    ex["teacher_crops"] = crop_proposals(image, boxes, cfg.teacher.crop_size)  # [A, S, S, 3]
    return ex


# --------------------------------------------------------------------------- other proposers

def cache_proposals(dataset: KittiDataset, cfg: Config, cache: str | Path, proposer, module: str,
                    modes=("train",), rotation_provider=None, overwrite: bool = False,
                    show_progress: bool = True) -> int:
    """Cache a proposer's proposals (e.g. UVPM's) next to UPM's, from the cached maps and planes.

    `tools/prepare_data.py` writes the maps, planes and UPM proposals; this adds
    `proposals_{module}_{mode}/ID.npz` for any object with UPM's `propose` signature
    (`proposals.uvpm_module.UVPMProposer`). Frames already cached are skipped.

    Returns:
        number of frames computed.
    """
    from wspct3d_tf.proposals.plane import ground_plane

    fc = FrameCache(cache, source=dataset)
    done = 0
    ids = list(dataset.frame_ids)
    for fid in progress(ids, desc=f"{module} proposals", stream=None if show_progress else _NullStream()):
        todo = [m for m in modes if overwrite or not fc.proposals_path(module, m, fid).is_file()]
        if not todo:
            continue
        xyz = load_xyz_map(Path(cache), fid, cfg)
        calib = dataset.calib(fid)
        plane = ground_plane(dataset, fid, cfg.plane, cache=fc, calib=calib)
        image = dataset.image(fid) if rotation_provider is not None else None
        shape = dataset.image_shape(fid)
        for mode in todo:
            props = proposer.propose(xyz, plane, calib, shape, image=image, rotation_provider=rotation_provider,
                                     training=mode == "train")
            fc.save_proposals(module, mode, fid, props)
        done += 1
    return done

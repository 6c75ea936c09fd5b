"""`tf.data` input pipeline of the student's distillation (DESIGN.md section 7).

Per frame, from the cache written by `tools/prepare_data.py`:

* the XYZ map (`xyz_map/ID.npy`),
* the training-mode proposals (`proposals_{module}_train/ID.npz`: UPM anchors with
  density score > 0.9, or UVPM proposals), of which up to `max_anchors` (1024) are
  kept, highest score first (deterministic, so cached teacher outputs line up),
* the calibration (velodyne -> camera transform, for the mask targets),
* the teacher's outputs per proposal: by default precomputed once
  (`teacher_{module}_train/ID.npz`, see `precompute_teacher_targets`), which is exact
  because the teacher is frozen and the training proposals are fixed; in "online"
  mode the 64x64 image crops instead, scored by the teacher inside the train step.

Every tensor is padded to `max_anchors` with a `valid` mask so that the train step's
graph never retraces. Frames are shuffled with a seeded `tf.data` shuffle. No label
file is ever opened here.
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


def load_xyz_map(cache: Path, frame_id: str, cfg: Config) -> np.ndarray:
    """[H, W, C] float32 cached map (MissingDataError when absent; shape checked against cfg)."""
    m = cfg.xyz_map
    out = FrameCache(cache).load_xyz_map(frame_id, (m.height, m.width, len(m.channels)))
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


# --------------------------------------------------------------------------- teacher outputs

def precompute_teacher_targets(teacher, dataset: KittiDataset, cache: str | Path, cfg: Config, module: str,
                               overwrite: bool = False, show_progress: bool = True) -> int:
    """Score every frame's training proposals with the frozen teacher, once; cache the outputs.

    Writes `teacher_{module}_train/ID.npz` with `teacher_score` [P] (min of class and
    full probability) and `teacher_viewpoint` [P] (local angle), P = the selected
    proposals (`select_train_proposals`), plus `image_boxes` to detect stale files.

    Returns:
        number of frames scored (frames already cached and matching are skipped).
    """
    from wspct3d_tf.models.teacher import TeacherRotation

    cache = Path(cache)
    provider = TeacherRotation(teacher, batch_size=cfg.distill.teacher_batch)
    done = 0
    for fid in progress(list(dataset.frame_ids), desc=f"teacher scores ({module})",
                        stream=None if show_progress else _NullStream()):
        props = select_train_proposals(load_proposals(cache, module, "train", fid), cfg, module)
        out_path = teacher_targets_path(cache, module, fid)
        if not overwrite and _teacher_file_matches(out_path, props):
            continue
        if len(props):
            viewpoint = provider(dataset.image(fid), props.image_boxes)
            score = provider.last_scores
        else:
            viewpoint = score = np.zeros((0,), np.float32)
        atomic_save_npz(out_path, teacher_score=score.astype(np.float32),
                        teacher_viewpoint=viewpoint.astype(np.float32),
                        image_boxes=props.image_boxes.astype(np.float32))
        done += 1
    return done


def _teacher_file_matches(path: Path, props: Proposals) -> bool:
    if not path.is_file():
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            return z["image_boxes"].shape == props.image_boxes.shape and np.allclose(
                z["image_boxes"], props.image_boxes)
    except (ValueError, OSError, KeyError):
        return False


def load_teacher_targets(cache: Path, module: str, frame_id: str, props: Proposals) -> dict:
    p = teacher_targets_path(cache, module, frame_id)
    if not _teacher_file_matches(p, props):
        raise MissingDataError(f"teacher outputs missing or stale: {p} (precompute_teacher_targets)")
    with np.load(p, allow_pickle=False) as z:
        return {k: z[k].astype(np.float32) for k in TEACHER_KEYS}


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
        (cached mode) or image_boxes [A, 4] (online mode; crops are cut in TF).
    """
    a = cfg.distill.max_anchors
    xyz = load_xyz_map(cache, frame_id, cfg)
    props = select_train_proposals(load_proposals(cache, module, "train", frame_id), cfg, module)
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
        ex.update({k: pad(v, ()) for k, v in t.items()})
    else:
        ex["image_boxes"] = pad(props.image_boxes, (4,))
    return ex


def example_signature(cfg: Config, teacher_mode: str = "cached") -> dict:
    """tf.TensorSpec of each field of `frame_example` (fixed shapes, no retracing)."""
    a = cfg.distill.max_anchors
    m = cfg.xyz_map
    sig = {"xyz_map": (m.height, m.width, len(m.channels)), "map_boxes": (a, 4), "bottom_centers": (a, 3),
           "boxes": (a, 7), "valid": (a,), "velo_to_rect": (4, 4)}
    if teacher_mode == "cached":
        sig.update({k: (a,) for k in TEACHER_KEYS})
    else:
        sig["image_boxes"] = (a, 4)
    return {k: tf.TensorSpec(v, tf.float32) for k, v in sig.items()}


def check_train_cache(dataset: KittiDataset, cache: Path, cfg: Config, module: str,
                      teacher_mode: str = "cached") -> None:
    """Fail early, naming the first missing file, instead of inside a tf.data worker."""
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
    ids = list(dataset.frame_ids)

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

    fc = FrameCache(cache)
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

"""Data preparation: XYZ maps, ground planes and UPM proposals of a split, cached per frame.

Resumable (a frame whose files all exist is skipped; files are written atomically)
and parallel over frames (a `multiprocessing` pool). Never reads `label_2`.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import sys
import zlib
from pathlib import Path

import numpy as np

from wspct3d_tf.config import Config
from wspct3d_tf.data.dataset import KittiDataset
from wspct3d_tf.errors import WSPCT3DError
from wspct3d_tf.proposals.cache import MODES, FrameCache
from wspct3d_tf.proposals.plane import ground_plane
from wspct3d_tf.proposals.upm import UPM
from wspct3d_tf.proposals.xyz_map import build_xyz_map, stored_channels
from wspct3d_tf.utils.progress import progress

log = logging.getLogger(__name__)

MODULE = "upm"


def default_modes(split: str | None) -> tuple[str, ...]:
    """Training proposals for a train split, test proposals for any other split."""
    return ("train",) if split is not None and Path(str(split)).stem.startswith("train") else ("test",)


def frame_rng(seed: int, frame_id: str) -> np.random.Generator:
    """The per-frame generator (run seed + frame id), so results do not depend on worker order."""
    return np.random.default_rng([int(seed), zlib.crc32(frame_id.encode())])


def frame_done(dataset: KittiDataset, cache: FrameCache, frame_id: str, modes) -> bool:
    """All of this frame's outputs are cached."""
    if not cache.xyz_map_path(frame_id).is_file():
        return False
    if not cache.plane_path(frame_id).is_file() and not dataset.path("planes", frame_id, ".txt").is_file():
        return False
    return all(cache.proposals_path(MODULE, m, frame_id).is_file() for m in modes)


def prepare_frame(dataset: KittiDataset, frame_id: str, cfg: Config, cache: FrameCache, modes=("test",),
                  upm: UPM | None = None, rotation_provider=None) -> bool:
    """Compute and cache one frame's map, plane and proposals (only what is missing).

    Args:
        dataset: `KittiDataset`.
        frame_id: frame id.
        cfg: project config.
        cache: where to write.
        modes: proposal modes, subset of ("train", "test").
        upm: reuse a `UPM` (built from cfg when None).
        rotation_provider: e.g. the teacher's `TeacherRotation` (needs `image_2`); None = geometric.

    Returns:
        True when something was computed, False when the frame was already complete.
    """
    if frame_done(dataset, cache, frame_id, modes):
        return False
    upm = upm or UPM(cfg.upm, cfg.xyz_map)
    mc = cfg.xyz_map
    points = None
    xyz = cache.load_xyz_map(frame_id, (mc.height, mc.width, len(stored_channels(mc))))
    if xyz is None:
        points = dataset.points(frame_id)
        xyz = build_xyz_map(points, mc)
        cache.save_xyz_map(frame_id, xyz)
    calib = dataset.calib(frame_id)
    if dataset.plane(frame_id) is None and cache.load_plane(frame_id) is None and points is None:
        points = dataset.points(frame_id)
    plane = ground_plane(dataset, frame_id, cfg.plane, cache=cache, points=points, calib=calib)
    todo = [m for m in modes if not cache.proposals_path(MODULE, m, frame_id).is_file()]
    if todo:
        image = dataset.image(frame_id) if rotation_provider is not None else None
        shape = image.shape[:2] if image is not None else _image_shape(dataset, frame_id)
        for mode in todo:
            props = upm.propose(xyz, plane, calib, shape, image=image, rotation_provider=rotation_provider,
                                training=mode == "train", rng=frame_rng(cfg.seed, frame_id),
                                max_anchors=cfg.distill.max_anchors)
            cache.save_proposals(MODULE, mode, frame_id, props)
    return True


def _image_shape(dataset: KittiDataset, frame_id: str) -> tuple[int, int]:
    """Image (H, W) from the PNG header; KITTI's 375 x 1242 when there are no images."""
    if dataset.path("image_2", frame_id, ".png").is_file():
        return dataset.image_shape(frame_id)
    return (375, 1242)


# --------------------------------------------------------------------------- pool workers

_WORKER: dict = {}


def _init_worker(root: str, split, subset: str, frame_ids, cfg: Config, cache_root: str, modes) -> None:
    _WORKER.update(dataset=KittiDataset(root, split=split, subset=subset, frame_ids=frame_ids), cfg=cfg,
                   cache=None, modes=tuple(modes), upm=UPM(cfg.upm, cfg.xyz_map))
    _WORKER["cache"] = FrameCache(cache_root, source=_WORKER["dataset"])


def _work(frame_id: str) -> tuple[str, bool]:
    w = _WORKER
    try:
        return frame_id, prepare_frame(w["dataset"], frame_id, w["cfg"], w["cache"], w["modes"], w["upm"])
    except (WSPCT3DError, OSError):
        raise  # picklable (tests/test_hardening.py), so the pool hands it to the main process
    except Exception as e:  # an exception that cannot be unpickled would leave the pool waiting forever
        raise RuntimeError(f"frame {frame_id}: {type(e).__name__}: {e}") from None


def prepare_dataset(dataset: KittiDataset, cfg: Config, cache_dir: str | Path, modes=("test",), workers: int = 1,
                    teacher: str | Path | None = None, show_progress: bool = True) -> dict:
    """Prepare every frame of `dataset` (resumable, parallel over frames).

    Args:
        dataset: `KittiDataset` (its frame list is what gets prepared).
        cfg: project config.
        cache_dir: cache folder.
        modes: proposal modes to compute ("train" and/or "test").
        workers: processes; 1 runs in this process. With a teacher, frames run here
            (one TF model on one device).
        teacher: optional `.keras` teacher file: its `TeacherRotation` gives the yaw.
        show_progress: progress bar on stderr.

    Returns:
        {"frames": N, "computed": n, "skipped": N - n, "cache_dir": str}.
    """
    modes = tuple(modes)
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise ValueError(f"unknown proposal mode(s) {bad}; known: {MODES}")
    cache = FrameCache(cache_dir, source=dataset)
    ids = list(dataset.frame_ids)
    cache.check_sources(ids)  # a cache of other data with the same frame ids: an error, not stale maps
    todo = [f for f in ids if not frame_done(dataset, cache, f, modes)]
    stream = None if show_progress else _Null()
    computed = 0
    provider = None
    if teacher is not None:
        provider = _teacher_provider(teacher)
        workers = 1
    if workers > 1 and len(todo) > 1:
        # fork is cheapest, but not after TensorFlow started its threads: then spawn
        fork_ok = "fork" in mp.get_all_start_methods() and "tensorflow" not in sys.modules
        ctx = mp.get_context("fork" if fork_ok else "spawn")
        args = (str(dataset.root), None, dataset.subset, ids, cfg, str(cache.root), modes)
        with ctx.Pool(min(workers, len(todo)), initializer=_init_worker, initargs=args) as pool:
            for _, did in progress(pool.imap_unordered(_work, todo), total=len(todo), desc="prepare",
                                   stream=stream):
                computed += int(did)
    elif todo:  # nothing to do (and no progress bar) when every frame is cached
        upm = UPM(cfg.upm, cfg.xyz_map)
        for fid in progress(todo, desc="prepare", stream=stream):
            computed += int(prepare_frame(dataset, fid, cfg, cache, modes, upm, provider))
    return {"frames": len(ids), "computed": computed, "skipped": len(ids) - computed, "cache_dir": str(cache.root)}


def _teacher_provider(path: str | Path):
    """The teacher module's `TeacherRotation` for a saved teacher; geometric (None) when absent."""
    try:
        from wspct3d_tf.models.teacher import TeacherRotation
    except ImportError:
        log.warning("teacher given but wspct3d_tf.models.teacher.TeacherRotation is not available; "
                    "using the geometric rotation")
        return None
    return TeacherRotation(path)


class _Null:
    def write(self, *_):
        pass

    def flush(self):
        pass

    def isatty(self):
        return False

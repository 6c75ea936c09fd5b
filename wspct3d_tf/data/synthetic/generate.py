"""Synthetic KITTI-format datasets: `generate_frame` and `generate_dataset`.

Frame i of seed S is drawn from `np.random.default_rng([S, i])` only, so frames
can be generated in any order or in parallel and the same seed gives
byte-identical files.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import time
from pathlib import Path

import numpy as np

from wspct3d_tf.config import SyntheticConfig
from wspct3d_tf.data.calibration import Calibration, default_calibration
from wspct3d_tf.data.kitti import ObjectLabels, plane_to_text, write_image, write_velodyne
from wspct3d_tf.data.synthetic.camera import render_image
from wspct3d_tf.data.synthetic.labels import make_labels
from wspct3d_tf.data.synthetic.lidar import simulate_lidar
from wspct3d_tf.data.synthetic.scene import Scene, sample_scene
from wspct3d_tf.utils.io import atomic_write_text
from wspct3d_tf.utils.progress import progress

SPLIT_STREAM = 2 ** 32 - 1  # rng stream of the train/val assignment (never a frame index)


@dataclasses.dataclass
class SyntheticFrame:
    """One generated frame.

    Attributes:
        points: [N, 4] float32 velodyne points (x, y, z, reflectance).
        image: [H, W, 3] uint8 RGB, or None when not rendered.
        labels: the frame's KITTI labels.
        calib: its calibration.
        plane: [4] true road plane (camera frame).
        scene: the scene it was drawn from.
        object_index: [N] scene object hit by each point (-1 = ground).
    """

    points: np.ndarray
    image: np.ndarray | None
    labels: ObjectLabels
    calib: Calibration
    plane: np.ndarray
    scene: Scene
    object_index: np.ndarray


def frame_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of frame `index` under `seed` (independent streams)."""
    return np.random.default_rng([int(seed), int(index)])


def generate_frame(seed: int, index: int, cfg: SyntheticConfig | None = None,
                   calib: Calibration | None = None, render: bool = True) -> SyntheticFrame:
    """Draw frame `index` of dataset `seed`: scene, LiDAR sweep, image, labels.

    Args:
        seed: dataset seed.
        index: frame index.
        cfg: scene / sensor config (defaults: `SyntheticConfig()`).
        calib: calibration (default: KITTI's real one).
        render: also render the camera image. Without it `image` is None, every
            label has occluded = 0, and objects without LiDAR returns stand in
            for the hidden ones (not labelled); the points are the same either way.

    Returns:
        A `SyntheticFrame`.
    """
    cfg = cfg or SyntheticConfig()
    calib = calib or default_calibration()
    rng = frame_rng(seed, index)
    scene = sample_scene(rng, cfg, calib)
    # independent sub-streams so that skipping the render does not change the LiDAR
    lidar_rng, image_rng = (np.random.default_rng(s) for s in rng.bit_generator.seed_seq.spawn(2))
    scan = simulate_lidar(scene, calib, cfg, lidar_rng)
    n_obj = len(scene.objects)
    counts = np.bincount(scan.object_index[scan.object_index >= 0], minlength=n_obj)
    if render:
        image, ids, own = render_image(scene, calib, cfg, image_rng)
        visible = np.bincount(ids.ravel(), minlength=n_obj + 1)[1:]
    else:
        image, visible, own = None, counts.astype(np.int64), np.maximum(counts, 1)
    labels = make_labels(scene, calib, cfg, visible, own, counts)
    return SyntheticFrame(points=scan.points_velo, image=image, labels=labels, calib=calib, plane=scene.plane,
                          scene=scene, object_index=scan.object_index)


def _write_frame(args) -> int:
    out, seed, index, cfg = args
    frame = generate_frame(seed, index, cfg)
    fid = f"{index:06d}"
    d = Path(out) / "training"
    write_velodyne(d / "velodyne" / f"{fid}.bin", frame.points)
    atomic_write_text(d / "calib" / f"{fid}.txt", frame.calib.to_text())
    write_image(d / "image_2" / f"{fid}.png", frame.image)
    atomic_write_text(d / "label_2" / f"{fid}.txt", frame.labels.to_text(with_score=False))
    if cfg.write_planes:
        atomic_write_text(d / "planes" / f"{fid}.txt", plane_to_text(frame.plane))
    return len(frame.points)


def split_ids(frames: int, seed: int, val_fraction: float) -> tuple[list[str], list[str]]:
    """Deterministic train / val assignment of frame ids (sorted)."""
    if not 0.0 <= val_fraction <= 1.0:
        raise ValueError(f"val_fraction must be in [0, 1], got {val_fraction}")
    n_val = int(round(frames * val_fraction))
    perm = np.random.default_rng([int(seed), SPLIT_STREAM]).permutation(frames)
    val = sorted(int(i) for i in perm[:n_val])
    train = sorted(int(i) for i in perm[n_val:])
    return [f"{i:06d}" for i in train], [f"{i:06d}" for i in val]


def generate_dataset(out: str | Path, frames: int = 40, seed: int = 0, val_fraction: float = 0.5,
                     cfg: SyntheticConfig | None = None, workers: int = 1, show_progress: bool = False) -> Path:
    """Write a synthetic KITTI object-detection folder.

    Layout: `out/training/{velodyne,calib,image_2,label_2}/NNNNNN.*` and
    `out/ImageSets/{train,val,trainval}.txt` (plus `training/planes/` when
    `cfg.write_planes`).

    Args:
        out: destination root (created).
        frames: number of frames (ids 000000 ..).
        seed: dataset seed; the same seed gives byte-identical files.
        val_fraction: share of frames in `val.txt`.
        cfg: scene / sensor config.
        workers: processes (frames are independent).
        show_progress: print a progress bar on stderr.

    Returns:
        `out` as a Path.
    """
    cfg = cfg or SyntheticConfig()
    out = Path(out)
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    train, val = split_ids(frames, seed, val_fraction)
    for sub in ("velodyne", "calib", "image_2", "label_2"):
        (out / "training" / sub).mkdir(parents=True, exist_ok=True)
    jobs = [(str(out), seed, i, cfg) for i in range(frames)]
    if workers > 1:
        # spawn, not fork: the caller may hold TensorFlow's threads, which do not survive a fork
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            it = pool.imap_unordered(_write_frame, jobs)
            for _ in (progress(it, total=frames, desc="synthetic") if show_progress else it):
                pass
    else:
        for job in (progress(jobs, desc="synthetic") if show_progress else jobs):
            _write_frame(job)
    sets = out / "ImageSets"
    atomic_write_text(sets / "train.txt", "".join(f"{i}\n" for i in train))
    atomic_write_text(sets / "val.txt", "".join(f"{i}\n" for i in val))
    atomic_write_text(sets / "trainval.txt", "".join(f"{i:06d}\n" for i in range(frames)))
    return out


def benchmark_generator(frames: int = 10, seed: int = 0, render: bool = True,
                        cfg: SyntheticConfig | None = None) -> dict:
    """Time `generate_frame` in this process (one core); no files written.

    Returns:
        {"frames", "seconds", "frames_per_s", "cpu_seconds", "frames_per_cpu_s", "mean_points", "render"};
        `frames_per_cpu_s` (process CPU time) is the per-core rate on a shared machine.
    """
    cfg = cfg or SyntheticConfig()
    generate_frame(seed, 0, cfg, render=render)  # warm caches (ray grid, pixel rays)
    t0, c0 = time.perf_counter(), time.process_time()
    n_pts = [len(generate_frame(seed, i, cfg, render=render).points) for i in range(1, frames + 1)]
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    return {"frames": frames, "seconds": dt, "frames_per_s": frames / dt, "cpu_seconds": dc,
            "frames_per_cpu_s": frames / dc, "mean_points": float(np.mean(n_pts)), "render": render}

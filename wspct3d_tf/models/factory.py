"""Student builders (TF Model Garden style) and the student forward benchmark.

A small registry maps `StudentConfig.backbone` to a builder that unpacks the
config into explicit constructor arguments; models never see config objects.

    >>> from wspct3d_tf.config import load_config
    >>> cfg = load_config("variant4", {"student.crop_size": 32, "student.sa_grid": 8})
    >>> model = build_student(cfg.student, map_shape=(64, 512, 5))
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Callable

import keras
import numpy as np

from wspct3d_tf.config import StudentConfig
from wspct3d_tf.errors import ConfigError
from wspct3d_tf.utils.memory import reset_peak_memory, vm_hwm_mb, vm_rss_mb
from wspct3d_tf.models.student import StudentNet
from wspct3d_tf.models.student_vs3d import VS3DStudent
from wspct3d_tf.variants import variant_spec

STUDENT_BUILDERS: dict[str, Callable[..., keras.Model]] = {}


def register_student(*backbones: str):
    """Decorator: register `fn(cfg, map_shape, xyz_channels) -> keras.Model` for backbone names."""
    def wrap(fn):
        for b in backbones:
            STUDENT_BUILDERS[b] = fn
        return fn
    return wrap


@register_student("resnet50", "resnet53")
def _build_wspct3d(cfg: StudentConfig, map_shape, xyz_channels) -> keras.Model:
    return StudentNet(
        map_shape=map_shape, backbone_depth=int(cfg.backbone[len("resnet"):]),
        num_sa_blocks=cfg.num_sa_blocks, crop_size=cfg.crop_size, xyz_channels=xyz_channels,
        sa_grid=cfg.sa_grid, sa_channels=cfg.sa_channels, attention_heads=cfg.attention_heads,
        attention_dropout=cfg.attention_dropout, ffn_filters=cfg.ffn_filters,
        map_filters=cfg.map_filters, map_groups=cfg.map_groups, fc_units=cfg.fc_units,
        rotation_bins=cfg.rotation_bins, mask_size=cfg.mask_size, crop_impl=cfg.crop_impl,
        fusion=cfg.fusion, rotation_frame=cfg.rotation_frame, position_input=cfg.position_input,
        map_roi=cfg.map_roi, crop_frame=cfg.crop_frame, direction_cue=cfg.direction_cue,
        cue_head=cfg.cue_head, rotation_dropout=cfg.rotation_dropout,
        name=f"student_variant{cfg.variant}")


@register_student("vs3d")
def _build_vs3d(cfg: StudentConfig, map_shape, xyz_channels) -> keras.Model:
    return VS3DStudent(
        map_shape=map_shape, crop_size=cfg.vs3d_crop_size, roi_size=cfg.vs3d_roi_size,
        xyz_channels=xyz_channels, groups=cfg.map_groups, fc_units=cfg.fc_units,
        rotation_bins=cfg.rotation_bins, mask_size=cfg.mask_size, crop_impl=cfg.crop_impl,
        rotation_frame=cfg.rotation_frame, name=f"student_variant{cfg.variant}")


def xyz_channel_indices(channel_names) -> tuple[int, ...]:
    """Indices of the velodyne "x", "y", "z" channels in `XYZMapConfig.channels`, or () if absent.

    Example: ["x", "y", "z", "range", "reflectance"] -> (0, 1, 2);
    ["height", "range", "reflectance"] -> () (nothing to subtract).
    """
    names = list(channel_names)
    if all(a in names for a in ("x", "y", "z")):
        return tuple(names.index(a) for a in ("x", "y", "z"))
    return ()


def build_student(cfg: StudentConfig, map_shape=(64, 512, 5), xyz_channels=(0, 1, 2)) -> keras.Model:
    """Build the student a `StudentConfig` describes (variant 0: VS3D; 1-5: WSPCT3D).

    Args:
        cfg: the student section of the config (`cfg.backbone` picks the builder).
        map_shape: (H, W, C) of the XYZ map (VS3D: 64, 512, 5).
        xyz_channels: map channels holding velodyne x, y, z (see `xyz_channel_indices`).

    Returns:
        A `keras.Model` with the named inputs / outputs of `wspct3d_tf.models.student`.

    Raises:
        ConfigError: unknown backbone, or sizes the architecture cannot take.
    """
    if cfg.backbone not in STUDENT_BUILDERS:
        raise ConfigError(f"student.backbone: unknown {cfg.backbone!r}; known: {sorted(STUDENT_BUILDERS)}")
    try:
        return STUDENT_BUILDERS[cfg.backbone](cfg, tuple(int(s) for s in map_shape), tuple(xyz_channels or ()))
    except ValueError as e:
        raise ConfigError(f"student (variant {cfg.variant}): {e}") from None


def variant_student_config(variant: int, **overrides) -> StudentConfig:
    """`StudentConfig` of a variant (VARIANTS table) with field overrides (e.g. crop_size=32)."""
    spec = variant_spec(variant)
    cfg = StudentConfig(variant=int(variant), proposals=spec.proposals, backbone=spec.backbone,
                        num_sa_blocks=spec.num_sa_blocks)
    return dataclasses.replace(cfg, **overrides)


# --------------------------------------------------------------------------- benchmark



def benchmark_inputs(num_proposals: int, map_shape=(64, 512, 5), frames: int = 1, seed: int = 0) -> dict:
    """Random student inputs: plausible map values, boxes about car-sized in the map."""
    rng = np.random.default_rng(seed)
    h, w, c = map_shape
    xyz_map = rng.normal(0.0, 10.0, size=(frames, h, w, c)).astype(np.float32)  # [B, H, W, C]
    cy = rng.uniform(0.2, 0.8, num_proposals)
    cx = rng.uniform(0.1, 0.9, num_proposals)
    hh = rng.uniform(0.05, 0.25, num_proposals)
    hw = rng.uniform(0.01, 0.06, num_proposals)
    boxes = np.stack([cy - hh, cx - hw, cy + hh, cx + hw], -1).astype(np.float32)  # [N, 4]
    return {
        "xyz_map": xyz_map,
        "boxes": boxes,
        "box_indices": rng.integers(0, frames, num_proposals).astype(np.int32),  # [N]
        "bottom_centers": rng.uniform(-20, 40, (num_proposals, 3)).astype(np.float32),  # [N, 3]
    }


def benchmark_student(variant: int, num_proposals: int = 128, crop_size: int = 128, repeats: int = 5,
                      map_shape=(64, 512, 5), warmup: int = 1, seed: int = 0) -> dict:
    """Inference time and peak memory of one frame's student forward pass.

    Builds the variant (random weights), compiles `model(inputs, training=False)` with
    `tf.function`, runs `warmup` untimed passes, then `repeats` timed ones on one
    frame with `num_proposals` proposals. Variant 0 (VS3D) always uses its own
    32 x 32 crop (`vs3d_crop_size`); `crop_size` applies to variants 1-5 (the SA grid
    is min(16, crop_size / 2)).

    Args:
        variant: 0..5.
        num_proposals: proposals per frame (VS3D keeps at most 128 after NMS).
        crop_size: per-proposal crop side for variants 1-5 (paper: 128).
        repeats: timed passes (the median is reported).
        map_shape: (H, W, C) of the map.
        warmup: untimed passes first (tracing, allocator warm-up).
        seed: seeds the random inputs and weights.

    Returns:
        dict with median_ms, min_ms (wall clock), median_cpu_ms (process CPU time
        per pass, all threads: on a shared machine less load-dependent than wall
        time), peak_mem_mb (GPU: peak allocator MiB from
        `tf.config.experimental.get_memory_info`; CPU: process VmHWM, reset once the
        model is built), baseline_mem_mb (memory in use before the first forward
        pass: weights, inputs, runtime), forward_mem_mb (peak - baseline: what the
        forward passes, tracing included, added), device, params, variant,
        num_proposals, crop_size.
    """
    import tensorflow as tf

    keras.utils.set_random_seed(seed)
    grid = min(16, crop_size // 2)
    cfg = variant_student_config(variant, crop_size=crop_size, sa_grid=grid)
    model = build_student(cfg, map_shape)
    inputs = {k: tf.constant(v) for k, v in benchmark_inputs(num_proposals, map_shape, seed=seed).items()}
    forward = tf.function(lambda x: model(x, training=False))
    gpus = tf.config.list_logical_devices("GPU")
    device = gpus[0].name if gpus else "CPU"
    # Peak memory covers tracing, warm-up and the timed passes; the baseline is taken
    # after the model and inputs exist, so the difference is the forward pass's own.
    if gpus:
        tf.config.experimental.reset_memory_stats(gpus[0].name)
        baseline = tf.config.experimental.get_memory_info(gpus[0].name)["current"] / 2 ** 20
    else:
        reset_peak_memory()  # reset first: the high-water mark then never falls below the baseline read
        baseline = vm_rss_mb()
    for _ in range(max(1, warmup)):
        np.asarray(forward(inputs)["class_prob"])
    times, cpu_times = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        np.asarray(forward(inputs)["class_prob"])  # forces the result
        times.append((time.perf_counter() - t0) * 1000.0)
        cpu_times.append((time.process_time() - c0) * 1000.0)
    if gpus:
        peak = tf.config.experimental.get_memory_info(gpus[0].name)["peak"] / 2 ** 20
    else:
        # VmHWM is synced lazily from per-thread RSS counters: it can lag an RSS already read.
        readings = [m for m in (vm_hwm_mb(), vm_rss_mb(), baseline) if m is not None]
        peak = max(readings) if readings else None
    return {
        "variant": int(variant), "num_proposals": int(num_proposals),
        "crop_size": cfg.vs3d_crop_size if cfg.backbone == "vs3d" else int(crop_size),
        "median_ms": float(np.median(times)), "min_ms": float(np.min(times)),
        "median_cpu_ms": float(np.median(cpu_times)),
        "peak_mem_mb": None if peak is None else float(peak),
        "baseline_mem_mb": None if baseline is None else float(baseline),
        "forward_mem_mb": None if peak is None or baseline is None else float(peak - baseline),
        "device": device, "params": int(model.count_params()), "threads": os.cpu_count(),
    }

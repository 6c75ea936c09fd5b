"""`tools/benchmark.py --suite gpu`: one prepared speed check, sized for 8 minutes on one GPU.

Rows, in this order (each a dict; the markdown table has one line per row):

    forward         student forward per variant 0-5, one frame's `upm.max_proposals` proposals
    train_step      steps / s of variants 4 and 5 at the paper's sizes (128 x 128 crops, 64 + 64
                    sampled proposals of 1024 anchors a frame) x {float32, mixed_float16} x {XLA off, on}
    input_pipeline  batches / s of the "memory" and "tfrecord" pipelines (64 x 512 maps, 1024 anchors)
    detect          ms per frame of `tools/detect.py`'s path (`Detector.detect_frame`: XYZ map, plane,
                    UPM, student, decoding) on synthetic scans
    saved_model     ms per frame of the exported end-to-end SavedModel (`tools/export.py`), loaded back

with peak GPU memory per row (`tf.config.experimental.get_memory_info`; None on a CPU).
Rows that would start after `budget_s` are recorded as skipped, so the suite ends in time
even on a slow device. `quick=True` shrinks every size (CPU tests, smoke runs); its
figures are not the paper-size ones.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from wspct3d_tf.config import Config, load_config

TRAIN_VARIANTS = (4, 5)
PRECISION_ROWS = (("float32", False), ("mixed_float16", False), ("float32", True), ("mixed_float16", True))


def paper_config(variant: int, quick: bool = False, small_map: bool = True) -> Config:
    """The variant's config at the paper's training sizes, or tiny ones when `quick`.

    `small_map` (quick only) also shrinks the XYZ map to 16 x 128 (not for rows that
    build maps from scans, whose geometry the map config fixes).
    """
    cfg = load_config(f"variant{int(variant)}")
    if quick:
        s, d, u = cfg.student, cfg.distill, cfg.upm
        s.crop_size, s.sa_grid, s.mask_size, s.vs3d_crop_size = 32, 8, 8, 32
        s.sa_channels, s.fc_units, s.map_filters = 16, 16, [8, 8]
        d.max_anchors, d.num_positives, d.num_negatives = 16, 4, 4
        u.max_proposals = 16
        if small_map:
            cfg.xyz_map.height, cfg.xyz_map.width = 16, 128
    return cfg


def _gpu_name() -> str | None:
    import tensorflow as tf

    gpus = tf.config.list_physical_devices("GPU")
    if not gpus:
        return None
    return tf.config.experimental.get_device_details(gpus[0]).get("device_name", gpus[0].name)


def run_gpu_suite(quick: bool = False, budget_s: float = 450.0, frames: int = 3, log=print,
                  forward_variants=tuple(range(6)), train_variants=TRAIN_VARIANTS,
                  precision_rows=PRECISION_ROWS, detect_variant: int = 5) -> dict:
    """Run every row (module docstring); returns {"device", "quick", "rows": [...], "seconds"}.

    `precision_rows` (precision, jit_compile) pairs of the train-step rows: all four by default;
    a CPU test takes the two without XLA (compiling a ResNet50 step with XLA on a CPU takes minutes).
    `detect_variant`: the student of the detect / SavedModel rows (variant 5's by default).
    """
    from wspct3d_tf.benchmarks import train_bench as tb

    t0 = time.perf_counter()
    rows = []

    def run(kind: str, label: str, fn):
        if time.perf_counter() - t0 > budget_s:
            rows.append({"kind": kind, "label": label, "skipped": f"time budget {budget_s:.0f} s spent"})
        else:
            tb.reset_gpu_memory_peak()
            try:
                row = {"kind": kind, "label": label, **fn()}
            except Exception as e:  # one failing row (e.g. an op XLA cannot compile) must not hide the rest
                row = {"kind": kind, "label": label, "error": f"{type(e).__name__}: {e}"[:300]}
            row.setdefault("gpu_peak_mb", tb.gpu_memory_peak_mb())
            rows.append(row)
        if log is not None:
            log(format_row(rows[-1]))

    for v in forward_variants:
        cfg = paper_config(v, quick)
        run("forward", f"variant {v}", lambda cfg=cfg: tb.time_forward(cfg, cfg.upm.max_proposals,
                                                                      calls=2 if quick else 10))
    for v in train_variants:
        for precision, xla in precision_rows:
            cfg = paper_config(v, quick)
            cfg.performance.precision, cfg.performance.jit_compile = precision, xla
            run("train_step", f"variant {v} {precision}{' XLA' if xla else ''}",
                lambda cfg=cfg: tb.time_train_step(cfg, calls=2 if quick else 20).as_dict())
    for mode in ("memory", "tfrecord"):
        cfg = paper_config(5, quick)
        run("input_pipeline", mode, lambda cfg=cfg, mode=mode: tb.time_input_pipeline(
            cfg, mode, frames=8 if quick else 64, batches=50 if quick else 1000))
    with tempfile.TemporaryDirectory(prefix="wspct3d-suite-") as tmp:
        cfg = paper_config(detect_variant, quick, small_map=False)
        cfg.student.proposals = "upm"  # no UVPM weights here: UPM proposals, the variant's student
        run("detect", "tools/detect.py path", lambda: time_detect(cfg, Path(tmp), frames))
        run("saved_model", "end-to-end SavedModel", lambda: time_saved_model(cfg, Path(tmp), frames))
    return {"device": _gpu_name() or "CPU", "quick": quick, "rows": rows,
            "seconds": round(time.perf_counter() - t0, 1)}


def _synthetic(tmp: Path, frames: int, seed: int = 0):
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.data.synthetic import generate_dataset

    root = tmp / "data"
    if not (root / "training").is_dir():
        generate_dataset(root, frames=frames, seed=seed, val_fraction=0.5)
    return KittiDataset(root, split=None)


def time_detect(cfg: Config, tmp: Path, frames: int) -> dict:
    """ms per frame of `Detector.detect_frame` (no cache: map, plane and UPM computed)."""
    from wspct3d_tf.inference.detector import Detector
    from wspct3d_tf.training.student_trainer import build_student_model

    ds = _synthetic(tmp, frames)
    det = Detector(build_student_model(cfg), cfg)
    ids = ds.frame_ids[:frames]
    det.detect_frame(ds, ids[0])  # trace
    times = []
    for fid in ids:
        t = time.perf_counter()
        det.detect_frame(ds, fid)
        times.append(1e3 * (time.perf_counter() - t))
    return _per_frame(times, len(ids))


def time_saved_model(cfg: Config, tmp: Path, frames: int) -> dict:
    """ms per frame of the exported end-to-end SavedModel's `detect` (points -> boxes)."""
    import tensorflow as tf

    from wspct3d_tf.inference.end_to_end import calib_inputs, export_end_to_end
    from wspct3d_tf.proposals.plane import fit_ground_plane
    from wspct3d_tf.training.student_trainer import build_student_model

    ds = _synthetic(tmp, frames)
    path = export_end_to_end(build_student_model(cfg), cfg, tmp / "export")
    loaded = tf.saved_model.load(str(path))
    feeds = []
    for fid in ds.frame_ids[:frames]:
        pts, calib = ds.points(fid), ds.calib(fid)
        plane = fit_ground_plane(pts, calib, cfg.plane).plane
        feeds.append(dict(points=tf.constant(pts), **calib_inputs(calib),
                          image_shape=tf.constant(ds.image_shape(fid), tf.int32),
                          plane=tf.constant(plane, tf.float64)))
    loaded.detect(**feeds[0])["scores"].numpy()
    times = []
    for x in feeds:
        t = time.perf_counter()
        loaded.detect(**x)["scores"].numpy()
        times.append(1e3 * (time.perf_counter() - t))
    return _per_frame(times, len(feeds))


def _per_frame(times, n) -> dict:
    import numpy as np

    ms = float(np.median(times))
    return {"frames": n, "median_ms": round(ms, 1), "frames_per_s": round(1e3 / ms, 2)}


def format_row(row: dict) -> str:
    """One markdown table line: kind | label | figure | peak GPU MiB."""
    if "skipped" in row or "error" in row:
        fig = row.get("skipped") or row.get("error")
    elif row["kind"] == "train_step":
        fig = f"{row['steps_per_s']:.2f} steps/s ({row['median_step_ms']:.0f} ms; retraces {row['retraces']})"
    elif row["kind"] == "input_pipeline":
        fig = f"{row['batches_per_s']:.0f} batches/s"
    elif row["kind"] in ("detect", "saved_model"):
        fig = f"{row['median_ms']:.0f} ms/frame ({row['frames_per_s']:.1f} frames/s)"
    else:
        fig = f"{row['median_ms']:.1f} ms ({row['proposals']} proposals)"
    peak = row.get("gpu_peak_mb")
    return f"| {row['kind']} | {row['label']} | {fig} | {'-' if peak is None else f'{peak:.0f}'} |"


def markdown_table(result: dict) -> str:
    head = (f"Device: {result['device']}{' (quick sizes)' if result['quick'] else ''}; "
            f"{result['seconds']:.0f} s\n\n| stage | row | figure | peak GPU MiB |\n|---|---|---|---|")
    return "\n".join([head] + [format_row(r) for r in result["rows"]])


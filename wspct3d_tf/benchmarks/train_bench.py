"""Training and inference throughput (`tools/benchmark.py --stages train_step input_pipeline`,
`--suite gpu`).

    time_train_step      steps / s of the full `DistillationModel.train_step` (sampling,
                         student forward + backward, mask targets, losses, Adam) on
                         synthetic frames of different proposal counts, with the config's
                         `performance` options; counts traces (must stay 1).
    time_input_pipeline  batches / s of a train input pipeline alone ("memory", "tfrecord",
                         or "files" from a prepared cache); the model is replaced by a no-op
                         that drains the iterator inside one `tf.function`.
    time_forward         ms of one student forward on P proposals of one frame.
    run_gpu_suite        the prepared GPU check (module `gpu_suite` docstring).

Synthetic frames come from `train_step_worker.synthetic_train_example`: random maps and
boxes of the right shapes, teacher scores uniform in [0, 1]. Speed depends on the sizes and,
with `distill.student_batch: compact` (the default), on how many anchors a step draws: a
frame with few real anchors has fewer than P positives above 0.7, and only the drawn crops
are computed. `--set distill.student_batch=fixed` times every slot, the work a step did
before d8141e0 (what a comparison with an older commit should set).
"""

from __future__ import annotations

import dataclasses
import tempfile
import time

import numpy as np
import tensorflow as tf

from wspct3d_tf.benchmarks.train_step_worker import synthetic_train_example
from wspct3d_tf.config import Config
from wspct3d_tf.training.distill_model import DistillationModel


class TracedDistillationModel(DistillationModel):
    """DistillationModel that counts its train-step traces (the Python body runs once per trace)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.train_step_traces = 0

    def train_step(self, data):
        self.train_step_traces += 1
        return super().train_step(data)


def gpu_memory_peak_mb() -> float | None:
    """Peak GPU memory since the last reset, MiB (None without a GPU)."""
    if not tf.config.list_physical_devices("GPU"):
        return None
    return tf.config.experimental.get_memory_info("GPU:0")["peak"] / 2 ** 20


def reset_gpu_memory_peak() -> None:
    if tf.config.list_physical_devices("GPU"):
        tf.config.experimental.reset_memory_stats("GPU:0")


def synthetic_frames(cfg: Config, frames: int, seed: int = 0) -> list[dict]:
    """`frames` synthetic train examples whose real-anchor counts differ (1/4 .. all of max_anchors)."""
    a = cfg.distill.max_anchors
    counts = np.linspace(max(1, a // 4), a, max(1, frames)).astype(int)
    return [synthetic_train_example(cfg, seed + i, int(n)) for i, n in enumerate(counts)]


def _memory_ds(cfg: Config, frames: list[dict]):
    from wspct3d_tf.training.pipeline import example_signature
    from wspct3d_tf.training.train_cache import memory_dataset, stack_examples

    return memory_dataset(stack_examples(frames, example_signature(cfg)), cfg)


@dataclasses.dataclass
class TrainStepResult:
    variant: int
    crop_size: int
    proposals: int
    precision: str
    jit_compile: bool
    steps_per_execution: int
    step_ms: list
    first_call_s: float
    traces: int      # train_step traces at the first call
    retraces: int    # traces during the timed calls: must be 0 (fixed shapes)
    gpu_peak_mb: float | None

    @property
    def steps_per_s(self) -> float:
        return 1e3 / float(np.median(self.step_ms))

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["median_step_ms"] = round(float(np.median(self.step_ms)), 2)
        d["steps_per_s"] = round(self.steps_per_s, 3)
        d["step_ms"] = [round(t, 2) for t in self.step_ms]
        return d


def time_train_step(cfg: Config, calls: int = 5, warmup: int = 1, frames: int = 4) -> TrainStepResult:
    """Time `calls` calls of the compiled train function (each `steps_per_execution` steps)."""
    from wspct3d_tf.training.precision import compile_distillation, resolve_for_xla, student_policy
    from wspct3d_tf.training.student_trainer import build_student_model

    resolve_for_xla(cfg)
    with student_policy(cfg.performance.precision):
        student = build_student_model(cfg)
    model = TracedDistillationModel.from_cfg(student, cfg)
    compile_distillation(model, cfg)
    it = iter(_memory_ds(cfg, synthetic_frames(cfg, frames)))
    model.make_train_function()
    fn = model.train_function
    reset_gpu_memory_peak()
    t = time.perf_counter()
    for _ in range(max(1, warmup)):
        float(fn(it)["loss"])
    first = time.perf_counter() - t
    traced = model.train_step_traces  # Keras' step loop may trace the body more than once, all at the first call
    spe = cfg.performance.steps_per_execution
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        float(fn(it)["loss"])  # the loss comes back to the host: the step has finished
        times.append(1e3 * (time.perf_counter() - t) / spe)
    p = cfg.performance
    return TrainStepResult(cfg.student.variant, cfg.student.crop_size,
                           cfg.distill.num_positives + cfg.distill.num_negatives, p.precision,
                           bool(p.jit_compile), spe, times, first, traced, model.train_step_traces - traced,
                           gpu_memory_peak_mb())


def drain_batches_per_s(ds: tf.data.Dataset, batches: int, repeats: int = 3) -> list[float]:
    """Batches / s of `ds` consumed by a no-op inside one tf.function (no per-batch Python)."""
    it = iter(ds)

    @tf.function
    def drain(n):
        total = tf.constant(0.0)
        for _ in tf.range(n):
            b = next(it)
            total += b["valid"][0, 0]  # touch one value so the batch is really produced
        return total

    drain(tf.constant(min(batches, 8))).numpy()  # trace + fill the prefetch buffer
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        drain(tf.constant(batches)).numpy()
        rates.append(batches / (time.perf_counter() - t))
    return rates


def time_input_pipeline(cfg: Config, mode: str = "memory", frames: int = 32, batches: int = 400,
                        repeats: int = 3, dataset=None, cache=None) -> dict:
    """Batches / s of the train input pipeline `mode` alone.

    With `dataset` and `cache` (a prepared cache: maps, proposals, teacher outputs) the
    real pipeline (`train_cache.make_cached_train_dataset`, any mode incl. "files");
    otherwise `frames` synthetic frames ("memory" or "tfrecord", written to a
    temporary folder).
    """
    from wspct3d_tf.training.pipeline import example_signature
    from wspct3d_tf.training.train_cache import make_cached_train_dataset, tfrecord_dataset, write_tfrecord_cache

    cfg.performance.train_cache = mode
    tmp = None
    if dataset is not None:
        ds = make_cached_train_dataset(cfg, dataset, cache)
        source = f"prepared cache, {len(dataset)} frames"
    elif mode == "memory":
        ds = _memory_ds(cfg, synthetic_frames(cfg, frames))
        source = f"{frames} synthetic frames"
    elif mode == "tfrecord":
        tmp = tempfile.TemporaryDirectory(prefix="wspct3d-tfr-")
        ex = synthetic_frames(cfg, frames)
        out = write_tfrecord_cache(ex, [f"{i:06d}" for i in range(frames)], example_signature(cfg),
                                   f"{tmp.name}/tfr")
        ds = tfrecord_dataset(out, cfg)
        source = f"{frames} synthetic frames, TFRecord"
    else:
        raise ValueError(f"input pipeline mode {mode!r} needs a prepared cache (--data-root with a cache)")
    rates = drain_batches_per_s(ds, batches, repeats)
    if tmp is not None:
        tmp.cleanup()
    m = cfg.xyz_map
    return {"mode": mode, "source": source, "batch_frames": cfg.distill.batch_frames,
            "max_anchors": cfg.distill.max_anchors, "map": [m.height, m.width, len(m.channels)],
            "batches_per_s": round(float(np.median(rates)), 1), "all_batches_per_s": [round(r, 1) for r in rates]}


def time_forward(cfg: Config, proposals: int, calls: int = 5) -> dict:
    """ms of one student forward (inference) on `proposals` proposals of one frame."""
    from wspct3d_tf.training.precision import resolve_for_xla, student_policy
    from wspct3d_tf.training.student_trainer import build_student_model

    resolve_for_xla(cfg)
    with student_policy(cfg.performance.precision):
        student = build_student_model(cfg)
    ex = synthetic_train_example(cfg, 0)
    reps = -(-proposals // len(ex["map_boxes"]))
    x = {"xyz_map": tf.constant(ex["xyz_map"][None]),
         "boxes": tf.constant(np.tile(ex["map_boxes"], (reps, 1))[:proposals]),
         "box_indices": tf.zeros([proposals], tf.int32),
         "bottom_centers": tf.constant(np.tile(ex["bottom_centers"], (reps, 1))[:proposals])}
    fwd = tf.function(lambda inp: student(inp, training=False), jit_compile=bool(cfg.performance.jit_compile))
    fwd(x)["class_prob"].numpy()
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        fwd(x)["class_prob"].numpy()
        times.append(1e3 * (time.perf_counter() - t))
    return {"variant": cfg.student.variant, "crop_size": cfg.student.crop_size, "proposals": proposals,
            "precision": cfg.performance.precision, "jit_compile": bool(cfg.performance.jit_compile),
            "median_ms": round(float(np.median(times)), 2), "params": int(student.count_params())}

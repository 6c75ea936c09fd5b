"""One process's timing of the distillation train step on a fixed batch (`compare_train_step`).

    python -m wspct3d_tf.benchmarks.train_step_worker --variant 5 --steps 5 [--demo-size]

Only uses APIs that exist at commit 2b3fabe too (`demo_config`, `build_student_model`,
`DistillationModel.from_cfg`, `make_optimizer`), so the same file times an older
checkout when run with that checkout on PYTHONPATH; where this checkout has
`training.precision.compile_distillation` (how `train_student` compiles), it is used.
Prints one JSON line: per-step seconds after `warmup` untimed steps.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def synthetic_train_example(cfg, seed: int = 0, real_anchors: int | None = None) -> dict:
    """One frame of the train batch layout (`training.distill_model` docstring), random but plausible.

    Map boxes are small normalised windows, proposal boxes car-sized in front of the
    sensor, teacher scores uniform in [0, 1] (so both positives and negatives exist).
    `real_anchors` (default all) anchors are valid; the rest is padding.
    """
    rng = np.random.default_rng(seed)
    a = cfg.distill.max_anchors
    n = a if real_anchors is None else int(real_anchors)
    m = cfg.xyz_map
    y1, x1 = rng.uniform(0.0, 0.8, a), rng.uniform(0.0, 0.9, a)
    map_boxes = np.stack([y1, x1, y1 + 0.2, x1 + 0.05], 1)
    boxes = np.zeros((a, 7))
    boxes[:, 0], boxes[:, 1], boxes[:, 2] = rng.uniform(-10, 10, a), 1.6, rng.uniform(5, 40, a)
    boxes[:, 3:6] = (1.5, 1.6, 3.9)  # h, w, l of a car
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, a)
    valid = (np.arange(a) < n).astype(np.float32)
    velo_to_rect = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
    ex = {"xyz_map": rng.normal(size=(m.height, m.width, len(m.channels))),
          "map_boxes": map_boxes, "bottom_centers": rng.normal(size=(a, 3)), "boxes": boxes,
          "valid": valid, "velo_to_rect": velo_to_rect,
          "teacher_score": rng.uniform(0, 1, a), "teacher_viewpoint": rng.uniform(-np.pi, np.pi, a)}
    ex = {k: np.asarray(v, np.float32) for k, v in ex.items()}
    for k in ("map_boxes", "bottom_centers", "boxes", "teacher_score", "teacher_viewpoint"):
        ex[k][n:] = 0.0  # padding slots hold zeros, as pipeline.frame_example writes them
    return ex


def demo_size_config(variant: int, out: Path, samples: int = 64):
    """The demo's config (`inference.demo.DemoSize`): crop 32, mask 16, SA grid 8, 256 anchors.

    `samples` positives and as many negatives a step, pinned (64 + 64, VS3D's) so that a
    baseline commit and this checkout time the same work whatever their demo defaults
    (the demo samples 32 + 32 since 1972912). Every slot is computed (`student_batch: fixed`
    where the checkout has the key, d8141e0 on): a compact batch's work depends on the draw.
    """
    from wspct3d_tf.inference.demo import DemoSize, demo_config

    cfg = demo_config(variant, DemoSize(), out)
    cfg.distill.num_positives = cfg.distill.num_negatives = int(samples)
    if hasattr(cfg.distill, "student_batch"):
        cfg.distill.student_batch = "fixed"
    return cfg


def compile_model(model, cfg) -> str:
    """Compile as this checkout's `train_student` does; returns which way was used."""
    try:
        from wspct3d_tf.training.precision import compile_distillation
    except ImportError:  # older checkout: train_student compiled like this
        from wspct3d_tf.training.schedule import make_optimizer

        model.compile(optimizer=make_optimizer(cfg.distill), jit_compile=False)
        return "compile(jit_compile=False)"
    compile_distillation(model, cfg)
    return "precision.compile_distillation"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variant", type=int, default=5)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    args = p.parse_args(argv)
    import tensorflow as tf

    from wspct3d_tf.training.distill_model import DistillationModel
    from wspct3d_tf.training.student_trainer import build_student_model

    with tempfile.TemporaryDirectory() as tmp:
        cfg = demo_size_config(args.variant, Path(tmp))
    model = DistillationModel.from_cfg(build_student_model(cfg), cfg)
    how = compile_model(model, cfg)
    batch = {k: v[None] for k, v in synthetic_train_example(cfg).items()}
    it = iter(tf.data.Dataset.from_tensors(batch).repeat())
    model.make_train_function()
    t0 = time.perf_counter()
    for _ in range(args.warmup):
        float(model.train_function(it)["loss"])
    warm = time.perf_counter() - t0
    times = []
    for _ in range(args.steps):
        t = time.perf_counter()
        float(model.train_function(it)["loss"])
        times.append(time.perf_counter() - t)
    import wspct3d_tf

    print(json.dumps({"package": str(Path(wspct3d_tf.__file__).parent), "variant": args.variant,
                      "compile": how, "warmup_s": round(warm, 2), "step_s": [round(t, 3) for t in times],
                      "median_step_s": round(float(np.median(times)), 3),
                      "onednn": os.environ.get("TF_ENABLE_ONEDNN_OPTS", "unset"),
                      "load_avg": os.getloadavg()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

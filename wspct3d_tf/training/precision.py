"""Speed options of the student's training: mixed precision, XLA, steps per execution.

All three are `PerformanceConfig` values (config section `performance`), off by default,
so a run is float32, graph-mode and one step per `tf.function` call unless asked:

    precision            "float32" | "mixed_float16" | "mixed_bfloat16": Keras dtype policy
                         of the student (variables stay float32; convolutions run in half
                         precision). mixed_float16 wraps Adam in a `LossScaleOptimizer`
                         (dynamic loss scale: float16 gradients underflow otherwise);
                         bfloat16 has float32's exponent range and needs none.
    jit_compile          compile the whole train step with XLA.
    steps_per_execution  optimizer steps per call of the compiled train function (fewer
                         returns to Python; metrics and callbacks then see every N-th step).

The policy must be set before the student is built (`student_policy` is a context
manager, so the global policy never leaks into other models of the process); the
student's output layers are float32 (models.student.student_heads), so losses are
computed in float32 whatever the policy.
"""

from __future__ import annotations

import contextlib

import keras

from wspct3d_tf.config import Config
from wspct3d_tf.errors import ConfigError

PRECISIONS = ("float32", "mixed_float16", "mixed_bfloat16")


def check_precision(precision: str) -> str:
    if precision not in PRECISIONS:
        raise ConfigError(f"performance.precision must be one of {PRECISIONS}, got {precision!r}")
    return precision


@contextlib.contextmanager
def student_policy(precision: str):
    """Build models under the Keras dtype policy `precision`, then restore the previous one."""
    check_precision(precision)
    previous = keras.config.dtype_policy()
    keras.config.set_dtype_policy(precision)
    try:
        yield
    finally:
        keras.config.set_dtype_policy(previous)


def resolve_for_xla(cfg: Config) -> Config:
    """With `jit_compile`, the student's crops use the "gather" RoIAlign (same maths; XLA has no
    CropAndResize kernel) and its batch has one shape (`distill.student_batch: fixed`: the drawn
    anchors repeated to fill the slots; XLA cannot compile a batch whose size varies). Call before
    the student is built; returns `cfg` (changed in place)."""
    if cfg.performance.jit_compile:
        cfg.student.crop_impl = "gather"
        cfg.distill.student_batch = "fixed"
    return cfg


def make_training_optimizer(cfg: Config, total_steps: int | None = None):
    """Adam on the configured schedule (training.schedule; VS3D's by default), loss-scaled under mixed_float16."""
    from wspct3d_tf.training.schedule import make_optimizer

    opt = make_optimizer(cfg.distill, total_steps)
    if check_precision(cfg.performance.precision) == "mixed_float16":
        opt = keras.optimizers.LossScaleOptimizer(opt)
    return opt


def compile_distillation(model, cfg: Config, total_steps: int | None = None) -> None:
    """`model.compile` with the config's optimizer (its schedule over `total_steps`, default
    `distill.steps`), XLA and steps-per-execution choices."""
    p = cfg.performance
    if p.steps_per_execution < 1:
        raise ConfigError(f"performance.steps_per_execution must be >= 1, got {p.steps_per_execution}")
    model.compile(optimizer=make_training_optimizer(cfg, total_steps), jit_compile=bool(p.jit_compile),
                  steps_per_execution=int(p.steps_per_execution))

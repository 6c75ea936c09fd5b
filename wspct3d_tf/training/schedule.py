"""Learning-rate schedule and optimizer of the student (VS3D: Adam, lr 1e-4, x0.2 per 120k steps)."""

from __future__ import annotations

import keras

from wspct3d_tf.config import LR_SCHEDULES, DistillConfig
from wspct3d_tf.errors import ConfigError


def make_lr_schedule(cfg: DistillConfig,
                     total_steps: int | None = None) -> keras.optimizers.schedules.LearningRateSchedule:
    """`distill.lr_schedule`: "exponential" (VS3D) `lr(step) = learning_rate * decay_rate ** (step /
    decay_steps)`, floor()ed when staircase; "cosine" (ours) `learning_rate * (1 + cos(pi * step / T)) / 2`
    over the run's `total_steps` T (default `distill.steps`), 0 from T on.

    The schedule is a function of `optimizer.iterations`, which BackupAndRestore
    restores, so a resumed run continues on the same curve.
    """
    if cfg.lr_schedule == "cosine":
        t = int(total_steps if total_steps is not None else cfg.steps)
        if t < 1:
            raise ConfigError(f"distill.lr_schedule cosine needs >= 1 training step, got {t}")
        return keras.optimizers.schedules.CosineDecay(initial_learning_rate=cfg.learning_rate, decay_steps=t,
                                                      alpha=0.0)
    if cfg.lr_schedule != "exponential":
        raise ConfigError(f"distill.lr_schedule must be one of {LR_SCHEDULES}, got {cfg.lr_schedule!r}")
    return keras.optimizers.schedules.ExponentialDecay(
        initial_learning_rate=cfg.learning_rate, decay_steps=cfg.decay_steps,
        decay_rate=cfg.decay_rate, staircase=cfg.lr_staircase)


def make_optimizer(cfg: DistillConfig, total_steps: int | None = None) -> keras.optimizers.Adam:
    """Adam on the decaying schedule (VS3D). L2 is added to the loss, not to the optimizer.

    `ema_momentum > 0` (ours) keeps a moving average of the weights in the optimizer's state (so
    BackupAndRestore resumes it) and `fit` writes it into the model when training ends.
    """
    m = float(cfg.ema_momentum)
    if not 0.0 <= m < 1.0:
        raise ConfigError(f"distill.ema_momentum must be in [0, 1), got {cfg.ema_momentum}")
    return keras.optimizers.Adam(learning_rate=make_lr_schedule(cfg, total_steps), use_ema=m > 0.0, ema_momentum=m)


def current_learning_rate(optimizer: keras.optimizers.Optimizer) -> float:
    """The learning rate the optimizer uses at its current `iterations`."""
    lr = optimizer.learning_rate
    return float(keras.ops.convert_to_numpy(lr))

"""`make_strategy`: one place that turns a strategy name into a `tf.distribute.Strategy`.

Build models and optimizers inside `strategy.scope()`; `model.fit` then distributes
the batches. "multiworker" reads the cluster from `$TF_CONFIG` (TensorFlow's
convention); without it, it runs as a single worker.
"""

from __future__ import annotations

import tensorflow as tf

from wspct3d_tf.errors import ConfigError

STRATEGIES = ("default", "mirrored", "multiworker")


def make_strategy(name: str = "default") -> tf.distribute.Strategy:
    """Return the distribution strategy called `name`.

    Args:
        name: "default" (no distribution: the default strategy, one device),
            "mirrored" (all local GPUs, or the CPU when there is none),
            "multiworker" (MultiWorkerMirroredStrategy, cluster from $TF_CONFIG).

    Raises:
        ConfigError: unknown name.
    """
    if name == "default":
        return tf.distribute.get_strategy()
    if name == "mirrored":
        return tf.distribute.MirroredStrategy()
    if name == "multiworker":
        return tf.distribute.MultiWorkerMirroredStrategy()
    raise ConfigError(f"unknown strategy {name!r}; known: {', '.join(STRATEGIES)}")

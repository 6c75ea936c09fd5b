"""`seed_run`: every trainer's randomness from the config's seed, and (optionally) the same numbers twice.

`keras.utils.set_random_seed(cfg.seed)` seeds Python, NumPy, TensorFlow and Keras' own
generator, so a model's initial weights are the config's, not the process's.

`performance.deterministic: true` (ours) adds two process-wide settings (`use_deterministic_ops`):
- `tf.config.experimental.enable_op_determinism()`: ops whose threads may add floating-point
  numbers in another order on each run use an order-fixed kernel, and tf.data keeps its order.
  Without it a student training on the same inputs differs from the first steps.
- one inter-op thread (`tf.config.threading.set_inter_op_parallelism_threads(1)`): TF then runs
  a graph's ops one at a time, each still on every intra-op thread. Without it UVPM's weight
  gradients of one fixed batch take one of two or three values from one call to the next, even
  with op determinism and with Grappler's passes off; with one inter-op thread they repeat
  (docs/results.md, twenty-ninth session). Which ops race is not found; the setting is TF's own
  lever for it.
Both repeat a demo-sized UVPM and student training to the bit across processes on one CPU. TF
fixes the thread count when its runtime starts, so `use_deterministic_ops` must run first: the
trainers, the demo and the CLIs call it before they touch TF, and it warns when it comes too
late. The cost is measured in the README ("Training speed"). On a GPU, TF raises for ops without
a deterministic GPU kernel (its list includes `crop_and_resize`'s gradient, which the student's
RoIAlign uses): not tried here, no GPU lent.
"""

from __future__ import annotations

import logging

import keras
import tensorflow as tf

from wspct3d_tf.config import Config

log = logging.getLogger(__name__)


def use_deterministic_ops(cfg: Config) -> None:
    """With `cfg.performance.deterministic`: op determinism and one inter-op thread (module doc).

    Call it before anything starts TF's runtime; later, the thread count cannot change, and a
    warning says so (op determinism still turns on).
    """
    if not cfg.performance.deterministic:
        return
    tf.config.experimental.enable_op_determinism()
    try:
        tf.config.threading.set_inter_op_parallelism_threads(1)
    except RuntimeError:  # the runtime started with another count (setting the same count is allowed)
        log.warning("performance.deterministic: TensorFlow's runtime started before the run with %d inter-op "
                    "threads (0 = its default) and cannot change now, so UVPM's training may differ between "
                    "runs; set the option before any TensorFlow work in this process (a fresh process, or "
                    "training.seeding.use_deterministic_ops first)",
                    tf.config.threading.get_inter_op_parallelism_threads())


def seed_run(cfg: Config) -> None:
    """Seed every generator from `cfg.seed`, after `use_deterministic_ops(cfg)`."""
    use_deterministic_ops(cfg)
    keras.utils.set_random_seed(int(cfg.seed))

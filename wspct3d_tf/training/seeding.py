"""`seed_run`: every trainer's randomness from the config's seed, and (optionally) TF's op determinism.

`keras.utils.set_random_seed(cfg.seed)` seeds Python, NumPy, TensorFlow and Keras' own
generator, so a model's initial weights are the config's, not the process's.
`performance.deterministic: true` (ours) also turns on
`tf.config.experimental.enable_op_determinism()`: ops whose threads may add floating-point
numbers in another order on each run (CPU or GPU) use an order-fixed kernel, and tf.data
keeps its order. Measured (docs/results.md, twenty-eighth session): a student training on the
same inputs then repeats to the bit, while UVPM's training still varies between runs (cause
not found). It is process-wide and stays on once set; about 6% of a demo student step on a CPU.
On a GPU, TF raises for ops without a deterministic GPU kernel (its list includes
`crop_and_resize`'s gradient, which the student's RoIAlign uses): not tried here, no GPU lent.
"""

from __future__ import annotations

import keras
import tensorflow as tf

from wspct3d_tf.config import Config


def seed_run(cfg: Config) -> None:
    """Seed every generator from `cfg.seed`; op determinism when `cfg.performance.deterministic`."""
    keras.utils.set_random_seed(int(cfg.seed))
    if cfg.performance.deterministic:
        tf.config.experimental.enable_op_determinism()

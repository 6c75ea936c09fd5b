"""Subprocess body of tests/test_distribute.py (TF devices must be set before TF starts).

    python distribute_worker.py MODE OUT.npz
    MODE: "single" (default strategy), "mirrored" (2 logical CPUs), "multiworker" (TF_CONFIG).

Trains the tiny stand-in student with DistillationModel and plain SGD for a fixed
number of steps on one synthetic batch of two identical frames, then saves the
student's weights (final "w*", initial "init*") and the optimizer step count.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402

STEPS = 2


def main(mode: str, out: str) -> None:
    if mode == "mirrored":
        cpu = tf.config.list_physical_devices("CPU")[0]
        tf.config.set_logical_device_configuration(
            cpu, [tf.config.LogicalDeviceConfiguration(), tf.config.LogicalDeviceConfiguration()])
    import keras

    keras.config.disable_traceback_filtering()

    from distill_stubs import synthetic_batch, tiny_student
    from wspct3d_tf.config import Config
    from wspct3d_tf.training.distill_model import DistillationModel
    from wspct3d_tf.training.strategy import make_strategy

    if mode == "mirrored":
        strategy = tf.distribute.MirroredStrategy(["/cpu:0", "/cpu:1"])
    elif mode == "multiworker":
        strategy = make_strategy("multiworker")
    else:
        strategy = make_strategy("default")

    one = synthetic_batch(np.random.default_rng(0), frames=1, anchors=12)
    two = {k: np.concatenate([v, v]) for k, v in one.items()}  # two identical frames
    ds = tf.data.Dataset.from_tensor_slices(two).repeat().batch(2)
    opts = tf.data.Options()
    opts.experimental_distribute.auto_shard_policy = tf.data.experimental.AutoShardPolicy.OFF
    ds = ds.with_options(opts)

    cfg = Config()
    cfg.distill.num_positives = 20  # more slots than anchors: sampling order does not matter
    cfg.distill.num_negatives = 20
    with strategy.scope():
        keras.utils.set_random_seed(0)
        model = DistillationModel.from_cfg(tiny_student(), cfg)
        model.compile(optimizer=keras.optimizers.SGD(0.1), jit_compile=False)
    initial = {f"init{i}": w.copy() for i, w in enumerate(model.student.get_weights())}
    hist = model.fit(ds, steps_per_epoch=STEPS, epochs=1, verbose=0, shuffle=False)
    weights = {f"w{i}": w for i, w in enumerate(model.student.get_weights())}
    np.savez(out, iterations=int(model.optimizer.iterations.numpy()), replicas=strategy.num_replicas_in_sync,
             loss=np.asarray(hist.history["loss"]), **weights, **initial)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])

"""Seeds come from the config: a student's initial weights, and (performance.deterministic) the same numbers twice:
op determinism, and one inter-op thread for UVPM's gradients."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import keras
import numpy as np
import pytest

from wspct3d_tf.config import load_config

REPO = Path(__file__).resolve().parent.parent


class _InitialWeights(keras.callbacks.Callback):
    """The student's weights as training starts (before the first step)."""

    def __init__(self):
        super().__init__()
        self.weights = None

    def on_train_begin(self, logs=None):
        self.weights = [np.array(w) for w in self.model.student.get_weights()]


def _train(cfg, run, cache, teacher):
    from distill_stubs import tiny_student
    from wspct3d_tf.training.student_trainer import train_student

    seen = _InitialWeights()
    train_student(cfg, run, teacher=teacher, cache_dir=cache, steps=2, verbose=0, evaluate=False,
                  student_builder=lambda: tiny_student((64, 512, 5)), extra_callbacks=[seen])
    return seen.weights


def test_student_initial_weights_come_from_the_config_seed(synthetic_root, tmp_path):
    from distill_stubs import prepare_cache, tiny_teacher

    cfg = load_config("variant4")
    cfg.data.root = str(synthetic_root)
    cfg.distill.max_anchors, cfg.distill.num_positives, cfg.distill.num_negatives = 32, 4, 4
    cfg.distill.steps_per_epoch = 2
    cache = tmp_path / "cache"
    prepare_cache(synthetic_root, cache, cfg, modes=("train",))
    teacher = tiny_teacher(8)
    first = _train(cfg, tmp_path / "a", cache, teacher)
    keras.utils.set_random_seed(999)  # whatever the process drew before, the run starts from the config's seed
    np.random.rand(17)
    keras.random.uniform((5,))
    again = _train(cfg, tmp_path / "b", cache, teacher)
    assert len(first) == len(again) > 0
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    cfg.seed = 1
    other = _train(cfg, tmp_path / "c", cache, teacher)
    assert not all(np.array_equal(a, b) for a, b in zip(first, other))


def _run_script(script: str, *args: str) -> str:
    """Run `script` in a fresh Python process (the settings under test are process-wide); its stdout.
    A non-zero exit fails the test with the script's output."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
               TF_CPP_MIN_LOG_LEVEL="2")
    proc = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True, env=env,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return proc.stdout


_DETERMINISTIC_UVPM = textwrap.dedent("""
    import sys
    import numpy as np
    from tensorflow.python.framework.config import is_op_determinism_enabled  # not in tf.config's public API
    from wspct3d_tf.config import load_config
    from wspct3d_tf.models.uvpm import tiny_uvpm_config
    from wspct3d_tf.training.uvpm_trainer import load_uvpm, train_uvpm

    root, out = sys.argv[1], sys.argv[2]
    cfg = load_config()
    cfg.uvpm = tiny_uvpm_config(epochs=2, batch_size=2)
    cfg.performance.deterministic = True
    assert not is_op_determinism_enabled()
    runs = []
    for name in ("a", "b"):
        res = train_uvpm(cfg, root, f"{out}/{name}", frame_ids=sys.argv[3:], verbose=0)
        runs.append((res["history"]["loss"], load_uvpm(res["model_path"]).get_weights()))
    assert is_op_determinism_enabled()
    (loss_a, w_a), (loss_b, w_b) = runs
    assert loss_a == loss_b, (loss_a, loss_b)
    assert len(w_a) == len(w_b) > 0 and all(np.array_equal(x, y) for x, y in zip(w_a, w_b))
    print("identical", loss_a)
""")


def test_deterministic_option_turns_on_op_determinism_and_uvpm_trains_under_it(synthetic_root, tmp_path):
    # A subprocess: op determinism is process-wide and stays on, so it must not leak into other tests.
    # It fails if the flag leaves determinism off, or if UVPM's training has an op TF refuses to run
    # deterministically. This tiny training repeats without the flag too, so the equality below only
    # checks that determinism does not break it; the test below catches the demo-sized race.
    ids = sorted(p.stem for p in (synthetic_root / "training" / "velodyne").glob("*.bin"))[:2]
    assert "identical" in _run_script(_DETERMINISTIC_UVPM, str(synthetic_root), str(tmp_path), *ids)


_UVPM_GRADIENTS = textwrap.dedent("""
    import hashlib
    import numpy as np
    import tensorflow as tf
    from wspct3d_tf.config import load_config
    from wspct3d_tf.models.uvpm import build_uvpm
    from wspct3d_tf.training.seeding import seed_run
    from wspct3d_tf.training.uvpm_trainer import uvpm_losses

    cfg = load_config(overrides={"performance.deterministic": True})
    seed_run(cfg)
    assert tf.config.threading.get_inter_op_parallelism_threads() == 1
    u = cfg.uvpm  # the demo's UVPM size: the race needs a graph this big (a tiny one repeats anyway)
    net = build_uvpm(u)
    rng = np.random.default_rng(0)
    b, n, t = 4, u.num_input_points, u.max_targets
    centres = rng.uniform([-15, 0, 5], [15, 1.5, 45], (b, 8, 3))
    xyz = centres[:, rng.integers(0, 8, n)] + rng.normal(0, 1.0, (b, n, 3))
    x = {"xyz": xyz.astype(np.float32),
         "features": rng.normal(size=(b, n, u.feature_channels)).astype(np.float32),
         "mask": (rng.uniform(size=(b, n)) < 0.9).astype(np.float32)}
    y = {"center": np.zeros((b, t, 3), np.float32), "score": np.zeros((b, t), np.float32),
         "rotation_bins": np.full((b, t, u.rotation_bins), 1 / u.rotation_bins, np.float32),
         "mask": np.zeros((b, t), np.float32)}
    y["center"][:, :8], y["score"][:, :8], y["mask"][:, :8] = centres, 0.9, 1.0

    @tf.function
    def gradients(x, y):
        with tf.GradientTape() as tape:
            loss = uvpm_losses(net(x, training=True), y, u)["total"]
        return tape.gradient(loss, net.trainable_weights)

    digests = {hashlib.md5(b"".join(np.asarray(g).tobytes() for g in gradients(x, y))).hexdigest()
               for _ in range(12)}
    print("distinct", len(digests))
""")


def test_deterministic_option_repeats_uvpm_weight_gradients():
    # Without one inter-op thread, the demo-sized UVPM's weight gradients of one batch took 2-3 values in
    # 8-10 calls, with or without op determinism (docs/results.md, twenty-ninth session); a regression shows
    # in most runs of this test, not in every one. A subprocess: the settings are process-wide and fixed once TF starts.
    out = _run_script(_UVPM_GRADIENTS)
    assert "distinct 1" in out, out[-2000:]


def test_deterministic_option_warns_when_tensorflow_started_first(caplog, monkeypatch):
    # In this (pytest) process TF runs already with its default thread count: the option cannot take
    # effect any more, and says so instead of promising repeatable runs. Op determinism is left off here
    # (it would leak into every later test), so only the thread half is exercised.
    import logging

    import tensorflow as tf

    from wspct3d_tf.training import seeding

    tf.constant(1.0)  # the runtime has started
    if tf.config.threading.get_inter_op_parallelism_threads() == 1:
        pytest.skip("this process already runs with one inter-op thread; the warning cannot be provoked")
    calls = []
    monkeypatch.setattr(tf.config.experimental, "enable_op_determinism", lambda: calls.append("on"))
    caplog.set_level(logging.WARNING, logger="wspct3d_tf.training.seeding")
    seeding.use_deterministic_ops(load_config(overrides={"performance.deterministic": True}))
    assert calls == ["on"]
    assert "cannot change now" in caplog.text
    caplog.clear()
    seeding.use_deterministic_ops(load_config())  # off: touches nothing, says nothing
    assert calls == ["on"] and caplog.text == ""


def test_deterministic_is_a_checked_bool():
    from wspct3d_tf.errors import ConfigError

    assert load_config().performance.deterministic is False  # a speed / reproducibility choice, off by default
    assert load_config(overrides={"performance.deterministic": True}).performance.deterministic is True
    with pytest.raises(ConfigError, match="performance.deterministic"):
        load_config(overrides={"performance.deterministic": "maybe"})

"""Seeds come from the config: a student's initial weights, and (performance.deterministic) the same numbers twice."""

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
    # checks that determinism does not break it. The demo-sized UVPM does not repeat even with the flag
    # (docs/results.md, twenty-eighth session).
    ids = sorted(p.stem for p in (synthetic_root / "training" / "velodyne").glob("*.bin"))[:2]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
               TF_CPP_MIN_LOG_LEVEL="2")
    proc = subprocess.run([sys.executable, "-c", _DETERMINISTIC_UVPM, str(synthetic_root), str(tmp_path), *ids],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert "identical" in proc.stdout


def test_deterministic_is_a_checked_bool():
    from wspct3d_tf.errors import ConfigError

    assert load_config().performance.deterministic is False  # a speed / reproducibility choice, off by default
    assert load_config(overrides={"performance.deterministic": True}).performance.deterministic is True
    with pytest.raises(ConfigError, match="performance.deterministic"):
        load_config(overrides={"performance.deterministic": "maybe"})

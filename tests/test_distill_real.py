"""Distillation with the real student (StudentNet, tiny sizes) and the real VS3D teacher (untrained).

The stand-ins of tests/distill_stubs.py keep the other distillation tests fast; these check
that the real models are wired into `DistillationModel` and `train_student`: the loss is finite,
the cached and online teacher modes compute the same loss, a step moves the heads the losses
reach, and the frozen teacher never changes.
"""

from __future__ import annotations

import keras
import numpy as np
import pytest
import tensorflow as tf

from distill_stubs import batch_dataset, prepare_cache, synthetic_batch
from wspct3d_tf.config import load_config
from wspct3d_tf.models.factory import build_student
from wspct3d_tf.models.teacher import build_teacher
from wspct3d_tf.training.distill_model import DistillationModel
from wspct3d_tf.training.schedule import make_optimizer

MAP_SHAPE = (32, 256, 5)  # half the paper's map each way: the ResNet50 step costs a quarter
CROP = 32  # the VS3D teacher's smallest input (five 2x2 pools)
LR = 1e-3
# Head kernels each loss term reaches; Adam's first step moves every weight with a non-zero
# gradient by about the learning rate, so "moved" means max |change| > LR / 4 (l2 = 0 here,
# so weight decay cannot move them on its own).
MOVED = {"class_logits/kernel": "class", "rotation_logits/kernel": "rotation", "mask_logits/kernel": "mask"}
BACKBONE = ("map_stage1_conv1/map_stage1_conv1_conv/kernel",)  # the map branch gets gradient too


def _cfg():
    cfg = load_config("variant4", {"student.crop_size": 32, "student.mask_size": 16, "student.sa_grid": 8,
                                   "teacher.crop_size": CROP, "teacher.architecture": "vs3d"})
    d = cfg.distill
    d.num_positives = d.num_negatives = 4
    d.max_anchors = 12
    d.learning_rate = LR
    d.l2 = 0.0
    d.eval_every_epochs = 0
    return cfg


@pytest.fixture(scope="module")
def models():
    """One real student and one real VS3D teacher, with copies of their initial weights."""
    keras.utils.set_random_seed(0)
    cfg = _cfg()
    student = build_student(cfg.student, MAP_SHAPE)
    teacher = build_teacher("vs3d", crop_size=CROP)
    # Untrained, its class and full scores sit in a narrow band: rescale the last layers so that
    # on the test batch's crops they spread over 0..1 (median 0.5, logit spread about 3).
    crops = _batch()["teacher_crops"].reshape(-1, CROP, CROP, 3)
    out = teacher(crops, training=False)
    for name, key in (("fc7_3", "class_prob"), ("fc8_3", "full_prob")):
        p = np.clip(np.asarray(out[key]), 1e-12, 1.0)
        logit = np.log(p[:, 1]) - np.log(p[:, 0])  # = (w1 - w0) . h with the zero initial bias
        k = 3.0 / max(float(logit.std()), 1e-6)
        layer = teacher.get_layer(name)
        layer.kernel.assign(layer.kernel * k)
        layer.bias.assign(np.array([0.0, -k * float(np.median(logit))], np.float32))
    return student, [w.copy() for w in student.get_weights()], teacher, [w.copy() for w in teacher.get_weights()]


def _values(model) -> dict:
    return {v.path: np.array(v.numpy()) for v in model.trainable_variables}


def _moved(before: dict, after: dict, path: str) -> float:
    return float(np.max(np.abs(after[path] - before[path])))


def _assert_teacher_frozen(teacher, weights):
    for a, b in zip(weights, teacher.get_weights()):
        np.testing.assert_array_equal(a, b)


def _batch():
    return synthetic_batch(np.random.default_rng(3), frames=2, anchors=12, map_shape=MAP_SHAPE, online_crop=CROP)


def _online_and_cached_batch(teacher):
    """A batch with teacher crops, and the same batch with the teacher's outputs computed once."""
    online = _batch()
    crops = online["teacher_crops"].reshape(-1, CROP, CROP, 3)
    out = {k: np.asarray(v) for k, v in teacher(crops, training=False).items()}
    cached = {k: v for k, v in online.items() if k != "teacher_crops"}
    cached["teacher_score"] = np.minimum(out["class_prob"][:, 1], out["full_prob"][:, 1]).reshape(2, 12)
    cached["teacher_viewpoint"] = out["viewpoint"].reshape(2, 12)
    return online, cached, out


def test_one_step_real_student_and_vs3d_teacher_cached_and_online(models):
    student, init, teacher, teacher_init = models
    student.set_weights(init)
    cfg = _cfg()
    online, cached, out = _online_and_cached_batch(teacher)
    s, valid = cached["teacher_score"], cached["valid"] > 0
    # the untrained teacher's class and full probabilities differ, and its scores reach both sides
    assert np.abs(out["class_prob"][:, 1] - out["full_prob"][:, 1]).max() > 0.1
    assert (valid & (s > 0.7)).any() and (valid & (s < 0.4)).any()

    cached_model = DistillationModel.from_cfg(student, cfg)
    online_model = DistillationModel.from_cfg(student, cfg, teacher=teacher)
    for m in (cached_model, online_model):
        m.compile(optimizer=make_optimizer(cfg.distill), jit_compile=False)
    t_cached = cached_model.compute_losses({k: tf.constant(v) for k, v in cached.items()})
    t_online = online_model.compute_losses({k: tf.constant(v) for k, v in online.items()})
    for name in ("loss", "class_loss", "rotation_loss", "mask_loss"):
        assert np.isfinite(float(t_cached[name])), name
        assert float(t_cached[name]) > 0, name  # every term sees drawn proposals
        assert float(t_online[name]) == pytest.approx(float(t_cached[name]), rel=1e-4), name
    assert float(t_cached["positives"]) > 0

    for model, batch in ((cached_model, cached), (online_model, online)):
        student.set_weights(init)
        before = _values(student)
        hist = model.fit(batch_dataset(batch), steps_per_epoch=1, epochs=1, verbose=0, shuffle=False)
        assert np.isfinite(hist.history["loss"][0])
        after = _values(student)
        for path in (*MOVED, *BACKBONE):
            assert _moved(before, after, path) > LR / 4, path
        assert int(model.optimizer.iterations.numpy()) == 1
    assert not any(v.path.startswith("fc") or "conv1_1" in v.path for v in online_model.trainable_variables)
    _assert_teacher_frozen(teacher, teacher_init)


@pytest.mark.large
@pytest.mark.parametrize("mode", ["cached", "online"])
def test_train_student_runs_with_the_real_models(models, synthetic_root, tmp_path, mode):
    from wspct3d_tf.training.student_trainer import build_student_model, train_student

    _, _, teacher, teacher_init = models
    # The real StudentNet (variant 4, ResNet50 + SA, ~24M weights: each checkpoint and backup is a
    # disk-bound part of this test) at the prepared maps' 64 x 512 size.
    cfg = _cfg()
    keras.utils.set_random_seed(0)
    student = build_student_model(cfg)
    cfg.data.root = str(synthetic_root)
    cfg.distill.teacher_mode = mode
    cfg.distill.steps_per_epoch = 2  # one epoch: one checkpoint and one backup
    cache = tmp_path / "cache"
    prepare_cache(synthetic_root, cache, cfg, modes=("train",))
    run = tmp_path / "run"
    before = _values(student)
    result = train_student(cfg, run, teacher=teacher, cache_dir=cache, steps=2, student=student, verbose=0)
    assert result.steps == 2
    assert np.isfinite(result.history["loss"]).all() and len(result.history["loss"]) == 1  # 1 epoch of 2 steps
    for name in ("config.yaml", "training_log.csv", "student.keras", "checkpoints/last.weights.h5"):
        assert (run / name).is_file(), name
    assert not (run / "backup").exists()  # removed after the finished run
    assert any((cache / "teacher_upm_train").glob("*.npz")) == (mode == "cached")  # scored once, cached
    after = _values(student)
    moved = [p for p in MOVED if _moved(before, after, p) > LR / 4]
    assert moved, "no head moved in 2 steps"
    saved = keras.saving.load_model(result.student_path, safe_mode=True, compile=False)
    for v in saved.trainable_variables:  # the file holds the trained weights
        np.testing.assert_array_equal(v.numpy(), after[v.path])
    _assert_teacher_frozen(teacher, teacher_init)

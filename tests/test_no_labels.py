"""The student's whole training path runs with `label_2` removed and label reading forbidden."""

from __future__ import annotations

import shutil

import keras
import numpy as np
import pytest

from distill_stubs import KillAtStep, prepare_cache, tiny_student, tiny_teacher
from wspct3d_tf.config import Config, load_config
from wspct3d_tf.data import dataset as dataset_mod
from wspct3d_tf.data import kitti as kitti_mod
from wspct3d_tf.evaluation import kitti_eval as kitti_eval_mod  # imported before any patch: it binds read_labels


@pytest.fixture
def unlabelled_root(synthetic_root, tmp_path, monkeypatch):
    root = tmp_path / "kitti"
    shutil.copytree(synthetic_root, root)
    shutil.rmtree(root / "training" / "label_2")

    def forbidden(*args, **kwargs):
        raise AssertionError("a training code path tried to read labels")

    monkeypatch.setattr(kitti_mod, "read_labels", forbidden)
    monkeypatch.setattr(dataset_mod, "read_labels", forbidden)
    monkeypatch.setattr(dataset_mod.KittiDataset, "labels", forbidden)
    monkeypatch.setattr(kitti_eval_mod, "read_labels", forbidden)  # the evaluator's own binding too
    return root


def _saturated_teacher():
    """A random tiny teacher with large weights, so its scores spread over 0..1."""
    t = tiny_teacher(8)
    t.set_weights([w * 200.0 for w in t.get_weights()])
    return t


def _small_cfg(root) -> Config:
    cfg = load_config("variant4")
    cfg.data.root = str(root)
    cfg.distill.max_anchors = 32
    cfg.distill.num_positives = 4
    cfg.distill.num_negatives = 4
    cfg.distill.steps_per_epoch = 2
    return cfg


def test_train_student_without_labels(unlabelled_root, tmp_path):
    from wspct3d_tf.training.pipeline import teacher_targets_path
    from wspct3d_tf.training.student_trainer import train_student

    cfg = _small_cfg(unlabelled_root)
    cache = tmp_path / "cache"
    ids = prepare_cache(unlabelled_root, cache, cfg, modes=("train",))
    run = tmp_path / "run"
    result = train_student(cfg, run, teacher=_saturated_teacher(), cache_dir=cache, steps=4,
                           student=tiny_student((64, 512, 5)), verbose=0)
    assert not (unlabelled_root / "training" / "label_2").exists()
    assert result.steps == 4
    assert (run / "config.yaml").is_file() and (run / "training_log.csv").is_file()
    assert (run / "checkpoints" / "last.weights.h5").is_file()
    assert np.isfinite(result.history["loss"]).all()
    with np.load(teacher_targets_path(cache, "upm", ids[0])) as z:  # teacher scored once, cached
        s = z["teacher_score"]
        assert s.shape[0] <= cfg.distill.max_anchors and ((s > 0.7).any() or (s < 0.4).any())
    student = keras.saving.load_model(result.student_path, safe_mode=True, compile=False)
    assert set(student.output) >= {"class_prob", "rotation_prob", "rotation", "mask_prob"}


def test_cli_train_student_without_labels(unlabelled_root, tmp_path):
    """The CLI on a missing cache fails with a clear error naming the folder, not a traceback."""
    from wspct3d_tf.cli.train_student import main

    rc = main(["--config", "variant4", "--data-root", str(unlabelled_root), "--cache-dir", str(tmp_path / "nope"),
               "--steps", "1", "--out", str(tmp_path / "run")])
    assert rc == 1


@pytest.mark.parametrize("schedule", ["exponential", "cosine"])
def test_train_student_resumes_after_a_kill(unlabelled_root, tmp_path, schedule):
    from wspct3d_tf.training.student_trainer import train_student

    cfg = _small_cfg(unlabelled_root)
    cfg.distill.decay_steps = 2  # the LR moves, so a reset schedule would show
    cfg.distill.lr_schedule = schedule  # cosine: over the run's 6 steps, not distill.steps
    cache = tmp_path / "cache"
    prepare_cache(unlabelled_root, cache, cfg, modes=("train",))
    teacher = _saturated_teacher()
    run = tmp_path / "run"
    kw = dict(teacher=teacher, cache_dir=cache, steps=6, verbose=0)
    with pytest.raises(RuntimeError, match="killed"):
        train_student(cfg, run, student=tiny_student((64, 512, 5)), extra_callbacks=[KillAtStep(3)], **kw)
    assert (run / "backup").is_dir()
    result = train_student(cfg, run, student=tiny_student((64, 512, 5)), **kw)
    assert result.steps == 6  # resumed at the epoch-1 backup (step 2), not from 0 (would be 6 too, but:)
    lr = result.history["learning_rate"]
    assert len(lr) == 2  # only epochs 2 and 3 ran in the resumed call
    if schedule == "exponential":
        assert lr[-1] == pytest.approx(1e-4 * 0.2 ** 3)  # step 6 // 2 = 3 decays
    else:
        assert lr[0] == pytest.approx(1e-4 * 0.25) and lr[-1] == pytest.approx(0.0, abs=1e-12)  # steps 4 and 6 of 6
    assert not (run / "backup").exists()  # removed after a finished run


@pytest.mark.large
def test_uvpm_and_student_without_labels(unlabelled_root, tmp_path):
    """Variant 5's path: UVPM trained (stand-alone pseudo targets), its proposals cached, student distilled."""
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.proposals.uvpm_module import make_uvpm_proposer
    from wspct3d_tf.training.pipeline import cache_proposals
    from wspct3d_tf.training.student_trainer import train_student
    from wspct3d_tf.training.uvpm_trainer import train_uvpm

    cfg = _small_cfg(unlabelled_root)
    cfg.student.proposals = "uvpm"
    u = cfg.uvpm
    u.num_input_points, u.sa_npoints, u.num_seeds = 256, [128, 128, 64, 32], 128
    u.num_clusters, u.epochs, u.batch_size = 16, 1, 1
    cache = tmp_path / "cache"
    prepare_cache(unlabelled_root, cache, cfg, modes=("train",))
    res = train_uvpm(cfg, unlabelled_root, tmp_path / "uvpm", split="train", verbose=0)
    proposer = make_uvpm_proposer(res["model_path"], cfg)
    ds = KittiDataset(unlabelled_root, split="train")
    assert cache_proposals(ds, cfg, cache, proposer, "uvpm", modes=("train",), show_progress=False) == len(ds)
    result = train_student(cfg, tmp_path / "run", teacher=_saturated_teacher(), cache_dir=cache, steps=2,
                           student=tiny_student((64, 512, 5)), verbose=0)
    assert result.steps == 2 and np.isfinite(result.history["loss"]).all()

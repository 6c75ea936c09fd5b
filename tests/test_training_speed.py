"""Speed options of the student's training: precision policies, XLA, steps per execution,
no retracing, and the memory / TFRecord input pipelines (training/precision.py,
training/train_cache.py)."""

from __future__ import annotations

import keras
import numpy as np
import pytest
import tensorflow as tf

from distill_stubs import synthetic_batch, tiny_student
from wspct3d_tf.config import Config
from wspct3d_tf.errors import ConfigError
from wspct3d_tf.models.factory import build_student, variant_student_config
from wspct3d_tf.training.distill_model import DistillationModel
from wspct3d_tf.training.precision import compile_distillation, student_policy

MAP = (8, 64, 5)


def _cfg(**perf) -> Config:
    cfg = Config()
    cfg.distill.num_positives = cfg.distill.num_negatives = 4
    for k, v in perf.items():
        setattr(cfg.performance, k, v)
    return cfg


def _student(precision="float32", variant=0, crop_impl="crop_and_resize"):
    # Variant 0 (VS3D's student): the real layers (Conv2DBlock, RoIAlign, float32 heads), no
    # dropout, a few hundred thousand weights; the ResNet variants share those layers.
    sc = variant_student_config(variant, crop_size=32, sa_grid=8, mask_size=8, sa_channels=16, fc_units=16,
                                map_filters=[8, 8], crop_impl=crop_impl)
    with student_policy(precision):
        return build_student(sc, MAP)


@pytest.fixture(scope="module")
def fixed_batch():
    b = synthetic_batch(np.random.default_rng(3), frames=1, anchors=12, map_shape=MAP)
    return {k: tf.constant(v) for k, v in b.items()}


@pytest.fixture(scope="module")
def reference():
    """float32 student and its loss terms on the fixed batch (inference mode: no dropout)."""
    return _student("float32")


def _train_calls(model, batch, calls=1):
    """`calls` calls of the compiled train function on a repeated batch; the last logs."""
    model.make_train_function()
    fn = model.train_function
    it = iter(tf.data.Dataset.from_tensors(batch).repeat())
    for _ in range(calls):
        logs = fn(it)
    return logs


def _losses(student, cfg, batch):
    model = DistillationModel.from_cfg(student, cfg)
    compile_distillation(model, cfg)
    terms = model.compute_losses(batch, training=False)
    return model, {k: float(v) for k, v in terms.items()}


@pytest.mark.parametrize("precision,rtol", [("mixed_float16", 2e-2), ("mixed_bfloat16", 5e-2)])
def test_mixed_precision_loss_matches_float32(precision, rtol, fixed_batch, reference):
    cfg = _cfg(precision=precision)
    ref_model, ref = _losses(reference, _cfg(), fixed_batch)
    student = _student(precision)
    student.set_weights(reference.get_weights())
    assert student.dtype_policy.name == precision
    assert keras.config.dtype_policy().name == "float32"  # the policy does not leak
    model, got = _losses(student, cfg, fixed_batch)
    out = student({"xyz_map": fixed_batch["xyz_map"], "boxes": fixed_batch["map_boxes"][0],
                   "box_indices": tf.zeros([12], tf.int32), "bottom_centers": fixed_batch["bottom_centers"][0]})
    assert all(v.dtype == "float32" for v in out.values())  # heads in float32
    for k in ("class_loss", "rotation_loss", "mask_loss", "loss"):
        assert got[k] == pytest.approx(ref[k], rel=rtol), k
    assert isinstance(model.optimizer, keras.optimizers.LossScaleOptimizer) == (precision == "mixed_float16")
    logs = _train_calls(model, fixed_batch)
    assert np.isfinite(float(logs["loss"]))
    assert int(model.optimizer.iterations.numpy()) == 1


def test_xla_train_step_matches_graph_mode(fixed_batch, reference):
    weights = reference.get_weights()
    losses = {}
    for jit in (False, True):
        student = _student(crop_impl="gather" if jit else "crop_and_resize")  # resolve_for_xla's choice
        student.set_weights(weights)
        cfg = _cfg(jit_compile=jit)
        cfg.distill.student_batch = "fixed"  # resolve_for_xla's under XLA; graph mode the same, to compare
        model = DistillationModel.from_cfg(student, cfg)
        compile_distillation(model, cfg)
        assert model.jit_compile is jit
        logs = _train_calls(model, fixed_batch)
        losses[jit] = float(logs["loss"])  # loss before the first update: same weights, same sample
    # XLA fuses and reorders float32 reductions (batch-norm statistics in training mode): ~1e-3 apart
    assert losses[True] == pytest.approx(losses[False], rel=5e-3)


def test_steps_per_execution_equals_single_steps(fixed_batch):
    # Variant 0 has no dropout: two runs from the same weights are deterministic.
    ref = _student()
    weights = ref.get_weights()
    finals = {}
    for spe, calls in ((1, 2), (2, 1)):
        student = _student()
        student.set_weights(weights)
        cfg = _cfg(steps_per_execution=spe)
        model = DistillationModel.from_cfg(student, cfg)
        compile_distillation(model, cfg)
        _train_calls(model, fixed_batch, calls)
        assert int(model.optimizer.iterations.numpy()) == 2
        finals[spe] = student.get_weights()
    for a, b in zip(finals[1], finals[2]):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_bad_performance_values_are_rejected():
    cfg = _cfg(steps_per_execution=0)
    model = DistillationModel.from_cfg(tiny_student(MAP), cfg)
    with pytest.raises(ConfigError, match="steps_per_execution"):
        compile_distillation(model, cfg)
    with pytest.raises(ConfigError, match="precision"):
        with student_policy("float8"):
            pass
    from wspct3d_tf.config import load_config

    with pytest.raises(ConfigError, match="train_cache"):
        load_config(None, {"performance.train_cache": "disk"})


class _CountingModel(DistillationModel):
    """Counts how often `train_step`'s Python body runs: once per trace in graph mode."""

    traces = 0

    def train_step(self, data):
        type(self).traces += 1
        return super().train_step(data)


def _frames_with_proposal_counts(counts, anchors=16):
    """Per-frame examples with `counts[i]` real anchors (the rest padding), stacked for memory_dataset."""
    rng = np.random.default_rng(0)
    frames = []
    for n in counts:
        ex = {k: v[0] for k, v in synthetic_batch(rng, frames=1, anchors=anchors, map_shape=MAP).items()}
        ex["valid"] = (np.arange(anchors) < n).astype(np.float32)
        for k in ("map_boxes", "bottom_centers", "boxes", "teacher_score", "teacher_viewpoint"):
            ex[k][n:] = 0
        frames.append(ex)
    return frames


def test_train_step_never_retraces_across_steps_and_proposal_counts():
    from wspct3d_tf.training.pipeline import example_signature
    from wspct3d_tf.training.train_cache import memory_dataset, stack_examples

    cfg = _cfg()
    cfg.distill.max_anchors = 16
    cfg.distill.batch_frames = 1
    cfg.xyz_map.height, cfg.xyz_map.width = MAP[0], MAP[1]
    counts = [3, 16, 7, 0, 11]
    ds = memory_dataset(stack_examples(_frames_with_proposal_counts(counts), example_signature(cfg)), cfg)
    _CountingModel.traces = 0
    model = _CountingModel.from_cfg(tiny_student(MAP), cfg)
    compile_distillation(model, cfg)
    seen = set()
    for batch in ds.take(10):  # every frame (hence every proposal count) at least once
        seen.add(int(batch["valid"].numpy().sum()))
    assert seen == set(counts)
    hist = model.fit(ds, steps_per_epoch=5, epochs=2, verbose=0)
    assert int(model.optimizer.iterations.numpy()) == 10
    assert np.all(np.isfinite(hist.history["loss"]))
    assert _CountingModel.traces == 1


def test_tfrecord_cache_round_trip_matches_memory_pipeline(tmp_path):
    from wspct3d_tf.training.pipeline import example_signature
    from wspct3d_tf.training.train_cache import (
        memory_dataset,
        read_format,
        stack_examples,
        tfrecord_dataset,
        write_tfrecord_cache,
    )

    cfg = _cfg()
    cfg.distill.max_anchors = 16
    cfg.distill.batch_frames = 2
    cfg.distill.shuffle_buffer = 1  # no shuffle: record order is the shards' interleave order
    cfg.xyz_map.height, cfg.xyz_map.width = MAP[0], MAP[1]
    sig = example_signature(cfg)
    frames = _frames_with_proposal_counts([3, 16, 7, 1, 11, 5])
    ids = [f"{i:06d}" for i in range(len(frames))]
    out = write_tfrecord_cache(frames, ids, sig, tmp_path / "tfr", shards=2, fingerprint="abc")
    meta = read_format(out)
    assert meta["fingerprint"] == "abc" and meta["fields"]["map_boxes"] == [16, 4]
    # Round-robin shards read one record from each in turn: frames 0, 1, 2, ... again.
    assert meta["frames"] == ["000000", "000002", "000004", "000001", "000003", "000005"]
    ds = tfrecord_dataset(out, cfg, repeat=False)
    assert all(s.shape.is_fully_defined() for s in ds.element_spec.values())
    got = list(ds)
    assert len(got) == 3
    want = list(memory_dataset(stack_examples(frames, sig), cfg, repeat=False))
    for g, w in zip(got, want):
        for k in sig:
            np.testing.assert_array_equal(g[k].numpy(), w[k].numpy(), err_msg=k)
    assert not (tmp_path / "tfr.partial").exists()


def test_cached_train_dataset_modes_agree(tmp_path, synthetic_root):
    """The prepared-cache pipelines ("files", "memory", "tfrecord") give the same batches."""
    from test_distill import _fake_cache

    from distill_stubs import tiny_teacher
    from wspct3d_tf.training.pipeline import precompute_teacher_targets
    from wspct3d_tf.training.train_cache import make_cached_train_dataset, tfrecord_dir

    ds, cache = _fake_cache(tmp_path, synthetic_root, [0.95, 0.99, 0.91, 0.93])
    cfg = Config()
    cfg.distill.train_anchors = "proposals"  # the fake cache holds proposals, not maps with anchors
    cfg.distill.max_anchors = 6
    cfg.distill.batch_frames = 1
    precompute_teacher_targets(tiny_teacher(8), ds, cache, cfg, "upm", show_progress=False)
    batches = {}
    for mode in ("files", "memory", "tfrecord"):
        cfg.performance.train_cache = mode
        data = make_cached_train_dataset(cfg, ds, cache, "upm")
        batches[mode] = [b for b in data.take(4)]
    assert (tfrecord_dir(cache, "upm") / "format.json").is_file()
    for mode in ("memory", "tfrecord"):
        for a, b in zip(batches["files"], batches[mode]):
            for k in a:
                np.testing.assert_allclose(a[k].numpy(), b[k].numpy(), err_msg=f"{mode} {k}")


def test_nearest_crop_matches_crop_and_resize_nearest():
    from wspct3d_tf.models.student_layers import nearest_crop

    rng = np.random.default_rng(1)
    feats = tf.constant(rng.normal(size=(2, 7, 11, 3)).astype(np.float32))
    boxes = tf.constant([[0.1, 0.2, 0.6, 0.9], [-0.2, 0.0, 0.5, 1.3], [0.25, 0.25, 0.75, 0.75]], tf.float32)
    idx = tf.constant([0, 1, 1], tf.int32)
    for m in (1, 4, 5):
        want = tf.image.crop_and_resize(feats, boxes, idx, [m, m], method="nearest").numpy()
        np.testing.assert_array_equal(nearest_crop(feats, boxes, idx, m).numpy(), want)

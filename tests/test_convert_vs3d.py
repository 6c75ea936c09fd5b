"""VS3D TF1 teacher checkpoint -> Keras: a TF1 Saver checkpoint with VS3D's names converts exactly."""

from __future__ import annotations

import keras
import numpy as np
import pytest
import tensorflow as tf

from wspct3d_tf.errors import CheckpointError
from wspct3d_tf.models.teacher_vs3d import (build_vs3d_teacher, convert_vs3d_checkpoint, load_vs3d_checkpoint,
                                            vs3d_variable_map)

CROP = 32


def write_tf1_checkpoint(prefix, values: dict) -> str:
    """Save {name: array} with tf.compat.v1.train.Saver in a TF1 graph (VS3D's format)."""
    graph = tf.Graph()
    with graph.as_default():
        for name, v in values.items():
            tf.compat.v1.Variable(np.asarray(v), name=name)
        saver = tf.compat.v1.train.Saver()
        with tf.compat.v1.Session(graph=graph) as sess:
            sess.run(tf.compat.v1.global_variables_initializer())
            return saver.save(sess, str(prefix))


@pytest.fixture(scope="module")
def source():
    keras.utils.set_random_seed(3)
    model = build_vs3d_teacher(CROP)
    # Non-trivial batch-norm parameters, so a bta/gma mix-up would show.
    rng = np.random.default_rng(0)
    for layer in model.layers:
        if layer.name.endswith("_bn"):
            layer.beta.assign(rng.normal(0, 0.1, layer.beta.shape).astype(np.float32))
            layer.gamma.assign(rng.uniform(0.5, 1.5, layer.gamma.shape).astype(np.float32))
    values = {name: var.numpy() for name, var in vs3d_variable_map(model).items()}
    return model, values


def test_mapping_covers_every_weight(source):
    model, values = source
    assert len(values) == 12 * 4 + 9 * 2 == len(model.weights)
    assert "backbone/conv1_1/conv2d/kernel" in values and values["backbone/conv1_1/conv2d/kernel"].shape == (3, 3, 1, 32)
    assert values["backbone/fc7_3/fully_connected/weights"].shape == (256, 2)
    assert values["backbone/fc6_3/fully_connected/biases"].shape == (16,)


def test_convert_gives_identical_outputs(source, tmp_path):
    model, values = source
    extra = {"backbone/conv1_1/conv2d/kernel/Adam": np.zeros((3, 3, 1, 32), np.float32),
             "beta1_power": np.float32(0.9), "global_step": np.int64(5)}  # training state: ignored
    prefix = write_tf1_checkpoint(tmp_path / "iter_000100", {**values, **extra})
    listed = {n for n, _ in tf.train.list_variables(prefix)}
    assert "backbone/conv1_1/bta" in listed and "backbone/fc7_1/fully_connected/weights" in listed
    out = tmp_path / "vs3d_teacher.keras"
    converted = convert_vs3d_checkpoint(prefix, out, crop_size=CROP)
    x = np.random.default_rng(1).uniform(0, 255, (4, CROP, CROP, 3)).astype(np.float32)
    want = model(x)
    for m in (converted, keras.saving.load_model(out, safe_mode=True)):
        got = m(x)
        for k in want:
            np.testing.assert_array_equal(got[k].numpy(), want[k].numpy())


def test_unknown_and_missing_variables(source, tmp_path):
    _, values = source
    bad = dict(values)
    del bad["backbone/conv3_2/gma"]
    bad["backbone/conv9_9/conv2d/kernel"] = np.zeros((3, 3, 1, 1), np.float32)
    prefix = write_tf1_checkpoint(tmp_path / "bad", bad)
    with pytest.raises(CheckpointError) as e:
        load_vs3d_checkpoint(build_vs3d_teacher(CROP), prefix)
    msg = str(e.value)
    assert "unknown" in msg and "backbone/conv9_9/conv2d/kernel" in msg
    assert "missing" in msg and "backbone/conv3_2/gma" in msg


def test_shape_mismatch_names_variable(source, tmp_path):
    _, values = source
    prefix = write_tf1_checkpoint(tmp_path / "ck", values)
    with pytest.raises(CheckpointError, match=r"backbone/fc6_1/fully_connected/weights has shape \[512, 512\]"):
        load_vs3d_checkpoint(build_vs3d_teacher(64), prefix)  # 64 crops flatten to 2048, not 512


def test_unreadable_checkpoint(tmp_path):
    with pytest.raises(CheckpointError, match="nothing_here"):
        convert_vs3d_checkpoint(tmp_path / "nothing_here", crop_size=CROP)


def test_cli_converts_and_reports_errors(source, tmp_path, capsys):
    from wspct3d_tf.cli.convert_vs3d_checkpoint import main

    _, values = source
    prefix = write_tf1_checkpoint(tmp_path / "ck", values)
    out = tmp_path / "t.keras"
    assert main([prefix, "--out", str(out), "--crop-size", str(CROP)]) == 0
    assert out.is_file()
    assert main([prefix, "--out", str(tmp_path / "u.keras")]) == 1  # default 64 crop: shape mismatch
    assert "fc6_1" in capsys.readouterr().err

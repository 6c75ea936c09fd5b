"""Student export: `tools/export.py --checkpoint C --out DIR` round trip and bad checkpoints."""

from __future__ import annotations

import keras
import numpy as np
import pytest
import tensorflow as tf

from wspct3d_tf.cli.export import main as export_main
from wspct3d_tf.errors import CheckpointError
from wspct3d_tf.models.factory import benchmark_inputs, build_student, variant_student_config
from wspct3d_tf.models.student import OUTPUT_NAMES
from wspct3d_tf.models.student_export import export_student, load_student_checkpoint

MAP_SHAPE = (16, 64, 5)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    keras.utils.set_random_seed(0)
    model = build_student(variant_student_config(0, mask_size=16, fc_units=32), MAP_SHAPE)
    path = tmp_path_factory.mktemp("ckpt") / "student.keras"
    model.save(path)
    return path, model


def test_cli_export_round_trip(checkpoint, tmp_path, capsys):
    path, model = checkpoint
    out_dir = tmp_path / "export"
    assert export_main(["--checkpoint", str(path), "--out", str(out_dir)]) == 0
    assert (out_dir / "student.keras").is_file() and (out_dir / "saved_model" / "saved_model.pb").is_file()
    assert "saved_model" in capsys.readouterr().out
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # temp folder cleaned up

    served = tf.saved_model.load(str(out_dir / "saved_model"))
    reloaded = keras.saving.load_model(out_dir / "student.keras", safe_mode=True)
    for n in (3, 7):  # the proposal dimension is free in the signature
        inp = benchmark_inputs(n, MAP_SHAPE, frames=2, seed=n)
        ref = model(inp, training=False)
        got = served.serve(**{k: tf.constant(v) for k, v in inp.items()})
        again = reloaded(inp, training=False)
        for k in OUTPUT_NAMES:
            np.testing.assert_allclose(np.asarray(got[k]), np.asarray(ref[k]), atol=1e-5, rtol=1e-5)
            np.testing.assert_allclose(np.asarray(again[k]), np.asarray(ref[k]), atol=1e-5, rtol=1e-5)
    sig = served.signatures["serve"].structured_input_signature[1]
    assert sig["xyz_map"].shape.as_list() == [None, 16, 64, 5]
    assert sig["box_indices"].dtype == tf.int32 and sig["boxes"].shape.as_list() == [None, 4]

    # a second export into the same folder replaces the files and keeps unrelated ones
    (out_dir / "notes.txt").write_text("keep me")
    export_student(model, out_dir)
    assert (out_dir / "notes.txt").read_text() == "keep me"
    assert not [p for p in out_dir.iterdir() if p.name.startswith(".")]


def test_tflite_export_matches_keras(checkpoint, tmp_path):
    _, model = checkpoint
    result = export_student(model, tmp_path / "e", tflite=True)
    assert result["tflite_error"] is None and result["tflite"].is_file()
    assert not [p for p in (tmp_path / "e").iterdir() if p.name.startswith(".")]  # staging removed
    runner = tf.lite.Interpreter(model_path=str(result["tflite"])).get_signature_runner("serve")
    inp = benchmark_inputs(5, MAP_SHAPE, frames=2, seed=3)
    got, ref = runner(**inp), model(inp, training=False)
    for k in OUTPUT_NAMES:
        np.testing.assert_allclose(got[k], np.asarray(ref[k]), atol=1e-4, rtol=1e-4)


def test_bad_checkpoints_raise_and_write_nothing(tmp_path, checkpoint, capsys):
    out_dir = tmp_path / "out"
    with pytest.raises(CheckpointError, match="not found"):
        load_student_checkpoint(tmp_path / "missing.keras")
    corrupt = tmp_path / "corrupt.keras"
    corrupt.write_bytes(b"this is not a zip archive")
    with pytest.raises(CheckpointError, match="corrupt.keras"):
        load_student_checkpoint(corrupt)
    truncated = tmp_path / "truncated.keras"
    truncated.write_bytes(checkpoint[0].read_bytes()[:5000])
    with pytest.raises(CheckpointError, match="truncated.keras"):
        load_student_checkpoint(truncated)
    assert export_main(["--checkpoint", str(corrupt), "--out", str(out_dir)]) == 1
    assert "corrupt.keras" in capsys.readouterr().err
    assert not out_dir.exists()

    other = keras.Sequential([keras.Input((3,)), keras.layers.Dense(2)])
    other_path = tmp_path / "other.keras"
    other.save(other_path)
    with pytest.raises(CheckpointError, match="not a student"):
        load_student_checkpoint(other_path)


@pytest.mark.parametrize("extras", [("proposal_axes",), ("direction_cues",), ("proposal_axes", "direction_cues")])
def test_a_student_with_extra_inputs_exports_them(tmp_path, extras):
    """A `crop_frame: proposal` and / or `direction_cue` student (ours) exports a `serve` endpoint that also
    takes `proposal_axes` / `direction_cues` by name and answers as the Keras model does, the inputs reaching
    the outputs."""
    from wspct3d_tf.config import load_config
    from wspct3d_tf.models.student import CUE_SIZE

    cfg = load_config("variant4", {"student.crop_size": 32, "student.sa_grid": 8, "student.mask_size": 4,
                                   "student.sa_channels": 8, "student.fc_units": 16, "student.map_filters": [8, 8],
                                   "student.crop_frame": "proposal" if "proposal_axes" in extras else "velodyne",
                                   "student.direction_cue": "direction_cues" in extras, "student.proposal_axis": "geometric"})
    keras.utils.set_random_seed(0)
    model = build_student(cfg.student, MAP_SHAPE)
    path = tmp_path / "student.keras"
    model.save(path)
    assert export_main(["--checkpoint", str(path), "--out", str(tmp_path / "export")]) == 0
    served = tf.saved_model.load(str(tmp_path / "export" / "saved_model"))
    sig = served.signatures["serve"].structured_input_signature[1]
    assert set(sig) == {"xyz_map", "boxes", "box_indices", "bottom_centers", *extras}
    inp = benchmark_inputs(5, MAP_SHAPE, frames=2, seed=4)
    if "proposal_axes" in extras:
        assert sig["proposal_axes"].shape.as_list() == [None]
        inp["proposal_axes"] = np.linspace(-3, 3, 5).astype(np.float32)
    if "direction_cues" in extras:
        assert sig["direction_cues"].shape.as_list() == [None, CUE_SIZE]
        inp["direction_cues"] = np.random.default_rng(0).normal(size=(5, CUE_SIZE)).astype(np.float32)
    ref = model(inp, training=False)
    got = served.serve(**{k: tf.constant(v) for k, v in inp.items()})
    for k in OUTPUT_NAMES:
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(ref[k]), atol=1e-5, rtol=1e-5)
    for name, out in (("proposal_axes", "rotation_logits"), ("direction_cues", "class_logits")):
        if name in extras:  # (logits: an untrained head's softmax may saturate)
            other = served.serve(**{k: tf.constant(v + 1.0 if k == name else v) for k, v in inp.items()})
            assert np.abs(np.asarray(other[out]) - np.asarray(ref[out])).max() > 1e-4, name

"""Export a trained student: `.keras` + TF SavedModel with a fixed serving signature (DESIGN.md 1.7).

    DIR/student.keras       the Keras model (loads with safe_mode=True)
    DIR/saved_model/        `tf.saved_model.load(...).serve(xyz_map, boxes, box_indices,
                            bottom_centers)` -> the student's output dict
    DIR/student.tflite      only with `tflite=True`: builtin TFLite ops only, from a copy
                            of the model whose crops use gathers instead of CropAndResize

Serving signature (the batch dimensions are free; H, W, C are the model's):
    xyz_map [None, H, W, C] float32, boxes [None, 4] float32,
    box_indices [None] int32, bottom_centers [None, 3] float32; a student with
    `crop_frame: proposal` also takes proposal_axes [None] float32 (the proposals' geometric
    axes as camera rotation_y, `proposals.rotation.proposal_axes`); one with `direction_cue` also
    direction_cues [None, 28] float32 (`proposals.direction_cue.proposal_cues`).

Everything is written into a temporary folder next to DIR first and moved into
place only once complete, so a failed export leaves DIR as it was.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

import keras

from wspct3d_tf.errors import CheckpointError
from wspct3d_tf.models.student import (AXES_INPUT, CUE_INPUT, CUE_SIZE, INPUT_NAMES, student_feed,
                                       takes_direction_cues, takes_proposal_axes)

KERAS_NAME = "student.keras"
SAVED_MODEL_NAME = "saved_model"
TFLITE_NAME = "student.tflite"


def _register_custom_objects() -> None:
    """Import the modules whose registered classes a student `.keras` file names."""
    import wspct3d_tf.models.resnet  # noqa: F401
    import wspct3d_tf.models.student  # noqa: F401
    import wspct3d_tf.models.student_layers  # noqa: F401
    import wspct3d_tf.models.student_vs3d  # noqa: F401


def load_student_checkpoint(path: str | os.PathLike) -> keras.Model:
    """Load a student `.keras` file with `safe_mode=True`.

    Raises:
        CheckpointError: the file is missing, not a `.keras` archive, corrupt, or not a
            student (lacks the named inputs of `wspct3d_tf.models.student`).
    """
    from wspct3d_tf.models.loading import load_model_file, model_input_names

    path = Path(path)
    _register_custom_objects()
    model = load_model_file(path, "student", compile=True)
    names = model_input_names(model)
    if set(names) - {AXES_INPUT, CUE_INPUT} != set(INPUT_NAMES):
        raise CheckpointError(f"{path}: not a student model (inputs: {names or type(model).__name__}); expected "
                              f"named inputs {list(INPUT_NAMES)}")
    return model


def serving_signature(model: keras.Model) -> list:
    """[xyz_map, boxes, box_indices, bottom_centers] `tf.TensorSpec`s for `model`, then
    `proposal_axes` / `direction_cues` for a student that takes them (`crop_frame: proposal`,
    `direction_cue`)."""
    import tensorflow as tf

    h, w, c = model.input["xyz_map"].shape[1:]
    specs = [
        tf.TensorSpec([None, h, w, c], tf.float32, name="xyz_map"),
        tf.TensorSpec([None, 4], tf.float32, name="boxes"),
        tf.TensorSpec([None], tf.int32, name="box_indices"),
        tf.TensorSpec([None, 3], tf.float32, name="bottom_centers"),
    ]
    if takes_proposal_axes(model):
        specs.append(tf.TensorSpec([None], tf.float32, name=AXES_INPUT))
    if takes_direction_cues(model):
        specs.append(tf.TensorSpec([None, CUE_SIZE], tf.float32, name=CUE_INPUT))
    return specs


def write_saved_model(model: keras.Model, path: str | os.PathLike) -> None:
    """SavedModel with one endpoint, `serve`, taking the student's inputs by name (inference mode)."""
    archive = keras.export.ExportArchive()
    archive.track(model)

    extra = [n for n in (AXES_INPUT, CUE_INPUT) if n in model.input]  # serving_signature's order

    # one function per input set: the SavedModel signature names its arguments
    if extra == [AXES_INPUT, CUE_INPUT]:
        def serve(xyz_map, boxes, box_indices, bottom_centers, proposal_axes, direction_cues):
            return model(student_feed(model, xyz_map, boxes, box_indices, bottom_centers, proposal_axes,
                                      direction_cues), training=False)
    elif extra == [AXES_INPUT]:
        def serve(xyz_map, boxes, box_indices, bottom_centers, proposal_axes):
            return model(student_feed(model, xyz_map, boxes, box_indices, bottom_centers, proposal_axes),
                         training=False)
    elif extra == [CUE_INPUT]:
        def serve(xyz_map, boxes, box_indices, bottom_centers, direction_cues):
            return model(student_feed(model, xyz_map, boxes, box_indices, bottom_centers,
                                      direction_cues=direction_cues), training=False)
    else:
        def serve(xyz_map, boxes, box_indices, bottom_centers):
            return model(student_feed(model, xyz_map, boxes, box_indices, bottom_centers), training=False)

    archive.add_endpoint("serve", serve, input_signature=serving_signature(model))
    archive.write_out(str(path), verbose=False)


def tflite_compatible_copy(model: keras.Model) -> keras.Model:
    """The same student with `crop_impl="gather"` (no CropAndResize op) and the same weights.

    The crop layers hold no weights, so `set_weights` maps one to one.
    """
    config = model.get_config()
    if "crop_impl" not in config:
        raise CheckpointError(f"{type(model).__name__} has no crop_impl option; cannot make a TFLite copy")
    clone = type(model).from_config({**config, "crop_impl": "gather"})
    clone.set_weights(model.get_weights())
    return clone


def write_tflite(model: keras.Model, path: str | os.PathLike) -> None:
    """TFLite flatbuffer with builtin ops only (no Select-TF / custom ops).

    `tf.image.crop_and_resize` has no TFLite builtin, so the model is first rebuilt
    with the gather-based crop (`tflite_compatible_copy`), exported as a SavedModel
    next to `path` and converted from there. Inputs keep a free proposal dimension;
    call `interpreter.resize_tensor_input` before `allocate_tensors`.

    Raises:
        CheckpointError: the converter still needs ops TFLite has no builtin for.
    """
    import tensorflow as tf

    path = Path(path)
    staging = path.parent / f".{path.name}.saved_model"
    try:
        write_saved_model(tflite_compatible_copy(model), staging)
        converter = tf.lite.TFLiteConverter.from_saved_model(str(staging), signature_keys=["serve"])
        converter.target_spec.supported_ops = [tf.lite.OpsSet.TFLITE_BUILTINS]
        try:
            flatbuffer = converter.convert()
        except Exception as e:  # the converter raises ConverterError and friends
            first = str(e).splitlines()[0] if str(e) else ""
            raise CheckpointError(f"TFLite conversion with builtin ops only failed: {type(e).__name__}: {first}") from e
        path.write_bytes(flatbuffer)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _move_into_place(tmp_dir: Path, out_dir: Path) -> None:
    """Move every entry of `tmp_dir` into `out_dir`, replacing same-named entries atomically."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for entry in sorted(tmp_dir.iterdir()):
        target = out_dir / entry.name
        if entry.is_dir() and target.exists():
            backup = out_dir / f".{entry.name}.old-{os.getpid()}"
            os.replace(target, backup)
            os.replace(entry, target)
            shutil.rmtree(backup, ignore_errors=True)
        else:
            os.replace(entry, target)


def export_student(model: keras.Model, out_dir: str | os.PathLike, tflite: bool = False) -> dict:
    """Write `DIR/student.keras` and `DIR/saved_model/` (and optionally `DIR/student.tflite`).

    Args:
        model: a student (named inputs of `wspct3d_tf.models.student`).
        out_dir: destination folder (created; other files in it are left alone).
        tflite: also try a builtin-ops TFLite conversion. Its failure does not fail
            the export: the result's "tflite_error" says why.

    Returns:
        {"keras": path, "saved_model": path, "tflite": path or None, "tflite_error": str or None}.
    """
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    # staged inside the target itself: os.replace never crosses filesystems (a mount point as OUT)
    tmp = Path(tempfile.mkdtemp(prefix=".export-", dir=out_dir))
    result = {"keras": out_dir / KERAS_NAME, "saved_model": out_dir / SAVED_MODEL_NAME,
              "tflite": None, "tflite_error": None}
    try:
        model.save(tmp / KERAS_NAME)
        write_saved_model(model, tmp / SAVED_MODEL_NAME)
        if tflite:
            try:
                write_tflite(model, tmp / TFLITE_NAME)
                result["tflite"] = out_dir / TFLITE_NAME
            except CheckpointError as e:
                result["tflite_error"] = str(e)
        _move_into_place(tmp, out_dir)
    finally:
        with contextlib.suppress(FileNotFoundError):
            shutil.rmtree(tmp)
    return result

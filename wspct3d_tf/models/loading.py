"""Reading a saved `.keras` file: one check of the file and one error that names it.

The teacher, UVPM and student loaders each check their own contract (outputs or inputs)
after this; what they share is here, so a missing, foreign or corrupt file reads the same
whichever model it was meant to be.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import keras

from wspct3d_tf.errors import CheckpointError


def load_model_file(path: str | Path, what: str, compile: bool = False) -> keras.Model:
    """`keras.saving.load_model(path, safe_mode=True)` with the file checked first.

    Args:
        path: a `.keras` file.
        what: the model it should hold ("teacher", "UVPM", "student"), named in the errors.
        compile: passed to Keras (the loaders' callers predict or re-save; none trains the loaded graph).

    Raises:
        CheckpointError: the file is missing, is not a zip archive (a `.keras` file is one), or
            Keras cannot read it; the message names the file (Keras raises many types for a bad
            file, all of them meaning a bad checkpoint).
    """
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{what} model file not found: {p}")
    if not zipfile.is_zipfile(p):
        raise CheckpointError(f"{p}: not a .keras archive (expected a zip file saved by keras)")
    try:
        return keras.saving.load_model(str(p), safe_mode=True, compile=compile)
    except Exception as e:
        text = str(e).strip()
        first = text.splitlines()[0] if text else ""
        raise CheckpointError(f"{p}: cannot load {what} model: {type(e).__name__}: {first}") from e


def model_input_names(model: keras.Model) -> list[str]:
    """The names of a functional model's dict inputs; [] for any other model (or one never built)."""
    try:
        inputs = model.input
    except AttributeError:  # e.g. a Sequential model never called on a tensor
        return []
    return sorted(inputs) if isinstance(inputs, dict) else []

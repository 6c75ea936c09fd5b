"""VS3D's own teacher (DESIGN.md section 10), the baseline row's image network.

Layout (VS3D `teacher/model.py`), input 64 x 64::

    RGB 0..255 -> gray / max                       GrayMaxNormalize      [B, 64, 64, 1]
    conv1_1 32, conv1_2 32, pool1                  each conv: 3x3 same (FastConv2D) + BatchStatNormalization
    conv2_1 64, conv2_2 64, pool2                  (eps 0.01, "bta"/"gma") + ReLU;
    conv3_1 128, conv3_2 128, pool3                pools 2x2 stride 2 "same"
    conv4_1..conv4_3 256, pool4
    conv5_1..conv5_3 512, pool5                    -> [B, 2, 2, 512]
    heads fc6_1 512, fc6_2 256, fc6_3 16  viewpoint (rotation)
          fc7_1 512, fc7_2 256, fc7_3 2   class
          fc8_1 512, fc8_2 256, fc8_3 2   full object

Keras layer names equal VS3D's scope names (`conv1_1`, `conv1_1_bn`, `fc7_1`, ...),
which the checkpoint converter below relies on.

The convolutions are `FastConv2D`: Conv2D's maths and weights with gradients computed as
forward convolutions (ours, for speed only). The demo's 2-epoch teacher fit on 2254 crops
took 284 s with Conv2D and 158 s with FastConv2D on 2 CPU cores; the forward alone is about
15% slower, since conv and bias no longer fuse (docs/results.md, issue 13, twenty-sixth session).

VS3D checkpoint conversion (`convert_vs3d_checkpoint`, `tools/convert_vs3d_checkpoint.py`).
VS3D's released teacher is a TF1 `tf.train.Saver` checkpoint; its variables map
onto this model's layers as follows (B = block 1..5, I = conv in block, H = head
6 (viewpoint) / 7 (class) / 8 (full), K = 1..3):

| TF1 variable (VS3D)                         | Keras layer . weight     | shape              |
| ------------------------------------------- | ------------------------ | ------------------ |
| `backbone/convB_I/conv2d/kernel`            | `convB_I` . kernel       | [3, 3, Cin, Cout]  |
| `backbone/convB_I/conv2d/bias`              | `convB_I` . bias         | [Cout]             |
| `backbone/convB_I/bta`                      | `convB_I_bn` . bta (beta)  | [Cout]           |
| `backbone/convB_I/gma`                      | `convB_I_bn` . gma (gamma) | [Cout]           |
| `backbone/fcH_K/fully_connected/weights`    | `fcH_K` . kernel         | [in, out]          |
| `backbone/fcH_K/fully_connected/biases`     | `fcH_K` . bias           | [out]              |

(convB_I: conv1_1, conv1_2, conv2_1, conv2_2, conv3_1, conv3_2, conv4_1..conv4_3,
conv5_1..conv5_3; fcH_K: fc6_1..fc6_3 (512, 256, 16), fc7_1..fc7_3 (512, 256, 2),
fc8_1..fc8_3 (512, 256, 2); fcH_1's input is the flattened [S/32, S/32, 512] map,
2048 for S = 64, in the same row-major (h, w, c) order as TF1's `flatten`.)

Ignored (training state, not weights): Adam/Momentum slots (`.../Adam`, `.../Adam_1`,
`.../Momentum`), `beta1_power`, `beta2_power`, `global_step`. Any other variable,
or any expected one that is absent, is a `CheckpointError` that lists them.
"""

from __future__ import annotations

import re
from pathlib import Path

import keras
import numpy as np

from wspct3d_tf.errors import CheckpointError
from wspct3d_tf.models.fast_conv import FastConv2D
from wspct3d_tf.models.layers_common import BatchStatNormalization, GrayMaxNormalize

# (block, number of convs, filters): VS3D teacher backbone.
VS3D_BLOCKS = ((1, 2, 32), (2, 2, 64), (3, 2, 128), (4, 3, 256), (5, 3, 512))
VS3D_BN_EPSILON = 0.01   # VS3D batch_norm_layer eps
VS3D_SCOPE = "backbone"  # VS3D's outer variable scope
VS3D_HEADS = ("fc6", "fc7", "fc8")  # viewpoint (rotation), class, full object (VS3D scopes)
# Optimiser / bookkeeping variables a TF1 training checkpoint also holds.
IGNORED_VARIABLES = re.compile(r"(^|/)(Adam|Adam_\d+|Momentum|beta1_power|beta2_power|global_step)$")


def vs3d_conv_names() -> list[str]:
    """Names of the 12 conv layers, in order: conv1_1 .. conv5_3."""
    return [f"conv{b}_{i}" for b, n, _ in VS3D_BLOCKS for i in range(1, n + 1)]


def build_vs3d_teacher(crop_size: int = 64, viewpoint_bins: int = 16, dropout: float = 0.0,
                       name: str = "teacher_vs3d") -> keras.Model:
    """VS3D's teacher. Same input and output dict as `teacher.build_teacher`.

    Args:
        crop_size: input side S (VS3D: 64); S / 32 must be >= 1.
        viewpoint_bins: n rotation bins (VS3D: 16).
        dropout: after each hidden FC (VS3D: none).
        name: model name.
    """
    from wspct3d_tf.models.teacher import add_heads

    if crop_size < 32:
        raise ValueError(f"VS3D teacher needs crop_size >= 32 (five 2x2 pools), got {crop_size}")
    inputs = keras.Input((crop_size, crop_size, 3), name="image")  # [B, S, S, 3] RGB 0..255
    x = GrayMaxNormalize(name="gray_max")(inputs)  # [B, S, S, 1]
    for block, n, filters in VS3D_BLOCKS:
        for i in range(1, n + 1):
            lname = f"conv{block}_{i}"
            x = FastConv2D(filters, 3, padding="same", name=lname)(x)
            x = BatchStatNormalization(VS3D_BN_EPSILON, name=f"{lname}_bn")(x)
            x = keras.layers.ReLU(name=f"{lname}_relu")(x)
        x = keras.layers.MaxPooling2D(2, padding="same", name=f"pool{block}")(x)
    outputs = add_heads(x, viewpoint_bins, dropout)  # x: [B, S/32, S/32, 512]
    return keras.Model(inputs, outputs, name=name)


# --------------------------------------------------------------------------- checkpoint conversion

def vs3d_variable_map(model: keras.Model) -> dict:
    """TF1 variable name -> Keras variable of a VS3D teacher (the table in the module docstring)."""
    mapping = {}
    for lname in vs3d_conv_names():
        conv = model.get_layer(lname)
        bn = model.get_layer(f"{lname}_bn")
        mapping[f"{VS3D_SCOPE}/{lname}/conv2d/kernel"] = conv.kernel
        mapping[f"{VS3D_SCOPE}/{lname}/conv2d/bias"] = conv.bias
        mapping[f"{VS3D_SCOPE}/{lname}/bta"] = bn.beta
        mapping[f"{VS3D_SCOPE}/{lname}/gma"] = bn.gamma
    for head in VS3D_HEADS:
        for k in (1, 2, 3):
            dense = model.get_layer(f"{head}_{k}")
            mapping[f"{VS3D_SCOPE}/{head}_{k}/fully_connected/weights"] = dense.kernel
            mapping[f"{VS3D_SCOPE}/{head}_{k}/fully_connected/biases"] = dense.bias
    return mapping


def _list(names) -> str:
    return "\n  " + "\n  ".join(sorted(names))


def load_vs3d_checkpoint(model: keras.Model, ckpt: str | Path) -> keras.Model:
    """Assign a VS3D TF1 checkpoint's variables to a VS3D teacher (in place).

    Args:
        model: from `build_vs3d_teacher` (crop size and bins must match the checkpoint).
        ckpt: checkpoint prefix (e.g. `models/iter_160000`) or its folder.

    Raises:
        CheckpointError: unreadable checkpoint; unknown or missing variables (listed);
            a shape mismatch (names the variable and both shapes).
    """
    import tensorflow as tf

    try:
        reader = tf.train.load_checkpoint(str(ckpt))
        shapes = reader.get_variable_to_shape_map()
    except Exception as e:  # NotFoundError / DataLossError / ValueError
        raise CheckpointError(f"{ckpt}: cannot read TF checkpoint: {e}") from e
    mapping = vs3d_variable_map(model)
    present = {n for n in shapes if not IGNORED_VARIABLES.search(n)}
    unknown = present - set(mapping)
    missing = set(mapping) - present
    if unknown or missing:
        parts = []
        if unknown:
            parts.append(f"{len(unknown)} unknown variable(s):{_list(unknown)}")
        if missing:
            parts.append(f"{len(missing)} missing variable(s):{_list(missing)}")
        raise CheckpointError(f"{ckpt}: not a VS3D teacher checkpoint for this layout; " + "; ".join(parts))
    for name, var in mapping.items():
        want = tuple(var.shape)
        got = tuple(shapes[name])
        if got != want:
            raise CheckpointError(f"{ckpt}: variable {name} has shape {list(got)}, the model expects "
                                  f"{list(want)} (crop size or viewpoint bins differ?)")
    for name, var in mapping.items():
        var.assign(np.asarray(reader.get_tensor(name), dtype=np.float32))
    return model


def convert_vs3d_checkpoint(ckpt: str | Path, out: str | Path | None = None, crop_size: int = 64,
                            viewpoint_bins: int = 16) -> keras.Model:
    """Build a VS3D teacher, load a TF1 checkpoint into it, optionally save it as `.keras`.

    Args:
        ckpt: TF1 checkpoint prefix or folder.
        out: destination `.keras` (atomic write); None = do not save.
        crop_size: S of the checkpoint's teacher (VS3D: 64).
        viewpoint_bins: rotation bins (VS3D: 16).

    Returns:
        The loaded keras.Model (same input/output dict as `build_teacher`).
    """
    model = build_vs3d_teacher(crop_size, viewpoint_bins)
    load_vs3d_checkpoint(model, ckpt)
    if out is not None:
        if not str(out).endswith(".keras"):
            raise CheckpointError(f"output {out}: must end in .keras")
        from wspct3d_tf.models.teacher import atomic_save_model

        atomic_save_model(model, out)
    return model

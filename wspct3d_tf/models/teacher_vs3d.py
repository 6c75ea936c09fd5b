"""VS3D's own teacher (DESIGN.md section 10), the baseline row's image network.

Layout (VS3D `teacher/model.py`), input 64 x 64::

    RGB 0..255 -> gray / max                       GrayMaxNormalize      [B, 64, 64, 1]
    conv1_1 32, conv1_2 32, pool1                  each conv: 3x3 same + BatchStatNormalization
    conv2_1 64, conv2_2 64, pool2                  (eps 0.01, "bta"/"gma") + ReLU;
    conv3_1 128, conv3_2 128, pool3                pools 2x2 stride 2 "same"
    conv4_1..conv4_3 256, pool4
    conv5_1..conv5_3 512, pool5                    -> [B, 2, 2, 512]
    heads fc6_1 512, fc6_2 256, fc6_3 16  viewpoint (rotation)
          fc7_1 512, fc7_2 256, fc7_3 2   class
          fc8_1 512, fc8_2 256, fc8_3 2   full object

Keras layer names equal VS3D's scope names (`conv1_1`, `conv1_1_bn`, `fc7_1`, ...),
which the checkpoint converter (`wspct3d_tf.models.convert_vs3d`) relies on.
"""

from __future__ import annotations

import keras

from wspct3d_tf.models.layers_common import BatchStatNormalization, GrayMaxNormalize

# (block, number of convs, filters): VS3D teacher backbone.
VS3D_BLOCKS = ((1, 2, 32), (2, 2, 64), (3, 2, 128), (4, 3, 256), (5, 3, 512))
VS3D_BN_EPSILON = 0.01   # VS3D batch_norm_layer eps


def vs3d_conv_names() -> list[str]:
    """Names of the 13 conv layers, in order: conv1_1 .. conv5_3."""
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
            x = keras.layers.Conv2D(filters, 3, padding="same", name=lname)(x)
            x = BatchStatNormalization(VS3D_BN_EPSILON, name=f"{lname}_bn")(x)
            x = keras.layers.ReLU(name=f"{lname}_relu")(x)
        x = keras.layers.MaxPooling2D(2, padding="same", name=f"pool{block}")(x)
    outputs = add_heads(x, viewpoint_bins, dropout)  # x: [B, S/32, S/32, 512]
    return keras.Model(inputs, outputs, name=name)

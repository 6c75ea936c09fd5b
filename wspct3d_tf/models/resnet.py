"""ResNet50 / ResNet53 backbones of the student's local branch (DESIGN.md 6, paper Fig. 2 b, c).

Five stages, as `keras.applications.ResNet50` (ResNet v1): stage 1 = 7x7/2 conv,
BN, ReLU, 3x3/2 max-pool; stages 2-5 = bottleneck blocks, each stage one
`ConvBlock` (projection shortcut; stride 1 in stage 2, 2 after) followed by
`IdentityBlock`s. A 128 x 128 crop gives a (4, 4, 2048) output (stride 32).

ResNet50: blocks per stage [3, 4, 6, 3] (He et al. 2016).
ResNet53: ResNet50 plus one bottleneck identity block (3 more conv layers, the
paper's only difference between the two) in stage 4: [3, 4, 7, 3]. The paper
does not say where; stage 4 is where ResNet-101/152 add their depth, so the
extra block goes there (ours). Parameter counts for a 5-channel input are in
`resnet_param_count` and the report.
"""

from __future__ import annotations

import keras

from wspct3d_tf.models.student_layers import ConvBlock, IdentityBlock

RESNET_STAGE_BLOCKS = {
    50: (3, 4, 6, 3),   # He et al. 2016
    53: (3, 4, 7, 3),   # ResNet50 + one identity block in stage 4 (ours; see module docstring)
}
STAGE_FILTERS = ((64, 64, 256), (128, 128, 512), (256, 256, 1024), (512, 512, 2048))  # He et al. 2016
STAGE_STRIDES = (1, 2, 2, 2)  # stage 2 follows the stride-2 max-pool
STEM_FILTERS = 64             # 7x7/2 stem conv (He et al. 2016)
BN_EPSILON = 1.001e-5         # keras.applications ResNet50


@keras.saving.register_keras_serializable(package="wspct3d")
class ResNetBackbone(keras.Model):
    """Functional ResNet50/53 (KerasHub style): arguments validated, graph built, args stored.

    Input [B, H, W, C] float32 (H, W multiples of 32) -> output [B, H/32, W/32, 2048].

    Args:
        depth: 50 or 53.
        image_shape: (H, W, C) of the input crops, e.g. (128, 128, 5).
        name: model name; layer names are prefixed "conv1_*", "stage{2..5}_block{k}".

    Example:
        >>> net = ResNetBackbone(depth=50, image_shape=(128, 128, 5))
        >>> net.output_shape
        (None, 4, 4, 2048)
    """

    def __init__(self, depth: int = 50, image_shape=(128, 128, 5), name: str | None = None, **kwargs):
        depth = int(depth)
        if depth not in RESNET_STAGE_BLOCKS:
            raise ValueError(f"ResNetBackbone: depth must be one of {sorted(RESNET_STAGE_BLOCKS)}, got {depth}")
        image_shape = tuple(int(s) for s in image_shape)
        if len(image_shape) != 3 or image_shape[0] % 32 or image_shape[1] % 32:
            raise ValueError(f"ResNetBackbone: image_shape must be (H, W, C) with H, W multiples of 32, "
                             f"got {image_shape}")
        name = name or f"resnet{depth}"
        inputs = keras.Input(shape=image_shape, name=f"{name}_input")
        x = keras.layers.ZeroPadding2D(3, name="conv1_pad")(inputs)
        x = keras.layers.Conv2D(STEM_FILTERS, 7, strides=2, kernel_initializer="he_normal", name="conv1_conv")(x)
        x = keras.layers.BatchNormalization(epsilon=BN_EPSILON, name="conv1_bn")(x)
        x = keras.layers.Activation("relu", name="conv1_relu")(x)
        x = keras.layers.ZeroPadding2D(1, name="pool1_pad")(x)
        x = keras.layers.MaxPooling2D(3, strides=2, name="pool1_pool")(x)
        for stage, (blocks, filters, stride) in enumerate(
                zip(RESNET_STAGE_BLOCKS[depth], STAGE_FILTERS, STAGE_STRIDES), start=2):
            x = ConvBlock(filters, strides=stride, bn_epsilon=BN_EPSILON, name=f"stage{stage}_block1")(x)
            for k in range(2, blocks + 1):
                x = IdentityBlock(filters, bn_epsilon=BN_EPSILON, name=f"stage{stage}_block{k}")(x)
        super().__init__(inputs=inputs, outputs=x, name=name, **kwargs)
        self.depth = depth
        self.image_shape = image_shape

    def get_config(self):
        return {"depth": self.depth, "image_shape": list(self.image_shape), "name": self.name,
                "trainable": self.trainable}

    @classmethod
    def from_config(cls, config):
        return cls(**config)


def build_resnet(depth: int = 50, input_shape=(128, 128, 5), name: str | None = None) -> ResNetBackbone:
    """ResNet50 (`depth=50`) or ResNet53 (`depth=53`) backbone; see the module docstring.

    Args:
        depth: 50 or 53.
        input_shape: (H, W, C), H and W multiples of 32.
        name: model name (default "resnet50" / "resnet53").

    Returns:
        A `ResNetBackbone`: [B, H, W, C] -> [B, H/32, W/32, 2048].
    """
    return ResNetBackbone(depth=depth, image_shape=input_shape, name=name)


def count_bottleneck_blocks(model: keras.Model) -> int:
    """Number of `ConvBlock` + `IdentityBlock` layers anywhere inside `model`."""
    return sum(isinstance(layer, (ConvBlock, IdentityBlock)) for layer in _walk_layers(model))


def _walk_layers(model):
    for layer in model.layers:
        yield layer
        if isinstance(layer, keras.Model):
            yield from _walk_layers(layer)

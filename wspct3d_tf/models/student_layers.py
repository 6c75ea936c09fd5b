"""Serialisable Keras layers of the LiDAR student (DESIGN.md section 6, paper "Student network").

Every layer is registered under the package "wspct3d", stores its constructor
arguments for `get_config`, creates its sub-layers in `build` and names them
`f"{self.name}_<part>"`, so `.keras` files load with `safe_mode=True` and weight
paths stay stable. `tf` is used only for `tf.image.crop_and_resize`, which Keras
has no op for.

Box convention (RoIAlign, ProposalCrop): boxes are `tf.image.crop_and_resize`'s
normalised `(y1, x1, y2, x2)`, where 0 is the centre of the first cell and 1 the
centre of the last one (`y_pixel = y * (H - 1)`). That is what
`Proposals.map_boxes` holds.
"""

from __future__ import annotations

import math

import keras
import numpy as np
import tensorflow as tf
from keras import ops

from wspct3d_tf.config import CROP_FRAMES  # ProposalCrop: the axes of the centred x, y (student.crop_frame)
from wspct3d_tf.geometry.angles import bin_centers
from wspct3d_tf.models.fast_conv import FastConv2D

_PACKAGE = "wspct3d"

CROP_IMPLS = ("crop_and_resize", "gather")


def _gather_crop(features, boxes, box_indices, crop_size: int, extrapolation_value: float):
    """`tf.image.crop_and_resize` (bilinear) re-written with `keras.ops` gathers.

    Same sampling grid and interpolation as TF's kernel (`in_y = y1 (H-1) + i (y2-y1)
    (H-1) / (s-1)`, the box centre when s = 1); used where CropAndResize is not
    available, e.g. TFLite builtins. [B, H, W, C], [N, 4], [N] -> [N, s, s, C].
    """
    features = ops.cast(features, "float32")
    boxes = ops.cast(boxes, "float32")
    h, w, c = (int(d) for d in features.shape[1:])
    flat = ops.reshape(features, (-1, c))  # [B * H * W, C]
    steps = ops.arange(crop_size, dtype="float32")  # [s]

    def axis_coords(lo, hi, n):  # [N], [N] -> [N, s] sample positions in cells
        if crop_size == 1:
            return ops.expand_dims(0.5 * (lo + hi) * (n - 1), 1)
        return lo[:, None] * (n - 1) + steps[None, :] * ((hi - lo) * (n - 1) / (crop_size - 1))[:, None]

    ys = axis_coords(boxes[:, 0], boxes[:, 2], h)  # [N, s]
    xs = axis_coords(boxes[:, 1], boxes[:, 3], w)  # [N, s]
    y0, x0 = ops.floor(ys), ops.floor(xs)
    wy = (ys - y0)[:, :, None, None]  # [N, s, 1, 1]
    wx = (xs - x0)[:, None, :, None]  # [N, 1, s, 1]
    clip_y = lambda v: ops.cast(ops.clip(v, 0, h - 1), "int32")  # noqa: E731
    clip_x = lambda v: ops.cast(ops.clip(v, 0, w - 1), "int32")  # noqa: E731
    ya, yb, xa, xb = clip_y(y0), clip_y(y0 + 1), clip_x(x0), clip_x(x0 + 1)  # [N, s]
    base = ops.cast(box_indices, "int32")[:, None, None] * (h * w)  # [N, 1, 1]

    def at(yy, xx):  # -> [N, s, s, C]
        return ops.take(flat, base + yy[:, :, None] * w + xx[:, None, :], axis=0)

    top = at(ya, xa) + (at(ya, xb) - at(ya, xa)) * wx
    bottom = at(yb, xa) + (at(yb, xb) - at(yb, xa)) * wx
    out = top + (bottom - top) * wy  # [N, s, s, C]
    inside = ops.logical_and(
        ops.logical_and(ys >= 0, ys <= h - 1)[:, :, None],
        ops.logical_and(xs >= 0, xs <= w - 1)[:, None, :])  # [N, s, s]
    return ops.where(inside[..., None], out, ops.cast(extrapolation_value, "float32"))


def _crop_and_resize(features, boxes, box_indices, crop_size: int, extrapolation_value: float,
                     impl: str = "crop_and_resize"):
    """[B, H, W, C], [N, 4], [N] -> [N, s, s, C] bilinear crops (float32)."""
    if impl == "gather":
        return _gather_crop(features, boxes, box_indices, crop_size, extrapolation_value)
    return tf.image.crop_and_resize(
        ops.cast(features, "float32"),
        ops.cast(boxes, "float32"),
        ops.cast(box_indices, "int32"),
        (crop_size, crop_size),
        method="bilinear",
        extrapolation_value=extrapolation_value,
    )


def _check_impl(impl: str, who: str) -> str:
    if impl not in CROP_IMPLS:
        raise ValueError(f"{who}: impl must be one of {CROP_IMPLS}, got {impl!r}")
    return impl


@keras.saving.register_keras_serializable(package=_PACKAGE)
class RoIAlign(keras.layers.Layer):
    """RoIAlign as bilinear `tf.image.crop_and_resize` (DESIGN.md 6: "RoIAlign is crop_and_resize").

    Call with `[features, boxes, box_indices]`:
        features: [B, H, W, C] float feature map.
        boxes: [N, 4] normalised (y1, x1, y2, x2), see the module docstring.
        box_indices: [N] int32, the frame of the batch each box belongs to.

    Returns:
        [N, crop_size, crop_size, C] float32.

    Args:
        crop_size: output side s.
        extrapolation_value: value of samples that fall outside the map.
        impl: "crop_and_resize" (TF's kernel, default) or "gather" (the same sampling
            in `keras.ops` gathers; for TFLite, which has no CropAndResize builtin).
    """

    def __init__(self, crop_size: int = 4, extrapolation_value: float = 0.0, impl: str = "crop_and_resize",
                 **kwargs):
        super().__init__(**kwargs)
        if int(crop_size) < 1:
            raise ValueError(f"RoIAlign: crop_size must be >= 1, got {crop_size}")
        self.crop_size = int(crop_size)
        self.extrapolation_value = float(extrapolation_value)
        self.impl = _check_impl(impl, "RoIAlign")

    def call(self, inputs):
        features, boxes, box_indices = inputs
        return _crop_and_resize(features, boxes, box_indices, self.crop_size, self.extrapolation_value,
                                self.impl)

    def compute_output_shape(self, input_shape):
        feat_shape, boxes_shape, _ = input_shape
        return (boxes_shape[0], self.crop_size, self.crop_size, feat_shape[-1])

    def get_config(self):
        config = super().get_config()
        config.update(crop_size=self.crop_size, extrapolation_value=self.extrapolation_value, impl=self.impl)
        return config


@keras.saving.register_keras_serializable(package=_PACKAGE)
class ProposalCrop(keras.layers.Layer):
    """Per-proposal XYZ-map crop minus the proposal's bottom centre (VS3D, DESIGN.md 6/10).

    Subtracting the velodyne bottom centre from the x, y, z channels makes the crop
    translation invariant: a car at 10 m and one at 40 m give similar inputs.

    Call with `[xyz_map, boxes, box_indices, bottom_centers]` (frame "proposal": `proposal_axes` too):
        xyz_map: [B, H, W, C] float32 front-view map.
        boxes: [N, 4] normalised (y1, x1, y2, x2).
        box_indices: [N] int32.
        bottom_centers: [N, 3] float32 velodyne x, y, z of each proposal's bottom centre.
        proposal_axes: [N] float32 the proposal's length axis as a camera rotation_y, either sign
            (`away_heading` points it away from the sensor).

    Returns:
        [N, crop_size, crop_size, C] float32; channel `xyz_channels[k]` has
        `bottom_centers[:, k]` subtracted.

    Args:
        crop_size: output side s (paper: 128; VS3D: 32).
        xyz_channels: indices of the velodyne x, y, z channels in the map, or an
            empty tuple when the map has none (then nothing is subtracted).
        impl: "crop_and_resize" or "gather", as in `RoIAlign`.
        frame: "velodyne" (VS3D: the centred x, y stay in the sensor's axes) or "ray" (ours):
            x, y turned about z by minus the bottom centre's azimuth, so that x runs along the
            line of sight to the proposal; a car seen at the same local angle (KITTI alpha, the
            student's default target) then gives the same values at every azimuth. "proposal"
            (ours; the canonical RoI frame of PointRCNN's and PV-RCNN's second stages): x, y turned
            by minus the proposal axis's velodyne heading pointed away from the sensor, so x runs
            along the car's length, + away from the sensor, at every yaw and azimuth.
    """

    def __init__(self, crop_size: int = 128, xyz_channels=(0, 1, 2), impl: str = "crop_and_resize",
                 frame: str = "velodyne", **kwargs):
        super().__init__(**kwargs)
        self.impl = _check_impl(impl, "ProposalCrop")
        if frame not in CROP_FRAMES:
            raise ValueError(f"ProposalCrop: frame must be one of {CROP_FRAMES}, got {frame!r}")
        self.frame = frame
        xyz_channels = tuple(int(c) for c in (xyz_channels or ()))
        if xyz_channels and len(xyz_channels) != 3:
            raise ValueError(f"ProposalCrop: xyz_channels must name 3 channels or none, got {xyz_channels}")
        self.crop_size = int(crop_size)
        self.xyz_channels = xyz_channels

    def build(self, input_shape):
        channels = int(input_shape[0][-1])
        if any(c < 0 or c >= channels for c in self.xyz_channels):
            raise ValueError(f"ProposalCrop: xyz_channels {self.xyz_channels} out of range for {channels} channels")
        select = np.zeros((3, channels), np.float32)  # [3, C] one-hot: velodyne axis -> map channel
        for axis, c in enumerate(self.xyz_channels):
            select[axis, c] = 1.0
        self._select = select
        self.built = True

    def call(self, inputs):
        xyz_map, boxes, box_indices, bottom_centers = inputs[:4]
        crops = _crop_and_resize(xyz_map, boxes, box_indices, self.crop_size, 0.0, self.impl)  # [N, s, s, C]
        if not self.xyz_channels:
            return crops
        centers = ops.cast(bottom_centers, "float32")
        select = ops.convert_to_tensor(self._select)
        crops = crops - ops.matmul(centers, select)[:, None, None, :]
        if self.frame == "velodyne":
            return crops
        if self.frame == "ray":
            theta = ops.arctan2(centers[:, 1], centers[:, 0])  # [N] azimuth, + = left
        else:  # "proposal": the axis's heading, pointed away from the sensor
            theta = away_heading(inputs[4], centers)
        theta = theta[:, None, None]  # [N, 1, 1]
        c, s = ops.cos(theta), ops.sin(theta)
        x, y = ops.sum(crops * select[0], axis=-1), ops.sum(crops * select[1], axis=-1)  # [N, s, s]
        dx, dy = c * x + s * y - x, -s * x + c * y - y
        return crops + dx[..., None] * select[0] + dy[..., None] * select[1]

    def compute_output_shape(self, input_shape):
        map_shape, boxes_shape = input_shape[0], input_shape[1]
        return (boxes_shape[0], self.crop_size, self.crop_size, map_shape[-1])

    def get_config(self):
        config = super().get_config()
        config.update(crop_size=self.crop_size, xyz_channels=list(self.xyz_channels), impl=self.impl,
                      frame=self.frame)
        return config


@keras.saving.register_keras_serializable(package=_PACKAGE)
class Conv2DBlock(keras.layers.Layer):
    """Conv2D (3x3, dilation 1 by default) + normalisation + ReLU (paper's Conv2D block).

    Args:
        filters: output channels.
        kernel_size: square kernel side (paper: 3).
        strides: stride (1 in the paper's blocks; 2 where the student downsamples).
        dilation_rate: paper: 1.
        norm: "batch", "group" (VS3D's map backbone, 4 groups) or "none".
        groups: groups of the group norm.
        activation: activation after the norm ("relu"; "linear" for none).

    Input [B, H, W, Cin] -> output [B, H / strides, W / strides, filters].
    """

    def __init__(self, filters: int, kernel_size: int = 3, strides: int = 1, dilation_rate: int = 1,
                 norm: str = "batch", groups: int = 4, activation: str = "relu", **kwargs):
        super().__init__(**kwargs)
        if norm not in ("batch", "group", "none"):
            raise ValueError(f"Conv2DBlock: norm must be batch, group or none, got {norm!r}")
        self.filters = int(filters)
        self.kernel_size = int(kernel_size)
        self.strides = int(strides)
        self.dilation_rate = int(dilation_rate)
        self.norm = norm
        self.groups = int(groups)
        self.activation = activation

    def build(self, input_shape):
        self.conv = FastConv2D(  # Conv2D, cheaper CPU gradients (models/fast_conv.py)
            self.filters, self.kernel_size, strides=self.strides, padding="same",
            dilation_rate=self.dilation_rate, use_bias=self.norm == "none",
            kernel_initializer="he_normal", name=f"{self.name}_conv")
        self.conv.build(input_shape)
        out_shape = self.conv.compute_output_shape(input_shape)
        if self.norm == "batch":
            self.norm_layer = keras.layers.BatchNormalization(name=f"{self.name}_bn")
        elif self.norm == "group":
            self.norm_layer = keras.layers.GroupNormalization(groups=self.groups, name=f"{self.name}_gn")
        else:
            self.norm_layer = None
        if self.norm_layer is not None:
            self.norm_layer.build(out_shape)
        self.act = keras.layers.Activation(self.activation, name=f"{self.name}_act")
        self.built = True

    def call(self, inputs, training=None):
        x = self.conv(inputs)
        if self.norm_layer is not None:
            x = self.norm_layer(x, training=training)
        return self.act(x)

    def compute_output_shape(self, input_shape):
        b, h, w, _ = input_shape
        down = lambda n: None if n is None else math.ceil(n / self.strides)  # noqa: E731 ("same" padding)
        return (b, down(h), down(w), self.filters)

    def get_config(self):
        config = super().get_config()
        config.update(filters=self.filters, kernel_size=self.kernel_size, strides=self.strides,
                      dilation_rate=self.dilation_rate, norm=self.norm, groups=self.groups,
                      activation=self.activation)
        return config


@keras.saving.register_keras_serializable(package=_PACKAGE)
class SelfAttentionBlock(keras.layers.Layer):
    """Pre-norm transformer encoder block over the flattened spatial positions (paper Fig. 2 a).

    LayerNorm -> MultiHeadAttention (1 head, dropout 0.5) -> Dropout -> residual ->
    LayerNorm -> Conv1D 1x1 to `ffn_filters` (4) + ReLU -> Dropout -> Conv1D 1x1 back
    to C -> residual. This is the Keras "timeseries transformer" encoder whose
    hyper-parameters the paper quotes ("Conv1D kernel 4, one attention head,
    dropout 0.5"); the two Dropout layers use the same rate, as there.
    Dropout is active only with `training=True`.

    Input [B, H, W, C] (attention over the H * W positions) or [B, S, C];
    output has the input's shape.

    Args:
        num_heads: attention heads (paper: 1).
        key_dim: per-head key size; None = C (ours).
        dropout: attention and block dropout rate (paper: 0.5).
        ffn_filters: hidden width of the 1x1 Conv1D pair (paper: 4).
        epsilon: LayerNorm epsilon (Keras example: 1e-6).
    """

    def __init__(self, num_heads: int = 1, key_dim: int | None = None, dropout: float = 0.5,
                 ffn_filters: int = 4, epsilon: float = 1e-6, **kwargs):
        super().__init__(**kwargs)
        self.num_heads = int(num_heads)
        self.key_dim = None if key_dim is None else int(key_dim)
        self.dropout = float(dropout)
        self.ffn_filters = int(ffn_filters)
        self.epsilon = float(epsilon)

    def build(self, input_shape):
        if len(input_shape) not in (3, 4):
            raise ValueError(f"SelfAttentionBlock expects [B, H, W, C] or [B, S, C], got {input_shape}")
        channels = int(input_shape[-1])
        positions = int(np.prod(input_shape[1:-1]))
        seq_shape = (input_shape[0], positions, channels)
        key_dim = self.key_dim or channels
        self.norm1 = keras.layers.LayerNormalization(epsilon=self.epsilon, name=f"{self.name}_norm1")
        self.attention = keras.layers.MultiHeadAttention(
            num_heads=self.num_heads, key_dim=key_dim, dropout=self.dropout, name=f"{self.name}_attention")
        self.drop1 = keras.layers.Dropout(self.dropout, name=f"{self.name}_drop1")
        self.norm2 = keras.layers.LayerNormalization(epsilon=self.epsilon, name=f"{self.name}_norm2")
        self.ffn1 = keras.layers.Conv1D(self.ffn_filters, 1, activation="relu", name=f"{self.name}_ffn1")
        self.drop2 = keras.layers.Dropout(self.dropout, name=f"{self.name}_drop2")
        self.ffn2 = keras.layers.Conv1D(channels, 1, name=f"{self.name}_ffn2")
        self.norm1.build(seq_shape)
        self.attention.build(seq_shape, seq_shape)
        self.norm2.build(seq_shape)
        self.ffn1.build(seq_shape)
        self.ffn2.build((input_shape[0], positions, self.ffn_filters))
        self._positions = positions
        self._channels = channels
        self.built = True

    def call(self, inputs, training=None):
        in_shape = ops.shape(inputs)
        x = ops.reshape(inputs, (-1, self._positions, self._channels))  # [B, S, C]
        h = self.norm1(x)
        h = self._self_attention(h, training)  # [B, S, C]
        x = x + self.drop1(h, training=training)
        h = self.norm2(x)
        h = self.ffn1(h)  # [B, S, ffn_filters]
        h = self.drop2(h, training=training)
        x = x + self.ffn2(h)  # [B, S, C]
        return ops.reshape(x, in_shape)

    def _self_attention(self, h, training):
        """`self.attention(h, h)` computed with 2-D matmuls on the same weights.

        Why (measured, issue 15): Keras' EinsumDense projections lower to a BatchMatMul that
        broadcasts the kernel over the batch; on TF's CPU kernels their gradients (a Sum of
        B small matmuls) made the four SA blocks ~40 % of a demo-size train step. Same maths
        as `MultiHeadAttention` (query scaled by 1/sqrt(key_dim), softmax, its own dropout
        layer on the attention weights, output projection); its variables hold the weights and
        the dropout's seed state, so checkpoints are unchanged (tests/test_student_layers.py
        checks the parity).
        """
        att = self.attention
        b, s = ops.shape(h)[0], self._positions
        heads, dim = att.num_heads, att.key_dim

        def project(dense, x, width):  # [..., in] -> [B * S, width]; EinsumDense kernels flattened to 2-D
            kernel = ops.cast(ops.reshape(dense.kernel, (-1, width)), x.dtype)
            y = ops.matmul(ops.reshape(x, (-1, ops.shape(kernel)[0])), kernel)
            return y + ops.cast(ops.reshape(dense.bias, (-1,)), x.dtype) if dense.bias is not None else y

        def split(y):  # [B * S, N * D] -> [B, N, S, D]
            return ops.transpose(ops.reshape(y, (b, s, heads, dim)), (0, 2, 1, 3))

        q = split(project(att.query_dense, h, heads * dim)) * ops.cast(1.0 / math.sqrt(dim), h.dtype)
        k = split(project(att.key_dense, h, heads * dim))
        v = split(project(att.value_dense, h, heads * dim))
        scores = ops.matmul(q, ops.transpose(k, (0, 1, 3, 2)))  # [B, N, S, S]
        weights = ops.cast(ops.softmax(ops.cast(scores, "float32"), axis=-1), h.dtype)
        weights = att._dropout_layer(weights, training=training)  # MHA's own dropout (and seed state)
        ctx = ops.transpose(ops.matmul(weights, v), (0, 2, 1, 3))  # [B, S, N, D]
        out = project(att.output_dense, ctx, self._channels)  # [B * S, C]
        return ops.reshape(out, (b, s, self._channels))

    def compute_output_shape(self, input_shape):
        return tuple(input_shape)

    def get_config(self):
        config = super().get_config()
        config.update(num_heads=self.num_heads, key_dim=self.key_dim, dropout=self.dropout,
                      ffn_filters=self.ffn_filters, epsilon=self.epsilon)
        return config


class _Bottleneck(keras.layers.Layer):
    """Shared body of the ResNet bottleneck blocks: 1x1 -> 3x3 -> 1x1, BN + ReLU.

    The stride sits on the first 1x1 conv, as in `keras.applications.ResNet50`
    (ResNet v1), so its layer layout matches the reference implementation.
    """

    projection = False

    def __init__(self, filters, kernel_size: int = 3, strides: int = 1,
                 bn_epsilon: float = 1.001e-5, **kwargs):
        super().__init__(**kwargs)
        filters = tuple(int(f) for f in filters)
        if len(filters) != 3:
            raise ValueError(f"{type(self).__name__}: filters must be (f1, f2, f3), got {filters}")
        self.filters = filters
        self.kernel_size = int(kernel_size)
        self.strides = int(strides)
        self.bn_epsilon = float(bn_epsilon)  # keras.applications ResNet50 value

    def build(self, input_shape):
        f1, f2, f3 = self.filters
        n = self.name
        if not self.projection and int(input_shape[-1]) != f3:
            raise ValueError(f"{type(self).__name__} {n}: input channels {input_shape[-1]} != filters[2] {f3}; "
                             f"use ConvBlock to change the width")
        bn = lambda part: keras.layers.BatchNormalization(epsilon=self.bn_epsilon, name=f"{n}_{part}")  # noqa: E731
        conv_cls = FastConv2D  # Conv2D's maths and weights, cheaper CPU gradients (models/fast_conv.py)
        self.conv1 = conv_cls(f1, 1, strides=self.strides, kernel_initializer="he_normal", name=f"{n}_conv1")
        self.bn1 = bn("bn1")
        self.conv2 = conv_cls(f2, self.kernel_size, padding="same", kernel_initializer="he_normal",
                              name=f"{n}_conv2")
        self.bn2 = bn("bn2")
        self.conv3 = conv_cls(f3, 1, kernel_initializer="he_normal", name=f"{n}_conv3")
        self.bn3 = bn("bn3")
        shape = input_shape
        for conv, norm in ((self.conv1, self.bn1), (self.conv2, self.bn2), (self.conv3, self.bn3)):
            conv.build(shape)
            shape = conv.compute_output_shape(shape)
            norm.build(shape)
        if self.projection:
            self.shortcut_conv = conv_cls(f3, 1, strides=self.strides, kernel_initializer="he_normal",
                                          name=f"{n}_shortcut_conv")
            self.shortcut_bn = bn("shortcut_bn")
            self.shortcut_conv.build(input_shape)
            self.shortcut_bn.build(shape)
        self.built = True

    def call(self, inputs, training=None):
        x = ops.relu(self.bn1(self.conv1(inputs), training=training))
        x = ops.relu(self.bn2(self.conv2(x), training=training))
        x = self.bn3(self.conv3(x), training=training)
        shortcut = inputs
        if self.projection:
            shortcut = self.shortcut_bn(self.shortcut_conv(inputs), training=training)
        return ops.relu(x + shortcut)

    def compute_output_shape(self, input_shape):
        b, h, w, _ = input_shape
        down = lambda n: None if n is None else (n - 1) // self.strides + 1  # noqa: E731 (1x1 "valid" conv)
        return (b, down(h), down(w), self.filters[2])

    def get_config(self):
        config = super().get_config()
        config.update(filters=list(self.filters), kernel_size=self.kernel_size, strides=self.strides,
                      bn_epsilon=self.bn_epsilon)
        return config


@keras.saving.register_keras_serializable(package=_PACKAGE)
class IdentityBlock(_Bottleneck):
    """ResNet bottleneck identity block (paper Figure 2 b): 1x1, 3x3, 1x1 + identity shortcut.

    Input [B, H, W, f3] -> output [B, H, W, f3]. `strides` must stay 1.

    Args:
        filters: (f1, f2, f3), e.g. (64, 64, 256).
        kernel_size: middle conv side (3).
    """

    projection = False

    def __init__(self, filters, kernel_size: int = 3, **kwargs):
        kwargs.pop("strides", None)
        super().__init__(filters, kernel_size=kernel_size, strides=1, **kwargs)


@keras.saving.register_keras_serializable(package=_PACKAGE)
class ConvBlock(_Bottleneck):
    """ResNet bottleneck conv block (paper Figure 2 c): 1x1 (stride), 3x3, 1x1 + projection shortcut.

    Input [B, H, W, Cin] -> output [B, ceil(H / strides), ceil(W / strides), f3].

    Args:
        filters: (f1, f2, f3).
        kernel_size: middle conv side (3).
        strides: stride of the first 1x1 conv and of the shortcut (2; 1 in stage 2).
    """

    projection = True

    def __init__(self, filters, kernel_size: int = 3, strides: int = 2, **kwargs):
        super().__init__(filters, kernel_size=kernel_size, strides=strides, **kwargs)


@keras.saving.register_keras_serializable(package=_PACKAGE)
class SoftmaxChannel(keras.layers.Layer):
    """Softmax over the last axis, then one channel: [..., K] logits -> [...] probability.

    The student's class and mask heads output 2-way logits (VS3D); this layer gives
    the car / foreground probability (channel `index`).
    """

    def __init__(self, index: int = 1, **kwargs):
        super().__init__(**kwargs)
        self.index = int(index)

    def call(self, logits):
        return ops.softmax(logits, axis=-1)[..., self.index]

    def compute_output_shape(self, input_shape):
        return tuple(input_shape[:-1])

    def get_config(self):
        config = super().get_config()
        config.update(index=self.index)
        return config


ROTATION_DECODES = ("mean", "axial")


def mirror_maps(xyz_map, lateral_channel):
    """[B, H, W, C] XYZ maps seen in a mirror (the velodyne x-z plane): columns reversed, the
    lateral y channel (index `lateral_channel`, None when the map has none) negated.

    The map's column is `center_col - azimuth / h_res` with the centre column at half the width
    (`proposals.xyz_map`), so azimuth -> -azimuth reverses the columns exactly. Used by the
    distillation's `mirror_augment` and the detector's `student_flip` (ours, both).
    """
    m = ops.flip(xyz_map, axis=2)
    if lateral_channel is None:
        return m
    sign = np.ones((int(xyz_map.shape[-1]),), np.float32)
    sign[int(lateral_channel)] = -1.0
    return m * ops.convert_to_tensor(sign)


def mirror_map_boxes(map_boxes):
    """[N, 4] normalised (y1, x1, y2, x2) -> the mirror's boxes (x -> 1 - x: crop_and_resize puts
    0 and 1 at the first and last cell centres)."""
    return ops.stack([map_boxes[:, 0], 1.0 - map_boxes[:, 3], map_boxes[:, 2], 1.0 - map_boxes[:, 1]], axis=-1)


def mirror_bottom_centers(bottom_centers):
    """[N, 3] velodyne bottom centres -> the mirror's (lateral y negated)."""
    return bottom_centers * ops.convert_to_tensor([1.0, -1.0, 1.0], "float32")


def rotate_maps(xyz_map, shifts, angles, xy_channels):
    """[B, H, W, C] XYZ maps of the scene turned about the velodyne z axis by whole map columns.

    The map's column is `center_col - azimuth / h_res` (`proposals.xyz_map`), so turning the
    scene by `angles[b] = shifts[b] * h_res` (+ = to the left) moves every cell `shifts[b]`
    columns to the left: output column j holds input column j + shift, zero (an empty column)
    where that lies outside the map. Rows (elevation), range, reflectance and height do not
    change; the velodyne x, y channels (`xy_channels`, None when the map has neither) turn with
    the scene. Used by the distillation's `world_rotation` (ours).

    Args:
        xyz_map: [B, H, W, C]; shifts: [B] int32 columns; angles: [B] float32 radians.
        xy_channels: (x index, y index) in the map, or None.
    """
    w = int(xyz_map.shape[2])
    cols = ops.arange(w, dtype="int32")[None, :] + ops.cast(shifts, "int32")[:, None]  # [B, W]
    inside = ops.cast((cols >= 0) & (cols < w), xyz_map.dtype)
    m = tf.gather(xyz_map, ops.clip(cols, 0, w - 1), axis=2, batch_dims=1) * inside[:, None, :, None]
    if xy_channels is None:
        return m
    ix, iy = (int(c) for c in xy_channels)
    chans = [m[..., k] for k in range(int(m.shape[-1]))]
    chans[ix], chans[iy] = _turn_xy(chans[ix], chans[iy], angles[:, None, None])
    return ops.stack(chans, axis=-1)


def _turn_xy(x, y, angles):
    """x, y turned about z by `angles` (broadcast against them; + = to the left)."""
    cos, sin = ops.cos(angles), ops.sin(angles)
    return x * cos - y * sin, x * sin + y * cos


def shift_map_boxes(map_boxes, shifts, width: int):
    """[N, 4] normalised (y1, x1, y2, x2) -> the boxes of a map whose cells moved `shifts` [N]
    columns to the left (`rotate_maps`): x -> x - shift / (W - 1) (0 and 1 are the first and
    last cell centres)."""
    dx = ops.cast(shifts, "float32") / float(int(width) - 1)
    return ops.stack([map_boxes[:, 0], map_boxes[:, 1] - dx, map_boxes[:, 2], map_boxes[:, 3] - dx], axis=-1)


def rotate_bottom_centers(bottom_centers, angles):
    """[N, 3] velodyne bottom centres turned about z by `angles` [N] radians (+ = to the left)."""
    x, y = _turn_xy(bottom_centers[:, 0], bottom_centers[:, 1], angles)
    return ops.stack([x, y, bottom_centers[:, 2]], axis=-1)


def check_rotation_frame(frame: str, who: str) -> str:
    """`frame` if it is one of config.ROTATION_FRAMES, else ValueError naming `who`."""
    from wspct3d_tf.config import ROTATION_FRAMES

    if frame not in ROTATION_FRAMES:
        raise ValueError(f"{who}: rotation_frame must be one of {ROTATION_FRAMES}, got {frame!r}")
    return frame


def student_rotation_frame(student) -> str:
    """What a student's rotation bins measure: "rotation_y" (VS3D) or "local" (KITTI alpha).

    Students saved before the frame was recorded have no attribute: they were trained on the
    local angle.
    """
    return getattr(student, "rotation_frame", "local")


def decode_rotation(probs, mode: str = "mean"):
    """[..., n] bin probabilities -> [...] angle in (-pi, pi] (bins: `geometry.angles.bin_centers`).

    "mean" (VS3D `prob_to_rot`): the circular mean atan2(sum p sin b, sum p cos b).
    "axial" (ours): the axis from the circular mean of the doubled angles (the heading
    modulo pi), pointed into the half circle holding more mass (the sign of the mean's
    component along the axis). A LiDAR car looks nearly the same from the front and the
    back, so a student's distribution is often bimodal at a and a + pi; the circular mean
    of such a distribution is pulled far off the axis when the two modes are nearly
    balanced and not exactly opposite, the axial decode is not. For one narrow mode both agree.
    """
    if mode not in ROTATION_DECODES:
        raise ValueError(f"rotation decode must be one of {ROTATION_DECODES}, got {mode!r}")
    probs = ops.convert_to_tensor(probs)
    b = bin_centers(int(probs.shape[-1]))

    def moment(k):
        sin = ops.convert_to_tensor(np.sin(k * b).astype(np.float32), probs.dtype)
        cos = ops.convert_to_tensor(np.cos(k * b).astype(np.float32), probs.dtype)
        return ops.sum(probs * sin, axis=-1), ops.sum(probs * cos, axis=-1)

    s1, c1 = moment(1)
    if mode == "mean":
        return ops.arctan2(s1, c1)
    s2, c2 = moment(2)
    axis = 0.5 * ops.arctan2(s2, c2)  # (-pi/2, pi/2]
    forward = ops.cos(axis) * c1 + ops.sin(axis) * s1  # the mean's component along the axis
    angle = ops.where(forward >= 0, axis, axis + np.pi)
    return ops.arctan2(ops.sin(angle), ops.cos(angle))


def away_heading(axis_ry, bottom_centers):
    """[N] velodyne heading (radians, + = to the left of x) of each proposal's length axis,
    pointed away from the sensor.

    `axis_ry` [N] is the axis as a camera rotation_y, either sign (UPM's geometric yaw is known
    modulo pi); its velodyne heading is -ry - pi/2 (KITTI's velodyne and camera axes, the small
    calibration rotation left out: the model has no calibration, and the same rule holds in
    training and at test). Pointed away: the heading's component along the bottom centre's
    x, y [N, 3] is >= 0; a car seen side-on has either.
    """
    psi = -ops.cast(axis_ry, "float32") - 0.5 * math.pi
    centers = ops.cast(bottom_centers, "float32")
    toward = ops.cos(psi) * centers[:, 0] + ops.sin(psi) * centers[:, 1] < 0
    psi = ops.where(toward, psi + math.pi, psi)
    return ops.arctan2(ops.sin(psi), ops.cos(psi))


@keras.saving.register_keras_serializable(package=_PACKAGE)
class CueDirection(keras.layers.Layer):
    """Relative rotation bins whose front / back only a direction logit decides (`student.cue_head`, ours).

    Call with `[probs, logit]`: probs [N, n] over `bin_centers(n)` relative to the proposal's axis
    pointed away from the sensor (`crop_frame="proposal"`), logit [N, 1]. The distribution is folded
    to be symmetric under a half turn (the axis and its residual, which the crop's features decide),
    then the bins within 90 degrees of "away" get the share sigmoid(logit), the others the rest (a
    bin at exactly 90 degrees half of each); the result sums to 1. With the logit a linear function
    of the cue alone, the direction cannot be told from anything the network could memorise.
    `gain` multiplies the logit first: Adam moves a weight by about the learning rate a step, so a
    plain linear unit would move its logit by only ~0.2 in the demo's 600 steps.
    """

    def __init__(self, num_bins: int = 16, gain: float = 1.0, **kwargs):
        super().__init__(**kwargs)
        if int(num_bins) % 2:
            raise ValueError(f"CueDirection: num_bins must be even, got {num_bins}")
        self.num_bins = int(num_bins)
        self.gain = float(gain)
        ang = np.abs(bin_centers(self.num_bins))  # [n] |relative angle|
        self._front = np.where(np.isclose(ang, 0.5 * np.pi), 0.5, (ang < 0.5 * np.pi).astype(np.float64))

    def call(self, inputs):
        probs, logit = inputs
        p = ops.cast(probs, "float32")
        folded = 0.5 * (p + ops.roll(p, self.num_bins // 2, axis=1))  # [N, n] half-turn symmetric
        away = ops.sigmoid(self.gain * ops.cast(logit, "float32"))  # [N, 1]
        front = ops.convert_to_tensor(self._front.astype(np.float32))[None, :]  # [1, n]
        return 2.0 * folded * (away * front + (1.0 - away) * (1.0 - front))

    def compute_output_shape(self, input_shape):
        return tuple(input_shape[0])

    def get_config(self):
        config = super().get_config()
        config.update(num_bins=self.num_bins, gain=self.gain)
        return config


@keras.saving.register_keras_serializable(package=_PACKAGE)
class CueStandardize(keras.layers.Layer):
    """The proposals' front / back cue [N, F] standardised per feature, zero where it holds nothing
    (`student.cue_head`, ours).

    `(x - mean) / scale`, times the cue's last column (its flag: 1 where the box held enough returns,
    else the whole row is 0), so a box without a cue still gives the direction logit nothing. mean and
    scale are non-trainable weights (saved with the model) set once before training by
    `set_statistics` from the training proposals' cues (label-free); until then 0 and 1. Why: the cue's
    numbers span a scale of 0.06 to 0.4, and a linear unit trained by Adam for a few hundred steps moves
    each one's share of the logit by its scale (a fit on the ORACLE's training proposals: 78-82% of the
    val cars' front / back on the raw cue, 83-85% standardised; docs/results.md, twenty-third session).
    """

    def build(self, input_shape):
        width = int(input_shape[-1])
        self.mean = self.add_weight(name="mean", shape=(width,), initializer="zeros", trainable=False)
        self.scale = self.add_weight(name="scale", shape=(width,), initializer="ones", trainable=False)

    def set_statistics(self, mean, scale) -> None:
        """Set the per-feature mean and scale ([F] each; the flag's should be 0 and 1)."""
        mean, scale = np.asarray(mean, np.float32), np.asarray(scale, np.float32)
        if mean.shape != tuple(self.mean.shape) or scale.shape != tuple(self.scale.shape):
            raise ValueError(f"CueStandardize: statistics of shape {mean.shape} / {scale.shape}, "
                             f"the layer's are {tuple(self.mean.shape)}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(scale)) and np.all(scale > 0)):
            raise ValueError("CueStandardize: the mean must be finite and the scale finite and > 0")
        self.mean.assign(mean)
        self.scale.assign(scale)

    def call(self, inputs):
        x = ops.cast(inputs, "float32")
        return (x - self.mean) / self.scale * x[:, -1:]

    def compute_output_shape(self, input_shape):
        return tuple(input_shape)


@keras.saving.register_keras_serializable(package=_PACKAGE)
class TurnBins(keras.layers.Layer):
    """Rotation bins predicted relative to the proposal's axis -> bins in the student's frame
    (`crop_frame="proposal"`, ours).

    Call with `[probs, bottom_centers, proposal_axes]`: probs [N, n] over `bin_centers(n)`
    measuring the heading relative to the axis pointed away from the sensor (`away_heading`);
    returns [N, n] over the same bins measuring `frame`'s angle ("local": KITTI alpha;
    "rotation_y"), the distribution turned by the axis's angle in that frame: a circular shift
    by a fractional number of bins, linear between the two nearest whole shifts (so it stays a
    distribution, and gradients reach every bin). The axis's local angle uses the velodyne
    bottom centre for the camera ray (atan2(x_velo, -y_velo) for atan2(z_cam, x_cam)).

    Args:
        num_bins: n.
        frame: the student's rotation frame, "local" or "rotation_y".
        log: return the log of the turned probabilities (the `rotation_logits` output).
    """

    def __init__(self, num_bins: int = 16, frame: str = "local", log: bool = False, **kwargs):
        super().__init__(**kwargs)
        self.num_bins = int(num_bins)
        self.frame = check_rotation_frame(frame, "TurnBins")
        self.log = bool(log)

    def call(self, inputs):
        probs, bottom_centers, axis_ry = inputs
        n = self.num_bins
        centers = ops.cast(bottom_centers, "float32")
        psi = away_heading(axis_ry, centers)  # [N]
        offset = -psi - 0.5 * math.pi  # the axis pointed away, as a camera rotation_y
        if self.frame == "local":
            offset = offset - 0.5 * math.pi + ops.arctan2(centers[:, 0], -centers[:, 1])
        steps = ops.mod(offset / (2.0 * math.pi / n), float(n))  # [N] in [0, n) bins
        whole = ops.floor(steps)
        frac = (steps - whole)[:, None]  # [N, 1]
        k = ops.arange(n, dtype="int32")[None, :]  # [1, n] output bin
        lo = ops.mod(k - ops.cast(whole, "int32")[:, None], n)  # input bin reaching k by `whole` bins
        hi = ops.mod(lo - 1, n)  # ... by whole + 1
        p = ops.cast(probs, "float32")
        out = (1.0 - frac) * ops.take_along_axis(p, lo, axis=1) + frac * ops.take_along_axis(p, hi, axis=1)
        return ops.log(ops.maximum(out, 1e-7)) if self.log else out

    def compute_output_shape(self, input_shape):
        return tuple(input_shape[0])

    def get_config(self):
        config = super().get_config()
        config.update(num_bins=self.num_bins, frame=self.frame, log=self.log)
        return config


@keras.saving.register_keras_serializable(package=_PACKAGE)
class CircularMean(keras.layers.Layer):
    """[N, n] bin probabilities -> [N] angle atan2(sum p sin b, sum p cos b) (VS3D `prob_to_rot`).

    Bin centres are `geometry.angles.bin_centers(n)` (-pi + k 2pi/n), the teacher's
    convention, so the result is the local angle (KITTI alpha) in (-pi, pi]. The axial
    decode (`decode_rotation(..., "axial")`) is applied by the detectors on `rotation_prob`.
    """

    def __init__(self, num_bins: int = 16, **kwargs):
        super().__init__(**kwargs)
        self.num_bins = int(num_bins)

    def call(self, probs):
        return decode_rotation(probs, "mean")

    def compute_output_shape(self, input_shape):
        return tuple(input_shape[:-1])

    def get_config(self):
        config = super().get_config()
        config.update(num_bins=self.num_bins)
        return config


def nearest_crop(features, boxes, box_indices, crop_size: int, extrapolation_value: float = 0.0):
    """`tf.image.crop_and_resize(..., method="nearest")` with gathers (XLA has no CropAndResize).

    Same sample positions as `_gather_crop`, rounded half away from zero like TF's kernel;
    samples outside the map get `extrapolation_value`. [B, H, W, C], [N, 4], [N] -> [N, s, s, C].
    """
    features = ops.cast(features, "float32")
    boxes = ops.cast(boxes, "float32")
    h, w, c = (int(d) for d in features.shape[1:])
    flat = ops.reshape(features, (-1, c))  # [B * H * W, C]
    steps = ops.arange(crop_size, dtype="float32")  # [s]

    def axis_coords(lo, hi, n):  # [N], [N] -> [N, s]
        if crop_size == 1:
            return ops.expand_dims(0.5 * (lo + hi) * (n - 1), 1)
        return lo[:, None] * (n - 1) + steps[None, :] * ((hi - lo) * (n - 1) / (crop_size - 1))[:, None]

    ys = axis_coords(boxes[:, 0], boxes[:, 2], h)  # [N, s]
    xs = axis_coords(boxes[:, 1], boxes[:, 3], w)  # [N, s]
    rnd = lambda v: ops.sign(v) * ops.floor(ops.abs(v) + 0.5)  # noqa: E731 (roundf: half away from zero)
    yi = ops.cast(ops.clip(rnd(ys), 0, h - 1), "int32")
    xi = ops.cast(ops.clip(rnd(xs), 0, w - 1), "int32")
    base = ops.cast(box_indices, "int32")[:, None, None] * (h * w)  # [N, 1, 1]
    out = ops.take(flat, base + yi[:, :, None] * w + xi[:, None, :], axis=0)  # [N, s, s, C]
    inside = ops.logical_and(
        ops.logical_and(ys >= 0, ys <= h - 1)[:, :, None],
        ops.logical_and(xs >= 0, xs <= w - 1)[:, None, :])  # [N, s, s]
    return ops.where(inside[..., None], out, ops.cast(extrapolation_value, "float32"))

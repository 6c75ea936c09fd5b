"""Small serialisable layers shared by the teachers (and usable by the student).

All layers are registered under the `wspct3d` package so a saved `.keras` model
loads with `keras.saving.load_model(path, safe_mode=True)`.
"""

from __future__ import annotations

import math

import keras
from keras import ops

# ImageNet channel means in BGR order, the "caffe" preprocessing VGG16 was trained with
# (keras.applications.vgg16.preprocess_input).
IMAGENET_BGR_MEAN = (103.939, 116.779, 123.68)
# ITU-R BT.601 luma weights for RGB -> gray (what PIL / OpenCV use).
GRAY_WEIGHTS = (0.299, 0.587, 0.114)


def bin_centers_list(num_bins: int) -> list[float]:
    """Bin centres -pi + k * 2 pi / n as Python floats (same as geometry.angles.bin_centers)."""
    return [-math.pi + k * (2.0 * math.pi / num_bins) for k in range(num_bins)]


def circular_mean_angle(probs):
    """[..., n] bin probabilities -> [...] angle atan2(sum p sin b, sum p cos b), b = `bin_centers_list(n)`."""
    centers = bin_centers_list(int(probs.shape[-1]))
    sin = ops.convert_to_tensor([math.sin(b) for b in centers], dtype=probs.dtype)  # [n]
    cos = ops.convert_to_tensor([math.cos(b) for b in centers], dtype=probs.dtype)  # [n]
    return ops.arctan2(ops.sum(probs * sin, axis=-1), ops.sum(probs * cos, axis=-1))


@keras.saving.register_keras_serializable(package="wspct3d")
class CircularMeanAngle(keras.layers.Layer):
    """Angle of a bin distribution by circular mean: atan2(sum p sin b, sum p cos b).

    Bin k is centred at -pi + k * 2 pi / n (16 bins: steps of pi / 8, VS3D).

    Args:
        num_bins: n, number of bins.

    Call:
        probs: [B, n] bin probabilities.

    Returns:
        [B] angle in (-pi, pi].
    """

    def __init__(self, num_bins: int = 16, **kwargs):
        super().__init__(**kwargs)
        if num_bins < 2:
            raise ValueError(f"num_bins must be >= 2, got {num_bins}")
        self.num_bins = int(num_bins)

    def call(self, probs):
        return circular_mean_angle(probs)

    def compute_output_shape(self, input_shape):
        return tuple(input_shape[:-1])

    def get_config(self):
        return {**super().get_config(), "num_bins": self.num_bins}


@keras.saving.register_keras_serializable(package="wspct3d")
class VGGPreprocess(keras.layers.Layer):
    """RGB in 0..255 -> VGG16's "caffe" input: BGR order minus the ImageNet channel means.

    Call:
        images: [B, H, W, 3] float RGB in 0..255.

    Returns:
        [B, H, W, 3] float BGR, mean-subtracted.
    """

    def call(self, images):
        bgr = ops.flip(images, axis=-1)  # [B, H, W, 3]
        mean = ops.convert_to_tensor(IMAGENET_BGR_MEAN, dtype=images.dtype)
        return bgr - mean

    def compute_output_shape(self, input_shape):
        return tuple(input_shape)


@keras.saving.register_keras_serializable(package="wspct3d")
class GrayMaxNormalize(keras.layers.Layer):
    """RGB -> gray, divided by each image's maximum (VS3D teacher input).

    VS3D averages the channels (`np.mean`) and divides by `max + 1e-6`; that is the
    default here. `use_luma=True` uses the BT.601 luma weights instead.

    Args:
        use_luma: True: BT.601 weights; False: channel mean (VS3D).
        epsilon: added to the max (VS3D: 1e-6).

    Call:
        images: [B, H, W, 3] float RGB in 0..255.

    Returns:
        [B, H, W, 1] float in [0, 1].
    """

    def __init__(self, use_luma: bool = False, epsilon: float = 1e-6, **kwargs):
        super().__init__(**kwargs)
        self.use_luma = bool(use_luma)
        self.epsilon = float(epsilon)

    def call(self, images):
        w = GRAY_WEIGHTS if self.use_luma else (1.0 / 3.0,) * 3
        w = ops.convert_to_tensor(w, dtype=images.dtype)
        gray = ops.sum(images * w, axis=-1, keepdims=True)  # [B, H, W, 1]
        mx = ops.max(gray, axis=(1, 2, 3), keepdims=True)  # [B, 1, 1, 1]
        return gray / (mx + self.epsilon)

    def compute_output_shape(self, input_shape):
        return tuple(input_shape[:-1]) + (1,)

    def get_config(self):
        return {**super().get_config(), "use_luma": self.use_luma, "epsilon": self.epsilon}


@keras.saving.register_keras_serializable(package="wspct3d")
class BatchStatNormalization(keras.layers.Layer):
    """Normalise with the batch's own statistics, at training AND at inference (VS3D).

    VS3D's `batch_norm_layer`: `tf.nn.moments(x, axes=[0, 1, 2])` then
    `tf.nn.batch_normalization(x, mean, var, bta, gma, 0.01)`; no moving averages.
    So a prediction depends on the other crops of its batch, exactly as in VS3D.

    Args:
        epsilon: variance epsilon (VS3D: 0.01).

    Call:
        x: [B, H, W, C] (or [B, C]).

    Returns:
        same shape, `gamma * (x - mean) / sqrt(var + eps) + beta`.
    """

    def __init__(self, epsilon: float = 0.01, **kwargs):
        super().__init__(**kwargs)
        self.epsilon = float(epsilon)

    def build(self, input_shape):
        c = int(input_shape[-1])
        # Names follow VS3D's variables ("bta", "gma") so the converter maps them 1:1.
        self.beta = self.add_weight(shape=(c,), initializer="zeros", name="bta")
        self.gamma = self.add_weight(shape=(c,), initializer="ones", name="gma")
        super().build(input_shape)

    def call(self, x):
        axes = tuple(range(len(x.shape) - 1))
        mean = ops.mean(x, axis=axes, keepdims=True)  # [1, ..., C]
        var = ops.var(x, axis=axes, keepdims=True)  # [1, ..., C]
        return self.gamma * (x - mean) / ops.sqrt(var + self.epsilon) + self.beta

    def compute_output_shape(self, input_shape):
        return tuple(input_shape)

    def get_config(self):
        return {**super().get_config(), "epsilon": self.epsilon}

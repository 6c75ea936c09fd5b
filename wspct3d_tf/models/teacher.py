"""The image teacher (DESIGN.md section 5): VGG16 + class, full-object and viewpoint heads.

Both architectures take the same input, [B, S, S, 3] float32 RGB in 0..255 (S = 64,
VS3D's crop side), and return the same dict::

    {"class_prob":     [B, 2]   softmax (background, car),
     "full_prob":      [B, 2]   softmax (partial, whole object),
     "viewpoint_prob": [B, n]   softmax over n bins on [-pi, pi) (16 bins: steps of pi / 8),
     "viewpoint":      [B]      circular mean of the bins (KITTI's alpha, the local angle)}

- `architecture="vgg16"` (WSPCT3D): `keras.applications.VGG16(include_top=False)`
  behind a registered VGG preprocessing layer (RGB -> BGR minus ImageNet means),
  ImageNet weights from a local notop `.h5` file when one is given (never downloaded).
- `architecture="vs3d"`: VS3D's own teacher (DESIGN.md section 10), see
  `wspct3d_tf.models.teacher_vs3d`.

The heads follow VS3D's layout for both: per head FC 512 -> 256 -> n with ReLU,
scopes fc6_* (viewpoint), fc7_* (class), fc8_* (full). The teacher score used by
distillation is `min(class_prob[:, 1], full_prob[:, 1])` (DESIGN.md section 7).
"""

from __future__ import annotations

import math
from pathlib import Path

import keras
import numpy as np
import tensorflow as tf

from wspct3d_tf.errors import CheckpointError
from wspct3d_tf.models.layers_common import CircularMeanAngle, VGGPreprocess, bin_centers_list, circular_mean_angle

ARCHITECTURES = ("vgg16", "vs3d")
OUTPUT_KEYS = ("class_prob", "full_prob", "viewpoint_prob", "viewpoint")
HEAD_UNITS = (512, 256)        # FC 512 -> 256 -> n per head (VS3D teacher)
DEFAULT_DROPOUT = {"vgg16": 0.5, "vs3d": 0.0}  # VGG16's classic FC dropout; VS3D used none
MIN_VGG_CROP = 32              # keras.applications.VGG16 needs inputs >= 32 x 32
# The standard Keras ImageNet file for the backbone (what users pass as imagenet_weights).
IMAGENET_NOTOP_FILE = "vgg16_weights_tf_dim_ordering_tf_kernels_notop.h5"


# --------------------------------------------------------------------------- heads

def add_heads(features, viewpoint_bins: int, dropout: float, head_units=HEAD_UNITS) -> dict:
    """The three VS3D heads on a feature map, plus the circular-mean viewpoint.

    Args:
        features: [B, h, w, C] backbone output (flattened here, as VS3D's fc layers do).
        viewpoint_bins: n bins of the viewpoint head.
        dropout: dropout rate after each hidden FC (0 = none).
        head_units: hidden FC widths.

    Returns:
        The output dict (see module docstring).
    """
    x = keras.layers.Flatten(name="flatten")(features)  # [B, h * w * C]

    def head(prefix: str, n: int):
        h = x
        for i, units in enumerate(head_units, start=1):
            h = keras.layers.Dense(units, activation="relu", name=f"{prefix}_{i}")(h)
            if dropout > 0:
                h = keras.layers.Dropout(dropout, name=f"{prefix}_{i}_dropout")(h)
        logits = keras.layers.Dense(n, name=f"{prefix}_{len(head_units) + 1}")(h)
        return logits

    viewpoint_prob = keras.layers.Softmax(name="viewpoint_prob")(head("fc6", viewpoint_bins))
    class_prob = keras.layers.Softmax(name="class_prob")(head("fc7", 2))
    full_prob = keras.layers.Softmax(name="full_prob")(head("fc8", 2))
    viewpoint = CircularMeanAngle(viewpoint_bins, name="viewpoint")(viewpoint_prob)
    return {"class_prob": class_prob, "full_prob": full_prob,
            "viewpoint_prob": viewpoint_prob, "viewpoint": viewpoint}


# --------------------------------------------------------------------------- builders

def load_imagenet_weights(backbone: keras.Model, path: str | Path) -> None:
    """Load a local ImageNet notop weights file into a VGG16 backbone (never downloads).

    Accepts the standard Keras file `vgg16_weights_tf_dim_ordering_tf_kernels_notop.h5`
    (legacy HDF5 layout) or a Keras 3 `.weights.h5` of a VGG16 notop.

    Raises:
        CheckpointError: the file is missing or does not fit the backbone (names it).
    """
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"ImageNet weights file not found: {p} (expected a local "
                              f"{IMAGENET_NOTOP_FILE}; nothing is downloaded)")
    if not p.name.endswith((".h5", ".hdf5")):
        raise CheckpointError(f"{p}: ImageNet weights must be an HDF5 file (.h5), e.g. {IMAGENET_NOTOP_FILE}")
    try:
        backbone.load_weights(str(p))
    except Exception as e:  # h5py/keras raise various types; re-raise typed, naming the file
        raise CheckpointError(f"{p}: cannot load into the VGG16 notop backbone: {e}") from e


def build_vgg16_teacher(crop_size: int = 64, viewpoint_bins: int = 16,
                        imagenet_weights: str | Path | None = None, dropout: float = 0.5,
                        name: str = "teacher_vgg16") -> keras.Model:
    """VGG16 teacher (WSPCT3D). See `build_teacher`."""
    if crop_size < MIN_VGG_CROP:
        raise ValueError(f"VGG16 teacher needs crop_size >= {MIN_VGG_CROP}, got {crop_size}")
    inputs = keras.Input((crop_size, crop_size, 3), name="image")  # [B, S, S, 3] RGB 0..255
    x = VGGPreprocess(name="vgg_preprocess")(inputs)
    backbone = keras.applications.VGG16(include_top=False, weights=None,
                                        input_shape=(crop_size, crop_size, 3))
    if imagenet_weights:
        load_imagenet_weights(backbone, imagenet_weights)
    feats = backbone(x)  # [B, S/32, S/32, 512]
    outputs = add_heads(feats, viewpoint_bins, dropout)
    return keras.Model(inputs, outputs, name=name)


def build_teacher(architecture: str = "vgg16", crop_size: int = 64, viewpoint_bins: int = 16,
                  imagenet_weights: str | Path | None = None, dropout: float | None = None,
                  name: str | None = None) -> keras.Model:
    """Build a teacher.

    Args:
        architecture: "vgg16" (WSPCT3D) or "vs3d" (VS3D's own teacher).
        crop_size: S, input side (VS3D: 64; VGG16 needs >= 32).
        viewpoint_bins: n viewpoint bins over [-pi, pi) (VS3D: 16).
        imagenet_weights: local VGG16 notop `.h5` (vgg16 only); None = random init.
        dropout: rate after each hidden FC; None = the architecture's default
            (vgg16 0.5, vs3d 0 as in VS3D).
        name: model name (default "teacher_<architecture>").

    Returns:
        keras.Model: [B, S, S, 3] float32 RGB 0..255 -> dict (module docstring).

    Raises:
        ValueError: unknown architecture. CheckpointError: bad weights file.
    """
    if architecture not in ARCHITECTURES:
        raise ValueError(f"unknown teacher architecture {architecture!r}; known: {ARCHITECTURES}")
    rate = DEFAULT_DROPOUT[architecture] if dropout is None else float(dropout)
    name = name or f"teacher_{architecture}"
    if architecture == "vgg16":
        return build_vgg16_teacher(crop_size, viewpoint_bins, imagenet_weights, rate, name)
    if imagenet_weights:
        raise ValueError("imagenet_weights applies to the vgg16 teacher only "
                         "(start the vs3d teacher from a VS3D checkpoint with convert_vs3d_checkpoint)")
    from wspct3d_tf.models.teacher_vs3d import build_vs3d_teacher

    return build_vs3d_teacher(crop_size, viewpoint_bins, rate, name)


def atomic_save_model(model: keras.Model, path: str | Path) -> None:
    """`model.save(path)` atomically (`utils.io.atomic_path`; path must end in .keras)."""
    from wspct3d_tf.utils.io import atomic_path

    with atomic_path(path) as tmp:
        model.save(tmp)


def load_teacher(path: str | Path) -> keras.Model:
    """Load a saved `.keras` teacher with `safe_mode=True`.

    Raises:
        CheckpointError: missing or unreadable file, or not a teacher (names it).
    """
    import wspct3d_tf.models.teacher_vs3d  # noqa: F401  (registers the layers)
    from wspct3d_tf.models.loading import load_model_file

    p = Path(path)
    model = load_model_file(p, "teacher")
    names = set(model.output.keys()) if isinstance(model.output, dict) else set()
    if not set(OUTPUT_KEYS) <= names:
        raise CheckpointError(f"{p}: not a teacher: outputs {sorted(names)}, expected {list(OUTPUT_KEYS)}")
    return model


# --------------------------------------------------------------------------- scores / targets

def teacher_score(outputs: dict):
    """Teacher score s = min(class_prob[:, 1], full_prob[:, 1]) (DESIGN.md section 7).

    Args:
        outputs: the teacher's output dict (numpy arrays or tensors).

    Returns:
        [B] score in [0, 1] (a numpy array for numpy input, else a tensor).
    """
    c, f = outputs["class_prob"][:, 1], outputs["full_prob"][:, 1]
    if isinstance(c, np.ndarray):
        return np.minimum(c, f)
    return keras.ops.minimum(c, f)


def soft_bin_target_tf(angle, num_bins: int = 16, variance: float = 0.1):
    """TF version of `geometry.angles.soft_bin_target`: Gaussian over circular bin distance.

    `w_k = exp(-d_k^2 / (2 variance))`, d_k the circular distance to bin centre k,
    normalised to sum 1 (variance 0.1 rad^2, VS3D). Graph- and tf.data-friendly.

    Args:
        angle: [...] angles (radians), float tensor.

    Returns:
        [..., n] float32 rows summing to 1.
    """
    a = tf.cast(angle, tf.float32)[..., None]  # [..., 1]
    centers = tf.constant(bin_centers_list(num_bins), tf.float32)  # [n]
    diff = a - centers  # [..., n]
    d = tf.math.atan2(tf.sin(diff), tf.cos(diff))  # circular distance in (-pi, pi]
    w = tf.exp(-tf.square(d) / (2.0 * variance))
    return w / tf.reduce_sum(w, axis=-1, keepdims=True)


def wrap_angle_tf(a):
    """Wrap angles to [-pi, pi) (TF version of geometry.boxes.wrap_angle)."""
    return tf.math.floormod(a + math.pi, 2.0 * math.pi) - math.pi


def mirror_bin_order(num_bins: int) -> np.ndarray:
    """Where a horizontal image flip sends each viewpoint bin: [n] int, bin k -> (n / 2 - k) mod n.

    The flip maps an azimuth a to pi - a (`data.crops.mirror_azimuth`); for the centre
    -pi + 2 pi k / n that is the centre of bin n / 2 - k, so `prob_mirror[:, order]` reads the
    mirrored crop's bins in the original crop's frame. Needs an even n.
    """
    n = int(num_bins)
    if n < 2 or n % 2:
        raise ValueError(f"a horizontal flip maps viewpoint bins onto bins only for an even count >= 2, got {n}")
    return (n // 2 - np.arange(n)) % n


def teacher_forward(model: keras.Model, crops, flip: bool = False) -> dict:
    """The teacher's output dict on [B, S, S, 3] crops, or with `flip` its flip-averaged outputs.

    `flip` (ours; `distill.teacher_flip`; VS3D reads each crop once): the mean of the outputs
    on the crops and on their mirror images, the mirror's viewpoint bins read back in the
    crop's frame (`mirror_bin_order`), the viewpoint the circular mean of the averaged bins.
    A car's mirror image is a car at the mirrored azimuth, so the two looks err apart and their
    mean errs less: on the demo's training proposals the viewpoint median fell from 16 / 12 / 24
    to 14 / 10 / 19 degrees (seeds 0 / 1 / 2; docs/results.md, issue 13, twelfth session).
    The mirror runs as its own batch, so a batch-statistics teacher normalises it over mirrors.
    """
    out = model(crops, training=False)
    if not flip:
        return out
    mirror = model(keras.ops.flip(crops, axis=2), training=False)
    n = int(out["viewpoint_prob"].shape[-1])
    order = keras.ops.convert_to_tensor(mirror_bin_order(n), "int32")
    prob = 0.5 * (out["viewpoint_prob"] + keras.ops.take(mirror["viewpoint_prob"], order, axis=1))
    return {"class_prob": 0.5 * (out["class_prob"] + mirror["class_prob"]),
            "full_prob": 0.5 * (out["full_prob"] + mirror["full_prob"]),
            "viewpoint_prob": prob, "viewpoint": circular_mean_angle(prob)}


@keras.saving.register_keras_serializable(package="wspct3d")
class MaskedAngularError(keras.metrics.Metric):
    """Mean absolute circular error in degrees over targets that are finite.

    The crop pipeline's "viewpoint" target is the azimuth for car crops and NaN for
    background, so this is the viewpoint error on cars.

    Call:
        y_true: [B] azimuth (NaN = ignore). y_pred: [B] predicted angle.
    """

    def __init__(self, name: str = "angle_err_deg", **kwargs):
        super().__init__(name=name, **kwargs)
        self.total = self.add_variable(shape=(), initializer="zeros", name="total")
        self.count = self.add_variable(shape=(), initializer="zeros", name="count")

    def update_state(self, y_true, y_pred, sample_weight=None):
        y_true = keras.ops.reshape(keras.ops.cast(y_true, "float32"), (-1,))
        y_pred = keras.ops.reshape(keras.ops.cast(y_pred, "float32"), (-1,))
        valid = keras.ops.logical_not(keras.ops.isnan(y_true))
        diff = keras.ops.where(valid, y_pred - y_true, 0.0)
        err = keras.ops.abs(keras.ops.arctan2(keras.ops.sin(diff), keras.ops.cos(diff)))  # [B]
        w = keras.ops.cast(valid, "float32")
        self.total.assign_add(keras.ops.sum(err * w) * (180.0 / math.pi))
        self.count.assign_add(keras.ops.sum(w))

    def result(self):
        return self.total / keras.ops.maximum(self.count, 1.0)

    def reset_state(self):
        self.total.assign(0.0)
        self.count.assign(0.0)


# --------------------------------------------------------------------------- provider

class TeacherRotation:
    """Rotation provider for UPM/UVPM: the teacher's local angle (viewpoint) per proposal.

    `provider(image, image_boxes, boxes) -> [P] local angle`, running the teacher on
    the crops of `image_boxes` in batches. `boxes` is part of the protocol (callers
    pass the 3D boxes) but the viewpoint depends on the crop only. The scores of the
    last call are kept in `last_scores` ([P] teacher score) for callers that want both.

    Args:
        model: a teacher keras.Model, or a path to a saved `.keras` teacher.
        batch_size: crops per teacher call (VS3D's batch-statistics teacher
            normalises over these, as VS3D ran it over a frame's proposals).
        flip: average each crop's outputs with its mirror image's (`teacher_forward`; ours).
    """

    def __init__(self, model: keras.Model | str | Path, batch_size: int = 256, flip: bool = False):
        self.model = load_teacher(model) if isinstance(model, (str, Path)) else model
        self.crop_size = int(self.model.input_shape[1])
        self.batch_size = int(batch_size)
        self.flip = bool(flip)
        if self.flip:
            mirror_bin_order(int(self.model.output["viewpoint_prob"].shape[-1]))  # fails early on an odd count
        self.last_scores = np.zeros((0,), np.float32)
        # One graph for every batch (the batch dimension left open, so a frame's last, smaller batch
        # does not retrace): on the demo's 2 CPU cores an eager call of the VS3D teacher on 64 crops
        # took 0.99 s, the traced one 0.52 s (same outputs, tested).
        spec = tf.TensorSpec([None, self.crop_size, self.crop_size, 3], tf.float32)
        self._forward = tf.function(self._forward_batch, input_signature=[spec])

    def _forward_batch(self, crops):
        """[B, S, S, 3] crops -> the teacher's output dict (traced once, `__init__`)."""
        out = teacher_forward(self.model, crops, self.flip)
        return {k: out[k] for k in OUTPUT_KEYS}

    def predict(self, image, image_boxes) -> dict:
        """Teacher outputs for the proposals' crops: dict of numpy arrays with P rows."""
        from wspct3d_tf.data.crops import crop_proposals

        boxes2d = np.asarray(image_boxes, np.float32).reshape(-1, 4)  # [P, 4]
        p = len(boxes2d)
        if image is None and p:
            raise ValueError("TeacherRotation needs the frame's image (got None): load image_2")
        if p == 0:
            n = int(self.model.output["viewpoint_prob"].shape[-1])
            return {"class_prob": np.zeros((0, 2), np.float32), "full_prob": np.zeros((0, 2), np.float32),
                    "viewpoint_prob": np.zeros((0, n), np.float32), "viewpoint": np.zeros((0,), np.float32)}
        img = tf.convert_to_tensor(image)
        parts = []
        for start in range(0, p, self.batch_size):  # loop over batches, not proposals
            crops = crop_proposals(img, boxes2d[start:start + self.batch_size], self.crop_size)
            out = self._forward(crops)
            parts.append({k: keras.ops.convert_to_numpy(out[k]) for k in OUTPUT_KEYS})
        return {k: np.concatenate([q[k] for q in parts]).astype(np.float32) for k in OUTPUT_KEYS}

    def __call__(self, image, image_boxes, boxes=None) -> np.ndarray:
        """[H, W, 3] image, [P, 4] x1, y1, x2, y2 pixels, [P, 7] boxes -> [P] local angle (alpha)."""
        out = self.predict(image, image_boxes)
        self.last_scores = teacher_score(out).astype(np.float32)
        return out["viewpoint"].astype(np.float32)

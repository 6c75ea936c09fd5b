"""Tiny stand-in student / teacher and synthetic batches for the distillation tests.

The stand-ins have the real models' input and output contracts (models/factory.py,
models/teacher.py) but a few hundred weights, so `fit` steps take milliseconds.
"""

from __future__ import annotations

import math

import keras
import numpy as np
import tensorflow as tf
from keras import ops


@keras.saving.register_keras_serializable(package="wspct3d_test")
class TinyStudentHead(keras.layers.Layer):
    """crop_and_resize of each map box -> conv -> class / rotation bins / mask."""

    def __init__(self, mask_size: int = 4, rotation_bins: int = 16, **kwargs):
        super().__init__(**kwargs)
        self.mask_size = mask_size
        self.rotation_bins = rotation_bins
        self.conv = keras.layers.Conv2D(4, 3, padding="same", activation="relu", name="conv")
        self.mask_conv = keras.layers.Conv2D(1, 1, name="mask_conv")
        self.cls = keras.layers.Dense(1, name="cls")
        self.rot = keras.layers.Dense(rotation_bins, name="rot")

    def build(self, input_shape):
        c = input_shape["xyz_map"][-1]
        m = self.mask_size
        self.conv.build((None, m, m, c))
        self.mask_conv.build((None, m, m, 4))
        self.cls.build((None, 4))
        self.rot.build((None, 4))

    def call(self, inputs):
        m = self.mask_size
        crops = tf.image.crop_and_resize(inputs["xyz_map"], inputs["boxes"], inputs["box_indices"], [m, m])
        feat = self.conv(crops)  # [N, m, m, 4]
        pooled = ops.mean(feat, axis=(1, 2))  # [N, 4]
        class_prob = ops.sigmoid(self.cls(pooled))[:, 0]
        rotation_prob = ops.softmax(self.rot(pooled), axis=-1)
        centers = ops.convert_to_tensor(
            [-math.pi + k * 2 * math.pi / self.rotation_bins for k in range(self.rotation_bins)])
        rotation = ops.arctan2(ops.sum(rotation_prob * ops.sin(centers), -1),
                               ops.sum(rotation_prob * ops.cos(centers), -1))
        mask_prob = ops.sigmoid(self.mask_conv(feat))[..., 0]
        return {"class_prob": class_prob, "rotation_prob": rotation_prob, "rotation": rotation,
                "mask_prob": mask_prob}

    def get_config(self):
        return {**super().get_config(), "mask_size": self.mask_size, "rotation_bins": self.rotation_bins}


def tiny_student(map_shape=(8, 32, 5), mask_size: int = 4) -> keras.Model:
    inputs = {
        "xyz_map": keras.Input(map_shape, name="xyz_map"),
        "boxes": keras.Input((4,), batch_size=None, name="boxes"),
        "box_indices": keras.Input((), dtype="int32", name="box_indices"),
        "bottom_centers": keras.Input((3,), name="bottom_centers"),
    }
    outputs = TinyStudentHead(mask_size, name="head")(inputs)
    return keras.Model(inputs, outputs, name="tiny_student")


def save_tiny_student(path, map_shape=(64, 512, 5), seed: int = 0):
    """A tiny student of the KITTI map's shape saved to `path` with weights fixed by `seed`, so that the
    detection counts a test asserts on it are reproducible."""
    keras.utils.set_random_seed(seed)
    tiny_student(map_shape).save(path)
    return path


class KillAtStep(keras.callbacks.Callback):
    """Raises once the optimizer has made `step` updates: a training run killed mid-epoch."""

    def __init__(self, step: int):
        super().__init__()
        self.step = step

    def on_train_batch_end(self, batch, logs=None):
        if int(self.model.optimizer.iterations.numpy()) == self.step:
            raise RuntimeError("killed")


@keras.saving.register_keras_serializable(package="wspct3d_test")
class TinyTeacherHead(keras.layers.Layer):
    """Mean colour -> class / full / viewpoint, the teacher's output dict."""

    def __init__(self, bins: int = 16, **kwargs):
        super().__init__(**kwargs)
        self.bins = bins
        self.dense = keras.layers.Dense(4 + bins, name="dense")

    def build(self, input_shape):
        self.dense.build((None, 3))

    def call(self, x):
        z = self.dense(ops.mean(x, axis=(1, 2)) / 255.0)
        vp = ops.softmax(z[:, 4:], -1)
        centers = ops.convert_to_tensor([-math.pi + k * 2 * math.pi / self.bins for k in range(self.bins)])
        return {"class_prob": ops.softmax(z[:, 0:2], -1), "full_prob": ops.softmax(z[:, 2:4], -1),
                "viewpoint_prob": vp,
                "viewpoint": ops.arctan2(ops.sum(vp * ops.sin(centers), -1), ops.sum(vp * ops.cos(centers), -1))}

    def get_config(self):
        return {**super().get_config(), "bins": self.bins}


def tiny_teacher(crop: int = 8) -> keras.Model:
    x = keras.Input((crop, crop, 3))
    return keras.Model(x, TinyTeacherHead(name="head")(x), name="tiny_teacher")


def synthetic_batch(rng: np.random.Generator, frames: int = 2, anchors: int = 12,
                    map_shape=(8, 32, 5), online_crop: int | None = None) -> dict:
    """A batch in the pipeline's layout with random maps, boxes and teacher outputs."""
    h, w, c = map_shape
    xyz = rng.normal(size=(frames, h, w, c)).astype(np.float32)
    xyz[..., 0] = rng.uniform(5, 20, size=(frames, h, w))  # forward distance
    y1 = rng.uniform(0, 0.5, size=(frames, anchors))
    x1 = rng.uniform(0, 0.7, size=(frames, anchors))
    map_boxes = np.stack([y1, x1, y1 + 0.4, x1 + 0.2], -1).astype(np.float32)
    boxes = np.zeros((frames, anchors, 7), np.float32)
    boxes[..., 0] = rng.uniform(-5, 5, size=(frames, anchors))
    boxes[..., 1] = 1.7
    boxes[..., 2] = rng.uniform(8, 20, size=(frames, anchors))
    boxes[..., 3:6] = [1.45, 1.55, 4.0]
    velo_to_rect = np.tile(np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], np.float32),
                           (frames, 1, 1))
    valid = np.ones((frames, anchors), np.float32)
    valid[:, -2:] = 0
    batch = {"xyz_map": xyz, "map_boxes": map_boxes, "bottom_centers": boxes[..., :3].copy(), "boxes": boxes,
             "valid": valid, "velo_to_rect": velo_to_rect}
    if online_crop:
        batch["teacher_crops"] = rng.uniform(0, 255, size=(frames, anchors, online_crop, online_crop, 3)
                                             ).astype(np.float32)
    else:
        batch["teacher_score"] = rng.choice([0.05, 0.2, 0.5, 0.8, 0.95], size=(frames, anchors)).astype(np.float32)
        batch["teacher_viewpoint"] = rng.uniform(-3, 3, size=(frames, anchors)).astype(np.float32)
    return batch


def batch_dataset(batch: dict) -> tf.data.Dataset:
    """An endless dataset repeating one batch."""
    return tf.data.Dataset.from_tensors(batch).repeat()


def prepare_cache(root, cache, cfg, split: str = "train", modes=("train", "test")) -> list:
    """XYZ maps, planes and UPM proposals of a split (proposals.prepare.prepare_dataset).

    Returns the frame ids. Uses UPM's geometric rotation (no teacher).
    """
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.proposals.prepare import prepare_dataset

    ds = KittiDataset(root, split=split)
    prepare_dataset(ds, cfg, cache, modes=modes, workers=1, show_progress=False)
    return ds.frame_ids

"""FastConv2D: Conv2D's outputs and gradients, exactly, on every path (models/fast_conv.py)."""

from __future__ import annotations

import keras
import numpy as np
import pytest
import tensorflow as tf

from wspct3d_tf.models.fast_conv import FastConv2D


@pytest.mark.parametrize("kernel,strides,padding,size,path", [
    (1, 1, "valid", 5, "matmul"),
    (1, 2, "valid", 5, "matmul"),   # strided 1x1 (ResNet ConvBlock): samples 0, 2, 4
    (1, 2, "same", 4, "matmul"),
    (3, 1, "same", 5, "same"),
    (3, 1, "same", 1, "same"),      # stage 5 at 32 x 32 crops: a 1 x 1 map
    (5, 1, "same", 6, "same"),
    (3, 2, "same", 6, None),        # strided k > 1: plain Conv2D
    (3, 1, "valid", 6, None),
])
def test_fast_conv_matches_conv2d(kernel, strides, padding, size, path):
    rng = np.random.default_rng(kernel * 10 + strides)
    x = tf.constant(rng.normal(size=(2, size, size, 3)).astype(np.float32))
    ref = keras.layers.Conv2D(4, kernel, strides=strides, padding=padding)
    fast = FastConv2D(4, kernel, strides=strides, padding=padding)
    ref.build(x.shape)
    fast.build(x.shape)
    fast.set_weights(ref.get_weights())
    assert fast._fast_path(fast.kernel.shape) == path
    got = []
    for layer in (ref, fast):
        with tf.GradientTape() as tape:
            tape.watch(x)
            y = layer(x)
            loss = tf.reduce_sum(y * tf.sin(y))  # non-uniform output gradient
        gx, gk, gb = tape.gradient(loss, [x, layer.kernel, layer.bias])
        got.append([y.numpy(), gx.numpy(), gk.numpy(), gb.numpy()])
    for a, b, what in zip(got[0], got[1], ("output", "input grad", "kernel grad", "bias grad")):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5, err_msg=what)


def test_fast_conv_round_trips_config_and_graph_mode():
    layer = FastConv2D(3, 3, padding="same", name="c")
    clone = FastConv2D.from_config(layer.get_config())
    assert clone.kernel_size == (3, 3) and clone.padding == "same"
    x = tf.ones((1, 4, 4, 2))
    layer.build(x.shape)

    @tf.function
    def grad(x):
        with tf.GradientTape() as tape:
            loss = tf.reduce_sum(layer(x) ** 2)
        return tape.gradient(loss, layer.kernel)

    assert np.isfinite(grad(x).numpy()).all()


def test_teacher_and_student_convs_take_the_fast_paths():
    """The VS3D teacher's 3 x 3 convs and the student's RoI projection are FastConv2D on a fast path."""
    from wspct3d_tf.models.teacher_vs3d import build_vs3d_teacher, vs3d_conv_names

    teacher = build_vs3d_teacher(crop_size=32)
    for name in vs3d_conv_names():
        layer = teacher.get_layer(name)
        assert isinstance(layer, FastConv2D) and layer._fast_path(layer.kernel.shape) == "same", name
    from wspct3d_tf.models.student import StudentNet

    student = StudentNet(map_shape=(16, 64, 3), crop_size=32, mask_size=8, sa_grid=4, backbone_depth=50,
                         map_roi=True, num_sa_blocks=0)
    layer = student.get_layer("local_roi_proj")
    assert isinstance(layer, FastConv2D) and layer._fast_path(layer.kernel.shape) == "matmul"

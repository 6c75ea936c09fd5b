"""Student layers: numpy references, config round trip, eager == tf.function, gradients, .keras reload."""

from __future__ import annotations

import keras
import numpy as np
import pytest
import tensorflow as tf

from wspct3d_tf.geometry.angles import bin_centers, circular_mean
from wspct3d_tf.models.student_layers import (
    CircularMean,
    Conv2DBlock,
    ConvBlock,
    IdentityBlock,
    ProposalCrop,
    RoIAlign,
    SelfAttentionBlock,
    SoftmaxChannel,
    TurnBins,
    away_heading,
)


def numpy_crop_and_resize(image, boxes, box_indices, size, extrapolation=0.0):
    """Reference bilinear crop: sample y = y1 (H-1) + i (y2 - y1) (H-1) / (s-1)."""
    _, h, w, _ = image.shape
    boxes = np.asarray(boxes, np.float64)  # float32 rounding would push 8.0 to 8.0000001 (outside)
    i = np.arange(size)
    def coords(a, b, n):  # [N], [N] -> [N, s]
        if size == 1:
            return np.repeat((0.5 * (a + b) * (n - 1))[:, None], 1, 1)
        return a[:, None] * (n - 1) + i[None] * ((b - a) * (n - 1) / (size - 1))[:, None]
    ys = coords(boxes[:, 0], boxes[:, 2], h)  # [N, s]
    xs = coords(boxes[:, 1], boxes[:, 3], w)  # [N, s]
    y0, x0 = np.floor(ys), np.floor(xs)
    wy, wx = (ys - y0)[:, :, None, None], (xs - x0)[:, None, :, None]
    img = image[box_indices]  # [N, H, W, C]
    n = np.arange(len(boxes))[:, None, None]
    def at(yy, xx):
        yc = np.clip(yy, 0, h - 1).astype(int)[:, :, None]
        xc = np.clip(xx, 0, w - 1).astype(int)[:, None, :]
        return img[n, yc, xc]  # [N, s, s, C]
    y1i, x1i = np.minimum(y0 + 1, h - 1), np.minimum(x0 + 1, w - 1)
    out = ((1 - wy) * (1 - wx) * at(y0, x0) + (1 - wy) * wx * at(y0, x1i)
           + wy * (1 - wx) * at(y1i, x0) + wy * wx * at(y1i, x1i))
    outside = ((ys < 0) | (ys > h - 1))[:, :, None] | ((xs < 0) | (xs > w - 1))[:, None, :]
    out[outside] = extrapolation
    return out


def check_layer(layer, inputs, tmp_path, trainable=True, training_arg=True):
    """Config round trip, eager == tf.function, one SGD step moves weights, .keras reload."""
    out = np.asarray(layer(inputs))
    config = layer.get_config()
    clone = type(layer).from_config(config)
    assert clone.get_config() == config
    fn_out = tf.function(lambda x: layer(x))(inputs)
    np.testing.assert_allclose(np.asarray(fn_out), out, rtol=1e-5, atol=1e-5)

    if trainable:
        assert layer.trainable_weights
        before = [np.array(w) for w in layer.trainable_weights]
        with tf.GradientTape() as tape:
            y = layer(inputs, training=True) if training_arg else layer(inputs)
            loss = tf.reduce_mean(tf.square(y - 1.0))
        grads = tape.gradient(loss, layer.trainable_weights)
        keras.optimizers.SGD(0.1).apply(grads, layer.trainable_weights)
        assert any(not np.allclose(b, np.array(w)) for b, w in zip(before, layer.trainable_weights))

    as_list = isinstance(inputs, (list, tuple))
    specs = inputs if as_list else [inputs]
    keras_inputs = [keras.Input(shape=np.shape(x)[1:], batch_size=None, dtype=np.asarray(x).dtype.name)
                    for x in specs]
    model = keras.Model(keras_inputs, layer(keras_inputs if as_list else keras_inputs[0]))
    path = tmp_path / f"{layer.name}.keras"
    model.save(path)
    loaded = keras.saving.load_model(path, safe_mode=True)
    np.testing.assert_array_equal(np.asarray(loaded(list(specs), training=False)),
                                  np.asarray(model(list(specs), training=False)))


# --------------------------------------------------------------------------- RoIAlign / crop

def test_roi_align_matches_numpy_reference(rng, tmp_path):
    feats = rng.normal(size=(2, 6, 9, 3)).astype(np.float32)
    boxes = np.array([[0.1, 0.2, 0.7, 0.9], [0.0, 0.0, 1.0, 1.0], [0.3, 0.5, 0.35, 0.55],
                      [-0.2, 0.8, 0.4, 1.3]], np.float32)  # the last one leaves the map
    idx = np.array([0, 1, 1, 0], np.int32)
    layer = RoIAlign(5, extrapolation_value=-1.0)
    out = np.asarray(layer([feats, boxes, idx]))
    assert out.shape == (4, 5, 5, 3)
    assert layer.compute_output_shape(((2, 6, 9, 3), (4, 4), (4,))) == (4, 5, 5, 3)
    np.testing.assert_allclose(out, numpy_crop_and_resize(feats, boxes, idx, 5, -1.0), atol=1e-5)
    assert np.all(out[3, 0] == -1.0)  # row above the map: extrapolated
    check_layer(layer, [feats, boxes, idx], tmp_path, trainable=False)


@pytest.mark.parametrize("size", [1, 4, 5])
def test_gather_impl_equals_crop_and_resize(rng, size):
    feats = rng.normal(size=(2, 6, 9, 3)).astype(np.float32)
    boxes = np.array([[0.1, 0.2, 0.7, 0.9], [0.0, 0.0, 1.0, 1.0], [-0.2, 0.8, 0.4, 1.3],
                      [0.6, 0.5, 0.2, 0.1]], np.float32)  # last: flipped box, as crop_and_resize allows
    idx = np.array([0, 1, 0, 1], np.int32)
    ref = numpy_crop_and_resize(feats, boxes, idx, size, 2.0)
    tf_out = np.asarray(RoIAlign(size, 2.0)([feats, boxes, idx]))
    gather_out = np.asarray(RoIAlign(size, 2.0, impl="gather")([feats, boxes, idx]))
    np.testing.assert_allclose(gather_out, tf_out, atol=1e-5)
    np.testing.assert_allclose(gather_out, ref, atol=1e-5)
    with pytest.raises(ValueError, match="impl"):
        RoIAlign(size, impl="nearest")


def test_roi_align_full_box_at_map_size_is_identity(rng):
    feats = rng.normal(size=(1, 4, 4, 2)).astype(np.float32)
    out = RoIAlign(4)([feats, np.array([[0, 0, 1, 1]], np.float32), np.zeros(1, np.int32)])
    np.testing.assert_allclose(np.asarray(out)[0], feats[0], atol=1e-6)


def test_proposal_crop_subtracts_bottom_centre_on_xyz_channels(rng, tmp_path):
    xyz_map = rng.normal(size=(2, 8, 16, 5)).astype(np.float32)
    boxes = np.array([[0.1, 0.1, 0.6, 0.4], [0.2, 0.5, 0.9, 0.8]], np.float32)
    idx = np.array([1, 0], np.int32)
    centers = np.array([[10.0, -2.0, -1.7], [30.0, 4.0, -1.5]], np.float32)
    ref = numpy_crop_and_resize(xyz_map, boxes, idx, 4)
    out = np.asarray(ProposalCrop(4, (0, 1, 2))([xyz_map, boxes, idx, centers]))
    expected = ref.copy()
    expected[..., :3] -= centers[:, None, None, :]
    np.testing.assert_allclose(out, expected, atol=1e-4)
    # channels in another order: velodyne x sits in channel 2, y in 4, z in 0
    out2 = np.asarray(ProposalCrop(4, (2, 4, 0))([xyz_map, boxes, idx, centers]))
    expected2 = ref.copy()
    expected2[..., 2] -= centers[:, None, None, 0]
    expected2[..., 4] -= centers[:, None, None, 1]
    expected2[..., 0] -= centers[:, None, None, 2]
    np.testing.assert_allclose(out2, expected2, atol=1e-4)
    # no xyz channels: a plain crop
    np.testing.assert_allclose(np.asarray(ProposalCrop(4, ())([xyz_map, boxes, idx, centers])), ref, atol=1e-5)
    check_layer(ProposalCrop(4, (0, 1, 2)), [xyz_map, boxes, idx, centers], tmp_path, trainable=False)


def test_proposal_crop_is_translation_invariant(rng):
    """Moving the scene by t and the bottom centre by t leaves the crop's xyz unchanged."""
    xyz_map = rng.normal(size=(1, 8, 16, 5)).astype(np.float32)
    boxes = np.array([[0.1, 0.1, 0.6, 0.4]], np.float32)
    idx = np.zeros(1, np.int32)
    c = np.array([[10.0, 1.0, -1.7]], np.float32)
    t = np.array([5.0, -3.0, 0.5], np.float32)
    moved = xyz_map.copy()
    moved[..., :3] += t
    layer = ProposalCrop(4)
    np.testing.assert_allclose(np.asarray(layer([moved, boxes, idx, c + t])),
                               np.asarray(layer([xyz_map, boxes, idx, c])), atol=1e-4)


def _turned_scene(xyz_map, centers, a):
    """The map (velodyne x, y in channels 2, 4) and bottom centres turned about the sensor by `a` (+ = left)."""
    def turn(v, xi, yi):
        return np.stack([np.cos(a) * v[..., xi] - np.sin(a) * v[..., yi],
                         np.sin(a) * v[..., xi] + np.cos(a) * v[..., yi]], -1)

    turned = xyz_map.copy()
    turned[..., [2, 4]] = turn(xyz_map, 2, 4)
    c_turned = centers.copy()
    c_turned[:, :2] = turn(centers, 0, 1)
    return turned, c_turned


def test_proposal_crop_ray_frame_turns_x_y_by_minus_the_azimuth(rng, tmp_path):
    """`frame="ray"` (ours, student.crop_frame): the centred x, y turned about z by minus the bottom centre's
    azimuth (x along the line of sight); z and the other channels as in the velodyne frame; azimuth 0 is a no-op.
    Turning the whole scene and the centre about the sensor leaves the ray-frame crop unchanged."""
    xyz_map = rng.normal(size=(2, 8, 16, 5)).astype(np.float32)
    boxes = np.array([[0.1, 0.1, 0.6, 0.4], [0.2, 0.5, 0.9, 0.8]], np.float32)
    idx = np.array([1, 0], np.int32)
    centers = np.array([[10.0, -2.0, -1.7], [30.0, 4.0, -1.5]], np.float32)
    velo = np.asarray(ProposalCrop(4, (2, 4, 0))([xyz_map, boxes, idx, centers]))
    ray_layer = ProposalCrop(4, (2, 4, 0), frame="ray")
    ray = np.asarray(ray_layer([xyz_map, boxes, idx, centers]))
    theta = np.arctan2(centers[:, 1], centers[:, 0])[:, None, None]
    x, y = velo[..., 2], velo[..., 4]
    np.testing.assert_allclose(ray[..., 2], np.cos(theta) * x + np.sin(theta) * y, atol=1e-4)
    np.testing.assert_allclose(ray[..., 4], -np.sin(theta) * x + np.cos(theta) * y, atol=1e-4)
    np.testing.assert_allclose(ray[..., [0, 1, 3]], velo[..., [0, 1, 3]], atol=1e-5)
    ahead = centers * np.array([1, 0, 1], np.float32)  # azimuth 0: the velodyne frame
    np.testing.assert_allclose(np.asarray(ray_layer([xyz_map, boxes, idx, ahead])),
                               np.asarray(ProposalCrop(4, (2, 4, 0))([xyz_map, boxes, idx, ahead])), atol=1e-5)
    a = 0.3  # the scene and the centres turned about the sensor by a: the same ray-frame crop
    turned, c_turned = _turned_scene(xyz_map, centers, a)
    np.testing.assert_allclose(np.asarray(ray_layer([turned, boxes, idx, c_turned])), ray, atol=1e-4)
    check_layer(ray_layer, [xyz_map, boxes, idx, centers], tmp_path, trainable=False)
    with pytest.raises(ValueError, match="frame"):
        ProposalCrop(4, frame="box")


def test_away_heading_points_the_axis_away_from_the_sensor():
    """`away_heading`: the velodyne heading -ry - pi/2 of a camera rotation_y axis, turned by pi when it points
    towards the sensor; either sign of the axis gives the same heading."""
    centers = np.array([[10.0, 0.0, -1.7], [10.0, 0.0, -1.7], [0.0, 10.0, -1.7], [10.0, -10.0, -1.7]], np.float32)
    ry = np.array([-np.pi / 2, np.pi / 2, 0.0, 0.5 * np.pi], np.float32)
    # ahead, axis along x (either sign) -> 0; on the left (y = 10), ry 0 is velodyne heading -pi/2 (towards
    # the sensor) -> +pi/2; ahead right at (10, -10), ry pi/2 is heading -pi (towards) -> 0
    want = np.array([0.0, 0.0, np.pi / 2, 0.0])
    got = np.asarray(away_heading(ry, centers))
    np.testing.assert_allclose(np.cos(got - want), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(away_heading(ry + np.float32(np.pi), centers)), got, atol=1e-5)


def test_proposal_crop_proposal_frame_is_the_canonical_roi_frame(rng, tmp_path):
    """`frame="proposal"` (ours, student.crop_frame): the centred x, y turned by minus the axis's away heading;
    the axis's sign does not matter; turning the scene, the centres and the axes about the sensor leaves it."""
    xyz_map = rng.normal(size=(2, 8, 16, 5)).astype(np.float32)
    boxes = np.array([[0.1, 0.1, 0.6, 0.4], [0.2, 0.5, 0.9, 0.8]], np.float32)
    idx = np.array([1, 0], np.int32)
    centers = np.array([[10.0, -2.0, -1.7], [30.0, 4.0, -1.5]], np.float32)
    axes = np.array([0.4, -1.2], np.float32)
    velo = np.asarray(ProposalCrop(4, (2, 4, 0))([xyz_map, boxes, idx, centers]))
    layer = ProposalCrop(4, (2, 4, 0), frame="proposal")
    out = np.asarray(layer([xyz_map, boxes, idx, centers, axes]))
    psi = np.asarray(away_heading(axes, centers))[:, None, None]
    x, y = velo[..., 2], velo[..., 4]
    np.testing.assert_allclose(out[..., 2], np.cos(psi) * x + np.sin(psi) * y, atol=1e-4)
    np.testing.assert_allclose(out[..., 4], -np.sin(psi) * x + np.cos(psi) * y, atol=1e-4)
    np.testing.assert_allclose(out[..., [0, 1, 3]], velo[..., [0, 1, 3]], atol=1e-5)
    np.testing.assert_allclose(np.asarray(layer([xyz_map, boxes, idx, centers, axes - np.float32(np.pi)])), out,
                               atol=1e-4)
    a = 0.3  # scene and centres turned left by a, the axes' rotation_y by -a: the same crop
    turned, c_turned = _turned_scene(xyz_map, centers, a)
    np.testing.assert_allclose(np.asarray(layer([turned, boxes, idx, c_turned, axes - np.float32(a)])), out,
                               atol=1e-4)
    check_layer(layer, [xyz_map, boxes, idx, centers, axes], tmp_path, trainable=False)


def test_turn_bins_shifts_the_relative_distribution_by_the_axis(rng, tmp_path):
    """`TurnBins`: bins relative to the axis pointed away -> the frame's bins, a circular shift by the axis's
    angle in that frame (rotation_y: the away axis; local: minus the ray angle, atan2(x_velo, -y_velo) for the
    camera's atan2(z, x)); whole bins roll exactly, half a bin lands halfway between two, the sum stays 1."""
    n = 16
    w = 2 * np.pi / n
    rel = rng.dirichlet(np.ones(n), size=3).astype(np.float32)  # [3, n]
    centers = np.array([[10.0, 0.0, -1.7], [10.0, -10.0, -1.7], [10.0, 0.0, -1.7]], np.float32)
    # by hand: (1) ahead, ry -pi/2 + 3w is heading -3w, away: rotation_y offset -pi/2 + 3w = -1 bin, local the
    # same (ray angle 0); (2) ahead right (ray angle pi/4 = 2 bins), ry -pi/2 - 5w is heading 5w, towards the
    # sensor, so the axis turns to heading 5w - pi, rotation_y -w: -1 bin, local -w - pi/4: -3 bins;
    # (3) ahead, ry -pi/2 + w/2: -3.5 bins, i.e. 12.5 mod 16
    axes = np.array([-np.pi / 2 + 3 * w, -np.pi / 2 - 5 * w, -np.pi / 2 + 0.5 * w], np.float32)
    ry_layer = TurnBins(n, "rotation_y")
    out = np.asarray(ry_layer([rel, centers, axes]))
    local = np.asarray(TurnBins(n, "local")([rel, centers, axes]))
    for got, row, shift in ((out, 0, -1), (local, 0, -1), (out, 1, -1), (local, 1, -3)):
        np.testing.assert_allclose(got[row], np.roll(rel[row], shift), atol=1e-5)
    np.testing.assert_allclose(out[2], 0.5 * np.roll(rel[2], 12) + 0.5 * np.roll(rel[2], 13), atol=1e-5)
    np.testing.assert_allclose(out.sum(1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(TurnBins(n, "rotation_y")([rel, centers, axes + np.float32(np.pi)])), out,
                               atol=1e-5)  # the axis's sign does not matter
    logs = np.asarray(TurnBins(n, "rotation_y", log=True)([rel, centers, axes]))
    np.testing.assert_allclose(np.exp(logs), out, atol=1e-5)
    check_layer(ry_layer, [rel, centers, axes], tmp_path, trainable=False, training_arg=False)
    with pytest.raises(ValueError, match="rotation_frame"):
        TurnBins(n, "camera")


def test_proposal_crop_rejects_bad_channels():
    with pytest.raises(ValueError, match="3 channels"):
        ProposalCrop(4, (0, 1))
    layer = ProposalCrop(4, (0, 1, 7))
    with pytest.raises(ValueError, match="out of range"):
        layer([np.zeros((1, 4, 4, 5), np.float32), np.zeros((1, 4), np.float32),
               np.zeros(1, np.int32), np.zeros((1, 3), np.float32)])


# --------------------------------------------------------------------------- conv blocks

def _numpy_conv_same(x, kernel, bias):
    """[B, H, W, Ci] * [k, k, Ci, Co] 'same' correlation, stride 1."""
    k = kernel.shape[0]
    p = k // 2
    xp = np.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))
    h, w = x.shape[1:3]
    out = sum(np.einsum("bhwc,co->bhwo", xp[:, i:i + h, j:j + w], kernel[i, j])
              for i in range(k) for j in range(k))
    return out + bias


def test_conv2d_block_matches_numpy(rng, tmp_path):
    x = rng.normal(size=(2, 5, 6, 3)).astype(np.float32)
    layer = Conv2DBlock(4, norm="none")
    out = np.asarray(layer(x))
    kernel, bias = (np.asarray(w) for w in layer.conv.weights)
    np.testing.assert_allclose(out, np.maximum(_numpy_conv_same(x, kernel, bias), 0), atol=1e-4)
    assert layer.compute_output_shape((2, 5, 6, 3)) == (2, 5, 6, 4)
    strided = Conv2DBlock(8, strides=2, norm="batch")
    assert np.asarray(strided(x)).shape == strided.compute_output_shape((2, 5, 6, 3)) == (2, 3, 3, 8)
    check_layer(Conv2DBlock(4, norm="group", groups=2), x, tmp_path)
    check_layer(Conv2DBlock(4, norm="batch"), x, tmp_path)


def test_identity_block_with_zero_kernels_is_relu_of_input(rng, tmp_path):
    x = rng.normal(size=(2, 4, 4, 16)).astype(np.float32)
    block = IdentityBlock((4, 4, 16), name="id")
    block(x)
    for conv in (block.conv1, block.conv2, block.conv3):
        conv.kernel.assign(np.zeros(conv.kernel.shape, np.float32))
    # inference BN at init: (0 - 0) / sqrt(1 + eps) * 1 + 0 = 0 on the main path
    np.testing.assert_allclose(np.asarray(block(x, training=False)), np.maximum(x, 0), atol=1e-5)
    assert sum(isinstance(v, keras.layers.Conv2D) for v in vars(block).values()) == 3
    assert {w.path.split("/")[1] for w in block.weights} >= {"id_conv1", "id_conv2", "id_conv3", "id_bn3"}
    with pytest.raises(ValueError, match="ConvBlock"):
        IdentityBlock((4, 4, 8))(x)
    check_layer(IdentityBlock((4, 4, 16)), x, tmp_path)


def test_conv_block_projection_shortcut_and_stride(rng, tmp_path):
    x = rng.normal(size=(2, 6, 6, 3)).astype(np.float32)
    block = ConvBlock((4, 4, 8), strides=2)
    assert np.asarray(block(x)).shape == (2, 3, 3, 8) == block.compute_output_shape((2, 6, 6, 3))
    for conv in (block.conv1, block.conv2, block.conv3):
        conv.kernel.assign(np.zeros(conv.kernel.shape, np.float32))
    proj = rng.normal(size=(3, 8)).astype(np.float32)
    block.shortcut_conv.kernel.assign(proj[None, None])
    block.shortcut_conv.bias.assign(np.zeros(8, np.float32))
    eps = block.bn_epsilon
    expected = np.maximum(np.einsum("bhwc,co->bhwo", x[:, ::2, ::2], proj) / np.sqrt(1 + eps), 0)
    np.testing.assert_allclose(np.asarray(block(x, training=False)), expected, atol=1e-4)
    assert sum(isinstance(v, keras.layers.Conv2D) for v in vars(block).values()) == 4
    check_layer(ConvBlock((4, 4, 8), strides=2), x, tmp_path)


# --------------------------------------------------------------------------- self-attention

def test_sa_block_shape_and_dropout_only_in_training(rng, tmp_path):
    x = rng.normal(size=(3, 4, 4, 8)).astype(np.float32)
    block = SelfAttentionBlock(num_heads=1, dropout=0.5, ffn_filters=4)
    y1 = np.asarray(block(x, training=False))
    y2 = np.asarray(block(x, training=False))
    assert y1.shape == (3, 4, 4, 8) == block.compute_output_shape((3, 4, 4, 8))
    np.testing.assert_array_equal(y1, y2)  # inference is deterministic
    yt = np.asarray(block(x, training=True))
    assert not np.allclose(yt, y1)  # dropout acts in training
    assert block.attention.num_heads == 1 and block.ffn1.filters == 4 and block.ffn2.filters == 8
    check_layer(SelfAttentionBlock(dropout=0.5), x, tmp_path)


def test_sa_block_matches_its_definition_and_attends_globally(rng):
    x = rng.normal(size=(2, 3, 3, 6)).astype(np.float32)
    block = SelfAttentionBlock(dropout=0.0)
    out = np.asarray(block(x))
    seq = x.reshape(2, 9, 6)
    h = block.norm1(seq)
    r = seq + np.asarray(block.attention(h, h))
    ref = r + np.asarray(block.ffn2(np.maximum(np.asarray(block.ffn1(block.norm2(r))), 0)))
    np.testing.assert_allclose(out, ref.reshape(2, 3, 3, 6), atol=1e-5)
    # a change at one position reaches every other position (global receptive field)
    x2 = x.copy()
    x2[0, 0, 0] += 3.0 * rng.normal(size=6).astype(np.float32)  # not a uniform shift (LayerNorm removes that)
    diff = np.abs(np.asarray(block(x2)) - out)[0].max(-1)  # [3, 3]
    assert np.all(diff > 1e-6)


def test_sa_block_attention_equals_keras_mha_with_gradients(rng):
    """The 2-D matmul attention (issue 15 speed) is MultiHeadAttention's, values and gradients."""
    import tensorflow as tf

    x = tf.constant(rng.normal(size=(3, 4, 4, 8)).astype(np.float32))
    for heads in (1, 2):
        block = SelfAttentionBlock(num_heads=heads, key_dim=5, dropout=0.0)
        block(x)
        h = tf.reshape(block.norm1(tf.reshape(x, (3, 16, 8))), (3, 16, 8))
        weights = block.attention.trainable_weights
        assert len(weights) == 8  # q, k, v, output kernels and biases: all used
        got = []
        for fn in (lambda t: block._self_attention(t, False), lambda t: block.attention(t, t)):
            with tf.GradientTape() as tape:
                tape.watch(h)
                y = fn(h)
                loss = tf.reduce_sum(y * tf.sin(3.0 * y))
            got.append([y] + tape.gradient(loss, [h] + weights))
        for a, b in zip(got[0], got[1]):
            # float32 sums in another order: the tolerance scales with the array (gradients reach ~8;
            # a wrong attention formula differs by O(1))
            b = np.asarray(b)
            np.testing.assert_allclose(np.asarray(a), b, rtol=1e-5, atol=1e-5 * max(1.0, float(np.abs(b).max())))


# --------------------------------------------------------------------------- heads

def test_circular_mean_and_softmax_channel(rng, tmp_path):
    probs = rng.dirichlet(np.ones(16), size=5).astype(np.float32)
    layer = CircularMean(16)
    np.testing.assert_allclose(np.asarray(layer(probs)), circular_mean(probs), atol=1e-5)
    onehot = np.eye(16, dtype=np.float32)[[3, 8, 12]]
    np.testing.assert_allclose(np.asarray(layer(onehot)), bin_centers(16)[[3, 8, 12]], atol=1e-6)
    check_layer(layer, probs, tmp_path, trainable=False)

    logits = rng.normal(size=(4, 3, 2)).astype(np.float32)
    sm = SoftmaxChannel(1)
    e = np.exp(logits)
    np.testing.assert_allclose(np.asarray(sm(logits)), e[..., 1] / e.sum(-1), atol=1e-6)
    check_layer(sm, logits, tmp_path, trainable=False)


def test_cue_direction_folds_the_axis_and_lets_the_logit_alone_pick_front_or_back():
    """`CueDirection` (student.cue_head, ours): the output sums to 1, is the half-turn-folded distribution
    with sigmoid(logit) of it on the bins within 90 degrees of "away" (a bin at 90 degrees shares), so the
    input's own front / back has no say."""
    from wspct3d_tf.geometry.angles import bin_centers
    from wspct3d_tf.models.student_layers import CueDirection

    rng = np.random.default_rng(0)
    n = 16
    p = rng.random((5, n)).astype(np.float32)
    p /= p.sum(1, keepdims=True)
    logit = np.array([[-3.0], [0.0], [1.0], [4.0], [-0.5]], np.float32)
    out = np.asarray(CueDirection(n)([p, logit]))
    np.testing.assert_allclose(out.sum(1), 1.0, atol=1e-6)
    folded = 0.5 * (p + np.roll(p, n // 2, axis=1))
    ang = np.abs(bin_centers(n))
    front = np.where(np.isclose(ang, np.pi / 2), 0.5, (ang < np.pi / 2).astype(float))
    away = 1.0 / (1.0 + np.exp(-logit))
    np.testing.assert_allclose(out, 2 * folded * (away * front + (1 - away) * (1 - front)), atol=1e-6)
    strict = ang < np.pi / 2 - 1e-6  # the bins strictly in front hold the logit's share of their folded mass
    np.testing.assert_allclose(out[:, strict].sum(1), 2 * away[:, 0] * folded[:, strict].sum(1), atol=1e-6)
    swapped = np.roll(p, n // 2, axis=1)  # the input turned round: the same output
    np.testing.assert_allclose(np.asarray(CueDirection(n)([swapped, logit])), out, atol=1e-6)
    assert CueDirection.from_config(CueDirection(n, gain=4.0).get_config()).gain == 4.0
    np.testing.assert_allclose(np.asarray(CueDirection(n, gain=4.0)([p, logit / 4.0])), out, atol=1e-6)
    with pytest.raises(ValueError, match="even"):
        CueDirection(15)

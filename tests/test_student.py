"""Students of variants 0-5: build from the variant configs, output contract, training step,
architecture differences between variants, .keras reload. Tiny maps and crops throughout."""

from __future__ import annotations

import keras
import numpy as np
import pytest
import tensorflow as tf

from wspct3d_tf.config import load_config
from wspct3d_tf.errors import ConfigError
from wspct3d_tf.geometry.angles import circular_mean
from wspct3d_tf.models.factory import (
    benchmark_inputs,
    build_student,
    variant_student_config,
    xyz_channel_indices,
)
from wspct3d_tf.models.resnet import ResNetBackbone, count_bottleneck_blocks
from wspct3d_tf.models.student import INPUT_NAMES, OUTPUT_NAMES
from wspct3d_tf.models.student_layers import Conv2DBlock, SelfAttentionBlock

MAP_SHAPE = (16, 64, 5)
MASK = 16
TINY = {"student.crop_size": 32, "student.sa_grid": 8, "student.mask_size": MASK, "student.sa_channels": 16,
        "student.fc_units": 32, "student.map_filters": [8, 16]}
N = 4


@pytest.fixture(scope="module")
def models():
    keras.utils.set_random_seed(0)
    return {v: build_student(load_config(f"variant{v}", TINY).student, MAP_SHAPE) for v in range(6)}


@pytest.fixture(scope="module")
def batch():
    inp = benchmark_inputs(N, MAP_SHAPE, frames=2, seed=1)
    inp["xyz_map"] = (inp["xyz_map"] / 10.0).astype(np.float32)
    return inp


def _walk(model):
    for layer in model.layers:
        yield layer
        if isinstance(layer, keras.Model):
            yield from _walk(layer)


def _count(model, cls):
    return sum(isinstance(layer, cls) for layer in _walk(model))


@pytest.mark.parametrize("variant", range(6))
def test_output_contract(models, batch, variant):
    model = models[variant]
    assert set(model.input) == set(INPUT_NAMES)
    out = model(batch, training=False)
    assert set(out) == set(OUTPUT_NAMES)
    shapes = {k: tuple(v.shape) for k, v in out.items()}
    assert shapes["class_prob"] == (N,) and shapes["rotation"] == (N,)
    assert shapes["rotation_prob"] == (N, 16) and shapes["rotation_logits"] == (N, 16)
    assert shapes["mask_prob"] == (N, MASK, MASK) and shapes["mask_logits"] == (N, MASK, MASK, 2)
    assert shapes["class_logits"] == (N, 2)
    rp = np.asarray(out["rotation_prob"])
    np.testing.assert_allclose(rp.sum(-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out["rotation"]), circular_mean(rp), atol=1e-4)
    cl = np.asarray(out["class_logits"])
    np.testing.assert_allclose(np.asarray(out["class_prob"]), 0.5 * (1 + np.tanh((cl[:, 1] - cl[:, 0]) / 2)),
                               atol=1e-5)  # softmax channel 1, overflow-free
    mp = np.asarray(out["mask_prob"])
    assert np.all((mp >= 0) & (mp <= 1))


@pytest.mark.parametrize("variant", [0, 4])
def test_box_indices_route_proposals_to_their_frame(models, batch, variant):
    """Same box on two identical frames -> same output; on a different frame -> different."""
    model = models[variant]
    same = dict(batch, xyz_map=np.repeat(batch["xyz_map"][:1], 2, 0),
                boxes=np.repeat(batch["boxes"][:1], 2, 0), bottom_centers=np.repeat(batch["bottom_centers"][:1], 2, 0),
                box_indices=np.array([0, 1], np.int32))
    out = model(same, training=False)
    # relative tolerance too: an untrained ResNet's logits reach the hundreds, where float32 kernels
    # that split work differently per row (seen on an AMD EPYC) differ in the 7th digit
    np.testing.assert_allclose(np.asarray(out["class_logits"])[0], np.asarray(out["class_logits"])[1],
                               rtol=1e-5, atol=1e-5)
    diff = dict(same, xyz_map=batch["xyz_map"])
    out2 = model(diff, training=False)
    assert not np.allclose(np.asarray(out2["class_logits"])[0], np.asarray(out2["class_logits"])[1],
                           rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def train_batch():
    # 16 proposals: BatchNorm statistics over only 4 values per channel (ResNet stage 5 is
    # 1 x 1 at crop 32) make the loss too rough for a two-step descent check.
    inp = benchmark_inputs(16, MAP_SHAPE, frames=2, seed=2)
    inp["xyz_map"] = (inp["xyz_map"] / 10.0).astype(np.float32)
    return {k: tf.constant(v) for k, v in inp.items()}


@pytest.mark.parametrize("variant", range(6))
def test_training_steps_reduce_a_toy_loss(models, train_batch, variant):
    model = models[variant]
    n = int(train_batch["boxes"].shape[0])
    rng = np.random.default_rng(variant)
    cls_t = tf.constant(np.arange(n) % 2, tf.int32)
    rot_t = tf.constant(rng.integers(0, 16, n), tf.int32)
    mask_t = tf.constant((rng.uniform(size=(n, MASK, MASK)) > 0.5).astype(np.float32))
    # Same dropout masks in every call (seed-generator states restored), so the toy loss
    # is a deterministic function of the weights and descent is what is measured.
    seeds = [v for v in model.variables if "seed_generator" in v.path]
    assert len(seeds) == 3 * {0: 0, 1: 2, 2: 2, 3: 0, 4: 4, 5: 4}[variant]  # MHA + 2 Dropout per SA block
    seed_state = [np.array(v) for v in seeds]

    def toy_loss():
        for v, state in zip(seeds, seed_state):
            v.assign(state)
        out = model(train_batch, training=True)
        cls = keras.losses.sparse_categorical_crossentropy(cls_t, out["class_logits"], from_logits=True)
        rot = keras.losses.sparse_categorical_crossentropy(rot_t, out["rotation_logits"], from_logits=True)
        msk = keras.losses.binary_crossentropy(mask_t[..., None], out["mask_prob"][..., None])
        return tf.reduce_mean(cls) + tf.reduce_mean(rot) + tf.reduce_mean(msk)

    opt = keras.optimizers.SGD(1e-2, global_clipnorm=1.0)
    weights = model.trainable_weights
    losses = []
    for _ in range(2):
        with tf.GradientTape() as tape:
            loss = toy_loss()
        losses.append(float(loss))
        grads = tape.gradient(loss, weights)
        assert all(g is not None for g in grads)  # every weight gets a gradient
        opt.apply(grads, weights)
    assert np.isfinite(losses).all()
    assert float(toy_loss()) < losses[0]


def test_variant_architectures_differ_as_the_paper_says(models):
    sa = {v: _count(m, SelfAttentionBlock) for v, m in models.items()}
    assert sa == {0: 0, 1: 2, 2: 2, 3: 0, 4: 4, 5: 4}
    # N SA blocks side by side with N Conv2D blocks (named conv_block{k})
    for v, m in models.items():
        assert sum(layer.name.startswith("conv_block") for layer in m.layers) == sa[v]
    blocks = {v: count_bottleneck_blocks(m) for v, m in models.items()}
    assert blocks == {0: 0, 1: 17, 2: 16, 3: 17, 4: 16, 5: 16}  # ResNet53 = ResNet50 + 1 bottleneck block
    resnets = {v: [layer for layer in m.layers if isinstance(layer, ResNetBackbone)] for v, m in models.items()}
    assert not resnets[0]
    assert [r.depth for v in (1, 2, 3, 4, 5) for r in resnets[v]] == [53, 50, 53, 50, 50]
    # the blocks' Conv2D sub-layers are not in model.layers: count conv kernels among the weights
    kernels = {v: sum(w.path.endswith("kernel") for w in r[0].weights) for v, r in resnets.items() if r}
    assert kernels[1] - kernels[2] == 3 and kernels[3] == kernels[1] and kernels[4] == kernels[2]
    assert kernels[2] == 53  # ResNet50: 49 convs of the main path + 4 projection shortcuts
    assert models[5].count_params() == models[4].count_params()  # 4 vs 5 differ only in proposals
    assert models[1].count_params() > models[2].count_params()
    assert _count(models[0], Conv2DBlock) > 0


def test_variant_zero_is_vs3d_layout(models):
    m = models[0]
    names = [layer.name for layer in m.layers]
    assert sum(n.startswith("map_conv") for n in names) == 10  # 5 stages x 2 convs
    assert sum(n.startswith("crop_conv") for n in names) == 8
    assert sum(n.startswith("decoder_conv") for n in names) == 6
    assert m.get_layer("roi_align").crop_size == 2
    assert m.get_layer("proposal_crop").crop_size == 32
    assert all(m.get_layer(f"map_conv1_{k}").norm == "group" for k in (1, 2))


def test_keras_round_trip_safe_mode(models, batch, tmp_path):
    model = models[4]
    path = tmp_path / "student.keras"
    model.save(path)
    loaded = keras.saving.load_model(path, safe_mode=True)
    ref, out = model(batch, training=False), loaded(batch, training=False)
    for k in OUTPUT_NAMES:
        np.testing.assert_allclose(np.asarray(out[k]), np.asarray(ref[k]), atol=1e-6)
    assert type(loaded).__name__ == "StudentNet" and loaded.get_config() == model.get_config()


def test_builder_errors_and_channel_indices():
    with pytest.raises(ConfigError, match="multiple of 32"):
        build_student(variant_student_config(2, crop_size=48, sa_grid=8), MAP_SHAPE)
    with pytest.raises(ConfigError, match="unknown"):
        build_student(variant_student_config(2, backbone="vgg"), MAP_SHAPE)
    with pytest.raises(ConfigError, match="power of two"):
        build_student(variant_student_config(2, crop_size=96, sa_grid=32), MAP_SHAPE)
    assert xyz_channel_indices(["x", "y", "z", "range", "reflectance"]) == (0, 1, 2)
    assert xyz_channel_indices(["range", "z", "y", "x"]) == (3, 2, 1)
    assert xyz_channel_indices(["height", "range", "reflectance"]) == ()


def test_gather_crop_copy_gives_the_same_outputs(models, batch):
    from wspct3d_tf.models.student_export import tflite_compatible_copy

    model = models[2]
    clone = tflite_compatible_copy(model)
    assert clone.get_layer("proposal_crop").impl == "gather" and model.get_layer("proposal_crop").impl != "gather"
    ref, out = model(batch, training=False), clone(batch, training=False)
    for k in ("class_logits", "rotation_logits", "mask_logits"):
        np.testing.assert_allclose(np.asarray(out[k]), np.asarray(ref[k]), rtol=1e-4, atol=1e-4)


def test_benchmark_student_reports_time_and_memory():
    from wspct3d_tf.models.factory import benchmark_student

    r = benchmark_student(0, num_proposals=2, crop_size=32, repeats=2, map_shape=MAP_SHAPE)
    assert r["variant"] == 0 and r["num_proposals"] == 2 and r["crop_size"] == 32
    assert r["median_ms"] >= r["min_ms"] > 0 and r["median_cpu_ms"] > 0
    assert r["params"] > 0 and r["device"] == "CPU"
    if r["peak_mem_mb"] is not None:  # Linux /proc
        assert r["peak_mem_mb"] >= r["baseline_mem_mb"] > 0


def test_paper_three_channel_map_without_xyz_builds():
    """The paper's (height, range, reflectance) map: nothing to subtract, same contract."""
    model = build_student(variant_student_config(0, mask_size=MASK, fc_units=32), (16, 64, 3), xyz_channels=())
    assert model.get_layer("proposal_crop").xyz_channels == ()
    inp = benchmark_inputs(3, (16, 64, 3), frames=1, seed=4)
    out = model(inp, training=False)
    assert tuple(out["mask_prob"].shape) == (3, MASK, MASK) and tuple(out["class_prob"].shape) == (3,)


def _bins(mass: dict, n: int = 16) -> np.ndarray:
    p = np.zeros(n, np.float32)
    for k, v in mass.items():
        p[k] = v
    return p


def test_rotation_decodes_agree_on_one_mode_and_axial_keeps_the_axis_of_two():
    """decode_rotation: VS3D's circular mean vs the axial decode, on hand-made distributions."""
    from wspct3d_tf.geometry.angles import bin_centers
    from wspct3d_tf.models.student_layers import decode_rotation

    b = bin_centers(16)  # -pi + k pi / 8
    one_hot = np.eye(16, dtype=np.float32)
    for mode in ("mean", "axial"):
        got = np.asarray(decode_rotation(one_hot, mode))
        np.testing.assert_allclose(np.cos(got - b), 1.0, atol=1e-5)  # every bin centre exactly
    # two bins either side of -pi/2 (bins 3 and 5, 0.5 each) -> -pi/2
    both = np.asarray(decode_rotation(np.stack([_bins({3: 0.5, 5: 0.5})]), "axial"))
    np.testing.assert_allclose(both, [-np.pi / 2], atol=1e-5)
    # front / back bimodal: 0.6 at bin 4 (-90 deg), 0.4 at bin 13 (112.5 deg, 22.5 deg past the
    # opposite). By hand: mean vector (-0.1531, -0.2304) -> -123.6 deg (33.6 off the main mode);
    # doubled angles 0.6 e^{-i 180} + 0.4 e^{-i 135} = (-0.8828, -0.2828) -> axis -81.1 deg, and the
    # mean's component along it is +0.204, so the decode keeps -81.1 (8.9 off the main mode).
    p = np.stack([_bins({4: 0.6, 13: 0.4})])
    np.testing.assert_allclose(np.degrees(np.asarray(decode_rotation(p, "mean"))), [-123.6], atol=0.1)
    np.testing.assert_allclose(np.degrees(np.asarray(decode_rotation(p, "axial"))), [-81.1], atol=0.1)
    # exactly opposite modes: the heavier one gives the direction (0.6 at bin 12 = +90 deg)
    p = np.stack([_bins({4: 0.4, 12: 0.6}), _bins({4: 0.6, 12: 0.4})])
    np.testing.assert_allclose(np.asarray(decode_rotation(p, "axial")), [np.pi / 2, -np.pi / 2], atol=1e-5)
    with pytest.raises(ValueError, match="rotation decode"):
        decode_rotation(p, "median")


def test_rotation_decode_is_a_validated_config_value():
    cfg = load_config("variant5")
    assert cfg.distill.rotation_decode == "mean"  # VS3D's prob_to_rot
    assert load_config("variant5", {"distill.rotation_decode": "axial"}).distill.rotation_decode == "axial"
    with pytest.raises(ConfigError, match="rotation_decode"):
        load_config("variant5", {"distill.rotation_decode": "mode"})


def test_flatten_fusion_keeps_where_a_feature_lies_and_round_trips(batch, tmp_path):
    """`student.fusion`: "gap" pools each branch to one vector (a feature's place in the crop is
    lost); "flatten" (VS3D's fusion) feeds every cell, so the head's input width is g*g*2D + (s/32)^2*2048."""
    keras.utils.set_random_seed(0)
    gap = build_student(load_config("variant4", TINY).student, MAP_SHAPE)
    flat = build_student(load_config("variant4", {**TINY, "student.fusion": "flatten"}).student, MAP_SHAPE)
    g, d = TINY["student.sa_grid"], TINY["student.sa_channels"]
    local = (TINY["student.crop_size"] // 32) ** 2 * 2048
    assert gap.get_layer("branch_concat").output.shape[-1] == 2 * d + 2048
    assert flat.get_layer("branch_concat").output.shape[-1] == g * g * 2 * d + local
    with pytest.raises(ValueError):
        gap.get_layer("global_flatten")
    out = flat(batch, training=False)
    assert set(out) == set(OUTPUT_NAMES) and tuple(out["rotation_prob"].shape) == (N, 16)
    path = tmp_path / "flat.keras"
    flat.save(path)
    loaded = keras.saving.load_model(path, safe_mode=True)
    assert loaded.get_config()["fusion"] == "flatten"
    np.testing.assert_allclose(np.asarray(loaded(batch, training=False)["rotation_prob"]),
                               np.asarray(out["rotation_prob"]), atol=1e-6)


def test_rotation_frame_is_a_config_value_recorded_and_saved(tmp_path):
    """student.rotation_frame: "local" (ours, the default) or VS3D's "rotation_y"; the model records
    its frame, a saved model keeps it, and a student saved before the frame was recorded reads as
    "local" (what it was trained on)."""
    from wspct3d_tf.models.student_layers import student_rotation_frame

    assert load_config("variant5").student.rotation_frame == "local"
    with pytest.raises(ConfigError, match="student.rotation_frame"):
        load_config("variant5", {"student.rotation_frame": "alpha"})
    for variant in (0, 4):
        model = build_student(load_config(f"variant{variant}", {**TINY, "student.rotation_frame": "rotation_y"}).student,
                              MAP_SHAPE)
        assert student_rotation_frame(model) == "rotation_y"
        path = tmp_path / f"v{variant}.keras"
        model.save(path)
        assert student_rotation_frame(keras.saving.load_model(path, safe_mode=True)) == "rotation_y"
        old = {k: v for k, v in model.get_config().items() if k != "rotation_frame"}
        assert type(model).from_config(old).rotation_frame == "local"
        assert build_student(load_config(f"variant{variant}", TINY).student, MAP_SHAPE).rotation_frame == "local"
    with pytest.raises(ValueError, match="rotation_frame"):
        type(model).from_config(dict(old, rotation_frame="yaw"))


def test_fusion_is_a_validated_config_value():
    assert load_config("variant5").student.fusion == "gap"
    with pytest.raises(ConfigError, match="student.fusion"):
        load_config("variant5", {"student.fusion": "max"})


def test_position_input_feeds_the_bottom_centre_to_the_heads_and_round_trips(batch, tmp_path):
    """`student.position_input` (ours, off): the proposal's bottom centre / 20 m is appended to the fused
    features the FC heads read (the crops are centred on it, so nothing else tells the heads where a car
    stands); off, the heads' input is the paper's two pooled branches only."""
    from wspct3d_tf.models.student import POSITION_SCALE

    assert load_config("variant5").student.position_input is False
    keras.utils.set_random_seed(0)
    off = build_student(load_config("variant4", TINY).student, MAP_SHAPE)
    on = build_student(load_config("variant4", {**TINY, "student.position_input": True}).student, MAP_SHAPE)
    d = TINY["student.sa_channels"]
    assert off.get_layer("branch_concat").output.shape[-1] == 2 * d + 2048
    assert on.get_layer("branch_concat").output.shape[-1] == 2 * d + 2048 + 3
    with pytest.raises(ValueError):
        off.get_layer("position_scale")
    fused = keras.Model(on.inputs, on.get_layer("branch_concat").output)(batch, training=False)
    np.testing.assert_allclose(np.asarray(fused)[:, -3:], batch["bottom_centers"] * POSITION_SCALE, rtol=1e-6)
    out = on(batch, training=False)
    path = tmp_path / "pos.keras"
    on.save(path)
    loaded = keras.saving.load_model(path, safe_mode=True)
    assert loaded.get_config()["position_input"] is True
    np.testing.assert_allclose(np.asarray(loaded(batch, training=False)["rotation_prob"]),
                               np.asarray(out["rotation_prob"]), atol=1e-6)
    old = {k: v for k, v in on.get_config().items() if k != "position_input"}
    assert type(on).from_config(old).position_input is False  # students saved before the option: the paper's
    with pytest.raises(ConfigError, match="position_input"):
        load_config("variant0", {"student.position_input": True})  # VS3D's student has no such input


def test_rotation_dropout_acts_on_the_rotation_head_in_training_only_and_round_trips(batch, tmp_path):
    """`student.rotation_dropout` (ours, a probe; 0 = the paper): dropout before each rotation FC layer. In
    training two calls give other rotation bins while the class head is untouched; at inference it is off."""
    assert load_config("variant5").student.rotation_dropout == 0.0
    keras.utils.set_random_seed(0)
    off = build_student(load_config("variant4", TINY).student, MAP_SHAPE)
    assert not any("rotation_dropout" in layer.name for layer in _walk(off))
    # Variant 3 has no SA block, whose attention dropout would make the class head differ between calls too.
    on = build_student(load_config("variant3", {**TINY, "student.rotation_dropout": 0.5}).student, MAP_SHAPE)
    assert [layer.name for layer in _walk(on) if "rotation_dropout" in layer.name] == [
        "rotation_dropout1", "rotation_dropout2"]
    a, b = on(batch, training=True), on(batch, training=True)
    assert not np.allclose(np.asarray(a["rotation_logits"]), np.asarray(b["rotation_logits"]))
    np.testing.assert_allclose(np.asarray(a["class_logits"]), np.asarray(b["class_logits"]), atol=1e-6)
    inf1, inf2 = on(batch, training=False), on(batch, training=False)
    np.testing.assert_array_equal(np.asarray(inf1["rotation_prob"]), np.asarray(inf2["rotation_prob"]))
    path = tmp_path / "rot_dropout.keras"
    on.save(path)
    loaded = keras.saving.load_model(path, safe_mode=True)
    assert loaded.get_config()["rotation_dropout"] == 0.5
    np.testing.assert_allclose(np.asarray(loaded(batch, training=False)["rotation_prob"]),
                               np.asarray(inf1["rotation_prob"]), atol=1e-6)
    old = {k: v for k, v in on.get_config().items() if k != "rotation_dropout"}
    assert type(on).from_config(old).rotation_dropout == 0.0  # students saved before the option: the paper's
    with pytest.raises(ConfigError, match="rotation_dropout"):
        load_config("variant4", {"student.rotation_dropout": 1.0})
    with pytest.raises(ConfigError, match="rotation_dropout"):
        load_config("variant0", {"student.rotation_dropout": 0.5})  # VS3D's student has no such option


def test_map_roi_off_reads_only_the_centred_crop_and_round_trips(batch, tmp_path):
    """`student.map_roi: false` (ours, a probe; on = the paper): no RoIAlign of the map backbone (whose
    features carry the map's absolute coordinates) in either branch, so the outputs depend on the map only
    through the proposals' crops: changing the map far from every crop changes nothing; on, it does."""
    assert load_config("variant5").student.map_roi is True
    keras.utils.set_random_seed(0)
    on = build_student(load_config("variant4", TINY).student, MAP_SHAPE)
    off = build_student(load_config("variant4", {**TINY, "student.map_roi": False}).student, MAP_SHAPE)
    assert not any(layer.name.startswith(("map_stage", "global_roi", "local_roi")) for layer in off.layers)
    assert any(layer.name == "global_roi_align" for layer in on.layers)
    # a copy of the batch whose map differs only in the columns right of every crop box (x2 < 0.5)
    narrow = dict(batch, boxes=np.asarray(batch["boxes"], np.float32) * np.array([1, 0.45, 1, 0.45], np.float32))
    changed = dict(narrow, xyz_map=np.asarray(narrow["xyz_map"]).copy())
    changed["xyz_map"][:, :, MAP_SHAPE[1] * 3 // 4:, :] += 3.0
    for model, same in ((off, True), (on, False)):
        a, b = (model(x, training=False) for x in (narrow, changed))
        a, b = (np.concatenate([np.asarray(o["rotation_logits"]), np.asarray(o["class_logits"])], -1) for o in (a, b))
        assert np.allclose(a, b, rtol=1e-5, atol=1e-5) is same, model.name
    path = tmp_path / "noroi.keras"
    off.save(path)
    loaded = keras.saving.load_model(path, safe_mode=True)
    assert loaded.get_config()["map_roi"] is False
    np.testing.assert_allclose(np.asarray(loaded(narrow, training=False)["rotation_prob"]),
                               np.asarray(off(narrow, training=False)["rotation_prob"]), atol=1e-6)
    old = {k: v for k, v in on.get_config().items() if k != "map_roi"}
    assert type(on).from_config(old).map_roi is True  # students saved before the option: the paper's
    with pytest.raises(ConfigError, match="map_roi"):
        load_config("variant0", {"student.map_roi": False})  # VS3D's student always reads its map features


def test_crop_frame_is_a_validated_config_value_that_reaches_the_crop():
    """`student.crop_frame` (ours, a probe: "ray"; "velodyne" = VS3D) sets the student's ProposalCrop frame."""
    assert load_config("variant5").student.crop_frame == "velodyne"
    ray = build_student(load_config("variant4", {**TINY, "student.crop_frame": "ray"}).student, MAP_SHAPE)
    assert ray.get_layer("proposal_crop").frame == "ray" and ray.get_config()["crop_frame"] == "ray"
    old = {k: v for k, v in ray.get_config().items() if k != "crop_frame"}
    assert type(ray).from_config(old).get_layer("proposal_crop").frame == "velodyne"
    with pytest.raises(ConfigError, match="crop_frame"):
        load_config("variant4", {"student.crop_frame": "box"})
    with pytest.raises(ConfigError, match="crop_frame"):
        load_config("variant0", {"student.crop_frame": "ray"})


def _turned_inputs(inp: dict, angle: float, channels=(0, 1)) -> dict:
    """The inputs of the scene turned about the velodyne z axis by `angle` (+ = left): the map's x, y values
    and the bottom centres turned, the axes' rotation_y minus the angle; the map's cells and boxes unmoved."""
    c, s = np.cos(angle), np.sin(angle)
    out = {k: np.array(v) for k, v in inp.items()}
    xi, yi = channels
    m = out["xyz_map"]
    m[..., xi], m[..., yi] = c * inp["xyz_map"][..., xi] - s * inp["xyz_map"][..., yi], \
        s * inp["xyz_map"][..., xi] + c * inp["xyz_map"][..., yi]
    b = out["bottom_centers"]
    b[:, 0], b[:, 1] = c * inp["bottom_centers"][:, 0] - s * inp["bottom_centers"][:, 1], \
        s * inp["bottom_centers"][:, 0] + c * inp["bottom_centers"][:, 1]
    out["proposal_axes"] = (inp["proposal_axes"] - angle).astype(np.float32)
    return {k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in out.items()}


def test_crop_frame_proposal_student_reads_the_axes_and_predicts_relative_to_them(batch, tmp_path):
    """`student.crop_frame: proposal` (ours, the canonical RoI frame): a fifth input (the proposals' axes);
    the axis's sign changes nothing; with the crop the only input (map_roi off, no position), turning the
    scene about the sensor by two bins rolls the rotation_y bins by minus two bins exactly and leaves the
    local bins (the teacher's frame) as they are; save / load with safe_mode; variant 0 refuses it."""
    from wspct3d_tf.models.student import AXES_INPUT, student_feed, takes_proposal_axes

    rng = np.random.default_rng(3)
    inp = dict(batch, proposal_axes=rng.uniform(-3, 3, N).astype(np.float32))
    inp["bottom_centers"] = np.abs(np.asarray(inp["bottom_centers"])).astype(np.float32)
    over = {**TINY, "student.crop_frame": "proposal", "student.map_roi": False, "student.proposal_axis": "geometric"}
    keras.utils.set_random_seed(0)
    models = {f: build_student(load_config("variant4", {**over, "student.rotation_frame": f}).student, MAP_SHAPE)
              for f in ("rotation_y", "local")}
    ry = models["rotation_y"]
    assert takes_proposal_axes(ry) and set(ry.input) == set(INPUT_NAMES) | {AXES_INPUT}
    assert not takes_proposal_axes(build_student(load_config("variant4", TINY).student, MAP_SHAPE))
    with pytest.raises(ValueError, match="axes"):
        student_feed(ry, *(inp[k] for k in INPUT_NAMES))
    out = {f: np.asarray(m(inp, training=False)["rotation_prob"]) for f, m in models.items()}
    np.testing.assert_allclose(out["rotation_y"].sum(1), 1.0, atol=1e-5)
    flipped = dict(inp, proposal_axes=(inp["proposal_axes"] + np.pi).astype(np.float32))
    np.testing.assert_allclose(np.asarray(ry(flipped, training=False)["rotation_prob"]), out["rotation_y"], atol=1e-4)
    turned = _turned_inputs(inp, 2 * (2 * np.pi / 16))
    np.testing.assert_allclose(np.asarray(ry(turned, training=False)["rotation_prob"]),
                               np.roll(out["rotation_y"], -2, axis=1), atol=1e-4)
    np.testing.assert_allclose(np.asarray(models["local"](turned, training=False)["rotation_prob"]), out["local"],
                               atol=1e-4)
    path = tmp_path / "canonical.keras"
    ry.save(path)
    loaded = keras.saving.load_model(path, safe_mode=True)
    assert loaded.get_config()["crop_frame"] == "proposal" and takes_proposal_axes(loaded)
    np.testing.assert_allclose(np.asarray(loaded(inp, training=False)["rotation_prob"]), out["rotation_y"], atol=1e-6)
    with pytest.raises(ConfigError, match="crop_frame"):
        load_config("variant0", {"student.crop_frame": "proposal"})


def test_direction_cue_student_reads_the_cues_and_round_trips(batch, tmp_path):
    """`student.direction_cue` (ours): an extra input `direction_cues` [N, 8] joins the fused features; the
    outputs depend on it, `student_feed` refuses to guess it, and the model saves / loads with safe_mode."""
    from wspct3d_tf.models.student import CUE_INPUT, CUE_SIZE, student_feed, takes_direction_cues

    rng = np.random.default_rng(5)
    inp = dict(batch, direction_cues=rng.normal(size=(N, CUE_SIZE)).astype(np.float32))
    keras.utils.set_random_seed(0)
    model = build_student(load_config("variant4", {**TINY, "student.direction_cue": True}).student, MAP_SHAPE)
    assert takes_direction_cues(model) and set(model.input) == set(INPUT_NAMES) | {CUE_INPUT}
    with pytest.raises(ValueError, match="cues"):
        student_feed(model, *(inp[k] for k in INPUT_NAMES))
    out = model(inp, training=False)
    other = model(dict(inp, direction_cues=np.zeros((N, CUE_SIZE), np.float32)), training=False)
    for k in ("rotation_logits", "class_logits"):  # (an untrained head's softmax may saturate)
        assert np.abs(np.asarray(out[k]) - np.asarray(other[k])).max() > 1e-4, k
    path = tmp_path / "cue.keras"
    model.save(path)
    loaded = keras.saving.load_model(path, safe_mode=True)
    assert loaded.get_config()["direction_cue"] is True
    np.testing.assert_allclose(np.asarray(loaded(inp, training=False)["rotation_logits"]),
                               np.asarray(out["rotation_logits"]), rtol=1e-5, atol=1e-4)


def test_cue_head_student_takes_its_direction_from_the_cue_alone(batch, tmp_path):
    """`student.cue_head` (ours): with the crop frame "proposal" and the cue, the relative bins' front / back
    share is sigmoid of one linear logit of the cue: another map (other crops) with the same cues keeps it,
    other cues change it; the model round-trips with safe_mode; the config refuses it without its two options."""
    from wspct3d_tf.geometry.angles import bin_centers
    from wspct3d_tf.models.student import CUE_SIZE

    rng = np.random.default_rng(7)
    inp = dict(batch, proposal_axes=rng.uniform(-3, 3, N).astype(np.float32),
               direction_cues=rng.normal(size=(N, CUE_SIZE)).astype(np.float32))
    over = {**TINY, "student.crop_frame": "proposal", "student.direction_cue": True, "student.cue_head": True,
            "student.proposal_axis": "geometric"}  # variant 4's unaligned anchors have no yaw
    keras.utils.set_random_seed(0)
    model = build_student(load_config("variant4", over).student, MAP_SHAPE)
    fold = keras.Model(model.input, model.get_layer("cue_fold").output)
    strict = np.abs(bin_centers(16)) < np.pi / 2 - 1e-6

    def away_share(x):
        rel = np.asarray(fold(x, training=False))
        half = 0.5 * (rel + np.roll(rel, 8, axis=1))  # the folded mass, recovered
        return rel[:, strict].sum(1) / (2 * half[:, strict].sum(1))

    from wspct3d_tf.models.student import CUE_GAIN

    dense = model.get_layer("cue_direction")
    assert np.all(dense.get_weights()[0] == 0)  # no direction before training
    dense.set_weights([rng.normal(0, 0.1, size=(CUE_SIZE, 1)).astype(np.float32), np.array([0.05], np.float32)])
    w, b = (np.asarray(v) for v in dense.get_weights())
    # the logit reads the cue standardised by the training statistics, zero where the flag (last column) is 0
    cues = inp["direction_cues"]
    cues[:, -1] = (np.arange(N) % 3 != 0).astype(np.float32)
    mean = rng.normal(size=CUE_SIZE).astype(np.float32)
    scale = rng.uniform(0.1, 2.0, CUE_SIZE).astype(np.float32)
    mean[-1], scale[-1] = 0.0, 1.0
    model.get_layer("cue_standardize").set_statistics(mean, scale)
    logit = CUE_GAIN * (((cues - mean) / scale * cues[:, -1:]) @ w[:, 0] + b[0])
    want = 1.0 / (1.0 + np.exp(-logit))
    np.testing.assert_allclose(away_share(inp), want, atol=1e-4)
    np.testing.assert_allclose(np.asarray(model(inp, training=False)["direction_logit"])[:, 0], logit, rtol=1e-4,
                               atol=1e-3)
    flagless = cues[:, -1] == 0  # no returns: only the bias decides
    np.testing.assert_allclose(want[flagless], 1.0 / (1.0 + np.exp(-CUE_GAIN * b[0])), atol=1e-6)
    other_map = dict(inp, xyz_map=(np.asarray(inp["xyz_map"]) * 1.7 + 0.3).astype(np.float32))
    np.testing.assert_allclose(away_share(other_map), want, atol=1e-4)
    out = np.asarray(model(inp, training=False)["rotation_prob"])
    np.testing.assert_allclose(out.sum(1), 1.0, atol=1e-5)
    path = tmp_path / "cue_head.keras"
    model.save(path)
    loaded = keras.saving.load_model(path, safe_mode=True)  # the statistics are saved with it
    np.testing.assert_allclose(np.asarray(loaded(inp, training=False)["rotation_prob"]), out, atol=1e-6)
    with pytest.raises(ValueError, match="scale"):
        model.get_layer("cue_standardize").set_statistics(mean, np.zeros_like(scale))
    with pytest.raises(ConfigError, match="cue_head"):
        load_config("variant4", {"student.cue_head": True, "student.direction_cue": True})

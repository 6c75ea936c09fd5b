"""Teachers (VGG16, VS3D): layers vs numpy, save/load, ImageNet weights file, training + resume."""

from __future__ import annotations

import csv

import keras
import numpy as np
import pytest
import tensorflow as tf

from wspct3d_tf.config import TeacherConfig
from wspct3d_tf.data.crops import crop_proposals, write_crop_index
from wspct3d_tf.data.kitti import write_image
from wspct3d_tf.errors import CheckpointError, DataFormatError, MissingDataError
from wspct3d_tf.geometry.angles import circular_mean, soft_bin_target
from wspct3d_tf.models.layers_common import (BatchStatNormalization, CircularMeanAngle, GrayMaxNormalize,
                                             VGGPreprocess)
from wspct3d_tf.data.crops import mirror_azimuth
from wspct3d_tf.geometry.angles import bin_centers
from wspct3d_tf.models.teacher import (OUTPUT_KEYS, TeacherRotation, build_teacher, load_teacher,
                                       mirror_bin_order, soft_bin_target_tf, teacher_forward, teacher_score)

CROP = 32  # smallest input keras' VGG16 accepts


@pytest.fixture(scope="module")
def vs3d_teacher():
    keras.utils.set_random_seed(1)
    return build_teacher("vs3d", crop_size=CROP)


# --------------------------------------------------------------------------- layers

def test_circular_mean_layer_vs_numpy(rng):
    p = rng.dirichlet(np.ones(16), size=7).astype(np.float32)
    p[0] = 0
    p[0, 4] = 1.0  # one-hot on bin 4: centre -pi + 4 pi / 8 = -pi / 2
    got = CircularMeanAngle(16)(p).numpy()
    np.testing.assert_allclose(got, circular_mean(p), atol=1e-5)
    np.testing.assert_allclose(got[0], -np.pi / 2, atol=1e-6)


def test_soft_target_tf_vs_numpy():
    a = np.array([-np.pi, -3.0, 0.0, 0.1, 1.7, np.pi - 1e-3], np.float32)
    got = soft_bin_target_tf(tf.constant(a), 16, 0.1).numpy()
    np.testing.assert_allclose(got, soft_bin_target(a, 16, 0.1), atol=1e-6)
    np.testing.assert_allclose(got.sum(1), 1.0, atol=1e-6)
    assert got[2].argmax() == 8  # angle 0 is bin 8's centre


def test_teacher_score_is_min():
    out = {"class_prob": np.array([[0.1, 0.9], [0.7, 0.3]]), "full_prob": np.array([[0.4, 0.6], [0.2, 0.8]])}
    np.testing.assert_allclose(teacher_score(out), [0.6, 0.3])
    t = teacher_score({k: tf.constant(v) for k, v in out.items()})
    np.testing.assert_allclose(np.asarray(t), [0.6, 0.3])


def test_batch_stat_norm_vs_numpy(rng):
    x = rng.normal(2.0, 3.0, (4, 3, 3, 5)).astype(np.float32)
    layer = BatchStatNormalization(0.01)
    layer.build(x.shape)
    layer.gamma.assign(np.arange(1, 6, dtype=np.float32))
    layer.beta.assign(np.full(5, 0.5, np.float32))
    ref = (x - x.mean((0, 1, 2))) / np.sqrt(x.var((0, 1, 2)) + 0.01) * np.arange(1, 6) + 0.5
    np.testing.assert_allclose(layer(x, training=False).numpy(), ref, atol=1e-4)
    np.testing.assert_allclose(layer(x, training=True).numpy(), ref, atol=1e-4)  # same in both modes (VS3D)


def test_input_layers_vs_numpy(rng):
    x = rng.uniform(0, 255, (2, 4, 4, 3)).astype(np.float32)
    np.testing.assert_allclose(VGGPreprocess()(x).numpy(),
                               keras.applications.vgg16.preprocess_input(x.copy()), atol=1e-4)
    g = x.mean(-1, keepdims=True)
    np.testing.assert_allclose(GrayMaxNormalize()(x).numpy(), g / (g.max((1, 2, 3), keepdims=True) + 1e-6),
                               atol=1e-6)


# --------------------------------------------------------------------------- models

@pytest.mark.parametrize("arch", ["vgg16", "vs3d"])
def test_build_outputs_and_save_load(arch, tmp_path, rng, vs3d_teacher):
    model = vs3d_teacher if arch == "vs3d" else build_teacher("vgg16", crop_size=CROP)
    x = rng.uniform(0, 255, (3, CROP, CROP, 3)).astype(np.float32)
    out = model(x)
    assert set(out) == set(OUTPUT_KEYS)
    assert out["class_prob"].shape == (3, 2) and out["full_prob"].shape == (3, 2)
    assert out["viewpoint_prob"].shape == (3, 16) and out["viewpoint"].shape == (3,)
    np.testing.assert_allclose(out["viewpoint"].numpy(), circular_mean(out["viewpoint_prob"].numpy()), atol=1e-5)
    path = tmp_path / f"{arch}.keras"
    model.save(path)
    loaded = keras.saving.load_model(path, safe_mode=True)
    again = loaded(x)
    for k in OUTPUT_KEYS:
        np.testing.assert_array_equal(again[k].numpy(), out[k].numpy())


def test_unknown_architecture_and_small_crop():
    with pytest.raises(ValueError, match="unknown teacher architecture"):
        build_teacher("resnet")
    with pytest.raises(ValueError, match=">= 32"):
        build_teacher("vgg16", crop_size=16)


def _write_legacy_vgg_h5(path, backbone):
    """Write weights in the layout of Keras' vgg16_weights_tf_dim_ordering_tf_kernels_notop.h5."""
    import h5py

    with h5py.File(path, "w") as f:
        f.attrs["layer_names"] = [layer.name.encode() for layer in backbone.layers]
        f.attrs["backend"] = b"tensorflow"
        f.attrs["keras_version"] = b"2.1.5"
        for layer in backbone.layers:
            g = f.create_group(layer.name)
            ws = layer.get_weights()
            names = [f"{layer.name}_{s}_1:0".encode() for s in ("W", "b")][:len(ws)]
            g.attrs["weight_names"] = names
            for n, w in zip(names, ws):
                g.create_dataset(n.decode(), data=w)


def test_imagenet_weights_file_loads_into_backbone(tmp_path):
    keras.utils.set_random_seed(7)
    src = keras.applications.VGG16(include_top=False, weights=None, input_shape=(CROP, CROP, 3))
    path = tmp_path / "vgg16_weights_tf_dim_ordering_tf_kernels_notop.h5"
    _write_legacy_vgg_h5(path, src)
    model = build_teacher("vgg16", crop_size=CROP, imagenet_weights=str(path))
    got = model.get_layer("vgg16").get_weights()
    want = src.get_weights()
    assert len(got) == len(want) == 26
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    # A fresh teacher without the file differs (the load did something).
    assert not np.array_equal(build_teacher("vgg16", crop_size=CROP).get_layer("vgg16").get_weights()[0], want[0])


def test_bad_imagenet_weights_file(tmp_path):
    missing = tmp_path / "nope_notop.h5"
    with pytest.raises(CheckpointError, match="nope_notop.h5"):
        build_teacher("vgg16", crop_size=CROP, imagenet_weights=str(missing))
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not an hdf5 file")
    with pytest.raises(CheckpointError, match="junk.h5"):
        build_teacher("vgg16", crop_size=CROP, imagenet_weights=str(junk))


def test_load_teacher_errors(tmp_path):
    with pytest.raises(CheckpointError, match="missing.keras"):
        load_teacher(tmp_path / "missing.keras")
    bad = tmp_path / "bad.keras"
    bad.write_bytes(b"zip? no")
    with pytest.raises(CheckpointError, match="bad.keras"):
        load_teacher(bad)


def test_teacher_rotation_provider(vs3d_teacher, rng):
    image = rng.integers(0, 256, (60, 90, 3), dtype=np.uint8)
    boxes2d = np.array([[0, 0, 40, 30], [10, 5, 80, 55], [50, 20, 89, 59]], np.float32)
    provider = TeacherRotation(vs3d_teacher, batch_size=8)
    got = provider(image, boxes2d, np.zeros((3, 7), np.float32))
    ref = vs3d_teacher(crop_proposals(image, boxes2d, CROP), training=False)
    assert got.shape == (3,) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref["viewpoint"].numpy(), atol=1e-5)
    np.testing.assert_allclose(provider.last_scores, teacher_score({k: ref[k].numpy() for k in ref}), atol=1e-6)
    assert provider(image, np.zeros((0, 4)), np.zeros((0, 7))).shape == (0,)


def _circ_diff(a, b):
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    return np.abs(np.arctan2(np.sin(d), np.cos(d)))


def test_mirror_bin_order_sends_each_bin_centre_to_its_mirror():
    for n in (4, 16):
        order = mirror_bin_order(n)
        centres = bin_centers(n)
        assert _circ_diff(centres[order], mirror_azimuth(centres)).max() < 1e-9
        np.testing.assert_array_equal(order[order], np.arange(n))  # a flip undone by a flip
    assert mirror_bin_order(16)[4] == 4  # -pi / 2 (car seen from the back) is its own mirror
    for bad in (1, 15):
        with pytest.raises(ValueError, match="even"):
            mirror_bin_order(bad)


def test_flip_averaged_teacher_is_the_mean_of_both_looks_and_mirror_equivariant(vs3d_teacher, rng):
    crops = rng.uniform(0, 255, (5, CROP, CROP, 3)).astype(np.float32)
    mirrored = crops[:, :, ::-1].copy()
    plain = {k: v.numpy() for k, v in teacher_forward(vs3d_teacher, crops).items()}
    ref = {k: v.numpy() for k, v in vs3d_teacher(crops, training=False).items()}
    for k in OUTPUT_KEYS:
        np.testing.assert_array_equal(plain[k], ref[k])  # flip off: exactly the model's one look
    look2 = {k: v.numpy() for k, v in vs3d_teacher(mirrored, training=False).items()}
    a = {k: keras.ops.convert_to_numpy(v) for k, v in teacher_forward(vs3d_teacher, crops, flip=True).items()}
    order = mirror_bin_order(16)
    np.testing.assert_allclose(a["class_prob"], 0.5 * (ref["class_prob"] + look2["class_prob"]), atol=1e-6)
    np.testing.assert_allclose(a["viewpoint_prob"], 0.5 * (ref["viewpoint_prob"] + look2["viewpoint_prob"][:, order]),
                               atol=1e-6)
    assert _circ_diff(a["viewpoint"], circular_mean(a["viewpoint_prob"])).max() < 1e-4
    # the mirrored crops' flip-averaged reading is the mirror of the crops' reading
    b = {k: keras.ops.convert_to_numpy(v) for k, v in teacher_forward(vs3d_teacher, mirrored, flip=True).items()}
    np.testing.assert_allclose(b["full_prob"], a["full_prob"], atol=1e-6)
    np.testing.assert_allclose(b["viewpoint_prob"], a["viewpoint_prob"][:, order], atol=1e-6)
    assert _circ_diff(b["viewpoint"], mirror_azimuth(a["viewpoint"])).max() < 1e-4
    assert _circ_diff(a["viewpoint"], plain["viewpoint"]).max() > 1e-3  # the mirror look changed the reading


def test_teacher_rotation_provider_with_flip(vs3d_teacher, rng):
    image = rng.integers(0, 256, (60, 90, 3), dtype=np.uint8)
    boxes2d = np.array([[0, 0, 40, 30], [10, 5, 80, 55], [50, 20, 89, 59]], np.float32)
    provider = TeacherRotation(vs3d_teacher, batch_size=8, flip=True)  # one batch: VS3D normalises over it
    got = provider(image, boxes2d)
    ref = teacher_forward(vs3d_teacher, crop_proposals(image, boxes2d, CROP), flip=True)
    assert _circ_diff(got, keras.ops.convert_to_numpy(ref["viewpoint"])).max() < 1e-4
    np.testing.assert_allclose(provider.last_scores,
                               teacher_score({k: keras.ops.convert_to_numpy(v) for k, v in ref.items()}), atol=1e-5)


def test_teacher_rotation_provider_traces_once_over_uneven_batches(vs3d_teacher, rng):
    """Batches of 2 over 5 boxes (the last one smaller): one traced graph, each batch's outputs
    those of an eager call on that batch (the batch-statistics teacher normalises per batch)."""
    image = rng.integers(0, 256, (60, 90, 3), dtype=np.uint8)
    boxes2d = np.array([[0, 0, 40, 30], [10, 5, 80, 55], [50, 20, 89, 59], [5, 5, 30, 50], [20, 10, 60, 40]],
                       np.float32)
    provider = TeacherRotation(vs3d_teacher, batch_size=2, flip=True)
    got = provider.predict(image, boxes2d)
    assert provider._forward.experimental_get_tracing_count() == 1
    for start in range(0, 5, 2):
        ref = teacher_forward(vs3d_teacher, crop_proposals(image, boxes2d[start:start + 2], CROP), flip=True)
        np.testing.assert_allclose(got["class_prob"][start:start + 2], keras.ops.convert_to_numpy(ref["class_prob"]),
                                   atol=1e-5)
        assert _circ_diff(got["viewpoint"][start:start + 2], keras.ops.convert_to_numpy(ref["viewpoint"])).max() < 1e-4


# --------------------------------------------------------------------------- training

def _crop_folder(root, n=12, size=CROP, seed=0):
    """Bright squares (cars, azimuth by position) vs dark noise (background)."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    files, cls, full, az = [], [], [], []
    for k in range(n):
        car = k % 2 == 0
        img = rng.integers(0, 40, (size, size, 3), dtype=np.uint8)
        if car:
            img[8:24, 8:24] = 220
        write_image(root / f"{k}.png", img)
        files.append(f"{k}.png")
        cls.append(int(car))
        full.append(int(car and k % 4 == 0))  # full != class: cars 2, 6, 10 are partial
        az.append(0.3 * k - 1.5 if car else np.nan)
    write_crop_index(root, files, cls, full, az)
    return root


def _tiny_cfg(**kw):
    base = dict(architecture="vs3d", crop_size=CROP, batch_size=4, epochs=2, learning_rate=1e-3,
                early_stopping_patience=10)
    base.update(kw)
    return TeacherConfig(**base)


class _Interrupt(keras.callbacks.Callback):
    def on_epoch_end(self, epoch, logs=None):
        if epoch == 0:
            raise KeyboardInterrupt("simulated kill after epoch 1")


def test_train_interrupt_and_resume(tmp_path):
    from wspct3d_tf.training.teacher_trainer import train_teacher

    crops = _crop_folder(tmp_path / "crops")
    out = tmp_path / "run"
    cfg = _tiny_cfg()
    with pytest.raises(KeyboardInterrupt):
        train_teacher(cfg, crops, out, val_crops=crops, seed=0, callbacks=[_Interrupt()], verbose=0)
    assert (out / "backup").is_dir() and (out / "last.keras").is_file()
    res = train_teacher(cfg, crops, out, val_crops=crops, seed=0, verbose=0)
    assert res["epochs"] == [1]  # resumed at epoch 2 of 2, not from zero
    with open(out / "history.csv") as f:
        assert [int(r["epoch"]) for r in csv.DictReader(f)] == [0, 1]
    for name in ("teacher.keras", "best.keras", "train_args.json", "metrics.json"):
        assert (out / name).is_file(), name
    from wspct3d_tf.training.teacher_trainer import tensorboard_available
    if tensorboard_available():
        assert any((out / "logs").rglob("*"))
    model = load_teacher(out / "teacher.keras")
    assert set(model(np.zeros((2, CROP, CROP, 3), np.float32))) == set(OUTPUT_KEYS)
    # the reported accuracy is the saved teacher's on the val crops, recomputed here
    from wspct3d_tf.data.crops import load_crop_index
    from wspct3d_tf.data.kitti import read_image

    idx = load_crop_index(crops)
    images = np.stack([read_image(p).astype(np.float32) for p in idx.paths])
    b = cfg.batch_size  # the VS3D teacher normalises with batch statistics: batch as the evaluation does
    pred = np.concatenate([np.asarray(model(images[i:i + b], training=False)["class_prob"]).argmax(1)
                           for i in range(0, len(images), b)])
    assert res["metrics"]["class_accuracy"] == pytest.approx(float((pred == idx.cls).mean()))
    car = idx.cls == 1
    full = np.concatenate([np.asarray(model(images[i:i + b], training=False)["full_prob"]).argmax(1)
                           for i in range(0, len(images), b)])
    assert res["metrics"]["full_accuracy"] == pytest.approx(float((full[car] == idx.full[car]).mean()))


class _WeightsAtEpochEnd(keras.callbacks.Callback):
    def __init__(self):
        super().__init__()
        self.weights = []

    def on_epoch_end(self, epoch, logs=None):
        self.weights.append([np.array(w) for w in self.model.get_weights()])


def test_first_epoch_does_not_depend_on_the_planned_epoch_count(tmp_path):
    """The demo trains its teacher 1 epoch because the best-validation teacher of its 2-epoch runs was
    always epoch 1's: that saving holds only if epoch 1's weights are the same whatever `epochs` says
    (constant learning rate, the same seeded shuffle), which this checks to the bit."""
    from wspct3d_tf.training.teacher_trainer import train_teacher

    crops = _crop_folder(tmp_path / "crops")
    runs = {}
    for epochs in (1, 2):
        rec = _WeightsAtEpochEnd()
        res = train_teacher(_tiny_cfg(epochs=epochs), crops, tmp_path / f"run{epochs}", val_crops=crops, seed=3,
                            callbacks=[rec], verbose=0)
        assert res["epochs"] == list(range(epochs))
        runs[epochs] = rec.weights
    one, two = runs[1][0], runs[2][0]
    assert len(one) == len(two) and all(np.array_equal(a, b) for a, b in zip(one, two))
    # the second epoch moved the weights: the comparison can tell epochs apart
    assert not all(np.array_equal(a, b) for a, b in zip(two, runs[2][1]))
    saved = load_teacher(tmp_path / "run1" / "teacher.keras").get_weights()
    assert all(np.array_equal(a, b) for a, b in zip(saved, one))


def test_vs3d_viewpoint_loss_hand_value_and_training(tmp_path):
    """VS3D's viewpoint loss: the mean element-wise BCE over the bins, averaged over the car rows only.
    Hand case, 4 bins: car row t = (0.2, 0.8, 0, 0), p = (0.1, 0.7, 0.1, 0.1); a background row (t = 0)
    adds nothing, so the batch loss is that one row's mean BCE whatever the background predicts."""
    from wspct3d_tf.training.losses import VS3DViewpointLoss
    from wspct3d_tf.training.teacher_trainer import compile_teacher, train_teacher

    t = np.array([[0.2, 0.8, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]], np.float32)
    car = -(0.2 * np.log(0.1 + 1e-6) + 0.8 * np.log(0.9 + 1e-6)  # bin 0: t log p + (1 - t) log(1 - p)
            + 0.8 * np.log(0.7 + 1e-6) + 0.2 * np.log(0.3 + 1e-6)  # bin 1
            + 2 * np.log(0.9 + 1e-6)) / 4  # bins 2, 3: t = 0
    for background in ([0.25] * 4, [0.97, 0.01, 0.01, 0.01]):
        p = np.array([[0.1, 0.7, 0.1, 0.1], background], np.float32)
        assert float(VS3DViewpointLoss()(t, p)) == pytest.approx(car, rel=1e-5)
    cfg = _tiny_cfg(viewpoint_loss="vs3d")
    model = compile_teacher(build_teacher("vs3d", CROP, 16, dropout=0.0), cfg)
    assert isinstance(model.loss["viewpoint_prob"], VS3DViewpointLoss)
    crops = _crop_folder(tmp_path / "crops")
    res = train_teacher(_tiny_cfg(viewpoint_loss="vs3d", epochs=1), crops, tmp_path / "run", val_crops=crops,
                        seed=0, verbose=0)
    assert np.isfinite(res["history"]["viewpoint_prob_loss"]).all()


def test_bad_crops_fail_before_training(tmp_path):
    from wspct3d_tf.training.teacher_trainer import train_teacher

    crops = _crop_folder(tmp_path / "crops", n=4)
    (crops / "labels.csv").write_text("file,class,full\n0.png,1,1\n")
    with pytest.raises(DataFormatError, match="azimuth"):
        train_teacher(_tiny_cfg(), crops, tmp_path / "run", verbose=0)
    assert not (tmp_path / "run").exists()  # nothing built or written
    good = _crop_folder(tmp_path / "good", n=4)
    (good / "2.png").unlink()
    with pytest.raises(MissingDataError, match="2.png"):
        train_teacher(_tiny_cfg(), good, tmp_path / "run2", verbose=0)
    assert not (tmp_path / "run2").exists()


def test_auc_hand_values():
    from wspct3d_tf.training.teacher_trainer import _auc

    assert _auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([False, False, True, True])) == pytest.approx(0.75)
    assert _auc(np.array([0.5, 0.5]), np.array([True, False])) == pytest.approx(0.5)
    assert np.isnan(_auc(np.array([0.5]), np.array([True])))


def test_cli_flags_override_config():
    from wspct3d_tf.cli.train_teacher import build_parser, resolve

    args = build_parser().parse_args(["--crops", "c", "--out", "o", "--architecture", "vs3d", "--epochs", "3",
                                      "--set", "teacher.batch_size=8", "--seed", "4"])
    teacher, seed = resolve(args)
    assert (teacher.architecture, teacher.epochs, teacher.batch_size, seed) == ("vs3d", 3, 8, 4)
    assert teacher.crop_size == 64 and teacher.viewpoint_variance == 0.1  # untouched defaults


def test_cli_make_crops_reports_missing_root(tmp_path, capsys):
    from wspct3d_tf.cli.make_crops import main

    assert main(["--data-root", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 1
    assert "none" in capsys.readouterr().err


def test_make_strategy():
    from wspct3d_tf.errors import ConfigError
    from wspct3d_tf.training.strategy import make_strategy

    assert make_strategy("default") is tf.distribute.get_strategy()
    mirrored = make_strategy("mirrored")
    assert isinstance(mirrored, tf.distribute.MirroredStrategy)
    devices = tf.config.list_logical_devices("GPU") or tf.config.list_logical_devices("CPU")[:1]
    assert mirrored.num_replicas_in_sync == len(devices)
    with pytest.raises(ConfigError, match="unknown strategy"):
        make_strategy("tpu")

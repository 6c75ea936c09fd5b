"""UVPM: PointNet++ / VoteNet layers, the network, 58 anchor features, self-training, proposals."""

from __future__ import annotations

import shutil

import keras
import numpy as np
import pytest
import tensorflow as tf

from wspct3d_tf.config import load_config
from wspct3d_tf.data.calibration import default_calibration
from wspct3d_tf.errors import ConfigError
from wspct3d_tf.models.pointnet2 import FeaturePropagation, SetAbstraction, SharedMLP
from wspct3d_tf.models.uvpm import build_uvpm, tiny_uvpm_config
from wspct3d_tf.models.votenet import ProposalHead, VoteAggregation, VotingModule
from wspct3d_tf.proposals.types import Proposals
from wspct3d_tf.proposals.uvpm_features import (FEATURE_INDEX, NUM_FEATURES, anchor_features,
                                                build_pseudo_cloud, select_anchors)
from wspct3d_tf.training.uvpm_trainer import (PseudoTargets, UVPMTrainer, pseudo_targets,
                                              rectify_score, uvpm_losses)

N = 256


def _inputs(rng, b=2, n=N, f=58):
    xyz = rng.uniform(0, 8, (b, n, 3)).astype(np.float32)
    xyz[..., 1] = 1.6  # anchors on a road plane
    mask = np.ones((b, n), np.float32)
    mask[1, n // 2:] = 0
    return {"xyz": xyz, "features": rng.normal(size=(b, n, f)).astype(np.float32), "mask": mask}


# --------------------------------------------------------------------------- layers

LAYER_CASES = [
    (lambda: SetAbstraction(32, 1.0, 8, [8, 16], chunk_size=16, name="sa"), ("xyz", "features", "mask")),
    (lambda: VotingModule([16], name="vote"), ("xyz", "features")),
    (lambda: VoteAggregation(8, 1.5, 4, [8, 8], chunk_size=16, name="agg"), ("xyz", "features", "mask")),
    (lambda: ProposalHead([8], rotation_bins=16, name="head"), ("xyz", "features")),
]


@pytest.mark.parametrize("make,args", LAYER_CASES)
def test_layer_config_eager_graph_gradient(make, args, rng):
    x = _inputs(rng, n=64, f=6)
    layer = make()
    call_args = [tf.constant(x[a]) for a in args]
    eager = layer(*call_args, training=False)
    clone = layer.__class__.from_config(layer.get_config())
    assert clone.get_config() == layer.get_config()
    graph = tf.function(lambda *a: layer(*a, training=False))(*call_args)
    for e, g in zip(tf.nest.flatten(eager), tf.nest.flatten(graph)):
        np.testing.assert_allclose(np.asarray(e), np.asarray(g), rtol=1e-5, atol=1e-5)
    with tf.GradientTape() as tape:
        outs = layer(*call_args, training=True)
        loss = sum(tf.reduce_sum(tf.cast(o, tf.float32) ** 2) for o in tf.nest.flatten(outs)
                   if o.dtype.is_floating)
    grads = tape.gradient(loss, layer.trainable_variables)
    assert grads and all(g is not None for g in grads)
    assert any(float(tf.reduce_sum(tf.abs(g))) > 0 for g in grads)


def test_feature_propagation_interpolates_and_roundtrips(rng):
    fp = FeaturePropagation([4], chunk_size=8, name="fp")
    xyz1 = rng.uniform(size=(1, 10, 3)).astype(np.float32)
    xyz2 = xyz1[:, :5]
    f1 = rng.normal(size=(1, 10, 2)).astype(np.float32)
    f2 = rng.normal(size=(1, 5, 3)).astype(np.float32)
    out = fp(xyz1, xyz2, f1, f2, np.ones((1, 5), np.float32))
    assert out.shape == (1, 10, 4)
    assert FeaturePropagation.from_config(fp.get_config()).get_config() == fp.get_config()


def test_shared_mlp_linear_last_layer():
    mlp = SharedMLP([3, 2], final_activation=False)
    y = mlp(-np.ones((1, 5, 4), np.float32) * 10)
    assert y.shape == (1, 5, 2)
    assert mlp.bn_layers[-1] is None  # the linear head has no BN / ReLU


def test_set_abstraction_ignores_padded_points():
    # padded points (mask 0) hold huge features; the max-pool must never see them
    xyz = np.zeros((1, 8, 3), np.float32)
    xyz[0, :, 0] = np.arange(8) * 0.1
    feats = np.zeros((1, 8, 1), np.float32)
    feats[0, 4:] = 1e6
    mask = np.array([[1, 1, 1, 1, 0, 0, 0, 0]], np.float32)
    sa = SetAbstraction(4, 10.0, 8, [1], use_xyz=False, name="sa")
    new_xyz, new_f, new_valid, idx = sa(xyz, feats, mask)
    assert set(idx.numpy()[0].tolist()) <= {0, 1, 2, 3}
    assert np.abs(new_f.numpy()).max() < 1e3
    np.testing.assert_array_equal(new_valid.numpy(), 1.0)


# --------------------------------------------------------------------------- network

def test_uvpm_model_shapes_save_load(rng, tmp_path):
    cfg = tiny_uvpm_config()
    model = build_uvpm(cfg)
    x = _inputs(rng)
    out = model(x, training=False)
    k, m = cfg.num_clusters, cfg.num_seeds
    assert out["center"].shape == (2, k, 3)
    assert out["objectness"].shape == (2, k)
    assert out["rotation_prob"].shape == (2, k, 16)
    assert out["seed_xyz"].shape == (2, m, 3) and out["vote_xyz"].shape == (2, m, 3)
    np.testing.assert_allclose(np.sum(out["rotation_prob"], -1), 1.0, rtol=1e-5)
    # seeds of the half-padded frame are real points
    seeds = np.asarray(out["seed_xyz"])[1]
    real = x["xyz"][1][x["mask"][1] > 0]
    assert np.min(np.abs(seeds[:, None] - real[None]).sum(-1), axis=1).max() < 1e-6
    path = tmp_path / "uvpm.keras"
    model.save(path)
    loaded = keras.saving.load_model(path, safe_mode=True)
    out2 = loaded(x, training=False)
    for key in out:
        np.testing.assert_allclose(np.asarray(out[key]), np.asarray(out2[key]), rtol=1e-5, atol=1e-6)


def test_uvpm_config_checks():
    with pytest.raises(ConfigError, match="num_seeds"):
        build_uvpm(tiny_uvpm_config(num_seeds=99))
    with pytest.raises(ConfigError, match="same length"):
        build_uvpm(tiny_uvpm_config(sa_radii=[0.2]))


# --------------------------------------------------------------------------- losses / targets

def test_rectify_score_matches_vs3d():
    s = np.array([1.0, 0.7, 0.0])
    r = rectify_score(s)
    alpha = np.exp(-0.3 / 0.15) + 1
    np.testing.assert_allclose(r, [1.0, alpha / 2, alpha / (np.exp(0.7 / 0.15) + 1)], rtol=1e-12)


def test_pseudo_targets_teacher_and_standalone():
    cfg = tiny_uvpm_config()
    boxes = np.zeros((3, 7), np.float32)
    boxes[:, 0] = [0, 5, 10]
    boxes[:, 2] = [10, 20, 30]
    props = Proposals(boxes, np.ones(3, np.float32), np.array([0.5, 0.1, 0.35], np.float32),
                      np.zeros((3, 4), np.float32), np.zeros((3, 4), np.float32), np.zeros((3, 3), np.float32))
    t = pseudo_targets(props, cfg, teacher_scores=[0.9, 0.95, 0.5])  # s > 0.7 and D_c >= 0.3
    np.testing.assert_array_equal(t.centers[:, 0], [0])
    np.testing.assert_allclose(t.scores, rectify_score([0.9]), rtol=1e-6)
    cfg.teacher_min_density = 0.0  # the teacher score alone
    t = pseudo_targets(props, cfg, teacher_scores=[0.9, 0.95, 0.5])
    np.testing.assert_array_equal(t.centers[:, 0], [0, 5])
    np.testing.assert_allclose(t.scores, rectify_score([0.9, 0.95]), rtol=1e-6)
    s = pseudo_targets(props, cfg)  # stand-alone: D_c >= 0.3
    np.testing.assert_array_equal(s.centers[:, 0], [0, 10])
    pad = s.padded(4)
    assert pad["mask"].tolist() == [1, 1, 0, 0]
    np.testing.assert_allclose(pad["rotation_bins"][:2].sum(1), 1.0, rtol=1e-6)
    assert len(s.ignore_centers) == 0 and pad["ignore_mask"].tolist() == [0, 0, 0, 0]  # stand-alone: no band


def test_pseudo_targets_ignore_the_teachers_ambiguous_proposals():
    """Teacher mode: proposals with s >= ignore_low that are not targets become ignore centres."""
    cfg = tiny_uvpm_config()
    boxes = np.zeros((4, 7), np.float32)
    boxes[:, 0] = [0, 5, 10, 15]
    boxes[:, 2] = [10, 20, 30, 40]
    props = Proposals(boxes, np.ones(4, np.float32), np.array([0.5, 0.1, 0.35, 0.5], np.float32),
                      np.zeros((4, 4), np.float32), np.zeros((4, 4), np.float32), np.zeros((4, 3), np.float32))
    s = [0.9, 0.95, 0.5, 0.39]  # a target; confident but thin (D_c 0.1); in the band; below it
    assert cfg.ignore_low == pytest.approx(0.4)  # VS3D's ambiguous band starts at 0.4
    t = pseudo_targets(props, cfg, teacher_scores=s)
    np.testing.assert_array_equal(t.centers[:, 0], [0])
    np.testing.assert_array_equal(t.ignore_centers[:, 0], [5, 10])
    pad = t.padded(3)
    assert pad["ignore_mask"].tolist() == [1, 1, 0]
    np.testing.assert_array_equal(pad["ignore_center"][:2], boxes[1:3, :3])
    cfg.ignore_low = 0.5  # inclusive
    np.testing.assert_array_equal(pseudo_targets(props, cfg, teacher_scores=s).ignore_centers[:, 0], [5, 10])
    cfg.ignore_low = 0.6
    np.testing.assert_array_equal(pseudo_targets(props, cfg, teacher_scores=s).ignore_centers[:, 0], [5])
    cfg.ignore_low = 1.0  # off: every non-target is a negative
    assert len(pseudo_targets(props, cfg, teacher_scores=s).ignore_centers) == 0


def test_losses_hand_case():
    """One seed on a target, one far; one cluster on the target, one far."""
    cfg = tiny_uvpm_config(positive_distance=1.0, near_distance=1.0, far_distance=2.0,
                           vote_weight=1, seed_score_weight=0, objectness_weight=0, center_weight=0,
                           rotation_weight=0)
    f = np.float32
    y = {"center": np.array([[[0, 0, 10], [0, 0, 0]]], f), "rotation_bins": np.full((1, 2, 16), 1 / 16, f),
         "score": np.array([[1, 0]], f), "mask": np.array([[1, 0]], f)}
    pred = {"seed_xyz": np.array([[[0.5, 0, 10], [5, 0, 10]]], f), "seed_mask": np.ones((1, 2), f),
            "vote_xyz": np.array([[[0.2, 0.1, 10.3], [9, 9, 9]]], f),
            "vote_score_logits": np.zeros((1, 2), f),
            "cluster_xyz": np.array([[[0, 0, 10.5], [0, 0, 20]]], f), "cluster_mask": np.ones((1, 2), f),
            "center": np.array([[[0, 0, 10.4], [0, 0, 20]]], f),
            "objectness_logits": np.zeros((1, 2), f), "rotation_logits": np.zeros((1, 2, 16), f)}
    terms = {k: float(v) for k, v in uvpm_losses(pred, y, cfg).items()}
    np.testing.assert_allclose(terms["vote"], 0.2 + 0.1 + 0.3, rtol=1e-5)  # only the near seed
    np.testing.assert_allclose(terms["vote_score"], np.log(2), rtol=1e-5)
    np.testing.assert_allclose(terms["objectness"], np.log(2), rtol=1e-5)  # p=0.5 vs 1 and vs 0
    np.testing.assert_allclose(terms["center"], 0.5 * 0.4 ** 2, rtol=1e-4)
    np.testing.assert_allclose(terms["rotation"], np.log(16), rtol=1e-5)
    np.testing.assert_allclose(terms["total"], terms["vote"], rtol=1e-6)


def test_losses_ignore_clusters_and_seeds_near_ambiguous_proposals():
    """A far cluster and a seed next to an ignore centre get no objectness / vote-score loss;
    a positive near one keeps its loss; with the ignore mask 0 nothing changes."""
    cfg = tiny_uvpm_config(positive_distance=1.0, near_distance=1.0, far_distance=2.0)
    f = np.float32
    y = {"center": np.array([[[0, 0, 10], [0, 0, 0]]], f), "rotation_bins": np.full((1, 2, 16), 1 / 16, f),
         "score": np.array([[1, 0]], f), "mask": np.array([[1, 0]], f),
         "ignore_center": np.array([[[0, 0, 20], [0, 0, 10.5]]], f), "ignore_mask": np.array([[1, 1]], f)}
    # seed 0 on the target (positive, also near the 2nd ignore centre), seed 1 at the 1st ignore centre,
    # seed 2 far from everything; clusters likewise
    pts = np.array([[[0.5, 0, 10], [0.3, 0, 20.2], [30, 0, 0]]], f)
    vlog = np.array([[2.0, 3.0, -1.0]], f)
    olog = np.array([[1.0, 4.0, -0.5]], f)
    pred = {"seed_xyz": pts, "seed_mask": np.ones((1, 3), f), "vote_xyz": pts, "vote_score_logits": vlog,
            "cluster_xyz": pts, "cluster_mask": np.ones((1, 3), f), "center": pts,
            "objectness_logits": olog, "rotation_logits": np.zeros((1, 3, 16), f)}

    def bce(label, logit):
        return np.log1p(np.exp(-logit)) if label else np.log1p(np.exp(logit))

    terms = {k: float(v) for k, v in uvpm_losses(pred, y, cfg).items()}
    np.testing.assert_allclose(terms["vote_score"], (bce(1, 2.0) + bce(0, -1.0)) / 2, rtol=1e-5)
    np.testing.assert_allclose(terms["objectness"], (bce(1, 1.0) + bce(0, -0.5)) / 2, rtol=1e-5)
    y["ignore_mask"] = np.zeros((1, 2), f)  # no ambiguous proposal: the middle ones are negatives again
    terms = {k: float(v) for k, v in uvpm_losses(pred, y, cfg).items()}
    np.testing.assert_allclose(terms["vote_score"], (bce(1, 2.0) + bce(0, 3.0) + bce(0, -1.0)) / 3, rtol=1e-5)
    np.testing.assert_allclose(terms["objectness"], (bce(1, 1.0) + bce(0, 4.0) + bce(0, -0.5)) / 3, rtol=1e-5)


def test_trainer_fit_reduces_loss(rng):
    cfg = tiny_uvpm_config(learning_rate=1e-2)
    keras.utils.set_random_seed(0)
    x = _inputs(rng, b=2)
    targets = PseudoTargets(x["xyz"][0, :3].copy(), np.zeros(3, np.float32), np.ones(3, np.float32)).padded(8)
    y = {k: np.stack([v, v]) for k, v in targets.items()}
    import dataclasses

    trainer = UVPMTrainer(build_uvpm(cfg), dataclasses.asdict(cfg))
    trainer.compile(optimizer=keras.optimizers.Adam(cfg.learning_rate))
    hist = trainer.fit(x, y, batch_size=2, epochs=3, verbose=0)
    loss = hist.history["loss"]
    assert np.all(np.isfinite(loss)) and loss[-1] < loss[0]
    assert "vote_loss" in hist.history


# --------------------------------------------------------------------------- features

def _car_scene():
    """Flat road 1.65 m below the camera and a car-sized block of points at z = 15 m."""
    from wspct3d_tf.proposals.xyz_map import build_xyz_map

    cfg = load_config()
    calib = default_calibration()
    r = np.random.default_rng(0)
    road = np.stack([r.uniform(-20, 20, 100000), np.full(100000, 1.65), r.uniform(2, 60, 100000)], 1)
    u = r.uniform(-0.5, 0.5, (40000, 3))
    car = np.stack([u[:, 0] * 4.0, 1.65 - (u[:, 1] + 0.5) * 1.45, 15.0 + u[:, 2] * 1.55], 1)
    velo = calib.rect_to_velo_points(np.concatenate([road, car]))
    pts = np.concatenate([velo, np.full((len(velo), 1), 0.3)], 1).astype(np.float32)
    return cfg, calib, build_xyz_map(pts, cfg.xyz_map), np.array([0.0, -1.0, 0.0, 1.65])


def test_features_58_finite_and_hand_case():
    cfg, calib, xyz_map, plane = _car_scene()
    anchors = np.array([[0.0, 1.65, 15.0], [8.0, 1.65, 20.0]])
    f = anchor_features(xyz_map, anchors, np.array([0.9, 0.1]), plane, calib, cfg.xyz_map, cfg.upm, cfg.uvpm)
    assert f.shape == (2, NUM_FEATURES) == (2, 58) and np.isfinite(f).all()
    fi = FEATURE_INDEX
    car, road = f[0], f[1]
    assert car[fi["upm_score"]] == pytest.approx(0.9)
    np.testing.assert_allclose(f[:, fi["anchor_range"]], np.linalg.norm(anchors, axis=1), rtol=1e-6)
    np.testing.assert_allclose(f[:, fi["anchor_azimuth"]], np.arctan2(anchors[:, 0], anchors[:, 2]), atol=1e-7)
    # the car lies along x (rotation_y 0): D_c is largest at rotation 0
    assert car[fi["dc_rot_0"]] > car[fi["dc_rot_90"]] + 0.2
    assert car[fi["dc_max"]] == pytest.approx(max(car[fi[f"dc_rot_{a}"]] for a in (0, 45, 90, 135)))
    assert car[fi["dc_best_cos2"]] == pytest.approx(1.0) and car[fi["dc_best_sin2"]] == pytest.approx(0, abs=1e-6)
    assert all(car[fi[f"dc_big_rot_{a}"]] >= car[fi[f"dc_rot_{a}"]] - 1e-6 for a in (0, 45, 90, 135))
    assert car[fi["height_max"]] == pytest.approx(1.45, abs=0.05)
    assert 0.2 < car[fi["height_min"]] < 0.3
    assert car[fi["refl_mean"]] == pytest.approx(0.3, abs=1e-6) and car[fi["refl_std"]] < 1e-6
    occ = car[fi["bev_occ_00"]:fi["bev_occ_33"] + 1]
    assert occ.sum() == pytest.approx(car[fi["fp_fraction"]], rel=1e-5)
    # the visible face is the near face (at dz = -0.78 m): BEV cells j = 0, 1 (near half)
    assert occ.reshape(4, 4)[:, 2:].sum() < 0.05 * occ.sum()
    hist = car[fi["hist_h_0.2_0.5"]:fi["hist_h_1.5_up"] + 1]
    assert hist.sum() == pytest.approx(1.0, rel=1e-5)
    normals = car[fi["normal_0"]:fi["normal_3"] + 1]
    assert normals.sum() == pytest.approx(1.0, rel=1e-5) and np.argmax(normals) == 0  # face seen along z
    # the empty-road anchor: nothing above the road, all road
    assert road[fi["fp_fraction"]] == 0 and road[fi["height_max"]] == 0
    assert road[fi["road_fraction"]] == pytest.approx(1.0, abs=0.02)
    assert road[fi["dc_max"]] == 0


def test_pseudo_cloud_selection_and_padding():
    cfg, calib, xyz_map, plane = _car_scene()
    anchors = np.array([[0.0, 1.65, 15.0], [1.0, 1.65, 15.0], [8.0, 1.65, 20.0], [9.0, 1.65, 20.0]])
    scores = np.array([0.95, 0.85, 0.5, 0.99])
    u = tiny_uvpm_config(num_input_points=8)
    c = build_pseudo_cloud(xyz_map, anchors, scores, plane, calib, cfg.xyz_map, cfg.upm, u, training=False)
    assert c.mask.tolist() == [1, 1, 1, 0, 0, 0, 0, 0]  # > 0.8
    assert c.anchor_index[:3].tolist() == [0, 1, 3]
    np.testing.assert_allclose(c.xyz[:3], anchors[[0, 1, 3]], rtol=1e-6)
    assert np.all(c.features[3:] == 0) and np.isfinite(c.features).all()
    ct = build_pseudo_cloud(xyz_map, anchors, scores, plane, calib, cfg.xyz_map, cfg.upm, u, training=True)
    assert ct.mask.sum() == 2  # > 0.9


def test_select_anchors_thins_evenly_then_by_score():
    gx, gz = np.meshgrid(np.arange(10) * 0.2, 10 + np.arange(10) * 0.2, indexing="ij")  # 100 grid anchors
    anchors = np.stack([gx.ravel(), np.full(100, 1.65), gz.ravel()], 1)
    scores = np.full(100, 0.95)
    assert select_anchors(anchors, scores, 0.8, 100).tolist() == list(range(100))  # fits: all kept
    idx = select_anchors(anchors, scores, 0.8, 30)  # thinned to the 0.4 m grid: 5 x 5 = 25
    assert len(idx) == 25
    cells = np.round(anchors[idx][:, [0, 2]] / 0.2).astype(int)
    assert (cells % 2 == 0).all()
    scores[idx[:3]] = 0.99
    assert select_anchors(anchors, scores, 0.8, 3).tolist() == sorted(idx[:3].tolist())  # still too many: best


# --------------------------------------------------------------------------- training without labels / proposals

def _small_cfg():
    cfg = load_config()
    cfg.uvpm = tiny_uvpm_config(epochs=1, batch_size=2)
    return cfg


def test_training_runs_without_label_2(synthetic_root, tmp_path):
    from wspct3d_tf.training.uvpm_trainer import load_uvpm, train_uvpm

    root = tmp_path / "nolabels"
    shutil.copytree(synthetic_root, root, ignore=shutil.ignore_patterns("label_2", "image_2"))
    assert not (root / "training" / "label_2").exists()
    ids = sorted(p.stem for p in (root / "training" / "velodyne").glob("*.bin"))[:2]
    cfg = _small_cfg()
    res = train_uvpm(cfg, root, tmp_path / "run", frame_ids=ids, epochs=1, verbose=0)
    assert res["frames"] == 2 and np.isfinite(res["history"]["loss"]).all()
    assert (tmp_path / "run" / "checkpoints" / "uvpm.weights.h5").is_file()
    net = load_uvpm(res["model_path"])
    assert net.output["center"].shape[1:] == (cfg.uvpm.num_clusters, 3)
    # the prepared examples were cached and are read back unchanged
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.training.uvpm_trainer import prepare_frame

    cached = sorted(p.name for p in (tmp_path / "run" / "cache" / "uvpm_standalone").glob("*.npz"))
    assert cached == [f"{i}.npz" for i in ids]
    ex = prepare_frame(KittiDataset(root, frame_ids=ids), ids[0], cfg, cache_dir=tmp_path / "run" / "cache")
    assert int(ex["num_targets"]) == res["targets_per_frame"][0]
    assert ex["features"].shape == (cfg.uvpm.num_input_points, 58)
    # the trained network serves `tools/proposals.py --module uvpm` through the registry
    from wspct3d_tf.proposals.recall import PROPOSAL_MODULES, _load_optional_modules

    _load_optional_modules()
    cfg.uvpm.model_path = res["model_path"]
    props = PROPOSAL_MODULES["uvpm"](KittiDataset(root, frame_ids=ids), ids[0], cfg, None, "test")
    assert isinstance(props, Proposals) and props.boxes.shape == (len(props), 7)


def test_proposer_returns_proposals_structure(synthetic_root):
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.proposals.plane import ground_plane
    from wspct3d_tf.proposals.uvpm_module import make_uvpm_proposer
    from wspct3d_tf.proposals.xyz_map import build_xyz_map

    cfg = _small_cfg()
    cfg.uvpm.candidates = "clusters+seeds"  # the default, named: the votes' own boxes ("anchors": tests below)
    cfg.uvpm.objectness_threshold = 0.0  # untrained network: keep every cluster
    keras.utils.set_random_seed(0)
    proposer = make_uvpm_proposer(build_uvpm(cfg.uvpm), cfg)
    ds = KittiDataset(synthetic_root, split=None)
    fid = ds.frame_ids[0]
    pts, calib = ds.points(fid), ds.calib(fid)
    plane = ground_plane(ds, fid, cfg.plane, points=pts, calib=calib)
    xyz_map = build_xyz_map(pts, cfg.xyz_map)
    props = proposer.propose(xyz_map, plane, calib, ds.image_shape(fid))
    assert isinstance(props, Proposals)
    p = len(props)
    assert 0 < p <= min(cfg.upm.max_proposals, cfg.uvpm.num_clusters + cfg.uvpm.num_seeds)  # clusters + seed votes
    assert props.boxes.shape == (p, 7) and props.image_boxes.shape == (p, 4)
    assert props.map_boxes.shape == (p, 4) and props.bottom_centers_velo.shape == (p, 3)
    assert props.score.shape == props.density.shape == (p,)
    assert all(getattr(props, k).dtype == np.float32 for k in ("boxes", "score", "density", "map_boxes"))
    np.testing.assert_allclose(props.boxes[:, 3:6], np.tile(cfg.upm.box_size, (p, 1)), rtol=1e-6)
    assert (props.density >= cfg.upm.density_threshold).all()
    # bottom centres lie on the road plane
    a, b, c, d = plane
    np.testing.assert_allclose(props.boxes[:, 1], -(a * props.boxes[:, 0] + c * props.boxes[:, 2] + d) / b,
                               atol=0.05)


class _FakeTeacher:
    """Stands in for models.teacher.TeacherRotation: the first proposal is a confident whole car
    (class 0.9, full 0.75: score min = 0.75), the second a confident car but a partial one
    (class 0.95, full 0.3: score 0.3), the rest unsure; class != full, so the score must be the min."""

    def __call__(self, image, image_boxes, boxes=None):
        return np.zeros(len(image_boxes), np.float32)

    def predict(self, image, image_boxes):
        p = len(image_boxes)
        car = np.full(p, 0.5, np.float32)
        whole = np.full(p, 0.6, np.float32)
        car[:2], whole[:2] = [0.9, 0.95][:p], [0.75, 0.3][:p]
        return {"class_prob": np.stack([1 - car, car], 1), "full_prob": np.stack([1 - whole, whole], 1),
                "viewpoint_prob": np.full((p, 16), 1 / 16, np.float32), "viewpoint": np.full(p, 0.25, np.float32)}


def test_prepare_frame_teacher_mode(synthetic_root):
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.geometry.angles import local_to_rotation_y, soft_bin_target
    from wspct3d_tf.training.uvpm_trainer import prepare_frame

    cfg = _small_cfg()
    cfg.uvpm.teacher_min_density = 0.0  # the teacher's score alone decides here
    ds = KittiDataset(synthetic_root, split=None)
    ex = None
    for fid in ds.frame_ids:  # the first frame with UPM proposals
        ex = prepare_frame(ds, fid, cfg, teacher=_FakeTeacher())
        if int(ex["num_targets"]) > 0:
            break
    assert int(ex["num_targets"]) == 1  # only the proposal whose min(class, full) is > 0.7
    assert ex["t_mask"].tolist() == [1.0] + [0.0] * (cfg.uvpm.max_targets - 1)
    assert ex["t_score"][0] == pytest.approx(rectify_score(0.75), rel=1e-6)  # the min, not class 0.9
    c = ex["t_center"][0]
    ry = local_to_rotation_y(0.25, c[0], c[2])
    np.testing.assert_allclose(ex["t_rotation_bins"][0], soft_bin_target(ry), rtol=1e-5, atol=1e-6)
    # the unsure proposals (score 0.5 >= ignore_low) are ignore centres, the partial car (0.3) is not
    from wspct3d_tf.proposals.recall import frame_inputs
    from wspct3d_tf.proposals.upm import UPM

    image = ds.image(fid)
    n = len(UPM(cfg.upm, cfg.xyz_map).propose(*frame_inputs(ds, fid, cfg), image.shape[:2], image=image,
                                               rotation_provider=_FakeTeacher(), training=False))
    assert n > 2 and int(ex["t_ignore_mask"].sum()) == min(n - 2, cfg.uvpm.max_targets)


def test_prepare_frame_cache_is_rebuilt_for_an_older_format_or_another_ignore_band(synthetic_root, tmp_path):
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.training.uvpm_trainer import prepare_frame

    cfg = _small_cfg()
    ds = KittiDataset(synthetic_root, split=None)
    fid = ds.frame_ids[0]
    ex = prepare_frame(ds, fid, cfg, teacher=_FakeTeacher(), cache_dir=tmp_path)
    path = next(tmp_path.rglob(f"{fid}.npz"))
    assert int(ex["t_ignore_mask"].sum()) > 0
    cfg.uvpm.ignore_low = 1.0  # another band: rebuilt, not read back
    assert int(prepare_frame(ds, fid, cfg, teacher=_FakeTeacher(), cache_dir=tmp_path)["t_ignore_mask"].sum()) == 0
    with np.load(path) as z:  # an example cached before the ignore band existed
        old = {k: z[k] for k in z.files if k not in ("t_ignore_center", "t_ignore_mask", "ignore_low")}
    np.savez(path, **old)
    again = prepare_frame(ds, fid, cfg, teacher=_FakeTeacher(), cache_dir=tmp_path)
    assert "t_ignore_mask" in again and "t_ignore_mask" in np.load(path).files


# --------------------------------------------------------------------------- issue 14: rotate-and-align, tracing,
# pseudo-target precision, objectness calibration

class _VotedProposer:
    """A UVPMProposer whose network output is fixed: one cluster at `center`, rotation head at `head_yaw`."""

    @staticmethod
    def make(cfg, center, head_yaw):
        from wspct3d_tf.geometry.angles import soft_bin_target
        from wspct3d_tf.proposals.upm import UPM
        from wspct3d_tf.proposals.uvpm_module import UVPMProposer

        class P(UVPMProposer):
            def forward(self, cloud):
                k = cfg.uvpm.num_clusters
                c = np.zeros((k, 3), np.float32)
                c[0] = center
                m = np.zeros(k, np.float32)
                m[0] = 1
                rot = np.tile(soft_bin_target(np.array([head_yaw]), 16, 0.01).astype(np.float32), (k, 1))
                s = cfg.uvpm.num_seeds  # no valid seed: the one cluster is the only candidate
                return {"center": c, "cluster_mask": m, "objectness": np.full(k, 0.9, np.float32),
                        "rotation_prob": rot, "seed_mask": np.zeros(s, np.float32),
                        "vote_xyz": np.zeros((s, 3), np.float32), "vote_score_logits": np.zeros(s, np.float32)}

        keras.utils.set_random_seed(0)
        return P(build_uvpm(cfg.uvpm), cfg.uvpm, UPM(cfg.upm, cfg.xyz_map))


def test_uvpm_boxes_are_rotated_and_aligned():
    """A voted centre 0.6 m off the car with a rotation head 45 degrees wrong comes out on the car,
    along it: the rotate-and-align step ran (without it the box keeps the offset and the yaw)."""
    cfg, calib, xyz_map, plane = _car_scene()  # car along x (ry = 0), bottom centre (0, 1.65, 15)
    cfg.uvpm = tiny_uvpm_config(candidates="clusters+seeds")  # boxes of the votes' own (named: not "anchors")
    proposer = _VotedProposer.make(cfg, (0.6, 1.65, 15.4), head_yaw=np.pi / 4)
    props = proposer.propose(xyz_map, plane, calib, (375, 1242))
    assert len(props) == 1
    b = props.boxes[0]
    assert abs((float(b[6]) + np.pi / 2) % np.pi - np.pi / 2) < 0.1  # along x (mod pi), not the head's pi/4
    assert np.hypot(b[0] - 0.0, b[2] - 15.0) < 0.35  # moved onto the car (was 0.72 m off)
    support = 1 - np.exp(-1 / cfg.uvpm.vote_scale)  # one candidate: one vote
    assert props.score[0] == pytest.approx((0.9 * props.density[0] * _fit(cfg, calib, xyz_map, b) * support) ** 0.25,
                                           rel=1e-4)
    cfg.uvpm.rotation_source = "head"  # the head's yaw only starts the alignment, which still runs
    props_head = _VotedProposer.make(cfg, (0.6, 1.65, 15.4), head_yaw=0.0).propose(xyz_map, plane, calib, (375, 1242))
    assert np.hypot(props_head.boxes[0, 0], props_head.boxes[0, 2] - 15.0) < 0.35



def test_uvpm_face_retry_replaces_weak_boxes_only_when_the_quarter_turn_is_better():
    """`retry_faces`: boxes with fit < face_retry_fit are aligned again from yaw + pi/2 and
    replaced when that box passes the checks and has the larger D_c x fit (or the first
    failed); boxes that fit are left alone. Alignment is the identity here and the fit is
    |cos(yaw)| (a car along x), so every outcome is known by hand."""
    from wspct3d_tf.proposals.uvpm_module import UVPMProposer

    failing_yaw = 2.5  # a retried box at this yaw fails the checks

    def checks(frame, boxes, calib, image_shape):
        yaw = boxes[:, 6]
        return (np.full(len(boxes), 0.5), np.abs(np.cos(yaw)), np.abs(yaw - failing_yaw) > 1e-6,
                np.tile(yaw[:, None], (1, 4)))

    class IdentityAlign:
        def point_align(self, frame, boxes, plane):
            return boxes

        def rotation_align(self, frame, boxes):
            return boxes

        def box_checks(self, frame, boxes, calib, image_shape):
            return checks(frame, boxes, calib, image_shape)

    p = UVPMProposer.__new__(UVPMProposer)
    p.cfg, p.upm = tiny_uvpm_config(face_retry_fit=0.8, candidates="clusters+seeds"), IdentityAlign()  # default 0 (off)
    # 0: across (fit 0) -> along; 1: fits, untouched; 2: pi/4 -> 3pi/4 is no better;
    # 3: its retry fails the checks; 4: across and failed the checks -> the passing retry
    yaws = np.array([np.pi / 2, 0.0, np.pi / 4, failing_yaw - np.pi / 2, np.pi / 2])
    boxes = np.zeros((5, 7))
    boxes[:, 6] = yaws
    dens, fit, ok, img = checks(None, boxes, None, None)
    ok[4] = False
    out, (d2, f2, ok2, img2) = p.retry_faces(None, boxes, (dens, fit, ok, img), None, None, None)
    expect = yaws.copy()
    expect[[0, 4]] = -np.pi  # pi/2 + pi/2 wrapped to [-pi, pi)
    np.testing.assert_allclose(out[:, 6], expect, atol=1e-12)
    np.testing.assert_allclose(f2, np.abs(np.cos(expect)), atol=1e-12)
    assert ok2.all()
    np.testing.assert_allclose(img2[:, 0], expect, atol=1e-12)  # the image boxes follow the kept box
    np.testing.assert_allclose(boxes[:, 6], yaws)  # the input is not modified
    p.cfg.face_retry_fit = 0.5  # pi/4 (fit 0.71) is no longer weak; pi/2 still is
    out, _ = p.retry_faces(None, boxes, (dens, fit, ok, img), None, None, None)
    np.testing.assert_allclose(out[:, 6], expect, atol=1e-12)
    p.cfg.face_retry_fit = 0.0  # nothing is weak
    out, _ = p.retry_faces(None, boxes, (dens, fit, ok, img), None, None, None)
    np.testing.assert_allclose(out[:, 6], yaws, atol=1e-12)


def _fit(cfg, calib, xyz_map, box):
    from wspct3d_tf.proposals.alignment import density_and_fit
    from wspct3d_tf.proposals.upm import UPM

    frame = UPM(cfg.upm, cfg.xyz_map).frame_map(xyz_map, calib)
    return float(density_and_fit(frame, np.asarray(box, np.float64)[None], cfg.upm.patch_size,
                                 cfg.upm.ground_margin, cfg.upm.face_tolerance)[1][0])


def test_uvpm_forward_traces_once(synthetic_root):
    """Frames with different anchor counts reuse one trace (fixed input signature)."""
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.proposals.plane import ground_plane
    from wspct3d_tf.proposals.uvpm_module import make_uvpm_proposer
    from wspct3d_tf.proposals.xyz_map import build_xyz_map

    cfg = _small_cfg()
    keras.utils.set_random_seed(0)
    proposer = make_uvpm_proposer(build_uvpm(cfg.uvpm), cfg)
    ds = KittiDataset(synthetic_root, split=None)
    counts = []
    for fid in ds.frame_ids[:3]:
        pts, calib = ds.points(fid), ds.calib(fid)
        plane = ground_plane(ds, fid, cfg.plane, points=pts, calib=calib)
        m = build_xyz_map(pts, cfg.xyz_map)
        counts.append(int(proposer.pseudo_cloud(m, plane, calib).mask.sum()))
        proposer.propose(m, plane, calib, ds.image_shape(fid))
    assert len(set(counts)) > 1  # the frames really differ
    assert proposer.trace_count == 1


def test_target_precision_hand_case():
    from wspct3d_tf.proposals.uvpm_eval import target_precision

    cars = [np.array([[0.0, 1.6, 10.0, 1.5, 1.6, 3.9, 0.0], [5.0, 1.6, 20.0, 1.5, 1.6, 3.9, 0.0]]),
            np.zeros((0, 7)), np.array([[0.0, 1.6, 30.0, 1.5, 1.6, 3.9, 0.0]])]
    targets = [np.array([[0.0, 0.0, 10.9], [5.0, 9.0, 21.5], [-3.0, 1.6, 10.0]]),  # 0.9 m (hit), 1.5 m, 3 m
               np.array([[0.0, 1.6, 10.0]]),  # a frame without cars: a miss
               np.zeros((0, 3))]  # no targets: nothing counted
    r = target_precision(targets, cars, 1.0)
    assert (r["targets"], r["correct"], r["frames"]) == (4, 1, 3)
    assert r["precision"] == pytest.approx(0.25)
    assert target_precision(targets, cars, 1.6)["correct"] == 2  # y ignored: BEV distance
    assert np.isnan(target_precision([np.zeros((0, 3))], [cars[0]])["precision"])


def test_recall_at_k_leaves_out_the_cars_kitti_does_not_count_only_when_asked(monkeypatch):
    """`max_truncation` drops the near cars truncated beyond it (KITTI's AP counts none of them);
    without it every near car counts (the headline figure)."""
    import types

    import wspct3d_tf.proposals.recall as recall_mod
    from wspct3d_tf.proposals.uvpm_eval import EVALUATED_MAX_TRUNCATION, recall_at_k

    cars = np.array([[0.0, 1.6, 10.0, 1.5, 1.6, 3.9, 0.0], [6.0, 1.6, 12.0, 1.5, 1.6, 3.9, 0.0],
                     [-6.0, 1.6, 14.0, 1.5, 1.6, 3.9, 0.0]])
    # label order: a pedestrian between the cars, so the truncation must be read in car order
    lab = types.SimpleNamespace(type=np.array(["Car", "Pedestrian", "Car", "Car"]),
                                truncated=np.array([0.0, 0.9, 0.8, 0.5]))
    ds = types.SimpleNamespace(labels=lambda fid: lab, frame_ids=["000000"])
    monkeypatch.setattr(recall_mod, "car_labels",
                        lambda d, f: (cars, np.array([500, 500, 500]), np.array([10.0, 13.4, 15.2])))

    class P:  # the proposals, best first: the first and the third car (the second one is missed)
        boxes = cars[[0, 2]].astype(np.float32)

        def __len__(self):
            return 2

    all_near = recall_at_k(ds, None, lambda d, f: P(), ks=(1, 2))
    assert all_near["near_cars"] == 3 and all_near["recall_at_k"][2] == pytest.approx(2 / 3)
    counted = recall_at_k(ds, None, lambda d, f: P(), ks=(1, 2), max_truncation=EVALUATED_MAX_TRUNCATION)
    assert counted["near_cars"] == 2  # the 0.8-truncated car (the second Car) left out; 0.5 kept
    assert counted["recall_at_k"] == {1: pytest.approx(0.5), 2: pytest.approx(1.0)}


class _StubNetwork:
    """Network stand-in: two clusters per frame at fixed places with fixed objectness."""

    def __init__(self, objectness):
        self.objectness = objectness  # frame index (from features[0, 0]) -> [2]

    def __call__(self, x, training=False):
        b = len(x["xyz"])
        idx = [int(v) for v in np.asarray(x["features"])[:, 0, 0]]
        cxyz = np.tile(np.array([[0.0, 1.6, 10.0], [10.0, 1.6, 30.0]], np.float32), (b, 1, 1))
        return {"cluster_xyz": cxyz, "center": cxyz, "cluster_mask": np.ones((b, 2), np.float32),
                "objectness": np.stack([self.objectness[i] for i in idx]).astype(np.float32),
                "rotation_prob": np.full((b, 2, 16), 1 / 16, np.float32),
                # one seed voting onto the first cluster, vote score sigmoid(0) = 0.5
                "seed_mask": np.ones((b, 1), np.float32), "vote_xyz": cxyz[:, :1],
                "vote_score_logits": np.zeros((b, 1), np.float32)}


def test_calibrate_objectness_uses_training_examples_only():
    """The threshold is the quantile of the objectness of clusters near the given (training)
    frames' pseudo targets; it changes with those frames and with nothing else."""
    from wspct3d_tf.training.uvpm_trainer import calibrate_objectness

    def example(i, targets):
        t = np.zeros((4, 3), np.float32)
        t[:len(targets)] = targets
        mask = (np.arange(4) < len(targets)).astype(np.float32)
        f = np.zeros((8, 58), np.float32)
        f[0, 0] = i
        return {"xyz": np.zeros((8, 3), np.float32), "features": f, "mask": np.ones(8, np.float32),
                "t_center": t, "t_mask": mask}

    net = _StubNetwork({0: [0.2, 0.9], 1: [0.4, 0.1], 2: [0.8, 0.7]})
    cfg = tiny_uvpm_config(near_distance=1.0, objectness_quantile=0.0)
    train = [example(0, [[0.3, 1.6, 10.2]]), example(1, [[0.0, 1.6, 10.0], [10.0, 1.6, 30.5]])]
    r = calibrate_objectness(net, train, cfg, batch_size=1)
    # positives: frame 0 cluster 0 (0.2) + its seed (0.5), frame 1 clusters 0, 1 (0.4, 0.1) + seed (0.5)
    assert r["positive_clusters"] == 5 and r["frames"] == 2
    assert r["objectness_threshold"] == pytest.approx(0.1)
    cfg.objectness_quantile = 0.5
    assert calibrate_objectness(net, train, cfg)["objectness_threshold"] == pytest.approx(0.4)
    cfg.candidates = "clusters"  # clusters only: 0.2, 0.4, 0.1 -> median 0.2
    assert calibrate_objectness(net, train, cfg)["objectness_threshold"] == pytest.approx(0.2)
    # another training set, another threshold: frame 2 alone (cluster 1 near its target)
    assert calibrate_objectness(net, [example(2, [[10.0, 1.6, 30.0]])], cfg)["objectness_threshold"] == \
        pytest.approx(0.7)


def test_train_uvpm_writes_training_frame_calibration(synthetic_root, tmp_path):
    """tools/train_uvpm.py's calibration is computed on the training frames and read back by the proposer."""
    import json

    from wspct3d_tf.proposals.uvpm_module import calibration_path, make_uvpm_proposer
    from wspct3d_tf.training.uvpm_trainer import train_uvpm

    ids = sorted(p.stem for p in (synthetic_root / "training" / "velodyne").glob("*.bin"))[:2]
    cfg = _small_cfg()
    res = train_uvpm(cfg, synthetic_root, tmp_path / "run", frame_ids=ids, epochs=1, verbose=0)
    cal = json.loads(calibration_path(res["model_path"]).read_text())
    assert cal["frames"] == 2 and cal == res["calibration"]
    assert make_uvpm_proposer(res["model_path"], cfg).objectness_threshold == pytest.approx(cal["objectness_threshold"])
    cfg.uvpm.objectness_threshold = 0.25  # an explicit value wins
    assert make_uvpm_proposer(res["model_path"], cfg).objectness_threshold == pytest.approx(0.25)


def test_raw_ap_ranks_proposals_by_their_nms_order_not_their_score(synthetic_root):
    """`uvpm_eval.raw_ap` ranks each frame's proposals in their order (the module's own NMS order,
    as the demo's raw rows), so UPM's density score (about 1 for hundreds of anchors) cannot reorder them."""
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.geometry.boxes import Box3D, project_boxes_to_image
    from wspct3d_tf.proposals.uvpm_eval import raw_ap

    cfg = load_config("variant5")
    ds = KittiDataset(synthetic_root, split="val")
    fid = next(f for f in ds.frame_ids if (ds.labels(f).type == "Car").sum() >= 2)
    lab = ds.labels(fid)
    cars = lab.boxes3d()[lab.type == "Car"].astype(np.float64)
    cars[:, Box3D.SIZE] = cfg.upm.box_size  # what decode_detections gives every box
    miss = cars[:1].copy()
    miss[:, Box3D.X] += 6.0  # a car's width and more off: a false positive
    calib = ds.calib(fid)

    def props(boxes, score):
        img, _ = project_boxes_to_image(boxes, calib.P2, ds.image_shape(fid))
        n = len(boxes)
        return Proposals(boxes=boxes.astype(np.float32), score=np.asarray(score, np.float32),
                         density=np.ones(n, np.float32), image_boxes=img.astype(np.float32),
                         map_boxes=np.zeros((n, 4), np.float32), bottom_centers_velo=np.zeros((n, 3), np.float32))

    n = len(cars)
    miss_first_low_score = raw_ap(ds, cfg, {fid: props(np.concatenate([miss, cars]), [0.1] + [1.0] * n)})
    miss_first = raw_ap(ds, cfg, {fid: props(np.concatenate([miss, cars]), [1.0] + [0.5] * n)})
    miss_last = raw_ap(ds, cfg, {fid: props(np.concatenate([cars, miss]), [1.0] * n + [0.1])})
    key = "AP2D_R11_0.5_hard"
    assert miss_first_low_score[key] == pytest.approx(miss_first[key])  # the score does not reorder
    assert miss_last[key] > miss_first[key] + 1.0


def test_candidates_are_the_valid_clusters_then_the_valid_seeds_votes():
    """"clusters" gives the valid clusters; "clusters+seeds" adds each valid seed's vote with its
    vote score (sigmoid of the logit) and a uniform rotation; padded seeds never become candidates."""
    from wspct3d_tf.proposals.uvpm_module import candidates

    out = {"cluster_mask": np.array([1.0, 0.0]), "center": np.array([[1.0, 0, 5], [9, 9, 9]]),
           "objectness": np.array([0.7, 0.9]), "rotation_prob": np.full((2, 4), 0.25, np.float32),
           "seed_mask": np.array([1.0, 1.0, 0.0]), "vote_xyz": np.array([[1.5, 0, 5.5], [2.5, 0, 6.5], [7, 7, 7]]),
           "vote_score_logits": np.array([0.0, np.log(3.0), 5.0])}
    c, o, r = candidates(out, "clusters")
    np.testing.assert_allclose(c, [[1, 0, 5]])
    np.testing.assert_allclose(o, [0.7])
    c, o, r = candidates(out, "clusters+seeds")
    np.testing.assert_allclose(c, [[1, 0, 5], [1.5, 0, 5.5], [2.5, 0, 6.5]])
    np.testing.assert_allclose(o, [0.7, 0.5, 0.75])
    np.testing.assert_allclose(r[1:], 0.25)
    c2, o2, _ = candidates(out, "anchors")  # the evidence that re-ranks UPM's boxes: the same votes
    np.testing.assert_allclose(c2, c)
    np.testing.assert_allclose(o2, o)
    with pytest.raises(ValueError, match="clusters\\+seeds"):
        candidates(out, "seeds")


def test_vote_evidence_is_the_best_objectness_within_the_radius_in_bev():
    """Hand case: BEV (x, z) distance only (height ignored), the radius inclusive, 0 without a vote."""
    from wspct3d_tf.proposals.uvpm_module import vote_evidence

    boxes = np.zeros((3, 7))
    boxes[:, 0], boxes[:, 2] = [0.0, 10.0, 30.0], [10.0, 20.0, 40.0]
    centers = np.array([[0.6, 5.0, 10.7], [0.0, -3.0, 10.5], [10.0, 0.0, 21.0], [10.0, 0.0, 18.5]])
    obj = np.array([0.9, 0.4, 0.7, 0.8])
    # box 0: votes at 0.92 m (0.9) and 0.5 m (0.4) -> 0.9; box 1: 1.0 m (0.7) in, 1.5 m (0.8) out; box 2: none
    np.testing.assert_allclose(vote_evidence(boxes, centers, obj, 1.0), [0.9, 0.7, 0.0])
    np.testing.assert_allclose(vote_evidence(boxes, centers, obj, 0.6), [0.4, 0.0, 0.0])
    np.testing.assert_allclose(vote_evidence(boxes, centers, obj, 2.0), [0.9, 0.8, 0.0])
    assert vote_evidence(boxes, centers[:0], obj[:0], 1.0).tolist() == [0.0, 0.0, 0.0]


def _frame(ds, fid, cfg):
    from wspct3d_tf.proposals.plane import ground_plane
    from wspct3d_tf.proposals.xyz_map import build_xyz_map

    pts, calib = ds.points(fid), ds.calib(fid)
    plane = ground_plane(ds, fid, cfg.plane, points=pts, calib=calib)
    return build_xyz_map(pts, cfg.xyz_map), plane, calib, ds.image_shape(fid)


def _anchor_proposer(synthetic_root):
    """An untrained tiny network with `uvpm.candidates = "anchors"` and one synthetic frame's inputs."""
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.proposals.uvpm_module import make_uvpm_proposer

    cfg = _small_cfg()
    cfg.uvpm.candidates = "anchors"
    keras.utils.set_random_seed(0)
    proposer = make_uvpm_proposer(build_uvpm(cfg.uvpm), cfg)
    ds = KittiDataset(synthetic_root, split=None)
    xyz_map, plane, calib, shape = _frame(ds, ds.frame_ids[0], cfg)
    return cfg, proposer, (xyz_map, plane, calib, shape)


def test_anchor_candidates_rerank_upm_boxes_by_the_vote_evidence(synthetic_root, monkeypatch):
    """`uvpm.candidates = "anchors"`: with evidence 1 everywhere the proposals are UPM's exactly
    (same boxes, same order); with no evidence at UPM's best box it is no longer first, and the
    scores are votes x D_c x fit x evidence (UPM's order weighted by the network)."""
    import wspct3d_tf.proposals.uvpm_module as um
    from wspct3d_tf.proposals.upm import UPM

    cfg, proposer, (xyz_map, plane, calib, shape) = _anchor_proposer(synthetic_root)
    ref = UPM(cfg.upm, cfg.xyz_map).propose(xyz_map, plane, calib, shape)
    assert len(ref) >= 3
    monkeypatch.setattr(um, "vote_evidence", lambda boxes, c, o, r: np.ones(len(boxes)))
    same = proposer.propose(xyz_map, plane, calib, shape)
    np.testing.assert_array_equal(same.boxes, ref.boxes)
    np.testing.assert_array_equal(same.image_boxes, ref.image_boxes)
    assert np.all(np.diff(same.score) <= 0)  # best first
    best = ref.boxes[0, [0, 2]]

    def no_evidence_at_best(boxes, c, o, r):
        return np.where(np.hypot(boxes[:, 0] - best[0], boxes[:, 2] - best[1]) < 1e-6, 0.0, 1.0)

    monkeypatch.setattr(um, "vote_evidence", no_evidence_at_best)
    moved = proposer.propose(xyz_map, plane, calib, shape)
    assert not np.allclose(moved.boxes[0], ref.boxes[0])
    np.testing.assert_array_equal(moved.boxes[0], ref.boxes[1])


def test_anchor_candidates_use_the_real_network_evidence(synthetic_root):
    """Unpatched: each proposal's score is votes x D_c x fit x the evidence of the network's own
    candidates at it, in NMS order, and every box is one of UPM's aligned, checked boxes."""
    import wspct3d_tf.proposals.uvpm_module as um

    cfg, proposer, (xyz_map, plane, calib, shape) = _anchor_proposer(synthetic_root)
    props = proposer.propose(xyz_map, plane, calib, shape)
    chain = proposer.upm.aligned_boxes(xyz_map, plane, calib, shape)
    centers, obj, _ = um.candidates(proposer.forward(proposer.pseudo_cloud(xyz_map, plane, calib)))
    assert len(props) > 0
    for box, score in zip(props.boxes, props.score):
        i = np.nonzero(np.all(np.abs(chain.boxes - box) < 1e-4, 1) & chain.ok)[0]
        assert len(i) == 1
        i = i[0]
        ev = um.vote_evidence(chain.boxes[i:i + 1], centers, obj, cfg.uvpm.evidence_radius)[0]
        assert score == pytest.approx(chain.votes[i] * chain.density[i] * chain.fit[i] * ev, rel=1e-5)
    assert np.all(np.diff(props.score) <= 1e-6)

"""The front / back probe (evaluation.direction_probe): features, target, the linear fit, the CLI."""

import json

import numpy as np
import pytest

from wspct3d_tf.evaluation import direction_probe as dp


def car_points(x, z, ry, setback=0.15, length=4.0, height=1.5, width=1.6, y=1.7, n=400, seed=0):
    """Returns of a two-box car (body below half height, cabin above, set back by `setback` lengths)."""
    rng = np.random.default_rng(seed)
    heading, side = np.array([np.cos(ry), -np.sin(ry)]), np.array([np.sin(ry), np.cos(ry)])
    body_u = rng.uniform(-length / 2, length / 2, n)
    cabin_u = rng.uniform(-0.25 * length, 0.25 * length, n) - setback * length
    u = np.r_[body_u, cabin_u]
    h = np.r_[rng.uniform(0.05, 0.5 * height, n), rng.uniform(0.66 * height, 0.98 * height, n)]
    v = rng.uniform(-width / 2, width / 2, 2 * n) * 0.95
    xz = np.array([x, z]) + u[:, None] * heading + v[:, None] * side
    return np.c_[xz[:, 0], y - h, xz[:, 1]], np.array([x, y, z, height, width, length, ry])


def test_axis_points_away_from_the_sensor_and_the_target_follows_the_heading():
    box = np.array([2.0, 1.7, 20.0, 1.5, 1.6, 4.0, -np.pi / 2])  # KITTI: ry = -pi/2 faces +z (away)
    np.testing.assert_allclose(dp.axis_away(box), [0.0, 1.0], atol=1e-12)
    turned = box.copy()
    turned[6] = np.pi / 2
    np.testing.assert_allclose(dp.axis_away(turned), [0.0, 1.0], atol=1e-12)  # same axis, same sign
    assert dp.front_is_away(box, -np.pi / 2) and not dp.front_is_away(box, np.pi / 2)
    assert dp.front_is_away(turned, -np.pi / 2)  # the target reads the car's heading, not the box's sign


def test_features_tell_the_cabin_side_and_ignore_the_box_sign_and_where_the_car_stands():
    away, box = car_points(2.0, 20.0, -np.pi / 2)
    toward, box_t = car_points(2.0, 20.0, np.pi / 2)
    fa, ft = dp.direction_features(away, box), dp.direction_features(toward, box_t)
    i = dp.FEATURE_NAMES.index("cabin centre - span centre")
    assert fa[i] < -0.1 and ft[i] > 0.1  # the cabin sits behind: near the sensor when the car drives away
    flipped = box.copy()
    flipped[6] += np.pi  # a proposal's yaw is an axis: its sign must not matter
    np.testing.assert_allclose(dp.direction_features(away, flipped), fa, atol=1e-9)
    moved, box_m = car_points(3.5, 31.0, -np.pi / 2)
    np.testing.assert_allclose(dp.direction_features(moved, box_m), fa, atol=1e-9)  # relative to the box only
    assert dp.direction_features(away[:10], box) is None  # too few returns
    assert dp.direction_features(away, box + np.array([30, 0, 0, 0, 0, 0, 0])) is None  # none in the box


def test_linear_probe_separates_a_cue_and_stays_near_a_coin_without_one():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 3))
    y = x[:, 1] - 0.5 * x[:, 2] > 0.2
    probe = dp.LinearProbe().fit(x[:200], y[:200])
    assert (probe.predict(x[200:]) == y[200:]).mean() > 0.95
    noise = rng.random(400) > 0.5
    chance = (dp.LinearProbe().fit(x[:200], noise[:200]).predict(x[200:]) == noise[200:]).mean()
    assert 0.35 < chance < 0.65
    with pytest.raises(ValueError):
        dp.LinearProbe().fit(np.zeros((0, 3)), np.zeros(0))


def test_probe_on_cars_of_both_headings_held_out():
    feats, targets = [], []
    for k in range(60):
        ry = -np.pi / 2 if k % 2 else np.pi / 2
        pts, box = car_points(np.random.default_rng(k).uniform(-6, 6), 10 + k % 20, ry,
                              setback=0.05 + 0.1 * (k % 3) / 2, seed=k)
        feats.append(dp.direction_features(pts, box))
        targets.append(dp.front_is_away(box, ry))
    x, y = np.array(feats), np.array(targets)
    probe = dp.LinearProbe().fit(x[:40], y[:40])
    assert (probe.predict(x[40:]) == y[40:]).mean() == 1.0


def test_diagnose_cli_direction_probe(synthetic_root, tmp_path, capsys):
    from distill_stubs import prepare_cache

    from wspct3d_tf.cli.main import main
    from wspct3d_tf.config import load_config, save_config

    cfg = load_config("variant4", {"data.root": str(synthetic_root)})
    cache = tmp_path / "cache"
    for split in ("train", "val"):
        prepare_cache(synthetic_root, cache, cfg, split=split, modes=("test",))
    save_config(cfg, tmp_path / "cfg.yaml")
    out = tmp_path / "diag.json"
    rc = main(["diagnose", "--data-root", str(synthetic_root), "--cache", str(cache), "--config",
               str(tmp_path / "cfg.yaml"), "--module", "upm", "--mode", "test", "--direction-probe", "val",
               "--out", str(out)])
    assert rc == 0
    rep = json.loads(out.read_text())["direction_probe"]
    assert rep["fit_split"] == "train" and rep["score_split"] == "val" and rep["module"] == "upm"
    assert rep["fit"]["positives"] >= 10 and rep["score"]["positives"] > 0 and rep["score"]["frames"] == 3
    assert 0.0 <= rep["score"]["accuracy"] <= 1.0 and 0.0 < rep["fit"]["away_share"] < 1.0
    assert "direction probe" in capsys.readouterr().out

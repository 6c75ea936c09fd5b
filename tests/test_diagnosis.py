"""Signal diagnosis (issue 13): matching, statistics by hand, oracle teacher cache, CLI; fair baselines."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from distill_stubs import prepare_cache, tiny_student, tiny_teacher
from wspct3d_tf.config import Config, load_config, save_config
from wspct3d_tf.data.kitti import ObjectLabels
from wspct3d_tf.evaluation import diagnosis as dg


def _labels(types, xz, alpha):
    m = len(types)
    loc = np.zeros((m, 3))
    loc[:, 0], loc[:, 2] = np.asarray(xz, float).T
    return ObjectLabels(type=np.array(types, dtype="<U16"), truncated=np.zeros(m), occluded=np.zeros(m, np.int64),
                        alpha=np.asarray(alpha, float), bbox=np.tile([0.0, 0.0, 10.0, 10.0], (m, 1)),
                        dimensions=np.tile([1.5, 1.6, 4.0], (m, 1)), location=loc, rotation_y=np.zeros(m),
                        score=np.zeros(m))


def _boxes(xz):
    b = np.zeros((len(xz), 7))
    b[:, 0], b[:, 2] = np.asarray(xz, float).T
    b[:, 3:6] = [1.45, 1.55, 4.0]
    return b


def test_nearest_label_counts_cars_and_vans_only():
    labels = _labels(["Car", "Pedestrian", "Van"], [(0, 10), (5, 10), (10, 20)], [0.1, 0.2, 0.3])
    d, j = dg.nearest_label(_boxes([(0, 11), (5, 10), (10, 23)]), labels)
    np.testing.assert_allclose(d, [1.0, 5.0, 3.0])  # the pedestrian at 0 m does not count
    np.testing.assert_array_equal(j, [0, 0, 2])
    d, j = dg.nearest_label(_boxes([(0, 0)]), _labels(["Cyclist"], [(0, 0)], [0.0]))
    assert np.isinf(d).all() and (j == -1).all()


def test_angle_stats_hand_values():
    err = dg.angle_error(np.radians([10, 170, -170, 45]), np.radians([0, 0, 170, 0]))
    np.testing.assert_allclose(np.degrees(err), [10, 170, 20, 45], atol=1e-9)
    s = dg.angle_stats(err)
    assert s["n"] == 4 and s["median_deg"] == pytest.approx(32.5)
    assert s["within_30deg"] == pytest.approx(0.5)
    assert s["median_mod_pi_deg"] == pytest.approx(15.0)  # 10, 10, 20, 45 -> median 15
    assert s["direction_right"] == pytest.approx(0.75)  # 10, 20, 45 below 90; 170 is the car turned round
    assert dg.angle_stats(np.radians([89.0, 91.0]))["direction_right"] == pytest.approx(0.5)
    assert dg.angle_stats(np.zeros(0))["direction_right"] is None


def test_match_detections_greedy_by_score_one_to_one_hand_case():
    labels = _labels(["Car", "Car", "Van"], [(0, 10), (0, 14), (5, 10)], [0.0, 0.0, 0.0])
    dets = _labels(["Car"] * 5, [(0, 11), (0, 10.5), (0, 13), (5, 10), (20, 20)], [0.0] * 5)
    dets.score[:] = [0.5, 0.9, 0.3, 0.8, 0.7]
    dets.rotation_y[:] = [0.1, math.pi, 0.2, 0.0, 0.0]
    di, li = dg.match_detections(dets, labels)
    # 0.9 takes car 0 (0.5 m); 0.8 sits on the Van, 5 m from car 0: none; 0.7 is far; 0.5 finds car 0
    # taken and car 1 3 m away: none; 0.3 takes car 1 (1 m)
    np.testing.assert_array_equal(di, [1, 2])
    np.testing.assert_array_equal(li, [0, 1])

    class _Data:
        def labels(self, fid):
            return labels

    m = dg.matched_detection_yaw(_Data(), {"a": dets, "b": _labels([], np.zeros((0, 2)), [])})
    # errors 180 (the car turned round) and 0.2 rad = 11.46 deg; frame b has no detections
    assert m["n"] == 2 and m["cars"] == 4 and m["matched_share"] == pytest.approx(0.5)
    assert m["median_deg"] == pytest.approx((180.0 + math.degrees(0.2)) / 2)
    assert m["direction_right"] == pytest.approx(0.5)
    assert m["median_mod_pi_deg"] == pytest.approx(math.degrees(0.1))  # 0 and 11.46 mod pi -> their mean


def test_calibration_error_hand_value():
    prob = np.array([0.05, 0.05, 0.95, 0.95])
    pos = np.array([0.0, 0.0, 1.0, 0.0])
    # bin 0: mean 0.05 vs 0 -> 0.05 x 1/2; bin 9: 0.95 vs 0.5 -> 0.45 x 1/2
    assert dg.calibration_error(prob, pos) == pytest.approx(0.25)


def test_summarise_hand_computed():
    cfg = Config()
    cfg.distill.num_positives, cfg.distill.num_negatives = 2, 2
    recs = [
        {"frame": "a", "n": 4, "distance": np.array([0.5, 1.5, 3.0, 9.0]), "alpha": np.array([0.0, 1.0, 2.0, 0.0]),
         "cars": 2, "cars_found": 1, "teacher_score": np.array([0.9, 0.8, 0.75, 0.1]),
         "teacher_viewpoint": np.array([0.0, 1.0 + math.radians(40), 0.0, 0.0])},
        {"frame": "b", "n": 2, "distance": np.array([1.0, 10.0]), "alpha": np.array([3.0, 0.0]),
         "cars": 1, "cars_found": 1, "teacher_score": np.array([0.5, 0.2]), "teacher_viewpoint": np.zeros(2)},
    ]
    rep = dg.summarise(recs, cfg)
    p = rep["proposals"]
    assert p["total"] == 6 and p["per_frame_mean"] == 3.0 and p["recall_2m"] == pytest.approx(2 / 3)
    t = rep["teacher"]
    assert t["high"] == 3 and t["precision_high"] == pytest.approx(2 / 3)  # 0.75 at 3 m is false
    assert t["positives_scored_high"] == pytest.approx(2 / 3)  # positives 0.5, 1.5 (a), 1.0 (b)
    v = t["viewpoint_true_positives"]
    assert v["n"] == 2 and v["median_deg"] == pytest.approx(20.0) and v["within_30deg"] == pytest.approx(0.5)
    bands = {b["band"]: b for b in t["bands"]}
    assert bands["0.7-0.9"]["n"] == 2 and bands["0.7-0.9"]["precision"] == pytest.approx(0.5)
    assert bands["0.4-0.7"]["n"] == 1 and bands["0.9-1.0"]["precision"] == 1.0
    s = rep["sampling"]
    # frame a: 2 of 3 positives fit 2 slots, 1 negative; frame b: 0 positives, 1 negative -> 4 of 8 slots used
    assert s["positives_per_frame"] == 1.0 and s["negatives_per_frame"] == 1.0 and s["padded_share"] == 0.5
    assert s["true_positives_per_frame"] == 1.0
    assert "teacher s > 0.7" in dg.format_summary(rep)
    assert "by_range" not in rep  # records without ranges (older callers): no band rows

    # by range: the two true positives of frame a, at 10 m (error 0) and 30 m (error 40 deg)
    recs[0]["range"], recs[1]["range"] = np.array([10.0, 30.0, 12.0, 50.0]), np.array([20.0, 40.0])
    recs[0]["student_prob"], recs[1]["student_prob"] = np.full(4, 0.9), np.full(2, 0.9)
    recs[0]["student_rotation"] = np.array([math.radians(170), 1.0, 0.0, 0.0])  # 170 deg off, then exact
    recs[1]["student_rotation"] = np.zeros(2)
    rows = {r["band_m"]: r for r in dg.summarise(recs, cfg)["by_range"]}
    assert list(rows) == ["0-15", "15-25", "25-35", "35+"]
    assert rows["0-15"]["teacher"]["n"] == 1 and rows["0-15"]["teacher"]["median_deg"] == pytest.approx(0.0, abs=1e-9)
    assert rows["0-15"]["student"]["median_deg"] == pytest.approx(170.0)
    assert rows["0-15"]["student"]["median_mod_pi_deg"] == pytest.approx(10.0)
    assert rows["25-35"]["teacher"]["median_deg"] == pytest.approx(40.0)
    assert rows["25-35"]["student"]["median_deg"] == pytest.approx(0.0, abs=1e-9)
    assert rows["15-25"]["teacher"]["n"] == 0 and rows["35+"]["teacher"]["n"] == 0  # 12 m / 50 m are not TPs
    assert "0-15 m" in dg.format_summary(dg.summarise(recs, cfg))


def _small_cfg(root) -> Config:
    cfg = load_config("variant4")
    cfg.data.root = str(root)
    cfg.distill.max_anchors = 32
    return cfg


@pytest.fixture
def prepared(synthetic_root, tmp_path):
    cfg = _small_cfg(synthetic_root)
    cache = tmp_path / "cache"
    prepare_cache(synthetic_root, cache, cfg, modes=("train",))
    return cfg, cache


def test_oracle_cache_and_diagnosis(synthetic_root, prepared, tmp_path):
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.errors import ConfigError
    from wspct3d_tf.training.pipeline import frame_train_proposals, load_teacher_targets, precompute_teacher_targets

    cfg, cache = prepared
    ds = KittiDataset(synthetic_root, split="train")
    precompute_teacher_targets(tiny_teacher(cfg.teacher.crop_size), ds, cache, cfg, "upm", show_progress=False)
    rep = dg.diagnose(ds, cache, cfg, "upm", student=tiny_student((64, 512, 5)))
    assert rep["oracle_teacher"] is False and rep["proposals"]["total"] > 0 and "teacher" in rep
    assert rep["teacher"]["reading"] == "one look" and "(one look)" in dg.format_summary(rep)
    n_pos = round(rep["proposals"]["positive_share"] * rep["proposals"]["total"])
    assert rep["student"]["rotation_positives"]["n"] == n_pos > 0  # the student ran on every proposal
    assert 0.0 <= rep["student"]["calibration_error"] <= 1.0
    assert "student yaw" in dg.format_summary(rep)
    by_decode = rep["student"]["rotation_positives_by_decode"]
    assert set(by_decode) == {"mean", "axial"} and by_decode["mean"] == rep["student"]["rotation_positives"]
    assert "axial decode" in dg.format_summary(rep)
    assert rep["student"]["reading"] == "one look"
    # the like-for-like student yaw: on exactly the teacher's true positives
    cfg.distill.student_flip = True  # the student read on the map and its mirror: said so, other numbers
    flipped = dg.diagnose(ds, cache, cfg, "upm", student=tiny_student((64, 512, 5)))["student"]
    assert flipped["reading"] == "map and its mirror (ours)"
    cfg.distill.student_flip = False
    cfg.distill.teacher_flip = True  # rescored with both looks: the report says which signal it measured
    precompute_teacher_targets(tiny_teacher(cfg.teacher.crop_size), ds, cache, cfg, "upm", show_progress=False)
    assert dg.diagnose(ds, cache, cfg, "upm")["teacher"]["reading"] == "flip-averaged"
    with pytest.raises(ConfigError):
        dg.write_oracle_cache(ds, cache, cache, cfg, "upm")
    oracle = dg.write_oracle_cache(ds, cache, tmp_path / "oracle", cfg, "upm", stream=open("/dev/null", "w"))
    assert dg.is_oracle_cache(oracle) and not dg.is_oracle_cache(cache)
    n_near = 0
    for fid in ds.frame_ids:  # the written files are what the training reader takes, with label values
        props = frame_train_proposals(oracle, cfg, "upm", fid)
        t = load_teacher_targets(oracle, "upm", fid, props)
        d, j = dg.nearest_label(props.boxes, ds.labels(fid))
        near = d <= dg.ORACLE_RADIUS_M
        n_near += int(near.sum())
        np.testing.assert_allclose(t["teacher_score"], np.where(near, 0.95, 0.05), atol=1e-6)
        np.testing.assert_allclose(t["teacher_viewpoint"][near], ds.labels(fid).alpha[j[near]], atol=1e-5)
    assert n_near > 0
    orep = dg.diagnose(ds, oracle, cfg, "upm", student=tiny_student((64, 512, 5)))
    assert orep["oracle_teacher"] is True
    # the like-for-like student yaw: on exactly the teacher's true positives (fewer than all positives)
    tp_n = orep["teacher"]["viewpoint_true_positives"]["n"]
    assert orep["student"]["rotation_teacher_true_positives"]["n"] == tp_n > 0
    assert tp_n < orep["student"]["rotation_positives"]["n"]
    assert "on teacher TPs" in dg.format_summary(orep)
    assert orep["teacher"]["reading"] == "ORACLE labels"
    assert orep["teacher"]["precision_high"] == 1.0  # within 1 m is within 2 m
    assert orep["teacher"]["viewpoint_true_positives"]["median_deg"] == pytest.approx(0.0, abs=1e-3)
    # the range bands partition the teacher's true positives; from labels each band's viewpoint is exact
    bands = orep["by_range"]
    assert sum(r["teacher"]["n"] for r in bands) == tp_n
    assert sum(r["student"]["n"] for r in bands) == tp_n
    assert all(r["teacher"]["median_deg"] == pytest.approx(0.0, abs=1e-3) for r in bands if r["teacher"]["n"])


def test_diagnose_test_mode_reports_matched_detections(synthetic_root, tmp_path):
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.inference.detector import Detector

    cfg = _small_cfg(synthetic_root)
    cache = tmp_path / "cache"
    prepare_cache(synthetic_root, cache, cfg, modes=("test",))
    ds = KittiDataset(synthetic_root, split="train")
    student = tiny_student((64, 512, 5))
    rep = dg.diagnose(ds, cache, cfg, "upm", mode="test", student=student)
    m = rep["student"]["rotation_matched_detections"]
    cars = sum(int((ds.labels(f).type == "Car").sum()) for f in ds.frame_ids)
    assert m["cars"] == cars > 0 and m["matched_share"] == pytest.approx(m["n"] / cars)
    assert (m["rotation"], m["decode"]) == (cfg.distill.detect_rotation, cfg.distill.rotation_decode)
    # the same figure from the detector's result files' content, matched by hand
    dets = Detector(student, cfg, cache_dir=cache).detect(ds, show_progress=False)
    err = []
    for fid in ds.frame_ids:
        di, li = dg.match_detections(dets[fid], ds.labels(fid))
        assert len(set(li)) == len(li) <= len(dets[fid])
        err += list(dg.angle_error(dets[fid].rotation_y[di], ds.labels(fid).rotation_y[li]))
    assert m["n"] == len(err) > 0
    assert m["median_deg"] == pytest.approx(math.degrees(float(np.median(err))))
    assert "detections" in dg.format_summary(rep)
    # a ready detector (the learning curve's, sharing its student passes) gives the same report
    again = dg.diagnose(ds, cache, cfg, "upm", mode="test", detector=Detector(student, cfg, cache_dir=cache))
    assert again["student"]["rotation_matched_detections"] == m


def test_diagnose_cli_writes_json(synthetic_root, prepared, tmp_path, capsys):
    from wspct3d_tf.cli.main import main

    cfg, cache = prepared
    save_config(cfg, tmp_path / "cfg.yaml")
    out = tmp_path / "diag.json"
    rc = main(["diagnose", "--data-root", str(synthetic_root), "--cache", str(cache), "--config",
               str(tmp_path / "cfg.yaml"), "--module", "upm", "--out", str(out)])
    assert rc == 0
    rep = json.loads(out.read_text())
    assert rep["frames"] == 3 and "teacher" not in rep  # no teacher outputs cached yet
    assert "proposals" in capsys.readouterr().out
    rc = main(["diagnose", "--data-root", str(tmp_path / "nowhere"), "--cache", str(cache), "--config",
               str(tmp_path / "cfg.yaml")])
    assert rc == 1  # bad input (the tools' exit policy, cli/common.py)


# --------------------------------------------------------------------------- fair baseline, row order

def test_nms_rank_scores_keep_order_above_min_score():
    from wspct3d_tf.inference.ablation import nms_rank_scores

    s = nms_rank_scores(5)
    np.testing.assert_allclose(s, [1.0, 0.775, 0.55, 0.325, 0.1])
    assert nms_rank_scores(1).tolist() == [1.0] and len(nms_rank_scores(0)) == 0
    assert (s >= Config().upm.min_score).all()


def test_raw_proposals_ranked_by_cached_nms_order_not_density_score(synthetic_root, tmp_path):
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.geometry.boxes import project_boxes_to_image
    from wspct3d_tf.inference.ablation import ranked_proposal_detections
    from wspct3d_tf.proposals.cache import FrameCache
    from wspct3d_tf.proposals.types import Proposals

    ds = KittiDataset(synthetic_root, split="val")
    fid = ds.frame_ids[0]
    calib = ds.calib(fid)
    boxes = _boxes([(-4.0, 15.0), (4.0, 15.0)]).astype(np.float32)
    boxes[:, 1] = 1.7
    img, _ = project_boxes_to_image(boxes, calib.P2, ds.image_shape(fid))
    # Cached in NMS order: box 0 first, though its density score is the lower one.
    props = Proposals(boxes=boxes, score=np.array([0.91, 1.0], np.float32), density=np.ones(2, np.float32),
                      image_boxes=img.astype(np.float32), map_boxes=np.tile([0, 0, 0.5, 0.5], (2, 1)).astype(np.float32),
                      bottom_centers_velo=np.zeros((2, 3), np.float32))
    FrameCache(tmp_path).save_proposals("upm", "test", fid, props)
    det = ranked_proposal_detections(ds, fid, Config(), tmp_path, "upm")
    assert len(det) == 2
    np.testing.assert_allclose(det.location[0, [0, 2]], [-4.0, 15.0], atol=1e-4)
    np.testing.assert_allclose(det.score, [1.0, 0.1])


def test_rotation_rows_paper_method_first(monkeypatch):
    from wspct3d_tf.inference import ablation
    from wspct3d_tf.inference.demo import DemoSize

    calls = []

    shared = []

    def fake_row(name, student, cfg, val, cache_dir, proposer=None, results_dir=None, rotation=None,
                 predictions=None, decode=None):
        calls.append((name, rotation, results_dir, decode))
        shared.append(predictions)
        return ablation.Row(name, {})

    monkeypatch.setattr(ablation, "student_row", fake_row)
    cfg = Config()
    assert cfg.distill.detect_rotation == "student" and DemoSize().detect_rotation == "student"
    assert cfg.distill.rotation_decode == "mean"  # VS3D's prob_to_rot is the default
    rows = ablation.rotation_rows("v5", None, cfg, None, None, results_dir="R")
    assert [c[1] for c in calls] == ["student", "student", "snapped", "geometric", "proposal"]
    assert [c[3] for c in calls] == ["mean", "axial", "mean", "mean", "mean"]
    assert "paper's method" in rows[0].name and "axial decode (ours)" in rows[1].name
    assert all("(diagnostic)" in r.name for r in rows[2:]) and "paper's method" not in rows[1].name
    assert [c[2] for c in calls] == ["R", None, None, None, None]  # result files are the first row's
    assert isinstance(shared[0], dict) and all(p is shared[0] for p in shared)  # one student pass a frame
    calls.clear()
    ablation.rotation_rows("v5", None, cfg, None, None, axial_row=False)
    assert [c[3] for c in calls] == ["mean"] * 4
    calls.clear()
    cfg.distill.rotation_decode = "axial"  # ours configured: the paper's decode still gets its named row
    rows = ablation.rotation_rows("v5", None, cfg, None, None, modes=("student",))
    assert [c[3] for c in calls] == ["axial", "mean"] and "paper's method" in rows[1].name
    assert "(ours)" in rows[0].name
    calls.clear()
    cfg.distill.rotation_decode = "mean"
    cfg.distill.detect_rotation = "snapped"
    ablation.rotation_rows("v5", None, cfg, None, None, modes=("student", "snapped"))
    assert [c[1] for c in calls] == ["snapped", "student", "student"]
    calls.clear()
    cfg.distill.detect_rotation = "student"  # an option of ours that changes the student's yaw: not the paper's
    cfg.student.crop_frame, cfg.distill.rotation_target = "proposal", "axis"
    rows = ablation.rotation_rows("v5", None, cfg, None, None, modes=("student",))
    assert "paper's method" not in rows[0].name
    assert "options of ours: student.crop_frame=proposal, distill.rotation_target=axis" in rows[0].name


def test_tables_carry_their_notes(tmp_path):
    from wspct3d_tf.inference.ablation import Row, write_tables

    md = write_tables([Row("r", {})], tmp_path, notes=["Options of ours in this run: a=1 (paper / VS3D: 0)."])
    assert md.rstrip().endswith("Options of ours in this run: a=1 (paper / VS3D: 0).")
    assert (tmp_path / "ablation.md").read_text() == md
    assert json.loads((tmp_path / "ablation.json").read_text())["notes"] == [
        "Options of ours in this run: a=1 (paper / VS3D: 0)."]
    (tmp_path / "plain").mkdir()
    write_tables([Row("r", {})], tmp_path / "plain")
    assert "notes" not in json.loads((tmp_path / "plain" / "ablation.json").read_text())


def test_direction_probe_fit_on_the_teacher_reads_no_labels(synthetic_root, prepared, tmp_path):
    """`direction_probe.teacher_probe_samples`: the training proposals the teacher scores above 0.7, the
    target read off the teacher's viewpoint (turning every viewpoint by pi flips every target, the features
    stay), and not a label read (the dataset's labels raise)."""
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.evaluation import direction_probe as dp
    from wspct3d_tf.training.pipeline import teacher_targets_path
    from wspct3d_tf.utils.io import atomic_save_npz

    cfg, cache = prepared
    ds = KittiDataset(synthetic_root, split="train")
    teacher = dg.write_oracle_cache(ds, cache, tmp_path / "teacher", cfg, "upm", stream=open("/dev/null", "w"))

    class NoLabels(KittiDataset):
        def labels(self, frame_id):
            raise AssertionError("the teacher-fit probe read a label")

    blind = NoLabels(synthetic_root, split="train")
    x, y = dp.teacher_probe_samples(blind, teacher, cfg, "upm")
    assert len(y) > 10 and x.shape == (len(y), len(dp.FEATURE_NAMES)) and 0 < y.mean() < 1
    for fid in ds.frame_ids:  # the same proposals, every teacher viewpoint turned round
        path = teacher_targets_path(teacher, "upm", fid)
        with np.load(path) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["teacher_viewpoint"] = arrays["teacher_viewpoint"] + np.pi
        atomic_save_npz(path, **arrays)
    x2, y2 = dp.teacher_probe_samples(blind, teacher, cfg, "upm")
    np.testing.assert_allclose(x2, x)
    np.testing.assert_array_equal(y2, ~y)
    # the student's whole cue: the seven, then the profile along the axis, for the same boxes
    xc, yc = dp.teacher_probe_samples(blind, teacher, cfg, "upm", features="cue")
    assert xc.shape == (len(y), len(dp.CUE_FEATURE_NAMES)) == (len(y), 27)
    np.testing.assert_allclose(xc[:, :len(dp.FEATURE_NAMES)], x2)
    np.testing.assert_array_equal(yc, y2)
    with pytest.raises(ValueError, match="features"):
        dp.probe_samples(ds, cache, "upm", features="pixels")
    with pytest.raises(ValueError, match="fit_from"):
        dp.direction_probe(ds, ds, cache, "upm", fit_from="guess")
    with pytest.raises(ValueError, match="config"):
        dp.direction_probe(ds, ds, cache, "upm", fit_from="teacher")
    # the CLI: `--probe-fit teacher` with the teacher cache named, scored against the val labels
    import json

    from distill_stubs import prepare_cache

    from wspct3d_tf.cli.main import main
    from wspct3d_tf.config import save_config

    for split in ("train", "val"):
        prepare_cache(synthetic_root, cache, cfg, split=split, modes=("test",))
    save_config(cfg, tmp_path / "cfg.yaml")
    out = tmp_path / "probe.json"
    assert main(["diagnose", "--data-root", str(synthetic_root), "--cache", str(cache), "--config",
                 str(tmp_path / "cfg.yaml"), "--module", "upm", "--mode", "test", "--no-student",
                 "--teacher-cache", str(teacher), "--direction-probe", "val", "--probe-fit", "teacher",
                 "--out", str(out)]) == 0
    rep = json.loads(out.read_text())["direction_probe"]
    assert rep["fit_from"] == "teacher" and rep["fit"]["positives"] == len(y)
    assert rep["score"]["positives"] > 0 and 0.0 <= rep["score"]["accuracy"] <= 1.0
    assert rep["features"] == list(dp.FEATURE_NAMES)
    assert main(["diagnose", "--data-root", str(synthetic_root), "--cache", str(cache), "--config",
                 str(tmp_path / "cfg.yaml"), "--module", "upm", "--mode", "test", "--no-student",
                 "--direction-probe", "val", "--probe-features", "cue", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())["direction_probe"]
    assert rep["fit_from"] == "labels" and rep["features"] == list(dp.CUE_FEATURE_NAMES)
    assert rep["fit"]["positives"] > 0 and 0.0 <= rep["fit"]["accuracy"] <= 1.0

"""Learning curves (issue 13): points every N steps, resumable, table and plots; a real tiny run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from wspct3d_tf.evaluation import learning_curve as lc


def _point(step, ap=10.0, rot=40.0, prec=0.5):
    return {"step": step, "ap3d_easy": ap, "ap3d_moderate": ap + 1, "ap3d_hard": ap + 2,
            "rotation_median_deg": rot, "rotation_mod_pi_deg": None if rot is None else rot / 2, "precision_at_0.5": prec}


class _Model:
    student = "the student"


def test_callback_appends_sorted_points_and_skips_measured_ones(tmp_path):
    calls, refreshed = [], []

    def measure(student, step):
        calls.append((student, step))
        return _point(step)

    path = tmp_path / "c" / lc.CURVE_FILE
    cb = lc.CurvePointCallback(measure, path, steps_per_epoch=50, meta={"name": "x"}, on_point=lambda: refreshed.append(1))
    cb.set_model(_Model())
    cb.on_epoch_end(1)            # step 100
    cb.add_point("untrained", 0)  # step 0 after it: the file stays sorted
    assert [p["step"] for p in lc.read_curve(path)] == [0, 100]
    assert json.loads(path.read_text())["name"] == "x"
    # a resumed run repeats epoch 2's end: the point is not measured twice
    cb2 = lc.CurvePointCallback(measure, path, 50, {"name": "x"})
    cb2.set_model(_Model())
    cb2.on_epoch_end(1)
    cb2.on_epoch_end(2)
    assert calls == [("the student", 100), ("untrained", 0), ("the student", 150)]
    assert [p["step"] for p in lc.read_curve(path)] == [0, 100, 150] and len(refreshed) == 2


def test_format_curves_by_hand():
    md = lc.format_curves({"v0": [_point(0), _point(200, 20.0, 30.0, 0.75)],
                           "v4": [_point(200, 5.0, None, None)]})
    lines = md.strip().splitlines()
    assert len(lines) == 4 and lines[0].count("AP3D@0.5 R11") == 2
    assert lines[2] == "| 0 | 10.00 / 11.00 / 12.00, 40 (20), 0.50 | - |"
    assert lines[3] == "| 200 | 20.00 / 21.00 / 22.00, 30 (15), 0.75 | 5.00 / 6.00 / 7.00, - (-), - |"
    axial = dict(_point(400, 20.0, 30.0, 0.75), ap3d_axial_easy=40.0, ap3d_axial_moderate=41.0, ap3d_axial_hard=None,
                 rotation_axial_median_deg=25.0, rotation_axial_mod_pi_deg=10.0)
    line = lc.format_curves({"v0": [axial]}).strip().splitlines()[2]
    assert line == "| 400 | 20.00 / 21.00 / 22.00, 30 (15), 0.75; axial: 40.00 / 41.00 / -, 25 (10) |"
    held_out = dict(_point(600, 20.0, 30.0, 0.75), val_rotation_median_deg=64.6, val_rotation_mod_pi_deg=9.4,
                    val_direction_right=0.58)
    line = lc.format_curves({"v0": [held_out]}).strip().splitlines()[2]
    assert line == "| 600 | 20.00 / 21.00 / 22.00, 30 (15), 0.75; val: 65 (9), 58% |"
    held_out.update(val_matched_median_deg=12.4, val_matched_mod_pi_deg=None, val_matched_direction_right=0.8)
    line = lc.format_curves({"v0": [held_out]}).strip().splitlines()[2]
    assert line.endswith("; val: 65 (9), 58%; matched: 12 (-), 80% |")


def test_line_chart_draws_each_series_in_its_colour():
    from wspct3d_tf.evaluation.plots import SERIES_COLORS, draw_line_chart

    img = draw_line_chart({"a": ([0, 1, 2], [0.0, 50.0, 100.0]), "b": ([0, 2], [10.0, None])}, "t", "steps",
                          y_max=100.0)
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    for color, at_least in ((SERIES_COLORS[0], 200), (SERIES_COLORS[1], 10)):  # a: a line; b: one dot + legend
        n = int(np.all(img == np.array(color, np.uint8), axis=-1).sum())
        assert n >= at_least, (color, n)
    assert int(np.all(img == np.array(SERIES_COLORS[2], np.uint8), axis=-1).sum()) == 0
    # fixed axes: x = 1 of x_max 2, y = 50 of 100 lands mid-plot (480 x 640, margins 40 / 60 / 50 / 20)
    one = draw_line_chart({"a": ([1], [50.0])}, "t", "steps", y_max=100.0, x_max=2)
    np.testing.assert_array_equal(one[40 + 390 // 2, 60 + 560 // 2], SERIES_COLORS[0])


def test_rejects_bad_arguments(tmp_path):
    from wspct3d_tf.errors import ConfigError

    with pytest.raises(ConfigError, match="signals"):
        lc.run_learning_curves(tmp_path, signals=("labels",))
    with pytest.raises(ConfigError, match="multiple"):
        lc.run_learning_curves(tmp_path, steps=300, every=200)
    with pytest.raises(ConfigError, match="not a finished demo folder"):
        lc.run_learning_curves(tmp_path, steps=2, every=1)


def test_tiny_curves_teacher_and_oracle_end_to_end(synthetic_root, tmp_path):
    """Variant 0 (VS3D student) at demo sizes, 1 step, a point per step, teacher and oracle."""
    import shutil

    from distill_stubs import prepare_cache, tiny_teacher
    from wspct3d_tf.inference.demo import DemoSize, demo_config

    run = tmp_path / "demo"
    shutil.copytree(synthetic_root, run / "data")
    cfg = demo_config(0, DemoSize(), run)
    prepare_cache(run / "data", run / "cache", cfg, split="train", modes=("train",))
    prepare_cache(run / "data", run / "cache", cfg, split="val", modes=("test",))
    (run / "teacher").mkdir()
    tiny_teacher(cfg.teacher.crop_size).save(run / "teacher" / "teacher.keras")
    out = tmp_path / "curves"
    curves = lc.run_learning_curves(run, variants=(0,), steps=1, every=1, out_dir=out, stream=open("/dev/null", "w"))
    assert list(curves) == ["variant 0, teacher", "variant 0, ORACLE teacher (labels)"]
    for signal in ("teacher", "oracle"):
        doc = json.loads((out / f"v0_{signal}" / lc.CURVE_FILE).read_text())
        assert doc["oracle"] is (signal == "oracle")
        assert [p["step"] for p in doc["points"]] == [0, 1]
        for p in doc["points"]:
            assert all(0.0 <= v <= 100.0 for v in (p["ap3d_easy"], p["ap3d_moderate"], p["ap3d_hard"]))
            assert 0.0 <= p["rotation_median_deg"] <= 180.0 and p["protocol"].startswith("R11")
            assert all(0.0 <= p[f"ap3d_axial_{d}"] <= 100.0 for d in ("easy", "moderate", "hard"))
            assert 0.0 <= p["rotation_axial_mod_pi_deg"] <= 90.0
            # the val yaw: on the val split's test proposals near a car (none would leave it None)
            assert 0.0 <= p["val_rotation_median_deg"] <= 180.0 and 0.0 <= p["val_rotation_mod_pi_deg"] <= 90.0
            assert 0.0 <= p["val_direction_right"] <= 1.0
            # matched detections exist wherever the AP pass found any (a 1-step student may score none above
            # the threshold: then AP is 0 and the figure None)
            if p["val_matched_median_deg"] is None:
                assert p["ap3d_moderate"] == 0.0 and p["val_matched_direction_right"] is None
            else:
                assert 0.0 <= p["val_matched_median_deg"] <= 180.0 and 0.0 <= p["val_matched_direction_right"] <= 1.0
            assert doc["points"][0]["val_matched_median_deg"] is not None  # the seeded untrained student has some
        assert (out / f"v0_{signal}" / "run" / "student.keras").is_file()
    assert (out / "oracle_cache" / "ORACLE_TEACHER.txt").is_file()
    md = (out / "curves.md").read_text()
    assert "ORACLE" in md and md.count("\n") == 4  # header, rule, steps 0, 1
    assert all((out / f"curves_{k.replace('.', '')}.png").is_file() for k, _, _ in lc.MEASURES)
    # rerun: finished curves are neither retrained nor re-measured
    before = (out / "v0_teacher" / lc.CURVE_FILE).read_text()
    again = lc.run_learning_curves(run, variants=(0,), steps=1, every=1, out_dir=out, stream=open("/dev/null", "w"))
    assert (out / "v0_teacher" / lc.CURVE_FILE).read_text() == before and again == curves

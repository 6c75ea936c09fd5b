"""tools/detect.py: result files, pictures, testing subset, raw .bin + calib, run folders."""

from __future__ import annotations

import json

import numpy as np
import pytest

from distill_stubs import save_tiny_student
from wspct3d_tf.cli import detect as detect_cli
from wspct3d_tf.cli import evaluate as evaluate_cli
from wspct3d_tf.data.kitti import read_image, read_labels
from wspct3d_tf.errors import CheckpointError
from wspct3d_tf.inference.detect_tool import resolve_model

FRAMES = ["000002", "000003"]  # one car each (34 m, 13 m)


@pytest.fixture(scope="module")
def student_file(tmp_path_factory):
    return save_tiny_student(tmp_path_factory.mktemp("student") / "tiny.keras")


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")  # shared: later runs reuse maps / planes / proposals


def _check_result_file(path, image_shape=(375, 1242)):
    text = path.read_text()
    for line in text.splitlines():
        assert len(line.split()) == 16 and line.split()[0] == "Car"
    labels = read_labels(path)
    h, w = image_shape
    assert np.all(labels.bbox[:, [0, 2]] >= 0) and np.all(labels.bbox[:, [0, 2]] <= w - 1)
    assert np.all(labels.bbox[:, [1, 3]] >= 0) and np.all(labels.bbox[:, [1, 3]] <= h - 1)
    assert np.all(np.isfinite(labels.location)) and np.all((labels.score >= 0.05) & (labels.score <= 1))
    return labels


@pytest.mark.large
def test_detect_kitti_sample_results_pictures_and_evaluate(kitti_sample, student_file, cache_dir, tmp_path):
    out = tmp_path / "results"
    rc = detect_cli.main(["--model", str(student_file), "--proposals", "upm", "--data-root", str(kitti_sample),
                          "--frames", *FRAMES, "--cache-dir", str(cache_dir), "--pictures", "--quiet",
                          "--out", str(out)])
    assert rc == 0
    assert sorted(p.stem for p in out.glob("*.txt")) == FRAMES
    total = sum(len(_check_result_file(out / f"{f}.txt")) for f in FRAMES)
    assert total > 0  # the tiny student's scores pass 0.05 somewhere on two real frames
    for f in FRAMES:
        pic = read_image(out / "pictures" / f"{f}.png")
        assert pic.shape[1] == 1242 and pic.shape[0] > 375  # camera overlay above the BEV
    split = tmp_path / "ids.txt"
    split.write_text("\n".join(FRAMES) + "\n")
    label_dir = kitti_sample / "training" / "label_2"

    def evaluate(result_dir, name):
        js = tmp_path / f"{name}.json"
        assert evaluate_cli.main(["--label-dir", str(label_dir), "--result-dir", str(result_dir), "--split",
                                  str(split), "--metric", "R11", "--kinds", "bbox", "--iou", "0.5",
                                  "--trained-classes", "Car", "--json", str(js)]) == 0  # also with no detections
        return json.loads(js.read_text())["ap"]["Car"]["0.5"]["R11"]["bbox"]

    ap = evaluate(out, "student")  # the tiny student's detections: some number per difficulty
    assert len(ap) == 3 and all(0.0 <= v <= 100.0 for v in ap)
    # known values: the labels' own cars as detections are all true positives, but the devkit samples
    # precision at one recall slot per true positive (getThresholds), so 1 (easy) or 2 (moderate, hard)
    # cars fill only slot 0 of R11's 11: AP = 100 / 11 exactly; no detections give 0
    perfect = tmp_path / "perfect"
    perfect.mkdir()
    for f in FRAMES:
        cars = [line.split() for line in (label_dir / f"{f}.txt").read_text().splitlines()
                if line.split()[0] == "Car"]
        (perfect / f"{f}.txt").write_text("".join(" ".join(c) + " 1.0\n" for c in cars))
    assert evaluate(perfect, "perfect") == pytest.approx([100 / 11] * 3)
    empty = tmp_path / "empty"
    empty.mkdir()
    for f in FRAMES:  # result files without detections (a folder without files is an error)
        (empty / f"{f}.txt").write_text("")
    assert evaluate(empty, "empty") == [0.0, 0.0, 0.0]


@pytest.mark.large
def test_detect_testing_subset_without_labels(kitti_sample, student_file, cache_dir, tmp_path):
    root = tmp_path / "kitti"
    (root / "testing").mkdir(parents=True)
    for folder in ("velodyne", "calib", "image_2"):  # a KITTI `testing` layout: no label_2
        (root / "testing" / folder).symlink_to(kitti_sample / "training" / folder)
    out = tmp_path / "results"
    rc = detect_cli.main(["--model", str(student_file), "--proposals", "upm", "--data-root", str(root),
                          "--subset", "testing", "--frames", "000003", "--cache-dir", str(cache_dir),
                          "--pictures", "--quiet", "--out", str(out)])
    assert rc == 0
    _check_result_file(out / "000003.txt")
    assert (out / "pictures" / "000003.png").is_file()


@pytest.mark.large
def test_detect_raw_bin_and_calib(kitti_sample, student_file, cache_dir, tmp_path):
    t = kitti_sample / "training"
    out = tmp_path / "results"
    rc = detect_cli.main(["--model", str(student_file), "--proposals", "upm", "--bin", str(t / "velodyne/000003.bin"),
                          "--calib", str(t / "calib/000003.txt"), "--cache-dir", str(cache_dir), "--pictures",
                          "--quiet", "--out", str(out)])
    assert rc == 0
    raw = _check_result_file(out / "000003.txt")
    assert (out / "pictures" / "000003.png").is_file()  # BEV only (no image given)
    assert len(raw) > 0


def test_resolve_model_run_folder(tmp_path, student_file):
    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(CheckpointError, match="student.keras"):
        resolve_model(run)
    (run / "student.keras").write_bytes(student_file.read_bytes())
    (run / "config.yaml").write_text("student:\n  proposals: upm\n")
    student, cfg = resolve_model(run)
    assert student == run / "student.keras" and cfg == run / "config.yaml"
    with pytest.raises(CheckpointError, match="not found"):
        resolve_model(tmp_path / "nope.keras")


def test_detect_cli_reports_missing_model(tmp_path, capsys):
    rc = detect_cli.main(["--model", str(tmp_path / "missing"), "--data-root", str(tmp_path), "--out",
                          str(tmp_path / "o")])
    assert rc == 1
    assert "missing" in capsys.readouterr().err


@pytest.mark.large
def test_visualize_gt_proposals_and_results(kitti_sample, cache_dir, tmp_path):
    from wspct3d_tf.cli import visualize as vis_cli

    res = tmp_path / "res"
    res.mkdir()
    (res / "000003.txt").write_text(
        "Car -1 -1 -1.57 500.00 170.00 600.00 220.00 1.45 1.55 4.00 2.00 1.60 15.00 0.00 0.9000\n")
    out = tmp_path / "pics"
    rc = vis_cli.main(["--data-root", str(kitti_sample), "--frames", "000003", "--results", str(res),
                       "--proposals", "--cache-dir", str(cache_dir), "--width", "800", "--out", str(out)])
    assert rc == 0
    pic = read_image(out / "000003.png")
    assert pic.shape[1] == 800
    top_h = round(375 * 800 / 1242)
    bev = pic[top_h + 4:]
    left, right = bev[:, :bev.shape[1] // 2], bev[:, bev.shape[1] // 2:]

    def reddish(img):  # detections (240, 60, 60), blended by the resize
        r, g, b = (img[..., i].astype(int) for i in range(3))
        return int(((r > 100) & (g < 0.5 * r) & (b < 0.5 * r)).sum())

    def yellowish(img):  # proposals (250, 210, 40)
        r, g, b = (img[..., i].astype(int) for i in range(3))
        return int(((r > 100) & (g > 0.65 * r) & (b < 0.4 * r)).sum())

    # both panels show the same points; boxes differ: proposals left, the detection right
    assert reddish(right) > reddish(left) + 20
    assert yellowish(left) > yellowish(right) + 20


def test_uvpm_without_model_or_cache_fails_early(tmp_path, student_file, capsys):
    (tmp_path / "kitti" / "training" / "velodyne").mkdir(parents=True)
    (tmp_path / "kitti" / "training" / "calib").mkdir()
    rc = detect_cli.main(["--model", str(student_file), "--proposals", "uvpm", "--data-root",
                          str(tmp_path / "kitti"), "--out", str(tmp_path / "o")])
    assert rc == 1 and "--uvpm-model" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()

"""Pipeline-level hardening: bad frames, degenerate frames, odd images and calibs, bad
checkpoints and configs, incomplete data roots, write failures.

Parser-level errors (tests/test_kitti_data.py, tests/test_parsers_fuzz.py) and the atomic
writers themselves (tests/test_io.py) are covered elsewhere; these tests drive the
detector and the CLIs end to end on real KITTI frames placed in a temporary root.
"""

from __future__ import annotations

import errno
import os

import keras
import numpy as np
import pytest

from distill_stubs import tiny_student
from wspct3d_tf.cli import detect as detect_cli
from wspct3d_tf.cli import export as export_cli
from wspct3d_tf.config import Config, load_config
from wspct3d_tf.data.dataset import KittiDataset
from wspct3d_tf.data.kitti import read_image, read_labels, write_image
from wspct3d_tf.errors import CheckpointError, ConfigError, MissingDataError
from wspct3d_tf.inference.detect_tool import detect_frames
from wspct3d_tf.inference.detector import Detector, load_student

FRAME = "000003"  # one car at 13 m


def _cfg() -> Config:
    cfg = Config()
    cfg.student.proposals = "upm"
    return cfg


@pytest.fixture(scope="module")
def student_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("student") / "tiny.keras"
    keras.utils.set_random_seed(0)  # fixed weights: the detection counts asserted below are reproducible
    tiny_student((64, 512, 5)).save(path)
    return path


@pytest.fixture(scope="module")
def student(student_file):
    return load_student(student_file)


def make_root(tmp_path, kitti_sample, frames: dict):
    """A KITTI root in tmp_path; frames = {new id: dict(src=, bin=bytes, calib=str, image=array)}.

    Whatever a frame does not override is copied from the sample frame `src`.
    """
    src_root = kitti_sample / "training"
    t = tmp_path / "kitti" / "training"
    for folder in ("velodyne", "calib", "image_2"):
        (t / folder).mkdir(parents=True, exist_ok=True)
    for fid, spec in frames.items():
        src = spec.get("src", FRAME)
        data = spec.get("bin", (src_root / "velodyne" / f"{src}.bin").read_bytes())
        (t / "velodyne" / f"{fid}.bin").write_bytes(data)
        (t / "calib" / f"{fid}.txt").write_text(spec.get("calib", (src_root / "calib" / f"{src}.txt").read_text()))
        if "image" in spec:
            write_image(t / "image_2" / f"{fid}.png", spec["image"])
        else:
            (t / "image_2" / f"{fid}.png").symlink_to(src_root / "image_2" / f"{src}.png")
    return tmp_path / "kitti"


def _points(kitti_sample, fid=FRAME) -> np.ndarray:
    return np.fromfile(kitti_sample / "training" / "velodyne" / f"{fid}.bin", dtype="<f4").reshape(-1, 4)


# --------------------------------------------------------------------------- bad frames

@pytest.mark.large
def test_truncated_and_empty_bin_are_skipped_and_named(kitti_sample, student_file, tmp_path, capsys):
    good = (kitti_sample / "training" / "velodyne" / f"{FRAME}.bin").read_bytes()
    root = make_root(tmp_path, kitti_sample, {"000010": {}, "000011": {"bin": good[:-7]}, "000012": {"bin": b""}})
    out = tmp_path / "out"
    rc = detect_cli.main(["--model", str(student_file), "--proposals", "upm", "--data-root", str(root),
                          "--quiet", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1  # documented: bad frames skipped, exit status 1
    assert "000011.bin" in err and "truncated" in err
    assert "000012.bin" in err and "empty" in err
    assert sorted(p.name for p in out.glob("*.txt")) == ["000010.txt"]  # the good frame was still processed


@pytest.mark.large
def test_truncated_bin_in_prepare_data_stops_with_the_file_named_and_resumes(kitti_sample, tmp_path, capsys):
    from wspct3d_tf.cli import prepare_data as prep_cli

    good = (kitti_sample / "training" / "velodyne" / f"{FRAME}.bin").read_bytes()
    root = make_root(tmp_path, kitti_sample, {"000090": {}, "000091": {"bin": good[:-7]}})
    cache = tmp_path / "cache"
    args = ["--data-root", str(root), "--split", "all", "--modes", "test", "--cache-dir", str(cache), "--quiet"]
    assert prep_cli.main(args) == 1  # documented: prepare stops at the bad frame, exit status 1
    err = capsys.readouterr().err
    assert "000091.bin" in err and "truncated" in err
    assert (cache / "proposals_upm_test" / "000090.npz").is_file()  # the frame before it is cached
    (root / "training" / "velodyne" / "000091.bin").write_bytes(good)  # fixed: the rerun resumes
    assert prep_cli.main(args) == 0
    assert "prepared 1 frame(s), skipped 1" in capsys.readouterr().out


@pytest.mark.large
def test_nan_and_inf_points_give_the_clean_frame_result(kitti_sample, student, tmp_path):
    pts = _points(kitti_sample)
    dirty = pts.copy()
    bad = np.arange(0, len(dirty), 97)
    dirty[bad[0::3], 0] = np.nan
    dirty[bad[1::3], 1] = np.inf
    dirty[bad[2::3], 3] = -np.inf
    clean = np.delete(pts, bad, axis=0)
    root = make_root(tmp_path, kitti_sample, {"000020": {"bin": clean.tobytes()}, "000021": {"bin": dirty.tobytes()}})
    ds = KittiDataset(root, split=None)
    det = Detector(student, _cfg())
    a, b = det.detect_frame(ds, "000020"), det.detect_frame(ds, "000021")
    assert len(a) == len(b)
    np.testing.assert_allclose(b.location, a.location, atol=1e-5)
    np.testing.assert_allclose(b.score, a.score, atol=1e-6)
    assert np.all(np.isfinite(b.location)) and np.all(np.isfinite(b.bbox))


@pytest.mark.large
def test_frame_without_proposals_writes_an_empty_result_file(kitti_sample, student, tmp_path):
    pts = _points(kitti_sample)
    behind = pts[pts[:, 0] < -2.0]  # only points behind the car: nothing in the camera's view
    root = make_root(tmp_path, kitti_sample, {"000030": {"bin": behind.tobytes()}})
    ds = KittiDataset(root, split=None)
    det = Detector(student, _cfg())
    assert len(det.detect_frame(ds, "000030", return_proposals=True)[1]) == 0
    rep = detect_frames(det, ds, ["000030"], tmp_path / "out", show_progress=False)
    assert rep.failed == {} and rep.detections == {"000030": 0}
    assert (tmp_path / "out" / "000030.txt").read_text() == ""


@pytest.mark.large
def test_every_proposal_filtered_writes_an_empty_result_file(kitti_sample, tmp_path):
    model = tiny_student((64, 512, 5))
    head = model.get_layer("head")
    head.cls.kernel.assign(np.zeros(head.cls.kernel.shape, np.float32))
    head.cls.bias.assign([-20.0])  # car probability ~2e-9 < min_score 0.05 everywhere
    root = make_root(tmp_path, kitti_sample, {"000040": {}})
    ds = KittiDataset(root, split=None)
    det = Detector(model, _cfg())
    labels, props = det.detect_frame(ds, "000040", return_proposals=True)
    assert len(props) > 0 and len(labels) == 0
    rep = detect_frames(det, ds, ["000040"], tmp_path / "out", show_progress=False)
    assert (tmp_path / "out" / "000040.txt").read_text() == "" and rep.detections["000040"] == 0


# --------------------------------------------------------------------------- odd inputs

@pytest.mark.large
def test_image_of_another_size_is_used_for_clipping_and_crops(kitti_sample, student, tmp_path):
    from wspct3d_tf.data.crops import crop_proposals

    img = read_image(kitti_sample / "training" / "image_2" / f"{FRAME}.png")[:300, :800]  # P2 still valid
    root = make_root(tmp_path, kitti_sample, {"000050": {"image": img}})
    ds = KittiDataset(root, split=None)
    assert ds.image_shape("000050") == (300, 800)
    labels, props = Detector(student, _cfg()).detect_frame(ds, "000050", return_proposals=True)
    assert len(props) > 0
    for boxes in (props.image_boxes, labels.bbox):
        assert np.all(boxes[:, [0, 2]] <= 799) and np.all(boxes[:, [1, 3]] <= 299) and np.all(boxes >= 0)
    whole = crop_proposals(img, np.array([[0, 0, 799, 299]], np.float32), 16).numpy()[0]  # teacher crop
    np.testing.assert_allclose(whole[0, 0], img[0, 0], atol=1e-3)
    np.testing.assert_allclose(whole[-1, -1], img[299, 799], atol=1e-3)


@pytest.mark.large
def test_calib_with_extra_keys_detects_the_same(kitti_sample, student, tmp_path):
    text = (kitti_sample / "training" / "calib" / f"{FRAME}.txt").read_text()
    extra = ("calib_time: 09-Jan-2012 13:57:47\n" + text + "P4: " + " ".join(["1.0"] * 12) + "\n"
             "Tr_cam_to_road: " + " ".join(["0.5"] * 12) + "\n\n")
    root = make_root(tmp_path, kitti_sample, {"000060": {}, "000061": {"calib": extra}})
    ds = KittiDataset(root, split=None)
    det = Detector(student, _cfg())
    a, b = det.detect_frame(ds, "000060"), det.detect_frame(ds, "000061")
    assert len(a) == len(b) > 0
    np.testing.assert_allclose(b.location, a.location)


# --------------------------------------------------------------------------- models, configs, roots

def test_corrupt_checkpoint_is_a_checkpoint_error_and_nothing_is_overwritten(tmp_path, capsys):
    bad = tmp_path / "student.keras"
    bad.write_bytes(b"PK\x03\x04 this is not a keras zip")
    with pytest.raises(CheckpointError, match="student.keras"):
        load_student(bad)
    out = tmp_path / "out"
    out.mkdir()
    (out / "000001.txt").write_text("previous results\n")
    root = tmp_path / "kitti" / "training"
    for folder in ("velodyne", "calib"):
        (root / folder).mkdir(parents=True)
    rc = detect_cli.main(["--model", str(bad), "--proposals", "upm", "--data-root", str(tmp_path / "kitti"),
                          "--out", str(out)])
    assert rc == 2 and "cannot load student model" in capsys.readouterr().err
    assert (out / "000001.txt").read_text() == "previous results\n"
    exp = tmp_path / "export"
    exp.mkdir()
    (exp / "student.keras").write_bytes(b"an earlier export")
    assert export_cli.main(["--checkpoint", str(bad), "--out", str(exp)]) != 0
    assert (exp / "student.keras").read_bytes() == b"an earlier export"


def test_unknown_variant_is_a_config_error(tmp_path, capsys):
    with pytest.raises(ConfigError, match="variant"):
        load_config(None, {"student.variant": 9})
    cfg_file = tmp_path / "bad.yaml"
    cfg_file.write_text("student:\n  variant: 7\n")
    with pytest.raises(ConfigError, match="variant"):
        load_config(cfg_file)
    model = tmp_path / "student.keras"
    model.write_bytes(b"unused")
    rc = detect_cli.main(["--model", str(model), "--config", str(cfg_file), "--data-root", str(tmp_path),
                          "--out", str(tmp_path / "o")])
    assert rc == 2 and "variant" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_data_root_missing_a_folder_lists_missing_and_expected(tmp_path, capsys, student_file):
    (tmp_path / "kitti" / "training" / "velodyne").mkdir(parents=True)
    with pytest.raises(MissingDataError) as e:
        KittiDataset(tmp_path / "kitti", split=None)
    msg = str(e.value)
    assert "missing training/calib" in msg and "expected training/velodyne/, training/calib/" in msg
    rc = detect_cli.main(["--model", str(student_file), "--proposals", "upm", "--data-root",
                          str(tmp_path / "kitti"), "--out", str(tmp_path / "o")])
    assert rc == 2 and "training/calib" in capsys.readouterr().err


# --------------------------------------------------------------------------- write failures

@pytest.mark.large
def test_disk_full_while_writing_results_leaves_nothing_half_written(kitti_sample, student_file, tmp_path,
                                                                     monkeypatch, capsys):
    root = make_root(tmp_path, kitti_sample, {"000070": {}, "000071": {}})
    out = tmp_path / "out"
    out.mkdir()
    (out / "000071.txt").write_text("Car -1 -1 0 0 0 10 10 1.5 1.6 4 1 1.7 20 0 0.5\n")  # earlier run
    real_fsync = os.fsync
    calls = {"n": 0}

    def fsync(fd):
        calls["n"] += 1
        if calls["n"] >= 2:  # 000070 written; the disk fills up while writing 000071
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    rc = detect_cli.main(["--model", str(student_file), "--proposals", "upm", "--data-root", str(root),
                          "--quiet", "--out", str(out)])
    assert rc == 2 and "No space left" in capsys.readouterr().err
    text = (out / "000070.txt").read_text()  # complete and parseable: whole lines of 16 fields
    assert text == "" or text.endswith("\n")
    assert len(read_labels(out / "000070.txt")) == len(text.splitlines())
    assert all(len(line.split()) == 16 for line in text.splitlines())
    assert (out / "000071.txt").read_text().startswith("Car -1 -1 0 0 0 10 10")  # untouched
    assert sorted(p.name for p in out.iterdir()) == ["000070.txt", "000071.txt"]  # no temporary left over


def test_unwritable_result_folder_is_reported(kitti_sample, student_file, tmp_path, monkeypatch, capsys):
    import wspct3d_tf.utils.io as io_mod

    def no_temp(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied", str(tmp_path / "out"))

    root = make_root(tmp_path, kitti_sample, {"000080": {"bin": _points(kitti_sample)[:20000].tobytes()}})
    monkeypatch.setattr(io_mod.tempfile, "mkstemp", no_temp)
    rc = detect_cli.main(["--model", str(student_file), "--proposals", "upm", "--data-root", str(root),
                          "--quiet", "--out", str(tmp_path / "out")])
    assert rc == 2 and "Permission denied" in capsys.readouterr().err
    assert list((tmp_path / "out").glob("*")) == []

"""Pipeline-level hardening: bad frames, degenerate frames, odd images and calibs, bad
checkpoints and configs, incomplete data roots, write failures.

Parser-level errors (tests/test_kitti_data.py, tests/test_parsers_fuzz.py) and the atomic
writers themselves (tests/test_io.py) are covered elsewhere; these tests drive the
detector and the CLIs end to end on real KITTI frames placed in a temporary root.
"""

from __future__ import annotations

import errno
import os

import numpy as np
import pytest

from distill_stubs import KillAtStep, save_tiny_student, tiny_student
from wspct3d_tf.cli import detect as detect_cli
from wspct3d_tf.cli import export as export_cli
from wspct3d_tf.config import Config, load_config
from wspct3d_tf.data.dataset import KittiDataset
from wspct3d_tf.data.kitti import read_image, read_labels, write_image
from wspct3d_tf.errors import CheckpointError, ConfigError, MissingDataError
from wspct3d_tf.inference.detect_tool import RawFrameSource, detect_frames
from wspct3d_tf.inference.detector import Detector, load_student

FRAME = "000003"  # one car at 13 m


def _cfg() -> Config:
    cfg = Config()
    cfg.student.proposals = "upm"
    return cfg


@pytest.fixture(scope="module")
def student_file(tmp_path_factory):
    return save_tiny_student(tmp_path_factory.mktemp("student") / "tiny.keras")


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
    assert rc == 1 and "not a .keras archive" in capsys.readouterr().err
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
    assert rc == 1 and "variant" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_data_root_missing_a_folder_lists_missing_and_expected(tmp_path, capsys, student_file):
    (tmp_path / "kitti" / "training" / "velodyne").mkdir(parents=True)
    with pytest.raises(MissingDataError) as e:
        KittiDataset(tmp_path / "kitti", split=None)
    msg = str(e.value)
    assert "missing training/calib" in msg and "expected training/velodyne/, training/calib/" in msg
    rc = detect_cli.main(["--model", str(student_file), "--proposals", "upm", "--data-root",
                          str(tmp_path / "kitti"), "--out", str(tmp_path / "o")])
    assert rc == 1 and "training/calib" in capsys.readouterr().err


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
    assert rc == 1 and "No space left" in capsys.readouterr().err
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
    assert rc == 1 and "Permission denied" in capsys.readouterr().err
    assert list((tmp_path / "out").glob("*")) == []


# =========================================================================== round two (issue 16)
# Each test below failed before its fix; tiny synthetic data and tiny models keep them fast.

import inspect  # noqa: E402
import logging  # noqa: E402
import pickle  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import wspct3d_tf.errors as errors_mod  # noqa: E402
from wspct3d_tf.cli.main import SUBCOMMANDS  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def syn_root(synthetic_root, tmp_path):
    """A private copy of the session's 6-frame synthetic set (tests may damage it)."""
    root = tmp_path / "syn"
    shutil.copytree(synthetic_root, root)
    return root


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("WARNING", "INFO", "I0000"))]
    assert len(lines) == 1, err  # one line, no traceback
    assert "Traceback" not in err
    return lines[0]


# --- item 1: error types pickle; a worker failure ends prepare_data --workers 2 with the file named

def test_every_error_type_survives_pickling():
    classes = [c for _, c in inspect.getmembers(errors_mod, inspect.isclass)
               if issubclass(c, errors_mod.WSPCT3DError)]
    assert len(classes) >= 10
    for cls in classes:
        params = inspect.signature(cls.__init__).parameters
        e = cls("/data/x.bin", "bad thing", 7) if "line" in params else cls("/data/x.bin: bad thing")
        back = pickle.loads(pickle.dumps(e))
        assert type(back) is cls and str(back) == str(e) and back.args == e.args
        if "line" in params:
            assert (back.path, back.line, back.message) == ("/data/x.bin", 7, "bad thing")


def test_prepare_data_workers_2_with_a_truncated_bin_ends_naming_it(syn_root, tmp_path):
    vel = syn_root / "training" / "velodyne" / "000002.bin"
    vel.write_bytes(vel.read_bytes()[:-7])
    cmd = [sys.executable, "-m", "wspct3d_tf.cli.main", "prepare-data", "--data-root", str(syn_root),
           "--split", "all", "--modes", "test", "--cache-dir", str(tmp_path / "cache"), "--workers", "2", "--quiet"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=env)  # hung forever before
    assert proc.returncode == 1
    assert "000002.bin" in proc.stderr and "truncated" in proc.stderr and "Traceback" not in proc.stderr


# --- item 2: a rerun from the cache gives exactly the fresh run's detections

def test_ground_plane_and_detections_identical_fresh_and_from_cache(syn_root, student_file, tmp_path):
    from wspct3d_tf.proposals.cache import FrameCache
    from wspct3d_tf.proposals.plane import ground_plane

    cfg = _cfg()
    ds = KittiDataset(syn_root, split=None)
    cache = FrameCache(tmp_path / "planes")
    fresh = ground_plane(ds, "000000", cfg.plane, cache=cache)
    assert np.array_equal(ground_plane(ds, "000000", cfg.plane, cache=cache), fresh)  # bit for bit
    outs = []
    for run in ("fresh", "cached"):
        out = tmp_path / run
        args = ["--model", str(student_file), "--proposals", "upm", "--data-root", str(syn_root),
                "--frames", "000001", "000003", "--cache-dir", str(tmp_path / "cache"), "--quiet", "--out", str(out)]
        assert detect_cli.main(args) == 0
        outs.append({p.name: p.read_bytes() for p in sorted(out.glob("*.txt"))})
    assert (tmp_path / "cache" / "planes" / "000001.txt").is_file()
    assert len(outs[0]) == 2 and outs[0] == outs[1]


# --- item 3: a damaged cache entry is rebuilt with a warning naming it

def test_damaged_cache_entries_are_rebuilt_with_a_warning(syn_root, student, tmp_path, caplog):
    from distill_stubs import prepare_cache
    from wspct3d_tf.proposals.cache import FrameCache

    cfg = _cfg()
    cfg.distill.detect_anchors = "proposals"  # the detector reads the cached test proposals
    cache_dir = tmp_path / "cache"
    prepare_cache(syn_root, cache_dir, cfg, split="val", modes=("test",))
    ds = KittiDataset(syn_root, split="val")
    fid = ds.frame_ids[0]
    want = Detector(student, cfg, cache_dir=cache_dir).detect_frame(ds, fid)
    fc = FrameCache(cache_dir)
    fc.proposals_path("upm", "test", fid).write_bytes(b"PK\x03\x04 not a zip at all")  # was zipfile.BadZipFile
    fc.xyz_map_path(fid).write_bytes(b"\x93NUMPY truncated")
    fc.plane_path(fid).write_bytes(b"\xff\xfe\x00binary")
    with caplog.at_level(logging.WARNING):
        got = Detector(student, cfg, cache_dir=cache_dir).detect_frame(ds, fid)
    text = caplog.text
    for p in (fc.proposals_path("upm", "test", fid), fc.xyz_map_path(fid), fc.plane_path(fid)):
        assert str(p) in text
    assert "rebuilding" in text
    np.testing.assert_allclose(got.score, want.score, atol=1e-6)
    assert fc.plane_path(fid).is_file()  # rebuilt


# --- a cache folder used with another data root whose frame ids collide is an error, not stale maps

def test_cache_of_other_data_with_the_same_frame_ids_is_an_error_naming_both(syn_root, student, tmp_path, capsys):
    from distill_stubs import prepare_cache
    from wspct3d_tf.errors import DataFormatError
    from wspct3d_tf.proposals.cache import FrameCache

    cfg = _cfg()
    cache_dir = tmp_path / "cache"
    ids = prepare_cache(syn_root, cache_dir, cfg, split="val", modes=("test",))
    fid = ids[0]
    assert FrameCache(cache_dir).source_path(fid).is_file()  # recorded on the first write
    copy = tmp_path / "copy"  # the same files under another path: the cache stays valid
    shutil.copytree(syn_root, copy)
    ds_copy = KittiDataset(copy, split="val")
    want = Detector(student, cfg, cache_dir=cache_dir).detect_frame(ds_copy, fid)
    other = tmp_path / "other"  # other data, the same frame ids (the KITTI sample against the demo's cache)
    shutil.copytree(syn_root, other)
    velo = other / "training" / "velodyne"
    src = sorted(velo.glob("*.bin"))
    a, b = velo / f"{fid}.bin", next(p for p in src if p.stem != fid)
    a.write_bytes(b.read_bytes())
    ds_other = KittiDataset(other, split="val")
    with pytest.raises(DataFormatError, match=rf"{fid}.*other data.*data.cache_dir"):
        Detector(student, cfg, cache_dir=cache_dir).detect_frame(ds_other, fid)
    raw = RawFrameSource(a, other / "training" / "calib" / f"{fid}.txt")  # a loose .bin whose stem collides
    with pytest.raises(DataFormatError, match="other data"):
        Detector(student, cfg, cache_dir=cache_dir).detect_frame(raw, fid)
    args = ["prepare-data", "--data-root", str(other), "--split", "val", "--modes", "test",
            "--cache-dir", str(cache_dir), "--quiet"]
    from wspct3d_tf.cli import main as main_cli

    assert main_cli.main(args) == 1
    line = _one_line(capsys.readouterr().err)
    assert str(FrameCache(cache_dir).source_path(fid)) in line and "data.cache_dir" in line
    from wspct3d_tf.proposals import uvpm_eval  # the diagnostics tool too, one line

    assert uvpm_eval.main(["--data-root", str(other), "--precision-split", "val",
                           "--set", f"data.cache_dir={cache_dir}"]) == 1
    assert "other data" in _one_line(capsys.readouterr().err)
    # nothing was lost: the cache still serves its own data, and a fresh folder serves the other
    got = Detector(student, cfg, cache_dir=cache_dir).detect_frame(ds_copy, fid)
    np.testing.assert_array_equal(got.score, want.score)
    Detector(student, cfg, cache_dir=tmp_path / "fresh").detect_frame(ds_other, fid)
    # a cache written before fingerprints existed (no sources/) is read as before
    shutil.rmtree(cache_dir / "sources")
    old = Detector(student, cfg, cache_dir=cache_dir).detect_frame(ds_other, fid)
    np.testing.assert_array_equal(old.score, want.score)  # its (stale) entries, unchecked


# --- item 4: export stages inside the target (no cross-device rename); write errors are one line

def test_export_never_renames_across_filesystems_and_reports_write_errors(tmp_path, monkeypatch, capsys):
    import tempfile

    from wspct3d_tf.models.student_export import export_student

    out = (tmp_path / "mnt" / "export").resolve()
    real_replace = os.replace

    def replace(src, dst):  # OUT is a mount point: a rename into it from outside fails
        src, dst = Path(src).resolve(), Path(dst).resolve()
        if dst.is_relative_to(out) and not src.is_relative_to(out):
            raise OSError(errno.EXDEV, "Invalid cross-device link", str(src))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    res = export_student(tiny_student((64, 512, 5)), out)
    assert Path(res["keras"]).is_file() and (out / "saved_model" / "saved_model.pb").is_file()
    assert sorted(p.name for p in out.iterdir()) == ["saved_model", "student.keras"]  # no staging left
    monkeypatch.setattr(os, "replace", real_replace)

    ckpt = tmp_path / "student.keras"
    tiny_student((64, 512, 5)).save(ckpt)

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "full"))

    monkeypatch.setattr(tempfile, "mkdtemp", full)
    assert export_cli.main(["--checkpoint", str(ckpt), "--out", str(tmp_path / "full")]) == 1
    assert "No space left on device" in _one_line(capsys.readouterr().err)


# --- item 5: resume: config validated first, model shape checked, damaged backup, finished runs

def _student_cfg(root):
    cfg = load_config("variant4")
    cfg.data.root = str(root)
    cfg.distill.max_anchors = 32
    cfg.distill.num_positives = 4
    cfg.distill.num_negatives = 4
    cfg.distill.steps_per_epoch = 2
    return cfg


@pytest.fixture
def killed_run(syn_root, tmp_path):
    """A student run killed in epoch 3 of 3 (backups after epochs 1 and 2)."""
    from distill_stubs import prepare_cache, tiny_teacher
    from wspct3d_tf.training.student_trainer import train_student

    cfg = _student_cfg(syn_root)
    cache = tmp_path / "cache"
    prepare_cache(syn_root, cache, cfg, modes=("train",))
    run = tmp_path / "run"
    kw = dict(teacher=tiny_teacher(8), cache_dir=cache, steps=6, verbose=0, evaluate=False)
    with pytest.raises(RuntimeError, match="killed"):
        train_student(cfg, run, student=tiny_student((64, 512, 5)), extra_callbacks=[KillAtStep(5)], **kw)
    return cfg, run, kw


def test_resume_with_another_model_shape_is_refused_naming_the_keys(killed_run, capsys):
    from wspct3d_tf.cli import train_student as ts_cli
    from wspct3d_tf.training.student_trainer import train_student

    cfg, run, kw = killed_run
    saved = (run / "config.yaml").read_text()
    cfg.student.crop_size = 64
    with pytest.raises(ConfigError, match=r"student\.crop_size=128->64"):
        train_student(cfg, run, student=tiny_student((64, 512, 5)), **kw)
    assert (run / "config.yaml").read_text() == saved
    import yaml

    from wspct3d_tf.training.student_trainer import changed_model_keys

    cfg.student.crop_size, cfg.student.proposals = 128, "uvpm"  # proposals feed the model, do not shape it
    assert changed_model_keys(cfg, yaml.safe_load(saved)) == []
    rc = ts_cli.main(["--config", "variant4", "--set", "student.crop_size=0", "--out", str(run)])  # invalid
    assert rc == 1 and "student.crop_size must be >= 1" in _one_line(capsys.readouterr().err)
    assert (run / "config.yaml").read_text() == saved  # validated before anything was written


def test_damaged_backup_resumes_from_the_previous_one_and_says_what(killed_run):
    from wspct3d_tf.training.student_trainer import train_student

    cfg, run, kw = killed_run
    latest = run / "backup" / "latest.weights.h5"
    assert (run / "backup" / "latest.weights.h5.bkp").is_file()  # double checkpoint
    latest.write_bytes(latest.read_bytes()[:1000])  # Ctrl-C while the backup was written
    result = train_student(cfg, run, student=tiny_student((64, 512, 5)), **kw)
    assert result.recovered and "latest.weights.h5" in result.recovered and "previous backup" in result.recovered
    assert result.resumed_epoch == 1 and result.steps == 6
    epochs = [ln.split(",")[0] for ln in (run / "training_log.csv").read_text().splitlines()[1:]]
    assert epochs == ["0", "1", "2"]  # the re-run epoch is not duplicated


def test_finished_run_is_reported_and_not_retrained(tmp_path, capsys):
    from wspct3d_tf.cli import train_student as ts_cli

    run = tmp_path / "run"
    run.mkdir()
    (run / "student.keras").write_bytes(b"a trained student")
    (run / "training_log.csv").write_text("epoch,loss\n0,1.0\n")
    rc = ts_cli.main(["--config", "variant4", "--data-root", str(tmp_path / "nowhere"), "--out", str(run)])
    assert rc == 0 and "finished run" in capsys.readouterr().out
    assert (run / "training_log.csv").read_text() == "epoch,loss\n0,1.0\n"
    assert (run / "student.keras").read_bytes() == b"a trained student"


def test_force_trains_a_finished_run_again_from_scratch(tmp_path, monkeypatch, capsys):
    import wspct3d_tf.training.student_trainer as st
    from wspct3d_tf.cli import train_student as ts_cli

    run = tmp_path / "run"
    for sub in ("backup", "checkpoints"):
        (run / sub).mkdir(parents=True)
    (run / "training_log.csv").write_text("epoch,loss\n0,1.0\n")
    st.clear_run(run)  # what force=True does first
    assert sorted(p.name for p in run.iterdir()) == []
    (run / "student.keras").write_bytes(b"a trained student")
    calls = []

    def record(cfg, out, **kw):
        calls.append(kw)
        return st.TrainResult(Path(out), Path(out) / "student.keras", {}, 3)

    monkeypatch.setattr(st, "train_student", record)
    assert ts_cli.main(["--config", "variant4", "--force", "--out", str(run)]) == 0
    assert len(calls) == 1 and calls[0]["force"] is True and "trained 3 steps" in capsys.readouterr().out


# --- item 6: nonsense values are one-line errors; duplicated ids are de-duplicated with a warning

@pytest.mark.parametrize("module,argv", [
    ("train_student", ["--steps", "0", "--out", "o"]),
    ("train_student", ["--steps", "-5", "--out", "o"]),
    ("train_teacher", ["--crops", "c", "--out", "o", "--epochs", "0"]),
    ("train_teacher", ["--crops", "c", "--out", "o", "--val-fraction", "1.5"]),
    ("train_teacher", ["--crops", "c", "--out", "o", "--batch-size", "0"]),
    ("evaluate", ["--label-dir", "l", "--result-dir", "r", "--iou", "1.5"]),
    ("evaluate", ["--label-dir", "l", "--result-dir", "r", "--iou", "0"]),
    ("evaluate", ["--label-dir", "l", "--result-dir", "r", "--iou", "-1"]),
])
def test_nonsense_flag_values_are_usage_errors(module, argv, capsys):
    import importlib

    with pytest.raises(SystemExit) as e:
        importlib.import_module(f"wspct3d_tf.cli.{module}").main(argv)
    assert e.value.code == 2  # argparse's usage error, one line after the usage
    assert "expected" in capsys.readouterr().err.strip().splitlines()[-1]


def test_nonsense_config_values_and_duplicated_split_ids(syn_root, caplog):
    from wspct3d_tf.data.dataset import read_split

    for key, value in (("distill.steps", 0), ("teacher.epochs", 0), ("teacher.val_fraction", 1.5),
                       ("eval.iou_thresholds", [0.5, 1.5])):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            load_config(None, {key: value})
    split = syn_root / "ImageSets" / "dup.txt"
    split.write_text("000001\n000003\n000001\n")
    with caplog.at_level(logging.WARNING):
        assert read_split(split) == ["000001", "000003"]
        assert KittiDataset(syn_root, split="dup").frame_ids == ["000001", "000003"]
    assert "dup.txt" in caplog.text and "duplicated" in caplog.text


# --- item 7: a frame that fails now loses its stale result file

def test_failed_frame_removes_its_result_file_from_an_earlier_run(syn_root, student_file, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "000002.txt").write_text("Car -1 -1 0 0 0 10 10 1.5 1.6 4 1 1.7 20 0 0.5\n")  # an earlier run
    vel = syn_root / "training" / "velodyne" / "000002.bin"
    vel.write_bytes(vel.read_bytes()[:-5])
    rc = detect_cli.main(["--model", str(student_file), "--proposals", "upm", "--data-root", str(syn_root),
                          "--frames", "000001", "000002", "--quiet", "--out", str(out)])
    assert rc == 1 and "000002.bin" in capsys.readouterr().err
    assert sorted(p.name for p in out.glob("*.txt")) == ["000001.txt"]


# --- item 8: user mistakes give one line, not a traceback

def test_evaluate_output_path_mistakes_are_one_line(syn_root, tmp_path, capsys):
    from wspct3d_tf.cli import evaluate as eval_cli

    labels = syn_root / "training" / "label_2"
    base = ["--label-dir", str(labels), "--result-dir", str(labels)]
    (tmp_path / "adir").mkdir()
    assert eval_cli.main(base + ["--json", str(tmp_path / "adir")]) == 1
    assert "is a folder" in _one_line(capsys.readouterr().err)
    (tmp_path / "afile").write_text("x")
    assert eval_cli.main(base + ["--plot-dir", str(tmp_path / "afile")]) == 1
    assert "is a file" in _one_line(capsys.readouterr().err)


def test_prepare_data_unwritable_root_says_pass_cache_dir(syn_root, tmp_path, monkeypatch, capsys):
    import wspct3d_tf.utils.io as io_mod
    from wspct3d_tf.cli import prepare_data as prep_cli

    def no_write(*a, dir=None, **k):
        raise PermissionError(errno.EACCES, "Permission denied", str(dir))

    monkeypatch.setattr(io_mod.tempfile, "mkstemp", no_write)
    args = ["--data-root", str(syn_root), "--split", "val", "--modes", "test", "--quiet"]
    assert prep_cli.main(args) == 1
    assert "pass --cache-dir" in _one_line(capsys.readouterr().err)

    def full(*a, dir=None, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(dir))

    monkeypatch.setattr(io_mod.tempfile, "mkstemp", full)
    assert prep_cli.main(args + ["--cache-dir", str(tmp_path / "c")]) == 1
    assert "No space left on device" in _one_line(capsys.readouterr().err)


def test_corrupt_crop_png_is_named_before_training(tmp_path, capsys):
    from wspct3d_tf.cli import train_teacher as tt_cli

    crops = tmp_path / "crops"
    crops.mkdir()
    rows = ["file,class,full,azimuth"]
    for i in range(6):
        write_image(crops / f"c{i}.png", np.full((16, 16, 3), 40 * i, np.uint8))
        rows.append(f"c{i}.png,{i % 2},{i % 2},{0.5 if i % 2 else ''}")
    (crops / "c3.png").write_bytes((crops / "c3.png").read_bytes()[:30])  # truncated PNG
    (crops / "labels.csv").write_text("\n".join(rows) + "\n")
    rc = tt_cli.main(["--crops", str(crops), "--out", str(tmp_path / "t"), "--epochs", "1", "--architecture",
                      "vs3d", "--crop-size", "32", "--val-fraction", "0.3", "--quiet"])
    assert rc == 1 and "c3.png" in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "t" / "backup").exists()  # nothing trained


def test_ctrl_c_during_training_is_one_line_saying_how_to_resume(monkeypatch, capsys):
    import wspct3d_tf.training.student_trainer as st
    from wspct3d_tf.cli import train_student as ts_cli

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(st, "train_student", interrupted)
    try:
        rc = ts_cli.main(["--config", "variant4", "--out", "/nonexistent/run"])
    except KeyboardInterrupt:
        pytest.fail("Ctrl-C escaped as a traceback")
    assert rc == 130
    assert "rerun the same command to resume" in _one_line(capsys.readouterr().err)


# --- item 9: messages that say what to do

def test_variant5_run_without_uvpm_model_says_uvpm_model(syn_root, student_file, tmp_path, capsys):
    from wspct3d_tf.config import save_config
    from wspct3d_tf.inference.demo import QUICK, demo_config

    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(student_file, run / "student.keras")
    save_config(load_config("variant5"), run / "config.yaml")
    rc = detect_cli.main(["--model", str(run), "--data-root", str(syn_root), "--frames", "000001",
                          "--cache-dir", str(tmp_path / "cache"), "--quiet", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1 and "--uvpm-model PATH" in err and "Detector(" not in err
    demo = demo_config(5, QUICK, tmp_path / "demo")  # the demo's run folders record their UVPM model
    assert demo.uvpm.model_path == str((tmp_path / "demo" / "uvpm" / "uvpm.keras").resolve())


def test_wrong_file_kinds_and_names_get_clear_messages(syn_root, student_file, tmp_path, capsys):
    from distill_stubs import tiny_teacher
    from wspct3d_tf.cli import evaluate as eval_cli
    from wspct3d_tf.errors import LabelFormatError

    res = tmp_path / "res"
    res.mkdir()
    (res / "000001.txt").write_bytes(b"\x89PNG\r\n\x1a\n\xff\x00\xfe")
    with pytest.raises(LabelFormatError, match="000001.txt: not a text file"):
        read_labels(res / "000001.txt")
    rc = eval_cli.main(["--label-dir", str(syn_root / "training" / "label_2"), "--result-dir", str(res)])
    assert rc == 1 and "000001.txt" in _one_line(capsys.readouterr().err)

    text = tmp_path / "notes.keras"
    text.write_text("I am text\n")
    with pytest.raises(CheckpointError, match="not a .keras archive"):
        load_student(text)

    teacher = tmp_path / "teacher.keras"
    tiny_teacher(8).save(teacher)
    assert export_cli.main(["--checkpoint", str(teacher), "--out", str(tmp_path / "e")]) == 1
    assert "not a student" in _one_line(capsys.readouterr().err)
    rc = detect_cli.main(["--model", str(teacher), "--proposals", "upm", "--data-root", str(syn_root),
                          "--frames", "000001", "--out", str(tmp_path / "d")])
    assert rc == 1 and "not a student" in _one_line(capsys.readouterr().err)  # was a Keras traceback per frame

    with pytest.raises(ConfigError, match="known variants: variant0.*variant5"):
        load_config("variant9")

    raw = tmp_path / "my frame.v2.bin"
    raw.write_bytes((syn_root / "training" / "velodyne" / "000001.bin").read_bytes())
    rc = detect_cli.main(["--model", str(student_file), "--proposals", "upm", "--bin", str(raw), "--calib",
                          str(syn_root / "training" / "calib" / "000001.txt"), "--quiet", "--out", str(tmp_path / "o")])
    assert rc == 0 and (tmp_path / "o" / "my_frame_v2.txt").is_file()


# --- item 10: one exit-status policy, `wspct3d NAME` everywhere, normal file modes, fsync, unique temps

BAD_INPUT = {  # each tool given input that does not exist
    "make-synthetic": ["--out", "OUT", "--config", "no_such_config"],
    "show-frame": ["MISSING", "000001", "--out", "OUT/x.png"],
    "prepare-data": ["--data-root", "MISSING"],
    "proposals": ["--data-root", "MISSING"],
    "train-teacher": ["--crops", "MISSING", "--out", "OUT"],
    "make-crops": ["--data-root", "MISSING", "--out", "OUT"],
    "convert-vs3d": ["MISSING", "--out", "OUT/t.keras"],
    "train-uvpm": ["--data-root", "MISSING", "--out", "OUT"],
    "train-student": ["--config", "variant4", "--data-root", "MISSING", "--out", "OUT"],
    "ablate": ["--variant", "4", "--data-root", "MISSING", "--out", "OUT"],
    "detect": ["--model", "MISSING", "--data-root", "MISSING", "--out", "OUT"],
    "evaluate": ["--label-dir", "MISSING", "--result-dir", "MISSING"],
    "visualize": ["--data-root", "MISSING", "--frames", "000001", "--out", "OUT"],
    "export": ["--checkpoint", "MISSING", "--out", "OUT"],
    "benchmark": ["--data-root", "MISSING", "--stages", "xyz_map"],
    "demo": ["--out", "FILE/demo"],
    "diagnose": ["--data-root", "MISSING", "--cache", "MISSING"],
    "learning-curve": ["--run", "MISSING", "--steps", "2", "--every", "1"],
}


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_every_tool_exits_1_on_bad_input_naming_itself(name, tmp_path, capsys):
    import importlib

    from wspct3d_tf.cli.main import main

    mod = importlib.import_module(f"wspct3d_tf.cli.{SUBCOMMANDS[name]}")
    assert mod.build_parser().prog == f"wspct3d {name}"
    (tmp_path / "FILE").write_text("a file, not a folder")
    argv = [a.replace("MISSING", str(tmp_path / "missing")).replace("OUT", str(tmp_path / "out"))
             .replace("FILE", str(tmp_path / "FILE")) for a in BAD_INPUT[name]]
    assert main([name] + argv) == 1
    assert _one_line(capsys.readouterr().err).startswith(f"wspct3d {name}: ")


def test_saved_models_get_normal_modes_are_fsynced_and_use_unique_temporaries(tmp_path, monkeypatch):
    from wspct3d_tf.models.teacher import atomic_save_model
    from wspct3d_tf.training.callbacks import AtomicModelCheckpoint
    from wspct3d_tf.training.student_trainer import save_student
    from wspct3d_tf.training.uvpm_trainer import save_network

    synced = []
    real_fsync = os.fsync

    def fsync(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    old = os.umask(0o022)
    try:
        model = tiny_student((8, 32, 5))
        other = tmp_path / ".uvpm.tmp.keras"  # the fixed temporary name UVPM saves used: another run's
        other.write_bytes(b"another run's temporary")
        save_student(model, tmp_path / "student.keras")
        atomic_save_model(model, tmp_path / "teacher.keras")
        save_network(model, tmp_path / "uvpm.keras")
        ckpt = AtomicModelCheckpoint(tmp_path / "checkpoints")
        ckpt.set_model(model)
        ckpt.on_epoch_end(0)
    finally:
        os.umask(old)
    files = [tmp_path / "student.keras", tmp_path / "teacher.keras", tmp_path / "uvpm.keras",
             tmp_path / "checkpoints" / "last.weights.h5", tmp_path / "checkpoints" / "epoch_0001.weights.h5"]
    for f in files:
        assert f.stat().st_mode & 0o777 == 0o644, f  # not mkstemp's 0600
    assert os.path.samefile(files[3], files[4])  # last: a hard link to the epoch file, written once
    assert len(synced) == len(files) - 1  # each written file fsynced before its rename
    assert other.read_bytes() == b"another run's temporary"  # not overwritten, not deleted
    assert sorted(p.name for p in tmp_path.iterdir()) == [".uvpm.tmp.keras", "checkpoints", "student.keras",
                                                          "teacher.keras", "uvpm.keras"]


# --- item 11: a float64 .bin, or a cloud beyond the sensor's range, is warned about by name

def test_float64_bin_and_out_of_range_cloud_warn_naming_the_file(syn_root, tmp_path, caplog):
    from wspct3d_tf.data.kitti import read_velodyne

    pts = read_velodyne(syn_root / "training" / "velodyne" / "000001.bin")
    f64 = tmp_path / "double.bin"
    pts.astype(np.float64).tofile(f64)
    far = tmp_path / "millimetres.bin"
    (pts * np.array([1000, 1000, 1000, 1], np.float32)).tofile(far)
    good = tmp_path / "good.bin"
    pts.tofile(good)
    with caplog.at_level(logging.WARNING):
        read_velodyne(good)
        assert caplog.text == ""  # a normal cloud is not warned about
        read_velodyne(f64)
        read_velodyne(far)
    assert "double.bin: looks like float64" in caplog.text
    assert "millimetres.bin: all" in caplog.text and "beyond 120 m" in caplog.text


def test_every_model_loader_names_a_missing_foreign_or_corrupt_file(tmp_path, student_file):
    import zipfile

    from wspct3d_tf.models.student_export import load_student_checkpoint
    from wspct3d_tf.models.teacher import load_teacher
    from wspct3d_tf.training.uvpm_trainer import load_uvpm

    text = tmp_path / "notes.keras"
    text.write_text("I am text\n")
    foreign = tmp_path / "foreign.keras"  # a zip archive, but not one Keras wrote
    with zipfile.ZipFile(foreign, "w") as z:
        z.writestr("readme.txt", "hello")
    loaders = {"teacher": load_teacher, "UVPM": load_uvpm, "student": load_student,
               "student (export)": load_student_checkpoint}
    for what, load in loaders.items():
        kind = what.split()[0]
        with pytest.raises(CheckpointError, match=f"{kind} model file not found: .*missing.keras"):
            load(tmp_path / "missing.keras")
        with pytest.raises(CheckpointError, match="notes.keras: not a .keras archive"):
            load(text)
        with pytest.raises(CheckpointError, match=f"foreign.keras: cannot load {kind} model: "):
            load(foreign)
    # a readable file of the wrong model is named by each loader's own contract check
    with pytest.raises(CheckpointError, match="not a teacher"):
        load_teacher(student_file)
    with pytest.raises(CheckpointError, match="not a UVPM network"):
        load_uvpm(student_file)

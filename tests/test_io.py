"""Atomic writes: a failure mid-write leaves the destination untouched and no temp files."""

import errno
import os

import numpy as np
import pytest

from wspct3d_tf.utils.io import atomic_link, atomic_open, atomic_save_npy, atomic_write_json, atomic_write_text


def test_atomic_write_creates_file_and_folders(tmp_path):
    p = tmp_path / "a" / "b" / "x.txt"
    atomic_write_text(p, "hello\n")
    assert p.read_text() == "hello\n"
    assert os.listdir(p.parent) == ["x.txt"]


def test_failure_mid_write_keeps_old_content(tmp_path):
    p = tmp_path / "result.txt"
    p.write_text("old\n")
    with pytest.raises(RuntimeError):
        with atomic_open(p) as f:
            f.write("new partial")
            raise RuntimeError("crash while writing")
    assert p.read_text() == "old\n"
    assert os.listdir(tmp_path) == ["result.txt"]


def test_disk_full_keeps_old_content(tmp_path, monkeypatch):
    p = tmp_path / "result.txt"
    p.write_text("old\n")

    def fsync_fails(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", fsync_fails)
    with pytest.raises(OSError, match="No space"):
        atomic_write_text(p, "new\n")
    assert p.read_text() == "old\n"
    assert os.listdir(tmp_path) == ["result.txt"]


def test_permission_error_is_raised_and_nothing_written(tmp_path):
    if os.geteuid() == 0:
        # root ignores directory permissions; simulate with a path under a file instead
        blocker = tmp_path / "not_a_dir"
        blocker.write_text("")
        with pytest.raises(OSError):
            atomic_write_text(blocker / "x.txt", "data")
        assert blocker.read_text() == ""
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        with pytest.raises(PermissionError):
            atomic_write_text(ro / "x.txt", "data")
        assert os.listdir(ro) == []


def test_npy_and_json(tmp_path):
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    atomic_save_npy(tmp_path / "a.npy", a)
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy", allow_pickle=False), a)
    atomic_write_json(tmp_path / "r.json", {"Car": {"0.5": 1.0}})
    assert (tmp_path / "r.json").read_text().startswith("{")


def test_only_write_modes():
    with pytest.raises(ValueError):
        with atomic_open("x", "a"):
            pass


def test_atomic_files_get_the_usual_mode(tmp_path):
    p = tmp_path / "x.txt"
    atomic_write_text(p, "x")
    mask = os.umask(0)
    os.umask(mask)
    assert (p.stat().st_mode & 0o777) == (0o666 & ~mask)


def test_atomic_link_names_the_same_file_and_replaces_the_old_one(tmp_path):
    src, dst = tmp_path / "epoch_0002.weights.h5", tmp_path / "last.weights.h5"
    src.write_bytes(b"epoch 2")
    dst.write_bytes(b"epoch 1")
    atomic_link(src, dst)
    assert os.path.samefile(src, dst)  # one inode: the bytes were not written again
    assert dst.read_bytes() == b"epoch 2"
    src.unlink()  # the checkpoint callback drops old epoch files: the link keeps the data
    assert dst.read_bytes() == b"epoch 2"
    assert sorted(os.listdir(tmp_path)) == ["last.weights.h5"]  # no temporaries


def test_atomic_link_copies_where_the_file_system_has_no_hard_links(tmp_path, monkeypatch):
    def no_link(src, dst):
        raise OSError(errno.EPERM, "hard links not supported")

    monkeypatch.setattr(os, "link", no_link)
    src, dst = tmp_path / "a.h5", tmp_path / "sub" / "b.h5"
    src.write_bytes(b"weights")
    atomic_link(src, dst)
    assert dst.read_bytes() == b"weights"
    assert not os.path.samefile(src, dst)
    assert os.listdir(dst.parent) == ["b.h5"]


def test_atomic_link_of_a_missing_file_raises_and_keeps_the_old_one(tmp_path):
    dst = tmp_path / "last.h5"
    dst.write_bytes(b"old")
    with pytest.raises(FileNotFoundError):
        atomic_link(tmp_path / "missing.h5", dst)
    assert dst.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["last.h5"]

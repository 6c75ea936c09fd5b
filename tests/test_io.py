"""Atomic writes: a failure mid-write leaves the destination untouched and no temp files."""

import errno
import os

import numpy as np
import pytest

from wspct3d_tf.utils.io import atomic_open, atomic_save_npy, atomic_write_json, atomic_write_text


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

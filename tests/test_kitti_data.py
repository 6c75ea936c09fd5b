"""KITTI data layer on the six real sample frames, and every bad-input path."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from wspct3d_tf.data.calibration import KITTI_DEFAULT_CALIB_TEXT, parse_calibration, read_calibration
from wspct3d_tf.data.dataset import KittiDataset, read_split
from wspct3d_tf.data.kitti import read_image, read_labels, read_velodyne, validate_frame_id
from wspct3d_tf.errors import (CalibrationFormatError, EmptyPointCloudError, InvalidFrameIdError, LabelFormatError,
                               MissingDataError, PointCloudFormatError)
from wspct3d_tf.geometry.boxes import points_in_boxes, project_boxes_to_image

LABEL_LINE = "Car 0.00 0 1.55 614.24 181.78 727.31 284.77 1.57 1.73 4.15 1.00 1.75 13.22 1.62"


# --------------------------------------------------------------------------- real frames

@pytest.fixture(scope="module")
def real(kitti_sample):
    return KittiDataset(kitti_sample, split=None, require_images=True)


def test_every_real_frame_parses(real):
    assert len(real) == 6
    for fid in real:
        pts = real.points(fid)
        assert pts.dtype == np.float32 and pts.shape[1] == 4 and 100_000 < len(pts) < 140_000
        assert np.isfinite(pts).all()
        calib = real.calib(fid)
        assert calib.P2.shape == (3, 4) and calib.R0_rect.shape == (3, 3)
        img = real.image(fid)
        assert img.dtype == np.uint8 and img.shape[2] == 3 and img.shape[:2] == real.image_shape(fid)
        labels = real.labels(fid)
        assert len(labels) >= 1 and labels.bbox.shape == (len(labels), 4)


def test_projected_boxes_reproduce_label_boxes(real):
    """Untruncated objects: the tight box of the projected 3D corners is the label's 2D box."""
    checked = {"Car": 0, "other": 0}
    for fid in real:
        labels = real.labels(fid)
        shape = real.image_shape(fid)
        sel = labels.select((labels.type != "DontCare") & (labels.truncated == 0)
                            & np.isin(labels.type, ["Car", "Van", "Truck", "Cyclist", "Pedestrian"]))
        if not len(sel):
            continue
        b2d, valid = project_boxes_to_image(sel.boxes3d(), real.calib(fid).P2, shape)
        assert valid.all()
        err = np.abs(b2d - sel.bbox).max(1)
        for name, e in zip(sel.type, err):
            if name == "Car":
                assert e < 3.0, f"{fid} Car: projected box off by {e:.2f} px"
                checked["Car"] += 1
            else:  # pedestrian / cyclist label boxes are drawn looser
                assert e < 15.0, f"{fid} {name}: projected box off by {e:.2f} px"
                checked["other"] += 1
    assert checked["Car"] >= 5 and checked["other"] >= 2


def test_every_labelled_car_contains_lidar_points(real):
    n_cars = 0
    for fid in real:
        labels = real.labels(fid)
        cars = labels.select(labels.type == "Car")
        if not len(cars):
            continue
        pts = real.calib(fid).velo_to_rect_points(real.points(fid)[:, :3])
        counts = points_in_boxes(pts, cars.boxes3d()).sum(1)
        assert (counts >= 5).all(), f"{fid}: cars with too few points: {counts}"
        n_cars += len(cars)
    assert n_cars == 5  # README of the sample: 1 + 1 + 1 + 2 cars


def test_labels_never_needed_to_open_a_frame(real, tmp_path):
    """A root without label_2 still opens (weak supervision) and says it has no labels."""
    root = tmp_path / "nolabels"
    for sub in ("velodyne", "calib"):
        (root / "training" / sub).mkdir(parents=True)
    (root / "training" / "velodyne" / "000000.bin").write_bytes(np.zeros((3, 4), np.float32).tobytes())
    (root / "training" / "calib" / "000000.txt").write_text(KITTI_DEFAULT_CALIB_TEXT)
    ds = KittiDataset(root, split=None)
    assert not ds.has_labels and ds.frame_ids == ["000000"]
    assert ds.points("000000").shape == (3, 4)


# --------------------------------------------------------------------------- bad point clouds

def test_truncated_bin_is_a_format_error(tmp_path):
    p = tmp_path / "bad.bin"
    p.write_bytes(b"\0" * 20)
    with pytest.raises(PointCloudFormatError, match="multiple of 16") as e:
        read_velodyne(p)
    assert str(p) in str(e.value) and e.value.path == str(p)
    assert not isinstance(e.value, EmptyPointCloudError)


def test_empty_bin(tmp_path):
    p = tmp_path / "empty.bin"
    p.write_bytes(b"")
    with pytest.raises(EmptyPointCloudError) as e:
        read_velodyne(p)
    assert str(p) in str(e.value)


def test_nonfinite_rows_dropped_with_counted_warning(tmp_path, caplog):
    pts = np.arange(20, dtype=np.float32).reshape(5, 4)
    pts[1, 0] = np.nan
    pts[3, 2] = np.inf
    p = tmp_path / "nan.bin"
    p.write_bytes(pts.tobytes())
    with caplog.at_level(logging.WARNING):
        out = read_velodyne(p)
    np.testing.assert_array_equal(out, pts[[0, 2, 4]])
    msgs = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("dropped 2 of 5" in m and str(p) in m for m in msgs), msgs


def test_all_nan_is_empty(tmp_path):
    p = tmp_path / "allnan.bin"
    p.write_bytes(np.full((3, 4), np.nan, np.float32).tobytes())
    with pytest.raises(EmptyPointCloudError, match="no finite points") as e:
        read_velodyne(p)
    assert str(p) in str(e.value)


# --------------------------------------------------------------------------- bad calibration

def _calib_lines() -> list[str]:
    return KITTI_DEFAULT_CALIB_TEXT.strip().splitlines()


def test_calib_missing_key(tmp_path):
    p = tmp_path / "calib.txt"
    p.write_text("\n".join(line for line in _calib_lines() if not line.startswith("R0_rect")) + "\n")
    with pytest.raises(CalibrationFormatError, match="R0_rect") as e:
        read_calibration(p)
    assert str(p) in str(e.value)


def test_calib_wrong_count_names_line(tmp_path):
    lines = _calib_lines()
    lines[1] = lines[1].rsplit(" ", 1)[0]  # R0_rect with 8 numbers
    p = tmp_path / "calib.txt"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(CalibrationFormatError, match="expected 9 numbers, got 8") as e:
        read_calibration(p)
    assert e.value.line == 2 and f"{p}:2" in str(e.value)


def test_calib_non_number_names_line(tmp_path):
    lines = _calib_lines()
    lines[2] = lines[2].replace("6.927964e-03", "abc")
    p = tmp_path / "calib.txt"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(CalibrationFormatError, match="numbers") as e:
        read_calibration(p)
    assert e.value.line == 3 and f"{p}:3" in str(e.value)


def test_calib_extra_keys_accepted(tmp_path):
    p = tmp_path / "calib.txt"
    p.write_text("calib_time: 09-Jan-2012 13:57:47\n" + KITTI_DEFAULT_CALIB_TEXT + "S_rect_02: 1 2\n")
    c = read_calibration(p)
    ref = parse_calibration(KITTI_DEFAULT_CALIB_TEXT)
    np.testing.assert_array_equal(c.P2, ref.P2)
    np.testing.assert_array_equal(c.Tr_velo_to_cam, ref.Tr_velo_to_cam)


def test_calib_round_trip_through_text():
    ref = parse_calibration(KITTI_DEFAULT_CALIB_TEXT)
    again = parse_calibration(ref.to_text())
    np.testing.assert_array_equal(again.P2, ref.P2)
    np.testing.assert_array_equal(again.R0_rect, ref.R0_rect)
    pts = np.array([[10.0, -2.0, -1.0], [30.0, 5.0, 0.5]])
    np.testing.assert_allclose(ref.rect_to_velo_points(ref.velo_to_rect_points(pts)), pts, atol=1e-9)


# --------------------------------------------------------------------------- bad labels, ids, folders

def test_label_wrong_field_count_names_line(tmp_path):
    p = tmp_path / "000000.txt"
    p.write_text(LABEL_LINE + "\n" + " ".join(LABEL_LINE.split()[:-2]) + "\n")
    with pytest.raises(LabelFormatError, match="got 13") as e:
        read_labels(p)
    assert e.value.line == 2 and f"{p}:2" in str(e.value)


def test_label_non_number_names_line(tmp_path):
    p = tmp_path / "000000.txt"
    p.write_text(LABEL_LINE.replace("1.55", "x") + "\n")
    with pytest.raises(LabelFormatError) as e:
        read_labels(p)
    assert e.value.line == 1


def test_good_label_line_parses():
    from wspct3d_tf.data.kitti import parse_labels

    lab = parse_labels(LABEL_LINE)
    assert lab.type[0] == "Car"
    np.testing.assert_allclose(lab.bbox[0], [614.24, 181.78, 727.31, 284.77])
    np.testing.assert_allclose(lab.boxes3d()[0], [1.00, 1.75, 13.22, 1.57, 1.73, 4.15, 1.62])
    assert parse_labels(lab.to_text()).to_text() == lab.to_text()


@pytest.mark.parametrize("reader, name", [(read_velodyne, "x.bin"), (read_calibration, "x.txt"),
                                          (read_labels, "x.txt"), (read_image, "x.png")])
def test_missing_files(tmp_path, reader, name):
    with pytest.raises(MissingDataError) as e:
        reader(tmp_path / name)
    assert str(tmp_path / name) in str(e.value)


def test_undecodable_image(tmp_path):
    from wspct3d_tf.errors import ImageFormatError

    p = tmp_path / "x.png"
    p.write_bytes(b"not a png")
    with pytest.raises(ImageFormatError) as e:
        read_image(p)
    assert str(p) in str(e.value)


@pytest.mark.parametrize("bad", ["../etc", "a/b", "..", "", "000001.bin/..", "x" * 65])
def test_frame_ids_that_escape_are_rejected(bad):
    with pytest.raises(InvalidFrameIdError):
        validate_frame_id(bad)


def test_dataset_rejects_escaping_id_in_split(tmp_path):
    root = tmp_path / "root"
    for sub in ("velodyne", "calib"):
        (root / "training" / sub).mkdir(parents=True)
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "train.txt").write_text("000000\n../../etc/passwd\n")
    with pytest.raises(InvalidFrameIdError):
        KittiDataset(root, split="train")


def test_root_missing_folder_lists_missing_and_expected(tmp_path):
    root = tmp_path / "root"
    (root / "training" / "velodyne").mkdir(parents=True)
    with pytest.raises(MissingDataError) as e:
        KittiDataset(root, split=None, require_images=True)
    msg = str(e.value)
    assert "missing training/calib, training/image_2" in msg
    assert "expected training/velodyne/, training/calib/, training/image_2/" in msg


def test_split_file_missing(tmp_path):
    root = tmp_path / "root"
    for sub in ("velodyne", "calib"):
        (root / "training" / sub).mkdir(parents=True)
    with pytest.raises(MissingDataError, match="ImageSets/val.txt"):
        KittiDataset(root, split="val")
    with pytest.raises(MissingDataError, match="split file not found"):
        read_split(tmp_path / "nope.txt")

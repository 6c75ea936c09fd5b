"""Property tests: the KITTI parsers never fail with anything but their documented errors."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from wspct3d_tf.data.calibration import KITTI_DEFAULT_CALIB_TEXT, parse_calibration
from wspct3d_tf.data.kitti import parse_labels, parse_plane, parse_velodyne
from wspct3d_tf.errors import (CalibrationFormatError, DataFormatError, LabelFormatError,
                               PlaneFormatError, PointCloudFormatError)

FUZZ = settings(max_examples=200, deadline=None)
label_token = st.one_of(st.sampled_from(["Car", "Van", "DontCare", "nan", "inf", "-1", "1e309", "x"]),
                        st.floats(allow_nan=True, allow_infinity=True).map(str),
                        st.text(alphabet="0123456789.-e", min_size=1, max_size=6))


@FUZZ
@given(st.binary(max_size=200))
def test_velodyne_bytes(data):
    try:
        pts = parse_velodyne(data, "fuzz.bin")
    except PointCloudFormatError:
        return
    assert pts.dtype == np.float32 and pts.shape[1] == 4 and len(pts) > 0
    assert np.isfinite(pts).all()


@FUZZ
@given(st.text(max_size=400))
def test_calibration_text(text):
    try:
        calib = parse_calibration(text, "fuzz.txt")
    except CalibrationFormatError:
        return
    assert calib.P2.shape == (3, 4)


@FUZZ
@given(st.lists(st.sampled_from(KITTI_DEFAULT_CALIB_TEXT.splitlines()), max_size=5),
       st.lists(st.text(alphabet="0123456789 .e-:PR_", max_size=30), max_size=3))
def test_calibration_mutations(lines, noise):
    text = "\n".join(lines + noise)
    try:
        parse_calibration(text, "fuzz.txt")
    except CalibrationFormatError as e:
        assert "fuzz.txt" in str(e)


@FUZZ
@given(st.lists(st.lists(label_token, min_size=0, max_size=17).map(" ".join), max_size=4))
def test_label_lines(lines):
    try:
        labels = parse_labels("\n".join(lines), "fuzz_label.txt")
    except LabelFormatError as e:
        assert "fuzz_label.txt" in str(e)
        return
    assert labels.bbox.shape == (len(labels), 4)
    assert np.isfinite(labels.location).all()


@FUZZ
@given(st.text(max_size=200))
def test_plane_text(text):
    try:
        plane = parse_plane(text, "fuzz_plane.txt")
    except PlaneFormatError:
        return
    assert plane.shape == (4,) and abs(np.linalg.norm(plane[:3]) - 1) < 1e-6 and plane[1] <= 0


def test_documented_errors_are_value_errors():
    # callers that catch ValueError keep working
    assert issubclass(DataFormatError, ValueError)

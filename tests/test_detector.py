"""Detector: decoding of student outputs into KITTI detections, result files, a synthetic frame."""

from __future__ import annotations

import math

import keras
import numpy as np
import pytest

from distill_stubs import tiny_student
from wspct3d_tf.config import Config
from wspct3d_tf.data.calibration import default_calibration
from wspct3d_tf.data.dataset import KittiDataset
from wspct3d_tf.data.kitti import read_labels
from wspct3d_tf.geometry.angles import circular_mean, local_to_rotation_y
from wspct3d_tf.geometry.boxes import project_boxes_to_image
from wspct3d_tf.inference.detector import Detector, decode_detections, flatten_ap, write_results
from wspct3d_tf.models.student_layers import decode_rotation
from wspct3d_tf.proposals.types import Proposals

IMAGE_SHAPE = (375, 1242)


def _proposals(boxes, density):
    boxes = np.asarray(boxes, np.float32)
    n = len(boxes)
    return Proposals(boxes=boxes, score=np.full(n, 0.95, np.float32), density=np.asarray(density, np.float32),
                     image_boxes=np.zeros((n, 4), np.float32), map_boxes=np.zeros((n, 4), np.float32),
                     bottom_centers_velo=np.zeros((n, 3), np.float32))


def test_decode_rotation_score_and_density_filters():
    cfg = Config()
    calib = default_calibration()
    props = _proposals([[2.0, 1.7, 10.0, 1.0, 1.0, 1.0, 0.0],   # kept
                        [-6.0, 1.7, 20.0, 1.0, 1.0, 1.0, 0.0],  # score 0.04 < 0.05: dropped
                        [6.0, 1.7, 30.0, 1.0, 1.0, 1.0, 0.0]],  # density 0.05 < 0.1: dropped
                       density=[0.5, 0.5, 0.05])
    local = np.array([0.3, 0.0, 0.0])
    out = decode_detections(props, np.array([0.9, 0.04, 0.9]), local, calib, IMAGE_SHAPE, cfg)
    assert len(out) == 1
    ry = 0.3 + math.pi / 2 - math.atan2(10.0, 2.0)  # DESIGN 4.1
    assert out.rotation_y[0] == pytest.approx(ry)
    assert out.alpha[0] == pytest.approx(0.3)  # alpha is the local angle back
    np.testing.assert_allclose(out.dimensions[0], [1.45, 1.55, 4.0])  # VS3D car size
    np.testing.assert_allclose(out.location[0], [2.0, 1.7, 10.0])
    box = np.array([[2.0, 1.7, 10.0, 1.45, 1.55, 4.0, ry]])
    want, _ = project_boxes_to_image(box, calib.P2, IMAGE_SHAPE)
    np.testing.assert_allclose(out.bbox[0], want[0], atol=1e-6)
    assert out.score[0] == pytest.approx(0.9)
    assert out.type[0] == "Car"


def test_decode_nms_keeps_the_better_of_two_overlapping():
    cfg = Config()
    props = _proposals([[2.0, 1.7, 10.0, 1.45, 1.55, 4.0, 0.0], [2.1, 1.7, 10.1, 1.45, 1.55, 4.0, 0.0],
                        [-5.0, 1.7, 25.0, 1.45, 1.55, 4.0, 0.0]], density=[0.5, 0.5, 0.5])
    out = decode_detections(props, np.array([0.6, 0.8, 0.3]), np.zeros(3), default_calibration(),
                            IMAGE_SHAPE, cfg)
    np.testing.assert_allclose(out.score, [0.8, 0.3])  # sorted, the 0.6 duplicate suppressed
    np.testing.assert_allclose(out.location[0], [2.1, 1.7, 10.1], atol=1e-6)


def test_decode_uses_realigned_boxes_and_density():
    cfg = Config()
    props = _proposals([[2.0, 1.7, 10.0, 1.45, 1.55, 4.0, 0.0]], density=[0.5])

    def realign(boxes):
        b = boxes.copy()
        b[:, 2] += 1.0
        return b, np.array([0.05])  # realigned density below 0.1 -> dropped

    assert len(decode_detections(props, np.array([0.9]), np.zeros(1), default_calibration(), IMAGE_SHAPE,
                                 cfg, realign=realign)) == 0


def test_write_results_has_16_fields_and_round_trips(tmp_path):
    cfg = Config()
    props = _proposals([[2.0, 1.7, 10.0, 1.45, 1.55, 4.0, 0.0]], density=[0.5])
    out = decode_detections(props, np.array([0.75]), np.array([0.2]), default_calibration(), IMAGE_SHAPE, cfg)
    path = write_results(tmp_path, "000007", out)
    line = path.read_text().split()
    assert len(line) == 16 and line[0] == "Car" and line[1] == "-1.00" and line[2] == "-1"
    back = read_labels(path)
    np.testing.assert_allclose(back.location, out.location, atol=0.01)
    np.testing.assert_allclose(back.score, [0.75])


def test_flatten_ap_names():
    nested = {"Car": {0.5: {"R11": {"3d": [10.0, 20.0, 30.0], "bbox": [1, 2, 3]}}}}
    flat = flatten_ap(nested)
    assert flat["AP3D_R11_0.5_moderate"] == 20.0
    assert flat["AP2D_R11_0.5_hard"] == 3.0


def _with_frame(student, frame: str):
    """A stub student that says what its rotation bins measure (as StudentNet records it)."""
    student.rotation_frame = frame
    return student


def test_detector_on_a_synthetic_frame(synthetic_root, tmp_path):
    cfg = Config()
    cfg.student.proposals = "upm"
    ds = KittiDataset(synthetic_root, split="val")
    det = Detector(tiny_student((64, 512, 5)), cfg, cache_dir=None)
    fid = ds.frame_ids[0]
    labels, props = det.detect_frame(ds, fid, return_proposals=True)
    assert len(props) > 0  # synthetic cars give proposals
    assert len(labels) <= len(props)
    assert np.all(labels.score >= cfg.upm.min_score)
    assert np.all(np.diff(labels.score) <= 0)
    h, w = ds.image_shape(fid)
    assert np.all(labels.bbox[:, [0, 2]] <= w - 1) and np.all(labels.bbox[:, [1, 3]] <= h - 1)
    prob, rot = det.predict(det.xyz_map(ds, fid), props)
    assert prob.shape == (len(props),) and np.all((prob >= 0) & (prob <= 1))
    # the default decode is VS3D's circular mean, i.e. the model's own "rotation" output
    _, bins = det.predict_distribution(det.xyz_map(ds, fid), props)
    assert bins.shape == (len(props), cfg.student.rotation_bins)
    np.testing.assert_allclose(np.cos(rot - circular_mean(bins)), 1.0, atol=1e-5)
    axial = det.decode_rotation(bins, props.boxes, "axial")
    np.testing.assert_allclose(np.cos(axial - np.asarray(decode_rotation(bins, "axial"))), 1.0, atol=1e-6)
    # a student whose bins measure rotation_y (VS3D): its yaw comes back as the local angle at each box
    ry_det = Detector(_with_frame(tiny_student((64, 512, 5)), "rotation_y"), cfg, cache_dir=None)
    local = ry_det.decode_rotation(bins, props.boxes)
    b = np.asarray(props.boxes, np.float64)
    np.testing.assert_allclose(np.cos(local_to_rotation_y(local, b[:, 0], b[:, 2]) - circular_mean(bins)),
                               1.0, atol=1e-5)
    assert np.max(np.abs(np.sin(local - rot))) > 0.1  # not the local student's reading of the same bins
    with pytest.raises(ValueError, match="decode"):
        Detector(det.student, cfg, decode="median")
    results = det.detect(ds, ds.frame_ids[:2], out_dir=tmp_path, show_progress=False)
    assert sorted(p.stem for p in tmp_path.glob("*.txt")) == sorted(ds.frame_ids[:2])
    assert len(results) == 2


def test_ablation_rows_and_table():
    from wspct3d_tf.inference.ablation import PAPER_ROWS, Row, beats, format_table, paper_rows, row_values

    nested = {"Car": {"0.5": {"R11": {"bbox": [50.0, 40.0, 30.0], "bev": [20.0, 10.0, None], "3d": [9.0, 8.0, 7.0]}},
                      "0.3": {"R11": {"bbox": [60.0, 55.0, 50.0], "3d": [30.0, 25.0, 20.0]}}}}
    vals = row_values(nested, metrics=("R11",))
    assert vals["R11"]["AP3D@0.5"] == (9.0, 8.0, 7.0)
    assert vals["R11"]["APBEV@0.5"] == (20.0, 10.0, None)
    assert vals["R11"]["AP2D@0.3"] == (60.0, 55.0, 50.0)
    ours = Row("ours", vals)
    worse = Row("worse", row_values({"Car": {"0.5": {"R11": {"3d": [9.0, 7.9, 9.0]}}}}, metrics=("R11",)))
    assert beats(ours, worse) is True and beats(worse, ours) is False
    md = format_table([ours] + paper_rows(), "R11")
    assert "| ours | 60.00 55.00 50.00 | 30.00 25.00 20.00 | 50.00 40.00 30.00 | 20.00 10.00 - | 9.00 8.00 7.00 |" in md
    assert "| variant 5 (paper) | 84.21 79.65 70.35 |" in md
    assert PAPER_ROWS["VS3D LiDAR (paper)"]["APBEV@0.5"] is None
    assert "variant 4 (paper)" not in format_table([ours] + paper_rows(), "R40")  # paper numbers are R11


def test_demo_stages_resume(tmp_path):
    import io

    from wspct3d_tf.inference.demo import _Stages

    calls = []
    st = _Stages(tmp_path, io.StringIO())
    st.run("a", lambda: calls.append("a"))
    st2 = _Stages(tmp_path, io.StringIO())
    st2.run("a", lambda: calls.append("again"))
    st2.run("b", lambda: calls.append("b"))
    assert calls == ["a", "b"]


def test_failed_stage_is_not_marked_done(tmp_path):
    import io

    from wspct3d_tf.inference.demo import _Stages

    st = _Stages(tmp_path, io.StringIO())
    with pytest.raises(RuntimeError):
        st.run("a", lambda: (_ for _ in ()).throw(RuntimeError("boom")))
    assert not st.done("a")


def test_detector_proposal_rotation_keeps_proposal_boxes(synthetic_root):
    cfg = Config()
    cfg.student.proposals = "upm"
    ds = KittiDataset(synthetic_root, split="val")
    cfg.upm.min_score = 0.0  # a random tiny student's scores may all sit below 0.05
    keras.utils.set_random_seed(0)
    det = Detector(tiny_student((64, 512, 5)), cfg, rotation="proposal")
    labels, props = det.detect_frame(ds, ds.frame_ids[0], return_proposals=True)
    assert len(labels) > 0
    # every detection is one of the proposal boxes, unmoved and with its own yaw
    d = np.abs(labels.location[:, None, :] - props.boxes[None, :, :3]).sum(-1)  # [D, P]
    j = d.argmin(1)
    np.testing.assert_allclose(d.min(1), 0, atol=1e-4)
    np.testing.assert_allclose(labels.rotation_y, props.boxes[j, 6], atol=1e-5)
    with pytest.raises(ValueError):
        Detector(tiny_student((64, 512, 5)), cfg, rotation="teacher")


def test_snap_rotation_picks_the_face_nearest_the_student():
    from wspct3d_tf.inference.detector import snap_rotation

    geo = np.deg2rad([10.0, 10.0, -10.0, 30.0])
    # student 80 deg off the geometric yaw -> the face at geo + 90 deg; -100 -> geo - 90;
    # 170 next to geo + 180; 31 deg -> geo itself
    student = np.deg2rad([90.0, -100.0, 170.0, 31.0])
    got = np.rad2deg(snap_rotation(student, geo, 4))
    np.testing.assert_allclose(got, [100.0, -80.0, 170.0, 30.0], atol=1e-9)
    # two directions: the geometric axis, heading (front / back) from the student
    got2 = np.rad2deg(snap_rotation(student, geo, 2))
    np.testing.assert_allclose(got2, [10.0, -170.0, 170.0, 30.0], atol=1e-9)


def test_detector_snapped_rotation_is_a_face_direction(synthetic_root):
    from wspct3d_tf.geometry.angles import local_to_rotation_y
    from wspct3d_tf.inference.detector import snap_rotation
    from wspct3d_tf.proposals.rotation import GeometricRotation

    cfg = Config()
    cfg.student.proposals = "upm"
    cfg.distill.detect_anchors = "proposals"  # the cached-proposals option (ours)
    cfg.distill.train_anchors = "proposals"  # crops as the proposals' own boxes
    ds = KittiDataset(synthetic_root, split="val")
    fid = ds.frame_ids[0]
    cfg.distill.snap_directions = 4  # every face (the default 2 keeps the geometric axis)
    cfg.distill.snap_reference = "points"  # around the yaw recomputed from the points
    cfg.upm.min_score = 0.0  # a random tiny student's scores may all sit below 0.05
    keras.utils.set_random_seed(0)
    det = Detector(tiny_student((64, 512, 5)), cfg, rotation="snapped", realign=False)
    labels, props = det.detect_frame(ds, fid, return_proposals=True)
    assert len(labels) > 0
    xyz = det.xyz_map(ds, fid)
    geo = GeometricRotation(det.upm.frame_map(xyz, ds.calib(fid)), cfg.upm).rotation_y(props.boxes)
    _, rot = det.predict(xyz, props)
    b = props.boxes.astype(np.float64)
    want = snap_rotation(local_to_rotation_y(rot, b[:, 0], b[:, 2]), geo, cfg.distill.snap_directions)
    j = np.abs(labels.location[:, None, :] - b[None, :, :3]).sum(-1).argmin(1)  # detection -> proposal
    d = np.angle(np.exp(1j * (labels.rotation_y - want[j])))
    np.testing.assert_allclose(d, 0, atol=1e-5)
    # and every detection yaw is geo + k pi / 2
    k = np.angle(np.exp(4j * (labels.rotation_y - geo[j]))) / 4
    np.testing.assert_allclose(k, 0, atol=1e-5)
    cfg.distill.detect_rotation = "bogus"
    with pytest.raises(ValueError):
        Detector(tiny_student((64, 512, 5)), cfg)


def test_detector_snapped_around_the_proposal_keeps_its_box(synthetic_root):
    cfg = Config()
    cfg.student.proposals = "upm"
    cfg.distill.detect_anchors = "proposals"  # the cached-proposals option (ours)
    cfg.distill.train_anchors = "proposals"  # crops as the proposals' own boxes
    cfg.upm.min_score = 0.0
    ds = KittiDataset(synthetic_root, split="val")
    keras.utils.set_random_seed(0)
    student = tiny_student((64, 512, 5))
    cfg.distill.snap_directions = 2  # the proposal's axis, heading from the student
    cfg.distill.snap_reference = "proposal"
    labels, props = Detector(student, cfg, rotation="snapped").detect_frame(ds, ds.frame_ids[0],
                                                                           return_proposals=True)
    assert len(labels) > 0
    d = np.abs(labels.location[:, None, :] - props.boxes[None, :, :3]).sum(-1)  # [D, P]
    j = d.argmin(1)
    np.testing.assert_allclose(d.min(1), 0, atol=1e-4)  # the proposal's (aligned) centre, not re-aligned
    turn = np.angle(np.exp(1j * (labels.rotation_y - props.boxes[j, 6])))
    assert np.all((np.abs(turn) < 1e-5) | (np.abs(np.abs(turn) - np.pi) < 1e-5))  # same axis, either heading
    # four directions: a box turned by pi / 2 is re-aligned at its new yaw, the others stay
    cfg.distill.snap_directions = 4
    labels4 = Detector(student, cfg, rotation="snapped").detect_frame(ds, ds.frame_ids[0])
    k = np.angle(np.exp(4j * (labels4.rotation_y[:, None] - props.boxes[None, :, 6])))
    assert np.all(np.abs(k).min(1) < 4 * 0.125)  # a face direction of some proposal (+- 0.12 rad rotation alignment)
    # "auto" snaps UPM proposals around their own yaw
    cfg.distill.snap_reference = "auto"
    auto = Detector(student, cfg, rotation="snapped").detect_frame(ds, ds.frame_ids[0])
    np.testing.assert_allclose(auto.rotation_y, labels4.rotation_y)
    np.testing.assert_allclose(auto.location, labels4.location)
    cfg.distill.snap_reference = "nearest"
    with pytest.raises(ValueError):
        Detector(student, cfg, rotation="snapped")


@pytest.mark.parametrize("anchors", ["all", "proposals"])
def test_shared_predictions_run_the_student_once_and_change_nothing(synthetic_root, anchors):
    """Detectors of one student that differ only in the yaw source share its outputs per frame
    (ablation.rotation_rows): the same detections as unshared, one student pass per frame."""
    cfg = Config()
    cfg.student.proposals = "upm"
    cfg.distill.detect_anchors = anchors
    cfg.upm.min_score = 0.0  # a random tiny student's scores may all sit below 0.05
    ds = KittiDataset(synthetic_root, split="val")
    fid = ds.frame_ids[0]
    keras.utils.set_random_seed(0)
    student = tiny_student((64, 512, 5))
    shared, calls = {}, []
    for mode, decode in (("student", "mean"), ("student", "axial"), ("snapped", "mean"), ("geometric", "mean")):
        alone = Detector(student, cfg, rotation=mode, decode=decode).detect_frame(ds, fid)
        det = Detector(student, cfg, rotation=mode, predictions=shared, decode=decode)
        predict = det.predict_distribution
        det.predict_distribution = lambda *a, _p=predict: calls.append(1) or _p(*a)
        together = det.detect_frame(ds, fid)
        assert len(alone) == len(together) > 0
        np.testing.assert_allclose(together.location, alone.location, atol=1e-6)
        np.testing.assert_allclose(together.rotation_y, alone.rotation_y, atol=1e-6)
        np.testing.assert_allclose(together.score, alone.score, atol=1e-6)
    assert len(calls) == 1 and list(shared) == [(anchors, False, fid)]


def test_mirror_student_inputs_is_the_map_of_the_mirrored_scan():
    """distill.student_flip reads the student on the scene reflected in the velodyne x-z plane:
    the mirrored map is exactly the map built from the scan with y negated, a point's box
    coordinate goes to 1 - x, and mirroring twice gives the inputs back."""
    from wspct3d_tf.inference.detector import mirror_student_inputs
    from wspct3d_tf.proposals.xyz_map import build_xyz_map, map_coords, to_crop_and_resize

    cfg = Config().xyz_map
    rng = np.random.default_rng(3)
    n = 4000
    pts = np.stack([rng.uniform(3, 60, n), rng.uniform(-25, 25, n), rng.uniform(-2.5, 1.0, n),
                    rng.uniform(0, 1, n)], axis=1)
    pts = pts[np.abs(np.arctan2(pts[:, 1], pts[:, 0])) < 0.6]
    mirrored_scan = pts * np.array([1.0, -1.0, 1.0, 1.0])
    xyz = build_xyz_map(pts, cfg)[None]
    want = build_xyz_map(mirrored_scan, cfg)[None]
    centers = pts[:5, :3].astype(np.float32)
    rows, cols = map_coords(pts[:5, :3], cfg)
    ny, nx = to_crop_and_resize(rows, cols, cfg)
    boxes = np.stack([ny, nx, ny + 0.1, nx + 0.05], axis=1).astype(np.float32)  # boxes whose left edge is a point
    m, b, c = mirror_student_inputs(xyz, boxes, centers, cfg.channels)
    assert np.abs(xyz - want).max() > 1.0  # the scan is not symmetric: the test can fail
    np.testing.assert_allclose(m, want, atol=1e-5)
    m_rows, m_cols = map_coords(mirrored_scan[:5, :3], cfg)
    m_ny, m_nx = to_crop_and_resize(m_rows, m_cols, cfg)
    np.testing.assert_allclose(b[:, 3], m_nx, atol=1e-5)  # the left edge became the right one
    np.testing.assert_allclose(b[:, [0, 2]], boxes[:, [0, 2]])
    np.testing.assert_allclose(c, mirrored_scan[:5, :3], atol=1e-6)
    back = mirror_student_inputs(m, b, c, cfg.channels)
    for got, orig in zip(back, (xyz, boxes, centers)):
        np.testing.assert_allclose(got, orig, atol=1e-6)
    # a map without a lateral channel (the paper's three) is only reversed
    m3, _, _ = mirror_student_inputs(xyz[..., 2:5], boxes, centers, ["height", "range", "reflectance"])
    np.testing.assert_allclose(m3, xyz[:, :, ::-1, 2:5])


def test_student_flip_averages_the_map_and_its_mirror(synthetic_root):
    """With distill.student_flip the Detector's class probability is the mean over both looks and
    its rotation bins the mean of the map's and the mirror's read back (bin k -> n/2 - k)."""
    from wspct3d_tf.inference.detector import mirror_student_inputs
    from wspct3d_tf.models.teacher import mirror_bin_order

    cfg = Config()
    cfg.student.proposals = "upm"
    ds = KittiDataset(synthetic_root, split="val")
    fid = ds.frame_ids[0]
    keras.utils.set_random_seed(0)
    student = tiny_student((64, 512, 5))
    one = Detector(student, cfg)
    assert one.flip is False  # the configs keep VS3D's one look
    two = Detector(student, cfg, flip=True)
    cfg_flip = Config()
    cfg_flip.distill.student_flip = True
    assert Detector(student, cfg_flip).flip is True
    xyz = one.xyz_map(ds, fid)
    calib = ds.calib(fid)
    props = one.test_anchors(xyz, one.plane(ds, fid), calib, ds.image_shape(fid)).select(np.arange(6))
    p1, r1 = one.predict_distribution(xyz, props)
    p2, r2 = two.predict_distribution(xyz, props)
    m, b, c = mirror_student_inputs(xyz[None, ..., :5], props.map_boxes, props.bottom_centers_velo,
                                    cfg.xyz_map.channels)
    out = student({"xyz_map": m, "boxes": b, "box_indices": np.zeros(len(b), np.int32), "bottom_centers": c},
                  training=False)
    pm, rm = np.asarray(out["class_prob"]).reshape(-1), np.asarray(out["rotation_prob"])
    assert np.abs(r1 - rm[:, mirror_bin_order(r1.shape[1])]).max() > 1e-3  # the two looks differ
    np.testing.assert_allclose(p2, 0.5 * (p1 + pm), atol=1e-5)
    np.testing.assert_allclose(r2, 0.5 * (r1 + rm[:, mirror_bin_order(r1.shape[1])]), atol=1e-5)
    np.testing.assert_allclose(r2.sum(1), 1.0, atol=1e-5)


def test_detector_feeds_a_student_the_axes_and_cues_of_its_proposals(synthetic_root, tmp_path):
    """A `crop_frame: proposal` student with `direction_cue` (both ours) needs each proposal's geometric axis
    and front / back cue: the Detector measures them (`proposals.rotation.proposal_axes` on the map,
    `proposals.direction_cue.proposal_cues` on the frame's LiDAR returns, the rules training used), refuses
    to guess them without the frame's calib or points, mirrors the axis (pi - a; the cue stays) for the
    flipped look, and detects end to end (reading the points itself)."""
    from wspct3d_tf.proposals.direction_cue import proposal_cues
    from wspct3d_tf.config import load_config
    from wspct3d_tf.inference.detector import mirror_student_inputs
    from wspct3d_tf.models.factory import build_student
    from wspct3d_tf.models.teacher import mirror_bin_order
    from wspct3d_tf.proposals.rotation import proposal_axes

    cfg = load_config("variant4", {"student.crop_size": 32, "student.sa_grid": 8, "student.mask_size": 4,
                                   "student.sa_channels": 8, "student.fc_units": 16, "student.map_filters": [8, 8],
                                   "student.crop_frame": "proposal", "student.map_roi": False,
                                   "student.direction_cue": True, "student.proposal_axis": "geometric"})  # VS3D's anchors: no yaw
    keras.utils.set_random_seed(0)
    student = build_student(cfg.student, (64, 512, 5))
    ds = KittiDataset(synthetic_root, split="val")
    fid = ds.frame_ids[0]
    det = Detector(student, cfg)
    xyz, calib = det.xyz_map(ds, fid), ds.calib(fid)
    anchors = det.test_anchors(xyz, det.plane(ds, fid), calib, ds.image_shape(fid))
    points = det.cue_points(ds, fid)
    np.testing.assert_array_equal(points, ds.points(fid))
    has_cue = proposal_cues(xyz, calib, anchors.boxes, cfg, points=points)[:, -1] > 0
    props = anchors.select(np.r_[np.nonzero(has_cue)[0][:3], np.nonzero(~has_cue)[0][:3]])  # with and without
    with pytest.raises(ValueError, match="calib"):
        det.predict_distribution(xyz, props)
    with pytest.raises(ValueError, match="velodyne points"):
        det.predict_distribution(xyz, props, calib)
    prob, rot = det.predict_distribution(xyz, props, calib, points)
    axes = proposal_axes(xyz, calib, props.boxes, cfg)
    cues = proposal_cues(xyz, calib, props.boxes, cfg, points=points)
    assert cues[:, -1].sum() >= 1  # some anchors hold a cue

    def direct(m, b, c, a, q=cues):
        out = student({"xyz_map": m, "boxes": b, "box_indices": np.zeros(len(b), np.int32), "bottom_centers": c,
                       "proposal_axes": a, "direction_cues": q}, training=False)
        return np.asarray(out["class_prob"]).reshape(-1), np.asarray(out["rotation_prob"])

    m = xyz[None, ..., :5].astype(np.float32)
    p1, r1 = direct(m, props.map_boxes, props.bottom_centers_velo, axes)
    np.testing.assert_allclose(prob, p1, atol=1e-5)
    np.testing.assert_allclose(rot, r1, atol=1e-5)
    _, r_wrong = direct(m, props.map_boxes, props.bottom_centers_velo, axes + 0.7)
    assert np.abs(r_wrong - r1).max() > 1e-3  # the axes reach the bins
    def class_logits(q):
        return np.asarray(student({"xyz_map": m, "boxes": props.map_boxes, "box_indices": np.zeros(len(props), np.int32),
                                   "bottom_centers": props.bottom_centers_velo, "proposal_axes": axes,
                                   "direction_cues": q}, training=False)["class_logits"])

    assert np.abs(class_logits(cues) - class_logits(np.zeros_like(cues))).max() > 1e-4  # the cues reach the heads
    two = Detector(student, cfg, flip=True)
    p2, r2 = two.predict_distribution(xyz, props, calib, points)
    pm, rm = direct(*mirror_student_inputs(m, props.map_boxes, props.bottom_centers_velo, cfg.xyz_map.channels),
                    (np.pi - axes).astype(np.float32))
    np.testing.assert_allclose(p2, 0.5 * (p1 + pm), atol=1e-5)
    np.testing.assert_allclose(r2, 0.5 * (r1 + rm[:, mirror_bin_order(r1.shape[1])]), atol=1e-5)
    results = det.detect(ds, ds.frame_ids[:1], out_dir=tmp_path, show_progress=False)
    assert len(results) == 1 and (tmp_path / f"{fid}.txt").is_file()

"""End-to-end graph detector: pieces against their numpy originals, parity with `Detector`
on real KITTI frames, non-finite / empty inputs, SavedModel export served without the package."""

from __future__ import annotations

import subprocess
import sys

import keras
import numpy as np
import pytest
import tensorflow as tf

from distill_stubs import tiny_student
from wspct3d_tf.config import Config
from wspct3d_tf.data.calibration import default_calibration
from wspct3d_tf.data.dataset import KittiDataset
from wspct3d_tf.geometry.boxes import corners_3d, project_boxes_to_image
from wspct3d_tf.geometry.nms import nms_2d
from wspct3d_tf.inference import end_to_end as e2e
from wspct3d_tf.inference.detector import Detector
from wspct3d_tf.proposals.plane import fallback_plane
from wspct3d_tf.proposals.upm import UPM
from wspct3d_tf.proposals.xyz_map import extrapolated_mask

PARITY_FRAMES = ["000002", "000003", "000004"]  # cars at 34 m, 13 m, 38 / 51 m


def _cfg() -> Config:
    cfg = Config()
    cfg.student.proposals = "upm"
    # the SavedModel runs the proposals path in-graph (not VS3D's every-anchor test path)
    cfg.distill.detect_anchors = "proposals"
    cfg.distill.train_anchors = "proposals"
    return cfg


def _boxes(rng, n):
    return np.stack([rng.uniform(-15, 15, n), rng.uniform(1.4, 1.9, n), rng.uniform(4, 50, n),
                     rng.uniform(1.2, 1.8, n), rng.uniform(1.4, 1.9, n), rng.uniform(3.0, 4.5, n),
                     rng.uniform(-np.pi, np.pi, n)], -1)


# --------------------------------------------------------------------------- pieces vs numpy

def test_corners_and_projection_match_numpy(rng):
    b = _boxes(rng, 20)
    b[0, 2] = -3.0  # wholly behind the camera: not visible
    calib = default_calibration()
    np.testing.assert_allclose(e2e.corners_3d(tf.constant(b)).numpy(), corners_3d(b), atol=1e-12)
    want, ok = project_boxes_to_image(b, calib.P2, (375, 1242))
    got, got_ok = e2e.project_boxes(tf.constant(b), tf.constant(calib.P2), tf.constant([375, 1242]))
    np.testing.assert_allclose(got.numpy(), want, atol=1e-9)
    np.testing.assert_array_equal(got_ok.numpy(), ok)
    assert not ok[0]


def test_greedy_nms_matches_numpy_including_ties(rng):
    xy = rng.uniform(0, 300, (60, 2))
    boxes = np.concatenate([xy, xy + rng.uniform(20, 80, (60, 2))], 1)
    scores = np.round(rng.uniform(0, 1, 60), 1)  # many exact ties: lower index first
    got = e2e.greedy_nms(tf.constant(boxes), tf.constant(scores), 0.3, 16).numpy()
    np.testing.assert_array_equal(got, nms_2d(boxes, scores, 0.3, 16))


def test_fallback_plane_and_extrapolated_mask_match_numpy(rng):
    cfg = _cfg()
    calib = default_calibration()
    det = e2e.EndToEndDetector(tiny_student((64, 512, 5)), cfg)
    v2r = tf.constant(calib.velo_to_rect)
    np.testing.assert_allclose(det.resolve_plane(tf.zeros([4], tf.float64), v2r).numpy(),
                               fallback_plane(calib, cfg.plane), atol=1e-12)
    given = tf.constant([0.01, -1.0, 0.02, 1.6], tf.float64)
    np.testing.assert_array_equal(det.resolve_plane(given, v2r).numpy(), given.numpy())  # a given plane is kept
    m = np.zeros((8, 5, 3), np.float32)
    m[:] = rng.normal(size=(1, 5, 3))  # column ends repeat ...
    m[3:6] = rng.normal(size=(3, 5, 3))  # ... around three real rows
    np.testing.assert_array_equal(e2e.extrapolated_mask(tf.constant(m)).numpy(), extrapolated_mask(m))


def test_dedupe_matches_upm(rng):
    cfg = _cfg()
    upm = UPM(cfg.upm, cfg.xyz_map)
    base = _boxes(rng, 30)
    boxes = np.concatenate([base, base[:20] + rng.normal(0, 0.02, (20, 7)), base[:5]])  # near duplicates
    scores = rng.uniform(0.8, 1.0, len(boxes)).astype(np.float32)
    scores[-5:] = scores[:5]  # exact ties
    keep, votes = upm.dedupe(boxes, scores)
    det = e2e.EndToEndDetector(tiny_student((64, 512, 5)), cfg)
    k2, v2 = det.dedupe(tf.constant(boxes), tf.constant(scores))
    np.testing.assert_array_equal(k2.numpy(), keep)
    np.testing.assert_array_equal(v2.numpy(), votes)


# --------------------------------------------------------------------------- parity on real frames

@pytest.fixture(scope="module")
def models():
    keras.utils.set_random_seed(1)
    student = tiny_student((64, 512, 5))
    cfg = _cfg()
    return student, cfg, e2e.EndToEndDetector(student, cfg), Detector(student, cfg)


def _run(module, pts, calib, shape, plane):
    return module.detect_with_proposals(tf.constant(pts, tf.float32), **e2e.calib_inputs(calib),
                                        image_shape=tf.constant(shape, tf.int32),
                                        plane=tf.constant(plane, tf.float64))


def _match(a, b, tol):
    """Indices (i, j) of rows of a and b whose (x, z) lie within tol metres."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    d = np.linalg.norm(a[:, None, [0, 2]] - b[None, :, [0, 2]], axis=-1)
    i = np.arange(len(a))
    j = d.argmin(1)
    ok = d[i, j] < tol
    return i[ok], j[ok]


@pytest.mark.large
def test_parity_with_the_python_detector(kitti_sample, models):
    """Documented tolerance: proposal counts within 2 of each other and >= 90 % of the numpy
    proposals matched within 1 cm (float32 atan2 / exp differ from numpy's in the last bits,
    which can flip an anchor at the 0.8 score threshold); matched proposals' D_c equal for
    >= 80 % and within 0.03 for all (point alignment puts a face exactly on the extreme
    point, so a last-bit difference moves that point, repeated in several cells of the
    nearest-resampled crop, in or out of the box); matched detections within 1 cm,
    rotation within 1e-3 rad and the same score to 1e-4."""
    student, cfg, module, det = models
    ds = KittiDataset(kitti_sample, split=None, frame_ids=PARITY_FRAMES)
    total = matched = 0
    for fid in PARITY_FRAMES:
        calib, shape = ds.calib(fid), ds.image_shape(fid)
        plane = det.plane(ds, fid)
        labels, props = det.detect_frame(ds, fid, return_proposals=True)
        dets, gprops = _run(module, ds.points(fid), calib, shape, plane)
        gb = gprops["boxes"].numpy()
        assert abs(len(gb) - len(props)) <= 2
        i, j = _match(props.boxes, gb, 0.01)
        total, matched = total + len(props), matched + len(i)
        dens_diff = np.abs(gprops["density"].numpy()[j] - props.density[i])
        assert np.all(dens_diff <= 0.03) and np.mean(dens_diff == 0) >= 0.8
        np.testing.assert_allclose(gprops["map_boxes"].numpy()[j], props.map_boxes[i], atol=1e-4)
        got = dets["boxes"].numpy()
        want = np.concatenate([labels.location, labels.dimensions, labels.rotation_y[:, None]], 1)
        assert abs(len(got) - len(want)) <= 1
        k, m = _match(want, got, 0.01)
        assert len(k) >= len(want) - 1
        np.testing.assert_allclose(got[m, 6], want[k, 6], atol=1e-3)
        np.testing.assert_allclose(dets["scores"].numpy()[m], labels.score[k], atol=1e-4)
        np.testing.assert_allclose(dets["alpha"].numpy()[m], labels.alpha[k], atol=1e-3)
        np.testing.assert_allclose(dets["boxes_2d"].numpy()[m], labels.bbox[k], atol=0.05)
    assert total > 30 and matched >= 0.9 * total


@pytest.mark.large
def test_a_rotation_y_student_gives_the_python_detectors_yaw(kitti_sample, models):
    """A student whose bins measure rotation_y (VS3D, `student.rotation_frame`): the graph reads
    its yaw as the Python detector does (were it read as a local angle, every yaw would be off by
    pi/2 - atan2(z, x))."""
    local_student, cfg, _, _ = models
    student = tiny_student((64, 512, 5))
    student.set_weights(local_student.get_weights())
    student.rotation_frame = "rotation_y"
    module, det = e2e.EndToEndDetector(student, cfg), Detector(student, cfg)
    assert module.rotation_frame == "rotation_y"
    labels, dets, k, m = _detect_both(kitti_sample, module, det, PARITY_FRAMES[1])
    np.testing.assert_allclose(np.cos(dets["boxes"].numpy()[m, 6] - labels.rotation_y[k]), 1.0, atol=1e-6)
    np.testing.assert_allclose(dets["alpha"].numpy()[m], labels.alpha[k], atol=1e-3)


def _detect_both(kitti_sample, module, det, fid):
    """One KITTI sample frame through the graph and the Python detector -> (labels, graph detections,
    matched label rows k, matched graph rows m); all but one of the Python detections matched."""
    ds = KittiDataset(kitti_sample, split=None, frame_ids=[fid])
    labels = det.detect_frame(ds, fid)
    dets, _ = _run(module, ds.points(fid), ds.calib(fid), ds.image_shape(fid), det.plane(ds, fid))
    want = np.concatenate([labels.location, labels.dimensions, labels.rotation_y[:, None]], 1)
    k, m = _match(want, dets["boxes"].numpy(), 0.01)
    assert len(want) > 0 and len(k) >= len(want) - 1
    return labels, dets, k, m


@pytest.mark.large
def test_non_finite_points_are_dropped_in_the_graph(kitti_sample, models):
    _, _, module, det = models
    ds = KittiDataset(kitti_sample, split=None, frame_ids=["000003"])
    pts, calib, shape = ds.points("000003"), ds.calib("000003"), ds.image_shape("000003")
    plane = det.plane(ds, "000003")
    dirty = pts.copy()
    dirty[::50, 0] = np.nan
    dirty[1::50, 2] = np.inf
    clean = np.delete(pts, np.r_[0:len(pts):50, 1:len(pts):50], axis=0)
    a, _ = _run(module, clean, calib, shape, plane)
    b, _ = _run(module, dirty, calib, shape, plane)
    assert a["boxes"].shape[0] > 0
    np.testing.assert_array_equal(a["boxes"].numpy(), b["boxes"].numpy())
    assert np.all(np.isfinite(b["boxes"].numpy()))


@pytest.mark.large
def test_frame_without_points_in_view_gives_no_boxes(models):
    _, _, module, _ = models
    pts = np.array([[-10.0, 2.0, -1.0, 0.5], [-20.0, -3.0, -1.5, 0.1]], np.float32)  # behind the car
    out = module.detect_default_plane(tf.constant(pts), **e2e.calib_inputs(default_calibration()),
                                      image_shape=tf.constant([375, 1242], tf.int32))
    assert out["boxes"].shape == (0, 7) and out["scores"].shape == (0,) and out["boxes_2d"].shape == (0, 4)


# --------------------------------------------------------------------------- export

SERVE = """
import sys, numpy as np, tensorflow as tf
m = tf.saved_model.load(sys.argv[1])
d = np.load(sys.argv[2])
out = m.detect(points=d["points"], P2=d["P2"], R0_rect=d["R0_rect"], Tr_velo_to_cam=d["Tr"],
               image_shape=d["shape"], plane=d["plane"])
assert not any(k.startswith("wspct3d_tf") for k in sys.modules), "served with the package imported"
np.savez(sys.argv[3], **{k: v.numpy() for k, v in out.items()})
"""


@pytest.mark.large
def test_export_cli_end_to_end_serves_without_the_package(kitti_sample, models, tmp_path):
    from wspct3d_tf.cli import export as export_cli

    student, cfg, module, det = models
    ckpt = tmp_path / "run" / "student.keras"
    ckpt.parent.mkdir()
    student.save(ckpt)
    assert export_cli.main(["--checkpoint", str(ckpt), "--end-to-end", "--out", str(tmp_path / "exp")]) == 0
    saved = tmp_path / "exp" / "end_to_end"
    assert (saved / "saved_model.pb").is_file()
    ds = KittiDataset(kitti_sample, split=None, frame_ids=["000003"])
    calib = ds.calib("000003")
    inputs = dict(points=ds.points("000003"), P2=calib.P2, R0_rect=calib.R0_rect, Tr=calib.Tr_velo_to_cam,
                  shape=np.array(ds.image_shape("000003"), np.int32), plane=det.plane(ds, "000003"))
    np.savez(tmp_path / "in.npz", **inputs)
    script = tmp_path / "serve.py"
    script.write_text(SERVE)
    subprocess.run([sys.executable, str(script), str(saved), str(tmp_path / "in.npz"), str(tmp_path / "out.npz")],
                   check=True, cwd=tmp_path, capture_output=True, timeout=120)
    served = np.load(tmp_path / "out.npz")
    want, _ = _run(module, inputs["points"], calib, tuple(inputs["shape"]), inputs["plane"])
    assert served["boxes"].shape[0] == want["boxes"].shape[0] > 0
    np.testing.assert_allclose(served["boxes"], want["boxes"].numpy(), atol=1e-5)
    np.testing.assert_allclose(served["scores"], want["scores"].numpy(), atol=1e-6)


def test_end_to_end_export_refuses_uvpm(tmp_path):
    from wspct3d_tf.errors import ConfigError

    cfg = Config()  # defaults: variant 5, UVPM proposals
    with pytest.raises(ConfigError, match="UPM"):
        e2e.export_end_to_end(tiny_student((64, 512, 5)), cfg, tmp_path)
    assert not (tmp_path / e2e.SAVED_MODEL_NAME).exists()


@pytest.mark.large
@pytest.mark.parametrize("axis", ["box", "geometric"])
def test_a_proposal_frame_student_gets_the_python_detectors_axes_and_yaw(kitti_sample, axis):
    """A `crop_frame: proposal` student (ours): the graph takes each proposal's axis itself (its box's yaw, or
    the geometric axis it measures) and feeds it to the student; its detections' yaw and score match the
    Python detector's, which takes the axes with `proposals.rotation.proposal_axes`."""
    from wspct3d_tf.config import load_config
    from wspct3d_tf.models.factory import build_student

    over = {"student.crop_size": 32, "student.sa_grid": 8, "student.mask_size": 4, "student.sa_channels": 8,
            "student.fc_units": 16, "student.map_filters": [8, 8], "student.crop_frame": "proposal",
            "student.proposals": "upm", "distill.detect_anchors": "proposals", "distill.train_anchors": "proposals",
            "student.proposal_axis": axis}
    cfg = load_config("variant4", over)
    keras.utils.set_random_seed(2)
    student = build_student(cfg.student, (64, 512, 5))
    module, det = e2e.EndToEndDetector(student, cfg), Detector(student, cfg)
    labels, dets, k, m = _detect_both(kitti_sample, module, det, PARITY_FRAMES[1])
    np.testing.assert_allclose(np.cos(dets["boxes"].numpy()[m, 6] - labels.rotation_y[k]), 1.0, atol=1e-4)
    np.testing.assert_allclose(dets["scores"].numpy()[m], labels.score[k], atol=1e-3)


def test_the_end_to_end_graph_refuses_a_direction_cue_student():
    """The graph has no numpy front / back cue (`student.direction_cue`, ours): it says so, naming the way out."""
    from wspct3d_tf.config import load_config
    from wspct3d_tf.errors import ConfigError
    from wspct3d_tf.models.factory import build_student

    cfg = load_config("variant4", {"student.crop_size": 32, "student.sa_grid": 8, "student.mask_size": 4,
                                   "student.sa_channels": 8, "student.fc_units": 16, "student.map_filters": [8, 8],
                                   "student.direction_cue": True, "student.proposals": "upm"})
    with pytest.raises(ConfigError, match="direction_cue"):
        e2e.EndToEndDetector(build_student(cfg.student, (64, 512, 5)), cfg)

"""The front / back cue a student may read (`proposals.direction_cue.proposal_cues`, `student.direction_cue`)."""

import numpy as np
import pytest

from wspct3d_tf.config import Config, load_config
from wspct3d_tf.data.dataset import KittiDataset
from wspct3d_tf.errors import ConfigError
from wspct3d_tf.proposals import direction_cue as dc
from wspct3d_tf.proposals.alignment import FrameMap
from wspct3d_tf.proposals.rotation import proposal_axes
from wspct3d_tf.proposals.xyz_map import build_xyz_map


@pytest.mark.parametrize("source", ["map", "lidar"])
def test_proposal_cues_are_the_features_of_the_returns_along_the_geometric_axis(synthetic_root, source):
    """Each row: `cue_features` of the map's valid cells ("map") or the frame's velodyne returns ("lidar") in
    the box turned to its geometric axis, then 1; a box in empty space gives a row of zeros; the box's own yaw
    (either sign, any value) changes nothing."""
    from wspct3d_tf.models.student import CUE_SIZE

    assert CUE_SIZE == dc.CUE_SIZE == len(dc.FEATURE_NAMES) + dc.PROFILE_SIZE + 1
    cfg = Config()
    cfg.student.cue_points = source
    cfg.student.proposal_axis = "geometric"  # measured on the map, whatever the box's own yaw
    ds = KittiDataset(synthetic_root, split="train")
    fid = ds.frame_ids[0]
    calib = ds.calib(fid)
    points = ds.points(fid)
    xyz = build_xyz_map(points, cfg.xyz_map)
    cars = ds.labels(fid).boxes3d()[:3]  # boxes on the labelled objects (a test of the geometry, not training)
    empty = np.array([[0.0, 1.7, 200.0, 1.5, 1.6, 4.0, 0.0]])  # far beyond the map's returns
    boxes = np.concatenate([cars, empty])
    cues = dc.proposal_cues(xyz, calib, boxes, cfg, points=points)
    assert cues.shape == (len(boxes), dc.CUE_SIZE) and cues.dtype == np.float32
    np.testing.assert_array_equal(cues[-1], 0.0)
    frame = FrameMap(xyz, calib, cfg.xyz_map, cfg.upm.normal_col_offset, cfg.upm.normal_max_jump)
    returns = frame.xyz_cam[frame.valid] if source == "map" else calib.velo_to_rect_points(points[:, :3])
    turned = boxes.copy()
    turned[:, 6] = proposal_axes(xyz, calib, boxes, cfg)
    for k in range(len(cars)):
        want = dc.cue_features(returns, turned[k])
        if want is None:
            np.testing.assert_array_equal(cues[k], 0.0)
        else:
            np.testing.assert_allclose(cues[k, :-1], want, atol=1e-5)
            np.testing.assert_allclose(cues[k, :len(dc.FEATURE_NAMES)], dc.direction_features(returns, turned[k]),
                                       atol=1e-5)
            assert cues[k, -1] == 1.0
    assert cues[:-1, -1].sum() >= 1  # at least one labelled object holds enough returns
    spun = boxes.copy()
    spun[:, 6] += np.array([np.pi, 1.0, -2.0, 0.5])
    np.testing.assert_allclose(dc.proposal_cues(xyz, calib, spun, cfg, points=points), cues, atol=1e-5)
    assert dc.proposal_cues(xyz, calib, np.zeros((0, 7)), cfg, points=points).shape == (0, dc.CUE_SIZE)


def test_box_axis_is_the_boxes_own_yaw_modulo_a_half_turn(synthetic_root):
    """`student.proposal_axis: box` (the default): the axis is the box's rotation_y folded into [-pi/2, pi/2),
    so a half turn of the box changes neither the axes nor the cue and a quarter turn changes both; the cue is
    the returns' features in the box turned to that axis."""
    cfg = Config()
    assert cfg.student.proposal_axis == "box"
    ds = KittiDataset(synthetic_root, split="train")
    fid = ds.frame_ids[0]
    calib, points = ds.calib(fid), ds.points(fid)
    xyz = build_xyz_map(points, cfg.xyz_map)
    boxes = ds.labels(fid).boxes3d()[:3].copy()
    boxes[:, 6] = [0.3, 2.0, -1.9]
    np.testing.assert_allclose(proposal_axes(xyz, calib, boxes, cfg), [0.3, 2.0 - np.pi, -1.9 + np.pi], atol=1e-6)
    cues = dc.proposal_cues(xyz, calib, boxes, cfg, points=points)
    returns = calib.velo_to_rect_points(points[:, :3])
    turned = boxes.copy()
    turned[:, 6] = [0.3, 2.0 - np.pi, -1.9 + np.pi]
    held = [k for k in range(len(boxes)) if dc.cue_features(returns, turned[k]) is not None]
    assert held  # at least one labelled object holds enough returns
    for k in held:
        np.testing.assert_allclose(cues[k, :-1], dc.cue_features(returns, turned[k]), atol=1e-5)
    half = boxes.copy()
    half[:, 6] += np.pi
    np.testing.assert_allclose(dc.proposal_cues(xyz, calib, half, cfg, points=points), cues, atol=1e-5)
    quarter = boxes.copy()
    quarter[:, 6] += np.pi / 2
    assert not np.allclose(dc.proposal_cues(xyz, calib, quarter, cfg, points=points)[held], cues[held], atol=1e-3)


def test_lidar_cues_need_the_points_and_differ_from_the_maps(synthetic_root):
    """`cue_points: lidar` without the frame's points is a clear error; with them the cue is not the map's (the
    map keeps one return a cell); NaN returns are dropped, not spread."""
    cfg = Config()
    ds = KittiDataset(synthetic_root, split="train")
    fid = ds.frame_ids[0]
    calib, points = ds.calib(fid), ds.points(fid)
    xyz = build_xyz_map(points, cfg.xyz_map)
    boxes = ds.labels(fid).boxes3d()[:3]
    with pytest.raises(ValueError, match="velodyne points"):
        dc.proposal_cues(xyz, calib, boxes, cfg)
    lidar = dc.proposal_cues(xyz, calib, boxes, cfg, points=points)
    with_nan = np.concatenate([points, np.full((5, 4), np.nan, np.float32)])
    np.testing.assert_array_equal(dc.proposal_cues(xyz, calib, boxes, cfg, points=with_nan), lidar)
    cfg.student.cue_points = "map"
    assert not np.allclose(dc.proposal_cues(xyz, calib, boxes, cfg), lidar)
    cfg.student.cue_points = "grid"
    with pytest.raises(ValueError, match="cue_points"):
        dc.proposal_cues(xyz, calib, boxes, cfg, points=points)


def test_profile_features_by_hand():
    """A 4 m box at (0, 1.5, 20) with its length along camera z ("away" is +z): 40 body returns 0.3 box
    heights up at z = 20 - 1.95 ... 20 + 1.95 (0.1 m apart), 10 cabin returns 0.9 up at 20.45 ... 21.05.
    Slices of 0.2 car lengths (0.8 m) over -0.6..0.6: body 4 / 8 / 8 / 8 / 8 / 4, cabin 0 / 0 / 0 / 6 / 4 / 0;
    the cabin's ends (0.45 / 4 = 0.1125 and 1.05 / 4 = 0.2625) 0.6 and 0.225 lengths inside the returns'."""
    box = np.array([0.0, 1.5, 20.0, 1.5, 1.6, 4.0, np.pi / 2])  # rotation_y pi/2: the length along camera z
    z_body, z_cab = np.linspace(-1.95, 1.95, 40), np.linspace(0.45, 1.05, 10)
    pts = np.concatenate([np.c_[np.zeros(40), np.full(40, 1.5 - 0.3 * 1.5), 20.0 + z_body],
                          np.c_[np.zeros(10), np.full(10, 1.5 - 0.9 * 1.5), 20.0 + z_cab]])
    f = dc.profile_features(pts, box)
    assert f.shape == (dc.PROFILE_SIZE,) == (20,)
    np.testing.assert_allclose(f[:6], np.array([4, 8, 8, 14, 12, 4]) / 50)
    np.testing.assert_allclose(f[6:12], [0.3, 0.3, 0.3, 0.9, 0.9, 0.3])
    np.testing.assert_allclose(f[12:18], [0, 0, 0, 6 / 14, 4 / 12, 0])
    np.testing.assert_allclose(f[18:], [0.6, 0.225])
    assert dc.profile_features(pts[:10], box) is None  # fewer than MIN_POINTS returns
    flipped = pts.copy()
    flipped[:, 2] = 40.0 - flipped[:, 2]  # the same car turned round: the profile runs the other way
    g = dc.profile_features(flipped, box)
    np.testing.assert_allclose(g[:6], f[5::-1])
    np.testing.assert_allclose(g[6:12], f[11:5:-1])
    np.testing.assert_allclose(g[18:], f[:17:-1])


def test_direction_cue_is_a_validated_option_of_variants_1_to_5():
    assert load_config("variant4").student.direction_cue is False  # configs: the paper's student
    assert load_config("variant5", {"student.direction_cue": True}).student.direction_cue is True
    with pytest.raises(ConfigError, match="direction_cue"):
        load_config("variant0", {"student.direction_cue": True})
    assert load_config("variant5").student.cue_points == "lidar"
    with pytest.raises(ConfigError, match="cue_points"):
        load_config("variant5", {"student.cue_points": "grid"})

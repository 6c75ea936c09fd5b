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


def test_proposal_cues_are_the_features_of_the_maps_cells_along_the_geometric_axis(synthetic_root):
    """Each row: `direction_features` of the map's valid cells in the box turned to its geometric axis, then 1;
    a box in empty space gives a row of zeros; the box's own yaw (either sign, any value) changes nothing."""
    from wspct3d_tf.models.student import CUE_SIZE

    assert CUE_SIZE == dc.CUE_SIZE == len(dc.FEATURE_NAMES) + 1
    cfg = Config()
    ds = KittiDataset(synthetic_root, split="train")
    fid = ds.frame_ids[0]
    calib = ds.calib(fid)
    xyz = build_xyz_map(ds.points(fid), cfg.xyz_map)
    cars = ds.labels(fid).boxes3d()[:3]  # boxes on the labelled objects (a test of the geometry, not training)
    empty = np.array([[0.0, 1.7, 200.0, 1.5, 1.6, 4.0, 0.0]])  # far beyond the map's returns
    boxes = np.concatenate([cars, empty])
    cues = dc.proposal_cues(xyz, calib, boxes, cfg)
    assert cues.shape == (len(boxes), dc.CUE_SIZE) and cues.dtype == np.float32
    np.testing.assert_array_equal(cues[-1], 0.0)
    frame = FrameMap(xyz, calib, cfg.xyz_map, cfg.upm.normal_col_offset, cfg.upm.normal_max_jump)
    turned = boxes.copy()
    turned[:, 6] = proposal_axes(xyz, calib, boxes, cfg)
    for k in range(len(cars)):
        want = dc.direction_features(frame.xyz_cam[frame.valid], turned[k])
        if want is None:
            np.testing.assert_array_equal(cues[k], 0.0)
        else:
            np.testing.assert_allclose(cues[k, :-1], want, atol=1e-5)
            assert cues[k, -1] == 1.0
    assert cues[:-1, -1].sum() >= 1  # at least one labelled object holds enough cells
    spun = boxes.copy()
    spun[:, 6] += np.array([np.pi, 1.0, -2.0, 0.5])
    np.testing.assert_allclose(dc.proposal_cues(xyz, calib, spun, cfg), cues, atol=1e-5)
    assert dc.proposal_cues(xyz, calib, np.zeros((0, 7)), cfg).shape == (0, dc.CUE_SIZE)


def test_direction_cue_is_a_validated_option_of_variants_1_to_5():
    assert load_config("variant4").student.direction_cue is False  # configs: the paper's student
    assert load_config("variant5", {"student.direction_cue": True}).student.direction_cue is True
    with pytest.raises(ConfigError, match="direction_cue"):
        load_config("variant0", {"student.direction_cue": True})

"""VS3D's training anchors and test path, and the paper's 3-channel map, end to end (issue 13)."""

from __future__ import annotations

import numpy as np

from distill_stubs import prepare_cache, tiny_student, tiny_teacher
from wspct3d_tf.config import load_config
from wspct3d_tf.data.dataset import KittiDataset


def _saturated_teacher():
    t = tiny_teacher(8)
    t.set_weights([w * 200.0 for w in t.get_weights()])  # scores spread over 0..1
    return t


def test_three_channel_map_prepare_train_detect_with_all_anchors(synthetic_root, tmp_path):
    from wspct3d_tf.inference.detector import Detector
    from wspct3d_tf.proposals.cache import FrameCache
    from wspct3d_tf.training.pipeline import teacher_targets_path, train_anchors_path
    from wspct3d_tf.training.student_trainer import train_student

    cfg = load_config("variant4")  # UPM
    cfg.data.root = str(synthetic_root)
    cfg.xyz_map.channels = ["height", "range", "reflectance"]  # the paper's map
    cfg.distill.max_anchors = 48
    cfg.distill.num_positives = 4
    cfg.distill.num_negatives = 4
    cfg.distill.steps_per_epoch = 2
    cfg.upm.test_anchor_stride = 3  # keep the test small
    assert cfg.distill.train_anchors == "all" and cfg.distill.detect_anchors == "all"  # VS3D defaults
    cache = tmp_path / "cache"
    ids = prepare_cache(synthetic_root, cache, cfg, modes=("train",))
    xyz = FrameCache(cache).load_xyz_map(ids[0])
    assert xyz.shape == (64, 512, 5)  # height, range, reflectance + x, y for the proposal geometry
    result = train_student(cfg, tmp_path / "run", teacher=_saturated_teacher(), cache_dir=cache, steps=2,
                           student=tiny_student((64, 512, 3)), evaluate=False, verbose=0)
    assert result.steps == 2 and np.isfinite(result.history["loss"]).all()
    with np.load(train_anchors_path(cache, ids[0])) as a, np.load(teacher_targets_path(cache, "upm", ids[0])) as t:
        n = len(a["score"])
        assert 0 < n <= 48 and np.all(a["score"] > 0.9)  # every anchor > 0.9 (up to max_anchors)
        assert t["target_boxes"].shape == (n, 7) and t["teacher_score"].shape == (n,)
        # the mask-target box is the anchor's car box, moved by point alignment (onto the plane)
        np.testing.assert_allclose(t["target_boxes"][:, 3:6], np.tile(cfg.upm.box_size, (n, 1)), atol=1e-5)
        assert np.abs(t["target_boxes"][:, [0, 2]] - a["boxes"][:, [0, 2]]).max() > 0.05  # it did move
    val = KittiDataset(synthetic_root, split="val")
    fid = val.frame_ids[0]
    for mode in ("all", "proposals"):
        cfg.distill.detect_anchors = mode
        cfg.upm.min_score = 0.0  # a barely trained student's scores may sit below 0.05
        det = Detector(result.student_path, cfg, cache_dir=cache)
        labels, props = det.detect_frame(val, fid, return_proposals=True)
        assert len(props) > 0 and len(labels) > 0, mode
        assert len(labels) <= cfg.upm.max_proposals
        assert np.all(np.diff(labels.score) <= 0)
    cfg.distill.detect_anchors = "all"
    det = Detector(result.student_path, cfg, cache_dir=cache)
    anchors = det.test_anchors(det.xyz_map(val, fid), det.plane(val, fid), val.calib(fid), val.image_shape(fid))
    assert np.all(anchors.score > 0.8)
    assert np.allclose(anchors.boxes[:, 6], 0.0)  # unaligned, yaw 0 before the student

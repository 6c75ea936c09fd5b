"""KITTI `label_2` objects of a synthetic frame (15 fields, KITTI's conventions).

- Objects wholly outside the camera's view (behind it or outside the image) and
  objects almost wholly hidden in the image (< `min_visible_fraction` of their
  pixels visible) are not labelled.
- truncated: fraction of the projected (unclipped) 2D box area outside the image.
- occluded: 0 / 1 / 2 from the fraction of the object's pixels covered by nearer
  objects (thresholds `occlusion_levels`).
- alpha = rotation_y - atan2(x, z); bbox = the projected 3D box, clipped.
- Tiny far objects (2D height < `dontcare_max_height_px` and fewer than
  `dontcare_max_points` LiDAR returns) become DontCare regions as in KITTI
  (-1 -1 -10 bbox -1 -1 -1 -1000 -1000 -1000 -10).
"""

from __future__ import annotations

import numpy as np

from wspct3d_tf.config import SyntheticConfig
from wspct3d_tf.data.calibration import Calibration
from wspct3d_tf.data.kitti import ObjectLabels
from wspct3d_tf.data.synthetic.scene import Scene
from wspct3d_tf.geometry.boxes import alpha_from_rotation, project_boxes_to_image


def _area(b: np.ndarray) -> np.ndarray:
    """[M, 4] boxes -> [M] areas (0 for empty)."""
    return np.maximum(b[:, 2] - b[:, 0], 0) * np.maximum(b[:, 3] - b[:, 1], 0)


def make_labels(scene: Scene, calib: Calibration, cfg: SyntheticConfig, visible_px: np.ndarray,
                own_px: np.ndarray, point_counts: np.ndarray) -> ObjectLabels:
    """Build the frame's labels.

    Args:
        scene: the scene.
        calib: calibration (P2).
        cfg: image size and label thresholds.
        visible_px: [num_objects] visible pixels of each object in the rendered image.
        own_px: [num_objects] pixels each object covers ignoring occluders.
        point_counts: [num_objects] LiDAR returns on each object.

    Returns:
        `ObjectLabels` in scene order (rounded as a label file stores them).
    """
    idx = np.array([i for i, o in enumerate(scene.objects) if o.labelled], np.int64)
    if len(idx) == 0:
        return ObjectLabels.empty()
    boxes = np.stack([scene.objects[i].box for i in idx])  # [M, 7]
    shape = (cfg.image_height, cfg.image_width)
    b2d, valid = project_boxes_to_image(boxes, calib.P2, shape)
    raw, _ = project_boxes_to_image(boxes, calib.P2, None)
    trunc = np.clip(1.0 - _area(b2d) / np.maximum(_area(raw), 1e-9), 0.0, 1.0)
    own = own_px[idx].astype(np.float64)
    vis_frac = np.where(own > 0, visible_px[idx] / np.maximum(own, 1), 0.0)
    keep = valid & (own > 0) & (vis_frac >= cfg.min_visible_fraction)
    occ_frac = 1.0 - vis_frac
    occluded = np.digitize(occ_frac, cfg.occlusion_levels).astype(np.int64)  # 0, 1, 2
    height = b2d[:, 3] - b2d[:, 1]
    dontcare = (height < cfg.dontcare_max_height_px) & (point_counts[idx] < cfg.dontcare_max_points)
    types = np.array([scene.objects[i].kind for i in idx], dtype="<U16")
    types[dontcare] = "DontCare"
    alpha = alpha_from_rotation(boxes[:, 6], boxes[:, 0], boxes[:, 2])
    labels = ObjectLabels(type=types, truncated=np.round(trunc, 2), occluded=occluded, alpha=alpha,
                          bbox=b2d, dimensions=boxes[:, [3, 4, 5]], location=boxes[:, :3],
                          rotation_y=boxes[:, 6], score=np.ones(len(idx)))
    dc = dontcare
    labels.truncated[dc] = -1
    labels.occluded[dc] = -1
    labels.alpha[dc] = -10
    labels.dimensions[dc] = -1
    labels.location[dc] = -1000
    labels.rotation_y[dc] = -10
    return labels.select(keep)

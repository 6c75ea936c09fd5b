"""The KITTI object protocol: difficulty rules, neighbouring classes, sample points.

Every value here is the official devkit's (`evaluate_object_3d_offline.cpp`, 2019 version with
40 recall positions); they define the benchmark and are not tunables. The IoU thresholds are
arguments (the devkit's defaults are in `DEVKIT_MIN_OVERLAP` for reference).

Rules, exactly as `cleanData` applies them (per class and difficulty):

- Ground truth of the class is *valid* (counts in recall) unless its occlusion > MAX_OCCLUSION,
  its truncation > MAX_TRUNCATION or its 2D height `y2 - y1` (a float) <= MIN_HEIGHT; then it is
  *ignored* (a detection may be matched to it, counting neither TP nor FP). Note the `<=`: a box
  exactly 40 px tall is not an Easy object, one exactly 25 px tall is neither Moderate nor Hard,
  while truncation exactly 0.15 / 0.30 / 0.50 and occlusion exactly 0 / 1 / 2 are still inside.
  Neighbouring classes (Van for Car, Person_sitting for Pedestrian) are always ignored ground
  truth. Others do not take part.
- A detection whose 2D height, truncated to an integer (the devkit stores it in an int32), is
  below MIN_HEIGHT (strictly: a detection 25.0 px tall is kept at Moderate, one 24.9 px tall is
  not) is *ignored*, whatever its class. Kept on purpose although it is a devkit quirk: a small
  detection of another class can thus be matched to an object of this class, which then counts
  as neither TP nor FN. Otherwise a detection of the class is valid and one of another class
  does not take part.
- DontCare regions swallow unmatched valid detections whose overlap with them, measured as
  intersection over the detection's own area, exceeds the IoU threshold. In the devkit this only
  ever happens for the 2D `bbox` metric: DontCare boxes carry 3D location -1000 and size -1, so
  their BEV / 3D overlap with any real box is 0. The evaluator therefore applies them to `bbox`
  (and AOS) only.
"""

from __future__ import annotations

import numpy as np

DIFFICULTIES = ("easy", "moderate", "hard")
MIN_HEIGHT = (40, 25, 25)           # px, min 2D box height per difficulty (devkit)
MAX_OCCLUSION = (0, 1, 2)           # max occlusion level per difficulty (devkit)
MAX_TRUNCATION = (0.15, 0.30, 0.50)  # max truncation per difficulty (devkit)
NUM_SAMPLE_PTS = 41                 # recall positions 0, 1/40, ..., 1 (devkit N_SAMPLE_PTS)
R11_POSITIONS = tuple(range(0, NUM_SAMPLE_PTS, 4))  # 0, 0.1, ..., 1: 11-point AP (devkit before 2019)
R40_POSITIONS = tuple(range(1, NUM_SAMPLE_PTS))     # 1/40 .. 1: 40-point AP (devkit since 2019)
METRICS = ("R11", "R40")
KINDS = ("bbox", "bev", "3d", "aos")
DONTCARE = "dontcare"
NEIGHBOURS = {"car": ("van",), "pedestrian": ("person_sitting",)}  # ignored GT classes (devkit)
DEVKIT_MIN_OVERLAP = {"car": 0.7, "pedestrian": 0.5, "cyclist": 0.5}  # devkit defaults (reference)
INVALID_ALPHA = -10.0               # a result with alpha == -10 disables AOS (devkit)


def gt_flags(names: np.ndarray, truncated: np.ndarray, occluded: np.ndarray, height: np.ndarray,
             cls: str, difficulty: int) -> np.ndarray:
    """The devkit's `ignored_gt` for one class and difficulty.

    Args:
        names: [G] lower-case class names.
        truncated: [G] float.
        occluded: [G] int.
        height: [G] 2D box height y2 - y1 in pixels (too small when <= MIN_HEIGHT).
        cls: lower-case class under evaluation.
        difficulty: 0 easy, 1 moderate, 2 hard.

    Returns:
        [G] int8: 0 valid, 1 ignored (neighbour class, or too hard for this difficulty),
        -1 not taking part.
    """
    own = names == cls
    neighbour = np.isin(names, NEIGHBOURS.get(cls, ()))
    too_hard = ((occluded > MAX_OCCLUSION[difficulty]) | (truncated > MAX_TRUNCATION[difficulty])
                | (height <= MIN_HEIGHT[difficulty]))
    flags = np.full(len(names), -1, np.int8)
    flags[neighbour | (own & too_hard)] = 1
    flags[own & ~too_hard] = 0
    return flags


def det_flags(names: np.ndarray, height: np.ndarray, cls: str, difficulty: int) -> np.ndarray:
    """The devkit's `ignored_det` for one class and difficulty.

    Args:
        names: [D] lower-case class names.
        height: [D] |y2 - y1| in pixels (truncated to an integer here, as the devkit does).
        cls: lower-case class under evaluation.
        difficulty: 0 easy, 1 moderate, 2 hard.

    Returns:
        [D] int8: 0 valid, 1 ignored (trunc(height) < MIN_HEIGHT, any class), -1 not taking part.
    """
    small = np.trunc(np.abs(height)) < MIN_HEIGHT[difficulty]
    flags = np.full(len(names), -1, np.int8)
    flags[names == cls] = 0
    flags[small] = 1
    return flags


def iou_key(iou: float) -> str:
    """IoU threshold as the result dict's key: 0.5 -> "0.5", 0.7 -> "0.7"."""
    return f"{float(iou):g}"

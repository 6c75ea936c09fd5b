"""Evaluation speed benchmark on plausible random KITTI-like labels and detections.

`benchmark_evaluation()` evaluates the val-split-sized case (3769 frames, Car, IoU 0.3 and 0.5,
R11 and R40, bbox / bev / 3d / aos) and reports wall time and peak RSS; `tools/benchmark.py`
can call it as a stage, `benchmarks/bench_eval.py` runs it alone.
"""

from __future__ import annotations

import resource
import sys
import time

import numpy as np

from wspct3d_tf.data.kitti import ObjectLabels
from wspct3d_tf.geometry.boxes import alpha_from_rotation, project_boxes_to_image

# KITTI frame 000000's P2 and image size: a realistic camera for projecting the random boxes
KITTI_P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728],
                     [0.0, 721.5377, 172.854, 0.2163791],
                     [0.0, 0.0, 1.0, 0.002745884]])
KITTI_IMAGE_SHAPE = (375, 1242)
_SIZES = {"Car": (1.53, 1.63, 3.88), "Van": (2.2, 1.9, 5.1), "Pedestrian": (1.76, 0.66, 0.84),
          "Cyclist": (1.74, 0.6, 1.76)}  # mean KITTI h, w, l per class (label statistics)


def _objects(rng: np.random.Generator, names: np.ndarray, location: np.ndarray, dims: np.ndarray,
             ry: np.ndarray, truncated: np.ndarray, occluded: np.ndarray, score: np.ndarray) -> ObjectLabels:
    boxes = np.concatenate([location, dims, ry[:, None]], 1)
    bbox, valid = project_boxes_to_image(boxes, KITTI_P2, KITTI_IMAGE_SHAPE)
    keep = valid
    alpha = alpha_from_rotation(ry, location[:, 0], location[:, 2])
    return ObjectLabels(type=names[keep], truncated=truncated[keep], occluded=occluded[keep],
                        alpha=alpha[keep], bbox=bbox[keep], dimensions=dims[keep], location=location[keep],
                        rotation_y=ry[keep], score=score[keep])


def synthetic_annotations(num_frames: int = 3769, seed: int = 0, objects_per_frame: float = 6.0,
                          false_positives_per_frame: float = 8.0, recall: float = 0.85
                          ) -> tuple[list[ObjectLabels], list[ObjectLabels]]:
    """Random but KITTI-like ground truth and detections.

    Ground truth: Poisson(objects_per_frame) objects (70 % Car, 8 % Van, 15 % Pedestrian,
    7 % Cyclist) in front of the camera, projected to 2D boxes with KITTI's camera, random
    occlusion and truncation, plus Poisson(2) DontCare regions. Detections: each Car or Van is
    found as a Car with probability `recall`, jittered (0.3 m, 0.1 rad, 5 % size), score
    U(0.3, 1); plus Poisson(false_positives_per_frame) random Cars with score U(0, 0.7).

    Returns:
        gt_annos, dt_annos: one `ObjectLabels` per frame each.
    """
    rng = np.random.default_rng(seed)
    classes = np.array(list(_SIZES))
    gts, dts = [], []
    for _ in range(num_frames):
        n = rng.poisson(objects_per_frame)
        names = rng.choice(classes, n, p=[0.70, 0.08, 0.15, 0.07])
        loc = np.c_[rng.uniform(-15, 15, n), rng.normal(1.7, 0.1, n), rng.uniform(4, 60, n)]
        dims = np.array([_SIZES[c] for c in names]).reshape(n, 3) * rng.normal(1, 0.05, (n, 3))
        ry = rng.uniform(-np.pi, np.pi, n)
        trunc = np.where(rng.random(n) < 0.8, 0.0, rng.uniform(0, 0.6, n))
        occ = rng.integers(0, 3, n)
        gt = _objects(rng, names, loc, dims, ry, trunc, occ, np.ones(n))
        ndc = rng.poisson(2)
        dc_bbox = np.sort(rng.uniform(0, 1242, (ndc, 2)), 1)
        dc_y = np.sort(rng.uniform(150, 250, (ndc, 2)), 1)
        dc = ObjectLabels(type=np.array(["DontCare"] * ndc), truncated=-np.ones(ndc), occluded=-np.ones(ndc, np.int64),
                          alpha=np.full(ndc, -10.0), bbox=np.c_[dc_bbox[:, 0], dc_y[:, 0], dc_bbox[:, 1], dc_y[:, 1]],
                          dimensions=-np.ones((ndc, 3)), location=np.full((ndc, 3), -1000.0),
                          rotation_y=np.full(ndc, -10.0), score=np.ones(ndc))
        gts.append(ObjectLabels.concat([gt, dc]))
        # detections
        found = np.isin(gt.type, ["Car", "Van"]) & (rng.random(len(gt)) < recall)
        k = int(found.sum())
        tp_loc = gt.location[found] + rng.normal(0, 0.3, (k, 3)) * [1, 0.3, 1]
        tp_dims = gt.dimensions[found] * rng.normal(1, 0.05, (k, 3))
        tp_ry = gt.rotation_y[found] + rng.normal(0, 0.1, k)
        m = rng.poisson(false_positives_per_frame)
        fp_loc = np.c_[rng.uniform(-20, 20, m), rng.normal(1.7, 0.1, m), rng.uniform(4, 70, m)]
        fp_dims = np.tile(_SIZES["Car"], (m, 1)) * rng.normal(1, 0.05, (m, 3))
        fp_ry = rng.uniform(-np.pi, np.pi, m)
        score = np.r_[rng.uniform(0.3, 1.0, k), rng.uniform(0.0, 0.7, m)]
        dts.append(_objects(rng, np.array(["Car"] * (k + m)), np.r_[tp_loc, fp_loc].reshape(-1, 3),
                            np.r_[tp_dims, fp_dims].reshape(-1, 3), np.r_[tp_ry, fp_ry],
                            np.zeros(k + m), np.zeros(k + m, np.int64), score))
    return gts, dts


def peak_rss_mb() -> float:
    """Peak resident memory of this process in MiB (ru_maxrss: KiB on Linux, bytes on macOS)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / (1024 * 1024) if sys.platform == "darwin" else r / 1024


def benchmark_evaluation(num_frames: int = 3769, seed: int = 0, repeats: int = 1) -> dict:
    """Time `evaluate` on `synthetic_annotations(num_frames)`: Car, IoU 0.3 / 0.5, R11 + R40, all kinds.

    Returns:
        {"frames", "gt_objects", "detections", "wall_s" (best of `repeats`), "peak_rss_mb",
         "ap_moderate_3d_R40_0.5"} (the last as a sanity value).
    """
    from wspct3d_tf.evaluation.kitti_eval import evaluate

    gts, dts = synthetic_annotations(num_frames, seed)
    best = float("inf")
    ap = None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        ap = evaluate(gts, dts, classes=("Car",), iou_thresholds=(0.3, 0.5), metrics=("R11", "R40"),
                      kinds=("bbox", "bev", "3d", "aos"))
        best = min(best, time.perf_counter() - t0)
    return {"frames": num_frames, "gt_objects": int(sum(len(g) for g in gts)),
            "detections": int(sum(len(d) for d in dts)), "wall_s": round(best, 3),
            "peak_rss_mb": round(peak_rss_mb(), 1),
            "ap_moderate_3d_R40_0.5": ap["Car"]["0.5"]["R40"]["3d"][1]}

"""Small builders for the evaluation tests: labels and detections from a few keyword rows."""

from __future__ import annotations

import numpy as np

from wspct3d_tf.data.kitti import ObjectLabels
from wspct3d_tf.evaluation import protocol as P


def objs(rows, score=None):
    """ObjectLabels from tuples (type, bbox(4), loc(3)=(0,1.7,10+..), ry, alpha, trunc, occ, dims)."""
    if not rows:
        return ObjectLabels.empty()
    out = {k: [] for k in ("type", "truncated", "occluded", "alpha", "bbox", "dimensions", "location",
                           "rotation_y", "score")}
    for i, r in enumerate(rows):
        r = dict(r)
        out["type"].append(r.get("type", "Car"))
        out["truncated"].append(r.get("trunc", 0.0))
        out["occluded"].append(r.get("occ", 0))
        out["alpha"].append(r.get("alpha", 0.0))
        out["bbox"].append(r.get("bbox", (100, 100, 200, 200)))
        out["dimensions"].append(r.get("dims", (1.5, 1.6, 4.0)))
        out["location"].append(r.get("loc", (0.0, 1.7, 10.0)))
        out["rotation_y"].append(r.get("ry", 0.0))
        out["score"].append(r.get("score", 1.0 if score is None else score[i]))
    return ObjectLabels(type=np.array(out["type"]), truncated=np.array(out["truncated"], float),
                        occluded=np.array(out["occluded"], np.int64), alpha=np.array(out["alpha"], float),
                        bbox=np.array(out["bbox"], float), dimensions=np.array(out["dimensions"], float),
                        location=np.array(out["location"], float), rotation_y=np.array(out["rotation_y"], float),
                        score=np.array(out["score"], float))


def car(i, **kw):
    """A valid (easy) car number i: its own 2D box and BEV spot, far from the others."""
    d = {"type": "Car", "bbox": (10 + 60 * i, 100, 60 + 60 * i, 160), "loc": (5.0 * i, 1.7, 20.0)}
    d.update(kw)
    return d


def ap_of(res, kind="bbox", iou=0.5, metric="R40", cls="Car"):
    return res[cls][P.iou_key(iou)][metric][kind]

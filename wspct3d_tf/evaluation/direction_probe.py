"""How much front / back a proposal's points hold: a linear probe (diagnosis only, issue 13).

A student must tell a car's front from its back from the XYZ crop of its proposal. Whether
the points hold that at all is measured here without the student: for every positive
proposal (within `diagnosis.POSITIVE_RADIUS_M` of a labelled Car) a few hand-made features
of the returns in the box, in the box's own length axis pointed away from the sensor, and a
logistic regression fit on one split's positives and scored on another's. The target is
whether the matched car's front points away from the sensor along that axis. Held-out
accuracy well above the majority share says the cue is in what the student sees; a student
near a coin on the same positives fails to learn it, not for want of it. Labels are read
only here, never for training.
"""

from __future__ import annotations

import numpy as np

from wspct3d_tf.geometry.boxes import Box3D

# the features themselves live with the proposals (a student may read them: `student.direction_cue`)
from wspct3d_tf.proposals.direction_cue import (CUE_FEATURE_NAMES, FEATURE_NAMES, axis_away, cue_features,
                                                direction_features, heading_vector)

# what the probe reads of a box's returns: the seven numbers, or the student's whole cue (the seven and the
# profile along the axis, `proposals.direction_cue.cue_features`)
PROBE_FEATURES = {"seven": (FEATURE_NAMES, direction_features), "cue": (CUE_FEATURE_NAMES, cue_features)}


def _probe_features(features: str):
    if features not in PROBE_FEATURES:
        raise ValueError(f"direction probe: features must be one of {list(PROBE_FEATURES)}, got {features!r}")
    return PROBE_FEATURES[features]


def front_is_away(box, rotation_y: float) -> bool:
    """Whether a car heading `rotation_y` faces along `axis_away(box)` (the probe's target)."""
    return bool(heading_vector(rotation_y) @ axis_away(box) > 0)


class LinearProbe:
    """L2-regularised logistic regression on standardised features (full-batch gradient descent)."""

    def __init__(self, l2: float = 1e-2, steps: int = 3000, learning_rate: float = 0.1):
        self.l2, self.steps, self.learning_rate = float(l2), int(steps), float(learning_rate)

    def _design(self, x):
        return np.c_[(np.asarray(x, np.float64) - self.mean) / self.scale, np.ones(len(x))]

    def fit(self, x, y) -> "LinearProbe":
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        if len(x) == 0:
            raise ValueError("LinearProbe.fit: no samples")
        self.mean, self.scale = x.mean(0), x.std(0) + 1e-9
        a = self._design(x)
        self.weights = np.zeros(a.shape[1])
        for _ in range(self.steps):
            p = 1.0 / (1.0 + np.exp(-a @ self.weights))
            self.weights -= self.learning_rate * (a.T @ (p - y) / len(y) + self.l2 * self.weights)
        return self

    def predict(self, x) -> np.ndarray:
        return self._design(x) @ self.weights > 0


def probe_samples(dataset, cache, module: str, mode: str = "test", types=("Car",),
                  features: str = "seven") -> tuple[np.ndarray, np.ndarray]:
    """(features [M, F], front_is_away [M] bool) over the positive proposals of a labelled split."""
    from wspct3d_tf.evaluation.diagnosis import POSITIVE_RADIUS_M, nearest_label
    from wspct3d_tf.training.pipeline import load_proposals

    names, rule = _probe_features(features)
    feats, targets = [], []
    for fid in dataset.frame_ids:
        labels = dataset.labels(fid)
        boxes = np.asarray(load_proposals(cache, module, mode, fid).boxes, np.float64).reshape(-1, 7)
        if not len(boxes) or not len(labels):
            continue
        dist, idx = nearest_label(boxes, labels, types)
        points = dataset.calib(fid).velo_to_rect_points(dataset.points(fid)[:, :3])
        for k in np.nonzero(dist <= POSITIVE_RADIUS_M)[0]:
            f = rule(points, boxes[k])
            if f is not None:
                feats.append(f)
                targets.append(front_is_away(boxes[k], float(labels.rotation_y[idx[k]])))
    return np.array(feats, np.float64).reshape(-1, len(names)), np.array(targets, bool)


def teacher_probe_samples(dataset, cache, cfg, module: str, min_score: float = 0.7,
                          features: str = "seven") -> tuple[np.ndarray, np.ndarray]:
    """(features [M, F], front_is_away [M] bool) from the teacher alone, no labels read: the split's
    training proposals the cached teacher scores above `min_score`, each box turned to its geometric
    axis (`proposals.rotation.proposal_axes`, label-free) and the target read off the teacher's
    viewpoint. What a label-free direction rule fit on the distillation's own signal could learn."""
    from wspct3d_tf.geometry.angles import local_to_rotation_y
    from wspct3d_tf.proposals.rotation import proposal_axes
    from wspct3d_tf.training.pipeline import frame_train_proposals, load_teacher_targets, load_xyz_map

    names, rule = _probe_features(features)
    feats, targets = [], []
    for fid in dataset.frame_ids:
        props = frame_train_proposals(cache, cfg, module, fid)
        if not len(props):
            continue
        t = load_teacher_targets(cache, module, fid, props)
        keep = np.nonzero(np.asarray(t["teacher_score"]) > min_score)[0]
        if not len(keep):
            continue
        calib = dataset.calib(fid)
        boxes = np.asarray(props.boxes, np.float64).reshape(-1, 7)[keep].copy()
        boxes[:, Box3D.RY] = proposal_axes(load_xyz_map(cache, fid, cfg), calib, boxes, cfg)
        ry = local_to_rotation_y(np.asarray(t["teacher_viewpoint"], np.float64)[keep], boxes[:, Box3D.X],
                                 boxes[:, Box3D.Z])
        points = calib.velo_to_rect_points(dataset.points(fid)[:, :3])
        for box, heading in zip(boxes, ry):
            f = rule(points, box)
            if f is not None:
                feats.append(f)
                targets.append(front_is_away(box, float(heading)))
    return np.array(feats, np.float64).reshape(-1, len(names)), np.array(targets, bool)


PROBE_FITS = ("labels", "teacher")  # what the probe is fit on (direction_probe `fit_from`)


def direction_probe(fit_dataset, score_dataset, cache, module: str, mode: str = "test", fit_from: str = "labels",
                    cfg=None, fit_cache=None, fit_module: str | None = None, features: str = "seven") -> dict:
    """Fit the probe on `fit_dataset`'s positives, score it there and on `score_dataset`'s (JSON-ready).

    `fit_from="teacher"` fits it label-free on the teacher's directions (`teacher_probe_samples`; needs
    `cfg` and the fit split's teacher cache, `fit_cache` if given, of `fit_module`'s training proposals,
    default the distillation's `cfg.student.proposals`); the scores are still against the labels.
    `features`: "seven" (`direction_features`) or "cue" (the student's cue, `cue_features`), on the
    frame's LiDAR returns."""
    names, _ = _probe_features(features)
    if fit_from not in PROBE_FITS:
        raise ValueError(f"direction_probe: fit_from must be one of {PROBE_FITS}, got {fit_from!r}")
    if fit_from == "teacher":
        if cfg is None:
            raise ValueError("direction_probe: fit_from='teacher' needs the config")
        xf, yf = teacher_probe_samples(fit_dataset, fit_cache or cache, cfg, fit_module or cfg.student.proposals,
                                       features=features)
    else:
        xf, yf = probe_samples(fit_dataset, cache, module, mode, features=features)
    xs, ys = probe_samples(score_dataset, cache, module, mode, features=features)
    if len(yf) < 10 or len(np.unique(yf)) < 2:
        return {"module": module, "mode": mode, "fit_from": fit_from, "fit": {"positives": int(len(yf))},
                "score": None, "note": "too few positives (or one direction only) to fit the probe"}
    probe = LinearProbe().fit(xf, yf)
    split = lambda ds, x, y: {"frames": len(ds.frame_ids), "positives": int(len(y)),  # noqa: E731
                              "accuracy": float((probe.predict(x) == y).mean()) if len(y) else None,
                              "away_share": float(y.mean()) if len(y) else None}
    return {"module": module, "mode": mode, "fit_from": fit_from, "features": list(names),
            "fit": split(fit_dataset, xf, yf), "score": split(score_dataset, xs, ys)}


def format_probe(rep: dict) -> str:
    """The probe's line of the diagnosis summary."""
    fit, score = rep["fit"], rep.get("score")
    if score is None:
        return f"  direction probe  {rep.get('note')} (n {fit['positives']})\n"
    held = (f"held-out {score['accuracy']:.0%} of {score['positives']} (majority {max(score['away_share'], 1 - score['away_share']):.0%})"
            if score["positives"] else "held-out: no positives")
    source = "the teacher's directions, no labels" if rep.get("fit_from") == "teacher" else "labels"
    return (f"  direction probe  front / back from the points, linear on {len(rep['features'])} features: "
            f"fit on {source} {fit['accuracy']:.0%} of {fit['positives']}, {held}\n")

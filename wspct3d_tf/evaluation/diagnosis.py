"""Diagnosis of the weak-supervision signal against the labels (diagnostics only, never training).

What the student learns from, checked on a labelled data root (issue 13):

- proposals: how many per frame, and their recall (share of labelled cars with a
  proposal within `POSITIVE_RADIUS_M` on the ground, BEV centre distance);
- teacher: precision of its score above 0.7 (a positive = a proposal within 2 m of a
  labelled Car or Van) and per score band; its viewpoint error on those true positives
  (median, share within 30 degrees, and modulo pi, which forgives front / back swaps);
- sampling: positives (> 0.7) and negatives (< 0.4) drawn per frame by the distillation
  (64 + 64 slots, VS3D), and the share of slots left to padding;
- student (when given): its rotation error and score calibration on the same proposals; in test
  mode also on its matched detections (`matched_detection_yaw`: the detector's output, each
  labelled Car taking the highest-scoring detection within 2 m), the yaw a user of its results sees;
- by range: the teacher's viewpoint and the student's yaw error on the teacher's true positives
  per ground range band (`RANGE_BANDS_M`). Near cars are mostly KITTI's Easy ones, and a teacher that
  has learnt only the street's prior (cars along the street, seen near +-90 degrees) is right on
  far cars and wrong on near, oblique ones, which the overall median hides.

It also writes an ORACLE teacher cache (`write_oracle_cache`): the labels in place of
the teacher (score 0.95 within `ORACLE_RADIUS_M` of a labelled car, else 0.05; the
label's alpha as viewpoint), in the teacher-cache format of
`training.pipeline.precompute_teacher_targets`, into a separate folder. It is an upper
bound of the student side, never a training default: only a run that names the folder
uses it, and everything trained from it is labelled "oracle".
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

import numpy as np

from wspct3d_tf.config import Config
from wspct3d_tf.geometry.boxes import Box3D
from wspct3d_tf.utils.io import atomic_save_npz, atomic_write_text

log = logging.getLogger(__name__)

POSITIVE_RADIUS_M = 2.0        # a proposal "is a car" within 2 m (BEV) of a labelled Car or Van (issue 13)
ORACLE_RADIUS_M = 1.0          # the oracle teacher's positives (issue 13)
ORACLE_SCORES = (0.95, 0.05)   # oracle teacher score near / away from a labelled car
POSITIVE_TYPES = ("Car", "Van")
RECALL_TYPES = ("Car",)
SCORE_BANDS = (0.0, 0.1, 0.4, 0.7, 0.9, 1.0 + 1e-6)
HIGH_SCORE = 0.7               # the distillation's positive threshold (VS3D)
WITHIN_DEG = 30.0
RANGE_BANDS_M = (0.0, 15.0, 25.0, 35.0, np.inf)  # ground range bands of the "by range" rows (ours)
ORACLE_MARKER = "ORACLE_TEACHER.txt"
ORACLE_WARNING = ("ORACLE teacher cache: the LABELS stand in for the teacher (score 0.95 within 1 m of a "
                  "labelled car, 0.05 otherwise; the label's alpha as viewpoint). An upper bound for the "
                  "student side only: NOT weak supervision. Label every result trained from it 'oracle'.")


# --------------------------------------------------------------------------- matching

def nearest_label(boxes: np.ndarray, labels, types=POSITIVE_TYPES) -> tuple[np.ndarray, np.ndarray]:
    """BEV centre distance of each box to its nearest labelled object of `types`.

    Args:
        boxes: [P, 7] proposal boxes (camera frame, Box3D layout).
        labels: the frame's `ObjectLabels`.

    Returns:
        distance [P] metres (inf without such a label), index [P] into `labels` (-1 without).
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    sel = np.nonzero(np.isin(labels.type, list(types)))[0]
    if len(sel) == 0 or len(boxes) == 0:
        return np.full(len(boxes), np.inf), np.full(len(boxes), -1, np.int64)
    loc = np.asarray(labels.location, np.float64)[sel]  # [M, 3]
    d = np.hypot(boxes[:, None, Box3D.X] - loc[None, :, 0], boxes[:, None, Box3D.Z] - loc[None, :, 2])  # [P, M]
    j = d.argmin(1)
    return d[np.arange(len(boxes)), j], sel[j]


def match_detections(detections, labels, types=RECALL_TYPES,
                     radius: float = POSITIVE_RADIUS_M) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one BEV centre matches of detections to labelled objects of `types` (ours).

    Greedy by descending detection score: each detection takes the nearest still unmatched
    label within `radius` metres, so each labelled car keeps the best-scored detection on it,
    the one AP counts. The match ignores the yaw, which is what it is used to measure.

    Returns:
        detection indices [K], label indices [K] (into `detections` / `labels`).
    """
    sel = np.nonzero(np.isin(labels.type, list(types)))[0]
    if len(detections) == 0 or len(sel) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    det_loc = np.asarray(detections.location, np.float64).reshape(-1, 3)
    loc = np.asarray(labels.location, np.float64)[sel]
    d = np.hypot(det_loc[:, None, 0] - loc[None, :, 0], det_loc[:, None, 2] - loc[None, :, 2])  # [D, M]
    free = np.ones(len(sel), bool)
    di, li = [], []
    for i in np.argsort(-np.asarray(detections.score, np.float64), kind="stable"):
        cand = np.where(free & (d[i] <= radius), d[i], np.inf)
        j = int(cand.argmin())
        if np.isfinite(cand[j]):
            free[j] = False
            di.append(int(i))
            li.append(int(sel[j]))
    return np.asarray(di, np.int64), np.asarray(li, np.int64)


def matched_detection_yaw(dataset, detections: dict, frame_ids=None) -> dict:
    """The yaw error (rotation_y against the label's) on matched detections over frames (`angle_stats`),
    with the labelled cars and how many were matched; `detections` = {frame id: ObjectLabels}."""
    errs, cars = [], 0
    for fid in frame_ids if frame_ids is not None else list(detections):
        labels, dets = dataset.labels(fid), detections[fid]
        cars += int(np.isin(labels.type, list(RECALL_TYPES)).sum())
        di, li = match_detections(dets, labels)
        errs.append(angle_error(np.asarray(dets.rotation_y, np.float64)[di],
                                np.asarray(labels.rotation_y, np.float64)[li]))
    err = np.concatenate(errs) if errs else np.zeros(0)
    return {**angle_stats(err), "cars": cars, "matched_share": float(len(err) / cars) if cars else None}


def angle_error(a, b) -> np.ndarray:
    """|a - b| wrapped to [0, pi] (radians)."""
    return np.abs(np.angle(np.exp(1j * (np.asarray(a, np.float64) - np.asarray(b, np.float64)))))


def angle_stats(err: np.ndarray) -> dict:
    """Median error, share within 30 degrees, median modulo pi (degrees) of errors in radians, and
    the share with the direction right (error below 90 degrees: front and back told apart)."""
    err = np.asarray(err, np.float64).reshape(-1)
    if len(err) == 0:
        return {"n": 0, "median_deg": None, "within_30deg": None, "median_mod_pi_deg": None,
                "direction_right": None}
    mod_pi = np.minimum(err, np.pi - err)
    return {"n": int(len(err)), "median_deg": float(np.degrees(np.median(err))),
            "within_30deg": float((err <= np.radians(WITHIN_DEG)).mean()),
            "median_mod_pi_deg": float(np.degrees(np.median(mod_pi))),
            "direction_right": float((err < 0.5 * np.pi).mean())}


def score_bands(score: np.ndarray, positive: np.ndarray, edges=SCORE_BANDS) -> list[dict]:
    """Per score band [lo, hi): proposals and the share that are positives."""
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (score >= lo) & (score < hi)
        out.append({"band": f"{lo:.1f}-{min(hi, 1.0):.1f}", "n": int(m.sum()),
                    "precision": float(positive[m].mean()) if m.any() else None})
    return out


def calibration_error(prob: np.ndarray, positive: np.ndarray, bins: int = 10) -> float | None:
    """Expected calibration error: sum over equal-width bins of share x |mean prob - share positive|."""
    prob = np.asarray(prob, np.float64).reshape(-1)
    if len(prob) == 0:
        return None
    k = np.minimum((prob * bins).astype(np.int64), bins - 1)
    ece = 0.0
    for b in range(bins):
        m = k == b
        if m.any():
            ece += m.mean() * abs(prob[m].mean() - positive[m].mean())
    return float(ece)


# --------------------------------------------------------------------------- per frame

def frame_records(dataset, cache: Path, cfg: Config, module: str, mode: str = "train",
                  teacher_cache: Path | None = None, student_detector=None) -> list[dict]:
    """Per frame: proposals matched to the labels, the teacher's (cached) and the student's outputs.

    Training mode takes the distillation's own training anchors (`frame_train_proposals`:
    VS3D's every anchor > 0.9, or the selected proposals), so the teacher rows line up with
    the cached teacher outputs.
    """
    from wspct3d_tf.models.student_layers import ROTATION_DECODES
    from wspct3d_tf.training.pipeline import (frame_train_proposals, load_proposals, load_teacher_targets,
                                              teacher_targets_flipped, teacher_targets_path)

    recs = []
    for fid in dataset.frame_ids:
        if mode == "train":
            props = frame_train_proposals(cache, cfg, module, fid)
        else:
            props = load_proposals(cache, module, mode, fid)
        labels = dataset.labels(fid)
        dist, idx = nearest_label(props.boxes, labels)
        alpha = np.where(idx >= 0, np.asarray(labels.alpha, np.float64)[np.maximum(idx, 0)], np.nan) \
            if len(labels) else np.full(len(props), np.nan)
        b = np.asarray(props.boxes, np.float64).reshape(-1, 7)
        rec = {"frame": fid, "n": len(props), "distance": dist, "alpha": alpha,
               "range": np.hypot(b[:, Box3D.X], b[:, Box3D.Z])}
        cars = np.nonzero(np.isin(labels.type, list(RECALL_TYPES)))[0]
        if len(cars):
            loc = np.asarray(labels.location, np.float64)[cars]
            d = np.hypot(loc[:, None, 0] - b[None, :, Box3D.X], loc[:, None, 2] - b[None, :, Box3D.Z]) \
                if len(b) else np.full((len(cars), 1), np.inf)
            rec["cars"], rec["cars_found"] = len(cars), int((d.min(1) <= POSITIVE_RADIUS_M).sum())
        else:
            rec["cars"], rec["cars_found"] = 0, 0
        tc = teacher_cache if teacher_cache is not None else cache
        if mode == "train" and teacher_targets_path(tc, module, fid).is_file():
            t = load_teacher_targets(tc, module, fid, props)
            rec["teacher_score"], rec["teacher_viewpoint"] = t["teacher_score"], t["teacher_viewpoint"]
            rec["teacher_flip"] = teacher_targets_flipped(tc, module, fid)
        if student_detector is not None and len(props):
            xyz = student_detector.xyz_map(dataset, fid)
            rec["student_prob"], rotation_prob = student_detector.predict_distribution(
                xyz, props, dataset.calib(fid), student_detector.cue_points(dataset, fid))
            for decode in ROTATION_DECODES:  # both decodes of the same bins (distill.rotation_decode)
                rec[f"student_rotation_{decode}"] = student_detector.decode_rotation(rotation_prob, props.boxes,
                                                                                      decode)
            rec["student_rotation"] = rec[f"student_rotation_{student_detector.decode}"]
            rec["student_flip"] = student_detector.flip
        recs.append(rec)
    return recs


# --------------------------------------------------------------------------- summary

def summarise(recs: list[dict], cfg: Config) -> dict:
    """The report (JSON-ready) from `frame_records`."""
    cat = lambda k: np.concatenate([r[k] for r in recs if k in r]) if any(k in r for r in recs) else None  # noqa: E731
    n = np.array([r["n"] for r in recs])
    cars, found = sum(r["cars"] for r in recs), sum(r["cars_found"] for r in recs)
    rep = {"frames": len(recs), "positive_radius_m": POSITIVE_RADIUS_M, "positive_types": list(POSITIVE_TYPES),
           "proposals": {"total": int(n.sum()), "per_frame_mean": float(n.mean()) if len(n) else 0.0,
                         "per_frame_min": int(n.min()) if len(n) else 0, "per_frame_max": int(n.max()) if len(n) else 0,
                         "labelled_cars": int(cars), "recall_2m": float(found / cars) if cars else None,
                         "positive_share": float((cat("distance") <= POSITIVE_RADIUS_M).mean()) if n.sum() else None}}
    dist, alpha = cat("distance"), cat("alpha")
    positive = dist <= POSITIVE_RADIUS_M if dist is not None else None
    tp = None  # the teacher's true positives (teacher > 0.7, near a car), when teacher outputs exist
    if all("teacher_score" in r for r in recs) and recs:
        s, v = cat("teacher_score"), cat("teacher_viewpoint")
        high = s > HIGH_SCORE
        tp = high & positive
        flips = {bool(r["teacher_flip"]) for r in recs if "teacher_flip" in r}
        reading = {frozenset({True}): "flip-averaged", frozenset({False}): "one look"}.get(frozenset(flips), "mixed")
        rep["teacher"] = {"reading": reading,  # distill.teacher_flip of the cached outputs
                          "high_threshold": HIGH_SCORE, "high": int(high.sum()),
                          "precision_high": float(positive[high].mean()) if high.any() else None,
                          "positives_scored_high": float(high[positive].mean()) if positive.any() else None,
                          "bands": score_bands(s, positive),
                          "viewpoint_true_positives": angle_stats(angle_error(v[tp], alpha[tp])),
                          "viewpoint_spread_deg": float(np.degrees(_circular_std(v[high]))) if high.any() else None}
        d = cfg.distill
        pos = np.array([min(int((r["teacher_score"] > d.ambiguous_high).sum()), d.num_positives) for r in recs])
        neg = np.array([min(int((r["teacher_score"] < d.ambiguous_low).sum()), d.num_negatives) for r in recs])
        slots = d.num_positives + d.num_negatives
        true_pos = np.array([min(int(((r["teacher_score"] > d.ambiguous_high)
                                      & (r["distance"] <= POSITIVE_RADIUS_M)).sum()), d.num_positives) for r in recs])
        rep["sampling"] = {"slots": slots, "positives_per_frame": float(pos.mean()),
                           "negatives_per_frame": float(neg.mean()),
                           "true_positives_per_frame": float(true_pos.mean()),
                           "padded_share": float(1.0 - (pos + neg).sum() / (slots * len(recs)))}
    if all("student_prob" in r for r in recs if r["n"]) and any("student_prob" in r for r in recs):
        p, rot = cat("student_prob"), cat("student_rotation")
        high = p > 0.5
        by_decode = {k[len("student_rotation_"):]: angle_stats(angle_error(cat(k)[positive], alpha[positive]))
                     for k in sorted({k for r in recs for k in r if k.startswith("student_rotation_")})}
        flips = {bool(r["student_flip"]) for r in recs if "student_flip" in r}
        rep["student"] = {"reading": "map and its mirror (ours)" if flips == {True} else "one look",
                          "rotation_positives": angle_stats(angle_error(rot[positive], alpha[positive])),
                          "rotation_positives_by_decode": by_decode,
                          "precision_at_0.5": float(positive[high].mean()) if high.any() else None,
                          "calibration_error": calibration_error(p, positive.astype(np.float64)),
                          "bands": score_bands(p, positive)}
        if tp is not None:  # the same proposals as the teacher's viewpoint figure: the like-for-like ratio
            rep["student"]["rotation_teacher_true_positives"] = angle_stats(angle_error(rot[tp], alpha[tp]))
    if tp is not None and all("range" in r for r in recs):
        student = cat("student_rotation") if "student" in rep else None
        rep["by_range"] = range_rows(cat("range"), tp, alpha, cat("teacher_viewpoint"), student)
    return rep


def range_rows(rng: np.ndarray, tp: np.ndarray, alpha: np.ndarray, teacher: np.ndarray,
               student: np.ndarray | None = None, edges=RANGE_BANDS_M) -> list[dict]:
    """Per ground range band [lo, hi) metres: the teacher's viewpoint (and the student's yaw) error
    on the teacher's true positives in that band (`angle_stats`)."""
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = tp & (rng >= lo) & (rng < hi)
        row = {"band_m": f"{lo:g}-{hi:g}" if np.isfinite(hi) else f"{lo:g}+",
               "teacher": angle_stats(angle_error(teacher[m], alpha[m]))}
        if student is not None:
            row["student"] = angle_stats(angle_error(student[m], alpha[m]))
        rows.append(row)
    return rows


def _circular_std(a: np.ndarray) -> float:
    r = np.abs(np.mean(np.exp(1j * np.asarray(a, np.float64))))
    return float(np.sqrt(-2.0 * np.log(max(r, 1e-12))))


def _fmt(v, pct=False, deg=False):
    if v is None:
        return "-"
    if pct:
        return f"{100 * v:.0f}%"
    return f"{v:.0f} deg" if deg else f"{v:.1f}"


def format_summary(rep: dict, title: str = "signal diagnosis") -> str:
    """A short screen table of the report."""

    def _yaw_line(label: str, v: dict, what: str) -> str:
        return (f"  {label} median {_fmt(v['median_deg'], deg=True)}, {_fmt(v['within_30deg'], pct=True)} within 30, "
                f"mod pi {_fmt(v['median_mod_pi_deg'], deg=True)}, direction right "
                f"{_fmt(v.get('direction_right'), pct=True)} ({what}n {v['n']})")

    p = rep["proposals"]
    lines = [f"{title} ({rep['frames']} frames; a positive = within {rep['positive_radius_m']:g} m of a "
             f"labelled {' or '.join(rep['positive_types'])})",
             f"  proposals        {p['per_frame_mean']:.1f} / frame ({p['per_frame_min']}-{p['per_frame_max']}), "
             f"recall {_fmt(p['recall_2m'], pct=True)} of {p['labelled_cars']} cars, "
             f"{_fmt(p['positive_share'], pct=True)} positives"]
    t = rep.get("teacher")
    if t:
        v = t["viewpoint_true_positives"]
        lines.append(f"  teacher s > 0.7  {t['high']} proposals, precision {_fmt(t['precision_high'], pct=True)}, "
                     f"{_fmt(t['positives_scored_high'], pct=True)} of positives above ({t['reading']})")
        lines.append(_yaw_line("teacher yaw (TP)", v, ""))
        lines.append("  teacher bands    " + ", ".join(f"{b['band']}: {b['n']} ({_fmt(b['precision'], pct=True)})"
                                                   for b in t["bands"]))
        s = rep["sampling"]
        lines.append(f"  sampling         {s['positives_per_frame']:.1f} positives ({s['true_positives_per_frame']:.1f} "
                     f"true) + {s['negatives_per_frame']:.1f} negatives / frame, "
                     f"{_fmt(s['padded_share'], pct=True)} of {s['slots']} slots padded")
    st = rep.get("student")
    if st:
        v = st["rotation_positives"]
        lines.append(_yaw_line("student yaw     ", v, f"positives, {st.get('reading', 'one look')}, "))
        for mode, w in (st.get("rotation_positives_by_decode") or {}).items():
            lines.append(_yaw_line(f"  {mode} decode".ljust(16), w, ""))
        if st.get("rotation_teacher_true_positives"):
            lines.append(_yaw_line("  on teacher TPs", st["rotation_teacher_true_positives"], "the teacher's, "))
        m = st.get("rotation_matched_detections")
        if m:
            lines.append(_yaw_line("  detections    ", m, f"matched to {_fmt(m['matched_share'], pct=True)} of "
                                                          f"{m['cars']} cars, yaw {m['rotation']}, {m['decode']} decode, "))
        lines.append(f"  student score    precision at 0.5 {_fmt(st['precision_at_0.5'], pct=True)}, "
                     f"calibration error {_fmt(st['calibration_error'], pct=True)}")
    if rep.get("by_range"):
        def _cell(v):
            return f"{_fmt(v['median_deg'], deg=True)} (mod pi {_fmt(v['median_mod_pi_deg'], deg=True)})"

        with_student = "student" in rep["by_range"][0]
        lines.append("  by range, teacher TPs: teacher yaw" + (" / student yaw" if with_student else ""))
        for r in rep["by_range"]:
            lines.append(f"    {r['band_m'] + ' m':9s} n {r['teacher']['n']:4d}  {_cell(r['teacher'])}"
                         + (f" / {_cell(r['student'])}" if "student" in r else ""))
    return "\n".join(lines) + "\n"


def diagnose(dataset, cache: str | Path, cfg: Config, module: str | None = None, mode: str = "train",
             teacher_cache: str | Path | None = None, student=None, detector=None) -> dict:
    """The report of a labelled split (see module docstring); `student` = model or `.keras` path, or a
    ready `detector` (an `inference.detector.Detector`, e.g. one sharing its student passes)."""
    if not dataset.has_labels:
        from wspct3d_tf.errors import MissingDataError

        raise MissingDataError(f"{dataset.dir / 'label_2'}: the diagnosis needs labels (it never trains)")
    module = module or cfg.student.proposals
    det = detector
    if det is None and student is not None:
        from wspct3d_tf.inference.detector import Detector

        det = Detector(student, cfg, cache_dir=cache)
    from wspct3d_tf.proposals.cache import FrameCache
    from wspct3d_tf.training.pipeline import ensure_train_anchors, uses_all_anchors

    FrameCache(cache, source=dataset).check_sources(dataset.frame_ids)  # the labels must match the cached frames
    if mode == "train" and uses_all_anchors(cfg, module):
        ensure_train_anchors(dataset, cache, cfg)  # derived from the cached maps; no labels
    recs = frame_records(dataset, Path(cache), cfg, module, mode,
                         None if teacher_cache is None else Path(teacher_cache), det)
    rep = summarise(recs, cfg)
    if det is not None and mode == "test" and "student" in rep:  # the detector's own output, matched to the cars
        rep["student"]["rotation_matched_detections"] = {
            **matched_detection_yaw(dataset, det.detect(dataset, show_progress=False), dataset.frame_ids),
            "rotation": det.rotation, "decode": det.decode}
    rep.update({"module": module, "mode": mode, "cache": str(cache),
                "oracle_teacher": is_oracle_cache(teacher_cache or cache)})
    if rep["oracle_teacher"] and "teacher" in rep:
        rep["teacher"]["reading"] = "ORACLE labels"
    return rep


# --------------------------------------------------------------------------- oracle teacher

def is_oracle_cache(cache) -> bool:
    return cache is not None and (Path(cache) / ORACLE_MARKER).is_file()


def oracle_targets(boxes: np.ndarray, labels) -> tuple[np.ndarray, np.ndarray]:
    """Oracle score [P] and viewpoint [P] (the nearest labelled car's alpha; 0 away from cars)."""
    dist, idx = nearest_label(boxes, labels)
    near = dist <= ORACLE_RADIUS_M
    score = np.where(near, ORACLE_SCORES[0], ORACLE_SCORES[1]).astype(np.float32)
    alpha = np.asarray(labels.alpha, np.float64)
    view = np.where(near, alpha[np.maximum(idx, 0)] if len(alpha) else 0.0, 0.0).astype(np.float32)
    return score, view


def write_oracle_cache(dataset, source_cache: str | Path, oracle_cache: str | Path, cfg: Config,
                       module: str | None = None, stream=None) -> Path:
    """An ORACLE teacher cache: the source cache's derived data plus label-made teacher outputs.

    The oracle folder links every folder of the source cache (maps, planes, proposals)
    except the teacher outputs, which it writes itself, file for file in the format of
    `precompute_teacher_targets` (`teacher_score`, `teacher_viewpoint`, `image_boxes`),
    so that `train_student(cache_dir=ORACLE)` reads them unchanged. A marker file and a
    loud warning say what it is.

    Returns:
        the oracle cache folder.
    """
    from wspct3d_tf.errors import ConfigError
    from wspct3d_tf.geometry.angles import local_to_rotation_y
    from wspct3d_tf.training.pipeline import (aligned_target_boxes, ensure_train_anchors, frame_train_proposals,
                                              load_teacher_targets, teacher_targets_path, uses_all_anchors)

    src, dst = Path(source_cache).resolve(), Path(oracle_cache)
    if dst.resolve() == src:
        raise ConfigError(f"{dst}: the oracle cache must be a separate folder from the source cache")
    module = module or cfg.student.proposals
    (stream or sys.stderr).write("!" * 78 + f"\nWARNING: {ORACLE_WARNING}\n  -> {dst}\n" + "!" * 78 + "\n")
    dst.mkdir(parents=True, exist_ok=True)
    atomic_write_text(dst / ORACLE_MARKER, ORACLE_WARNING + "\n")
    teacher_dir = teacher_targets_path(dst, module, "x").parent.name
    all_anchors = uses_all_anchors(cfg, module)
    if all_anchors:
        ensure_train_anchors(dataset, src, cfg)
    for sub in src.iterdir():
        if sub.is_dir() and not sub.name.startswith("teacher_") and not (dst / sub.name).exists():
            os.symlink(sub, dst / sub.name, target_is_directory=True)
    for fid in dataset.frame_ids:
        props = frame_train_proposals(src, cfg, module, fid)
        score, view = oracle_targets(props.boxes, dataset.labels(fid))
        extra = {}
        if all_anchors:  # the mask target as the teacher path builds it, at the label's heading
            centers = np.asarray(props.boxes, np.float64).reshape(-1, 7)[:, :3]
            ry = local_to_rotation_y(view.astype(np.float64), centers[:, 0], centers[:, 2])
            extra["target_boxes"] = (aligned_target_boxes(dataset, src, cfg, fid, centers, ry) if len(props)
                                     else np.zeros((0, 7))).astype(np.float32)
        path = teacher_targets_path(dst, module, fid)
        atomic_save_npz(path, teacher_score=score, teacher_viewpoint=view,
                        image_boxes=props.image_boxes.astype(np.float32), **extra)
        load_teacher_targets(dst, module, fid, props)  # the reader accepts what was written
    log.warning("oracle teacher cache written to %s (%s)", dst / teacher_dir, ORACLE_WARNING)
    return dst

"""KITTI object evaluation in memory: the official devkit protocol, all frames at once.

`evaluate(gt_annos, dt_annos)` returns AP in percent shaped
`{CLASS: {IOU: {METRIC: {KIND: [easy, moderate, hard]}}}}`, e.g.
`ap["Car"]["0.5"]["R40"]["3d"][1]` is the moderate 3D AP of cars at IoU 0.5 over 40 recall
positions. It equals the numbers of `evaluate_object_3d_offline.cpp` (with the IoU thresholds
passed instead of its 0.7 / 0.5) on the same files; see `protocol` for the rules and `ap` for
the threshold sampling.

What is *not* a number:

- a class with no valid ground-truth object at any difficulty maps to None
  ("not evaluated: no ground truth"), never to a row of zeros;
- a class outside `trained_classes` maps to None ("not trained");
- a difficulty with no valid object is None inside its list (the devkit would print 0);
- "aos" is None when any detection has alpha == -10 (the devkit then skips AOS).

`evaluate_detailed` returns the same plus precision curves, object counts and the notes.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from wspct3d_tf.data.kitti import ObjectLabels, read_labels, validate_frame_id
from wspct3d_tf.errors import MissingDataError
from wspct3d_tf.evaluation import protocol as P
from wspct3d_tf.evaluation.ap import average_precision, get_thresholds, interpolate
from wspct3d_tf.evaluation.matching import (FrameSet, first_pass_scores, frame_pairs, overlap_ranks,
                                            second_pass)
from wspct3d_tf.geometry.boxes import Box3D
from wspct3d_tf.geometry.iou import (bev_intersection_pairs, iou_2d_pairs, vertical_overlap)

log = logging.getLogger(__name__)

NOT_TRAINED = "not trained"
NO_GROUND_TRUTH = "not evaluated: no ground truth"
EVALUATED = "evaluated"
_BEV_OF_BOX = [Box3D.X, Box3D.Z, Box3D.L, Box3D.W, Box3D.RY]


@dataclasses.dataclass
class EvalResult:
    """Everything one evaluation produced.

    Attributes:
        ap: {CLASS: None | {IOU: {METRIC: {KIND: [E, M, H] (float or None)}}}} in percent.
        curves: {CLASS: {IOU: {KIND: {"precision": [3][41], "recall": [3][<=41]} | None}}}:
            interpolated precision (orientation similarity for "aos") at the 41 recall positions,
            and the recall reached at each sampled score threshold (None: AOS not computed).
        num_gt: {CLASS: [E, M, H]} valid ground-truth objects.
        status: {CLASS: "evaluated" | "not trained" | "not evaluated: no ground truth"}.
        notes: human-readable remarks (also logged).
        num_frames: frames evaluated.
    """

    ap: dict
    curves: dict
    num_gt: dict
    status: dict
    notes: list
    num_frames: int

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PAIR_CHUNK = 1 << 20  # candidate pairs scored per batch (bounds memory: ~60 MB per [chunk, 7] array)


def _pair_overlaps(gb: np.ndarray, db: np.ndarray, g2d: np.ndarray, d2d: np.ndarray, kinds: set) -> dict:
    """Overlaps of aligned (gt, det) pairs for each kind. gb, db: [P, 7]; g2d, d2d: [P, 4] -> {kind: [P]}."""
    out = {}
    if "bbox" in kinds:
        out["bbox"] = iou_2d_pairs(d2d, g2d)
    if kinds & {"bev", "3d"}:
        ra = 0.5 * np.hypot(gb[:, Box3D.L], gb[:, Box3D.W])
        rb = 0.5 * np.hypot(db[:, Box3D.L], db[:, Box3D.W])
        near = np.hypot(gb[:, Box3D.X] - db[:, Box3D.X], gb[:, Box3D.Z] - db[:, Box3D.Z]) <= (ra + rb) * (1 + 1e-9)
        inter = np.zeros(len(gb))
        inter[near] = bev_intersection_pairs(db[near][:, _BEV_OF_BOX], gb[near][:, _BEV_OF_BOX])
        if "bev" in kinds:
            den = gb[:, Box3D.L] * gb[:, Box3D.W] + db[:, Box3D.L] * db[:, Box3D.W] - inter
            out["bev"] = np.divide(inter, den, out=np.zeros(len(gb)), where=den > 0)
        if "3d" in kinds:
            num = inter * vertical_overlap(db, gb)
            den = np.prod(gb[:, Box3D.SIZE], 1) + np.prod(db[:, Box3D.SIZE], 1) - num
            out["3d"] = np.divide(num, den, out=np.zeros(len(gb)), where=den > 0)
    return out


def _class_pairs(gt: FrameSet, dt: FrameSet, cls: str, kinds_needed: set, min_thr: float) -> dict:
    """Candidate pairs of one class and their overlaps for each needed kind.

    Every (object, detection) pair of a frame is scored, in chunks of `PAIR_CHUNK`; only pairs
    with overlap > `min_thr` are kept.

    Returns:
        {"g": [G] gt indices, "d": [D] det indices, "dc_overlap": [D] max DontCare overlap
         (area of detection), KIND: (pair_gt, pair_det, overlap, rank) each [P_kind]}.
    """
    g = np.flatnonzero((gt.name == cls) | np.isin(gt.name, P.NEIGHBOURS.get(cls, ())))  # [G]
    # detections of another class take part as ignored ones when small (devkit quirk)
    small = np.trunc(np.abs(dt.height)) < max(P.MIN_HEIGHT)
    d = np.flatnonzero((dt.name == cls) | small)                                       # [D]
    out = {"g": g, "d": d}
    gb, db = gt.boxes3d[g], dt.boxes3d[d]                                              # [G, 7], [D, 7]
    g2d, d2d = gt.bbox[g], dt.bbox[d]                                                  # [G, 4], [D, 4]
    ia, ib = frame_pairs(gt.frame[g], dt.frame[d], gt.num_frames)                      # [P]
    kept = {k: ([], [], []) for k in kinds_needed}
    for s in range(0, len(ia), PAIR_CHUNK):
        ca, cb = ia[s:s + PAIR_CHUNK], ib[s:s + PAIR_CHUNK]
        ovs = _pair_overlaps(gb[ca], db[cb], g2d[ca], d2d[cb], kinds_needed)
        for kind, ov in ovs.items():
            keep = ov > min_thr
            kept[kind][0].append(ca[keep])
            kept[kind][1].append(cb[keep])
            kept[kind][2].append(ov[keep])
    for kind, (pa, pb, po) in kept.items():
        pa, pb, po = (np.concatenate(x) if x else np.zeros((0,)) for x in (pa, pb, po))
        pa, pb = pa.astype(np.int64), pb.astype(np.int64)
        out[kind] = (pa, pb, po, overlap_ranks(pa, po))
    if "bbox" in kinds_needed:
        # DontCare: intersection over the detection's own area, max over the frame's regions
        dc = np.flatnonzero(gt.name == P.DONTCARE)
        dd, dg = frame_pairs(dt.frame[d], gt.frame[dc], gt.num_frames)
        dc_ov = iou_2d_pairs(d2d[dd], gt.bbox[dc][dg], criterion="a")
        best = np.zeros(len(d))
        np.maximum.at(best, dd, dc_ov)
        out["dc_overlap"] = best
    return out


def _precision_curve(tp, fp, sim) -> tuple[np.ndarray, np.ndarray]:
    """[T] counts -> interpolated precision and orientation similarity, [41] each."""
    prec = np.zeros(P.NUM_SAMPLE_PTS)
    aos = np.zeros(P.NUM_SAMPLE_PTS)
    n = min(len(tp), P.NUM_SAMPLE_PTS)
    den = (tp + fp)[:n].astype(np.float64)
    # tp + fp == 0 cannot happen on sane data (the threshold is a detection's score); the devkit
    # would divide by zero there, we record precision 0
    np.divide(tp[:n], den, out=prec[:n], where=den > 0)
    np.divide(sim[:n], den, out=aos[:n], where=den > 0)
    return interpolate(prec), interpolate(aos)


def evaluate_detailed(gt_annos: Sequence[ObjectLabels], dt_annos: Sequence[ObjectLabels],
                      classes: Iterable[str] = ("Car",), iou_thresholds: Iterable[float] = (0.3, 0.5),
                      metrics: Iterable[str] = P.METRICS, kinds: Iterable[str] = P.KINDS,
                      trained_classes: Iterable[str] | None = None) -> EvalResult:
    """Evaluate detections against labels with the KITTI devkit protocol.

    Args:
        gt_annos: one `ObjectLabels` per frame (the label files, DontCare lines included).
        dt_annos: one `ObjectLabels` per frame, same order (score in `.score`); an empty one
            for a frame without detections.
        classes: class names to report (matched case-insensitively, as the devkit does).
        iou_thresholds: overlap thresholds; a match needs overlap > threshold.
        metrics: any of "R11", "R40".
        kinds: any of "bbox" (2D IoU), "bev" (rotated BEV IoU), "3d", "aos".
        trained_classes: classes the detector was trained for; others are reported as
            "not trained". None: every class in `classes`.

    Returns:
        `EvalResult` (see its attributes and the module docstring).

    Raises:
        ValueError: frame counts differ, or an unknown metric or kind.
    """
    if len(gt_annos) != len(dt_annos):
        raise ValueError(f"{len(gt_annos)} ground-truth frames but {len(dt_annos)} detection frames")
    classes, metrics, kinds = list(classes), list(metrics), list(kinds)
    thresholds = [float(t) for t in iou_thresholds]
    bad = [m for m in metrics if m not in P.METRICS] + [k for k in kinds if k not in P.KINDS]
    if bad:
        raise ValueError(f"unknown metric or kind {bad}; metrics: {P.METRICS}, kinds: {P.KINDS}")
    if not thresholds:
        raise ValueError("need at least one IoU threshold")
    trained = None if trained_classes is None else {c.lower() for c in trained_classes}
    gt = FrameSet.from_labels(list(gt_annos))
    dt = FrameSet.from_labels(list(dt_annos))
    compute_aos = not bool(np.any(dt.alpha == P.INVALID_ALPHA))
    match_kinds = [k for k in ("bbox", "bev", "3d") if k in kinds or (k == "bbox" and "aos" in kinds)]
    result = EvalResult(ap={}, curves={}, num_gt={}, status={}, notes=[], num_frames=len(gt_annos))
    if "aos" in kinds and not compute_aos:
        result.notes.append("AOS not computed: some detections have alpha = -10 (devkit rule)")

    for cls_name in classes:
        cls = cls_name.lower()
        num_gt = []
        for diff in range(3):
            flags = P.gt_flags(gt.name, gt.truncated, gt.occluded, gt.height, cls, diff)
            num_gt.append(int((flags == 0).sum()))
        result.num_gt[cls_name] = num_gt
        if trained is not None and cls not in trained:
            result.status[cls_name] = NOT_TRAINED
            result.ap[cls_name] = None
            result.notes.append(f"{cls_name}: {NOT_TRAINED}")
            continue
        if sum(num_gt) == 0:
            result.status[cls_name] = NO_GROUND_TRUTH
            result.ap[cls_name] = None
            result.notes.append(f"{cls_name}: {NO_GROUND_TRUTH} (no valid object at any difficulty)")
            continue
        result.status[cls_name] = EVALUATED
        for diff, n in enumerate(num_gt):
            if n == 0:
                result.notes.append(f"{cls_name} {P.DIFFICULTIES[diff]}: no valid object, AP not defined "
                                    f"(reported as null; the devkit would print 0)")
        pairs = _class_pairs(gt, dt, cls, set(match_kinds), min(thresholds))
        g, d = pairs["g"], pairs["d"]
        gt_frame = gt.frame[g]
        d_score, d_alpha = dt.score[d], dt.alpha[d]
        cls_ap = {}
        cls_curves = {}
        for thr in thresholds:
            key = P.iou_key(thr)
            prec = {k: np.zeros((3, P.NUM_SAMPLE_PTS)) for k in kinds}
            recall = {k: [[], [], []] for k in kinds}
            for diff in range(3):
                gflag = P.gt_flags(gt.name[g], gt.truncated[g], gt.occluded[g], gt.height[g], cls, diff)
                dflag = P.det_flags(dt.name[d], dt.height[d], cls, diff)
                for kind in match_kinds:
                    ia, ib, ov, rank = pairs[kind]
                    m = (ov > thr) & (dflag[ib] != -1)
                    pg, pd, pr = ia[m], ib[m], rank[m]
                    v = first_pass_scores(pg, pd, gflag, dflag, d_score, gt_frame)
                    score_thr = get_thresholds(v, num_gt[diff])
                    dc_hit = (pairs["dc_overlap"] > thr) if kind == "bbox" else np.zeros(len(d), bool)
                    st = second_pass(pg, pd, pr, gflag, dflag, d_score, gt.alpha[g], d_alpha, gt_frame,
                                     score_thr, dc_hit)
                    p_curve, a_curve = _precision_curve(st.tp, st.fp, st.similarity)
                    rec = np.zeros(len(st.tp))
                    np.divide(st.tp, st.tp + st.fn, out=rec, where=(st.tp + st.fn) > 0)
                    if kind in prec:
                        prec[kind][diff] = p_curve
                        recall[kind][diff] = rec.tolist()
                    if kind == "bbox" and "aos" in prec:
                        prec["aos"][diff] = a_curve
                        recall["aos"][diff] = rec.tolist()
            cls_ap[key] = {}
            for metric in metrics:
                entry = {}
                for kind in kinds:
                    if kind == "aos" and not compute_aos:
                        entry[kind] = None
                        continue
                    ap = average_precision(prec[kind], metric)
                    entry[kind] = [float(ap[i]) if num_gt[i] > 0 else None for i in range(3)]
                cls_ap[key][metric] = entry
            cls_curves[key] = {kind: ({"precision": prec[kind].tolist(), "recall": recall[kind]}
                                      if kind != "aos" or compute_aos else None) for kind in kinds}
        result.ap[cls_name] = cls_ap
        result.curves[cls_name] = cls_curves
    for note in result.notes:
        log.info("%s", note)
    return result


def evaluate(gt_annos: Sequence[ObjectLabels], dt_annos: Sequence[ObjectLabels],
             classes: Iterable[str] = ("Car",), iou_thresholds: Iterable[float] = (0.3, 0.5),
             metrics: Iterable[str] = P.METRICS, kinds: Iterable[str] = P.KINDS,
             trained_classes: Iterable[str] | None = None) -> dict:
    """AP in percent, `{CLASS: {IOU: {METRIC: {KIND: [E, M, H]}}}}`; see `evaluate_detailed`."""
    return evaluate_detailed(gt_annos, dt_annos, classes, iou_thresholds, metrics, kinds, trained_classes).ap


# --------------------------------------------------------------------------- files

def _result_folder(result_dir: Path) -> Path:
    """The folder holding NNNNNN.txt results: `result_dir` or the devkit's `result_dir/data`."""
    if not result_dir.is_dir():
        raise MissingDataError(f"result folder not found: {result_dir}")
    if not any(result_dir.glob("*.txt")) and (result_dir / "data").is_dir():
        return result_dir / "data"
    return result_dir


def load_annotations(label_dir: str | Path, result_dir: str | Path, frame_ids: Sequence[str] | None = None
                     ) -> tuple[list[ObjectLabels], list[ObjectLabels], list[str], int]:
    """Read label and result files for a list of frames.

    Args:
        label_dir: folder of KITTI label files (`label_2`).
        result_dir: folder of result files (or the devkit layout `result_dir/data/`). A frame
            without a result file has no detections; empty files are fine.
        frame_ids: frames to evaluate; None = every label file in `label_dir`.

    Returns:
        gt_annos, dt_annos, frame_ids, number of frames that had a result file.

    Raises:
        MissingDataError: a folder or a label file is missing, or no frame has a result file.
        LabelFormatError: a malformed line (names the file and line).
    """
    label_dir, result_dir = Path(label_dir), Path(result_dir)
    if not label_dir.is_dir():
        raise MissingDataError(f"label folder not found: {label_dir}")
    res = _result_folder(result_dir)
    if frame_ids is None:
        frame_ids = sorted(p.stem for p in label_dir.glob("*.txt"))
        if not frame_ids:
            raise MissingDataError(f"no label files (*.txt) in {label_dir}")
    frame_ids = [validate_frame_id(f) for f in frame_ids]
    gts, dts, found = [], [], 0
    for fid in frame_ids:
        gts.append(read_labels(label_dir / f"{fid}.txt", allow_score=False))
        rp = res / f"{fid}.txt"
        if rp.is_file():
            found += 1
            dts.append(read_labels(rp, allow_score=True))  # names the file when it is not text
        else:
            dts.append(ObjectLabels.empty())
    if found == 0:
        raise MissingDataError(
            f"no result file in {res} matches any of the {len(frame_ids)} frames "
            f"(expected files like {res / (frame_ids[0] + '.txt')})" if frame_ids else f"no frames to evaluate in {res}")
    return gts, dts, frame_ids, found


def classes_in_detections(dt_annos: Sequence[ObjectLabels]) -> set:
    """Lower-case class names that occur at least once in the detections."""
    names = [np.asarray(d.type).astype(str) for d in dt_annos if len(d)]
    return set(np.char.lower(np.concatenate(names)).tolist()) if names else set()


def run_evaluation(label_dir: str | Path, result_dir: str | Path, split: str | Path | None = None,
                   classes: Iterable[str] = ("Car",), iou_thresholds: Iterable[float] = (0.3, 0.5),
                   metrics: Iterable[str] = P.METRICS, kinds: Iterable[str] = P.KINDS,
                   trained_classes: Iterable[str] | None = None) -> EvalResult:
    """Evaluate KITTI result files against label files (what `tools/evaluate.py` runs).

    Args:
        label_dir: `label_2` folder.
        result_dir: folder of NNNNNN.txt result files (16 fields; a 15-field line counts as score 1).
        split: split file (one frame id per line); None = every label file.
        classes, iou_thresholds, metrics, kinds: as in `evaluate_detailed`.
        trained_classes: classes the detector was trained for; None = the classes that occur
            in the result files (a requested class never detected is reported "not trained").

    Returns:
        `EvalResult` with a note on how many frames had result files.

    Raises:
        MissingDataError: missing folder, split or label file; no frame has a result file.
        LabelFormatError: malformed line, naming file and line.
    """
    from wspct3d_tf.data.dataset import read_split

    frame_ids = read_split(split) if split is not None else None
    gts, dts, ids, found = load_annotations(label_dir, result_dir, frame_ids)
    if trained_classes is None:
        trained_classes = classes_in_detections(dts)
    res = evaluate_detailed(gts, dts, classes, iou_thresholds, metrics, kinds, trained_classes)
    if found < len(ids):
        res.notes.insert(0, f"{len(ids) - found} of {len(ids)} frames have no result file "
                            f"(counted as frames without detections)")
    return res

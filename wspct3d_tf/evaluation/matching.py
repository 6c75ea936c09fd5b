"""The devkit's greedy ground-truth / detection matching, vectorised over all frames at once.

The devkit (`computeStatistics`) walks each frame's ground truth in file order; each object takes
one still-unassigned candidate detection (overlap > threshold):

- pass 1 (`compute_fp = false`, for the score thresholds): the candidate with the highest score;
- pass 2 (`compute_fp = true`, once per threshold, detections below it removed): the valid
  candidate with the largest overlap, or, when there is none, the first ignored one.

Ties go to the detection that comes first in the file. Order matters only where two objects of a
frame compete for one detection, so this module works on the sparse list of candidate pairs of
all frames together. Objects whose candidates nobody else wants are matched in one vectorised
step for all thresholds (their choice at threshold t is the best-ranked candidate scoring >= t:
one sorted search per object and threshold). Competing objects are resolved in rounds (round r
takes the r-th competing object of every frame) with the thresholds as a second axis. No Python
loop over frames or pairs; the rounds loop runs as often as the most crowded frame has
competing objects.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class FrameSet:
    """Boxes of many frames as one struct of arrays, sorted by frame (file order inside a frame).

    Attributes:
        frame: [N] int64 frame index.
        name: [N] lower-case class names.
        truncated: [N] float64.
        occluded: [N] int64.
        alpha: [N] float64.
        bbox: [N, 4] float64 image boxes x1, y1, x2, y2.
        boxes3d: [N, 7] float64 (x, y, z, h, w, l, ry).
        score: [N] float64.
        num_frames: number of frames (frames may hold no boxes).
    """

    frame: np.ndarray
    name: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    alpha: np.ndarray
    bbox: np.ndarray
    boxes3d: np.ndarray
    score: np.ndarray
    num_frames: int

    @classmethod
    def from_labels(cls, annos: list) -> "FrameSet":
        """Concatenate per-frame `ObjectLabels` (one per frame, in frame order)."""
        counts = np.array([len(a) for a in annos], np.int64)
        frame = np.repeat(np.arange(len(annos)), counts)

        def cat(field, shape):
            parts = [np.asarray(getattr(a, field), np.float64).reshape((-1,) + shape) for a in annos]
            return np.concatenate(parts) if parts else np.zeros((0,) + shape)

        names = [np.asarray(a.type).astype(str) for a in annos]
        name = np.char.lower(np.concatenate(names)) if names else np.zeros((0,), "<U16")
        boxes3d = np.concatenate([cat("location", (3,)), cat("dimensions", (3,)), cat("rotation_y", ())[:, None]], 1)
        return cls(frame=frame, name=name, truncated=cat("truncated", ()),
                   occluded=cat("occluded", ()).astype(np.int64), alpha=cat("alpha", ()),
                   bbox=cat("bbox", (4,)), boxes3d=boxes3d, score=cat("score", ()), num_frames=len(annos))

    def __len__(self) -> int:
        return len(self.frame)

    def subset(self, index: np.ndarray) -> "FrameSet":
        kw = {f.name: getattr(self, f.name)[index] for f in dataclasses.fields(self) if f.name != "num_frames"}
        return FrameSet(num_frames=self.num_frames, **kw)

    @property
    def height(self) -> np.ndarray:
        """[N] 2D box height y2 - y1."""
        return self.bbox[:, 3] - self.bbox[:, 1]


def frame_pairs(frame_a: np.ndarray, frame_b: np.ndarray, num_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Every (a, b) pair of items of the same frame.

    Args:
        frame_a: [A] sorted frame index of each a.
        frame_b: [B] sorted frame index of each b.
        num_frames: number of frames.

    Returns:
        ia, ib: [P] int64 indices, sorted by a then b.
    """
    b_count = np.bincount(frame_b, minlength=num_frames)          # [F]
    b_start = np.cumsum(b_count) - b_count                        # [F]
    per_a = b_count[frame_a]                                      # [A]
    total = int(per_a.sum())
    ia = np.repeat(np.arange(len(frame_a)), per_a)                # [P]
    offset = np.arange(total) - np.repeat(np.cumsum(per_a) - per_a, per_a)
    ib = b_start[frame_a][ia] + offset
    return ia, ib


def _segments(sorted_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and length of each run of equal values in a sorted [P] array."""
    if len(sorted_ids) == 0:
        return np.zeros((0,), np.int64), np.zeros((0,), np.int64)
    start = np.flatnonzero(np.r_[True, sorted_ids[1:] != sorted_ids[:-1]])
    length = np.diff(np.r_[start, len(sorted_ids)])
    return start, length


def _ranges(start: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Concatenation of arange(start[i], start[i] + length[i])."""
    total = int(length.sum())
    return np.repeat(start - (np.cumsum(length) - length), length) + np.arange(total)


def greedy_assign(pair_gt: np.ndarray, pair_det: np.ndarray, key: np.ndarray, pair_score: np.ndarray,
                  thresholds: np.ndarray | None, gt_frame: np.ndarray, num_det: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Sequential greedy assignment (each object in order takes its best free candidate).

    At threshold t a pair is available when its detection's score >= thresholds[t] and no earlier
    object of the frame took that detection.

    Args:
        pair_gt: [P] object index of each candidate pair, sorted ascending (objects in file order).
        pair_det: [P] detection index; within an object's pairs, in file order.
        key: [P] preference (higher wins; ties: the earlier pair).
        pair_score: [P] score of the pair's detection.
        thresholds: [T] score thresholds, or None for one pass without a threshold (T = 1).
        gt_frame: [G] frame of each object (objects of one frame are consecutive).
        num_det: number of detections (range of pair_det).

    Returns:
        seg_gt: [S] the objects that have at least one pair.
        chosen: [S, T] chosen pair index, -1 where the object took nothing.
    """
    t = 1 if thresholds is None else len(thresholds)
    seg_start, seg_len = _segments(pair_gt)
    seg_gt = pair_gt[seg_start]
    chosen = np.full((len(seg_start), t), -1, np.int64)
    if len(pair_gt) == 0 or t == 0:
        return seg_gt, chosen
    # objects that compete for a detection with another object must go in file order
    shared = np.bincount(pair_det, minlength=num_det)[pair_det] > 1         # [P]
    competing = np.logical_or.reduceat(shared, seg_start)                   # [S]
    alone = np.flatnonzero(~competing)
    if len(alone):
        chosen[alone] = _assign_alone(seg_start[alone], seg_len[alone], key, pair_score, thresholds)
    rivals = np.flatnonzero(competing)
    if len(rivals):
        chosen[rivals] = _assign_in_rounds(seg_start[rivals], seg_len[rivals], gt_frame[seg_gt[rivals]],
                                           pair_det, key, pair_score, thresholds, num_det)
    return seg_gt, chosen


def _assign_alone(start: np.ndarray, length: np.ndarray, key: np.ndarray, score: np.ndarray,
                  thresholds: np.ndarray | None) -> np.ndarray:
    """Objects whose candidates nobody else wants: at threshold t each takes its best-key pair
    among those with score >= t, found by one sorted search per (object, threshold).

    Returns:
        [S, T] chosen pair index or -1.
    """
    s = len(start)
    pidx = _ranges(start, length)                                           # [p]
    sid = np.repeat(np.arange(s), length)                                   # [p] local object id
    order = np.lexsort((pidx, -key[pidx], sid))                             # best key first per object
    pidx_sorted = pidx[order]
    first = np.cumsum(length) - length                                      # [S] local starts
    if thresholds is None:
        return pidx_sorted[first][:, None]
    # the first pair in key order with score >= thr is the first where the running max of the
    # scores reaches thr; dense ranks of scores and thresholds make that an integer search
    values, inverse = np.unique(np.r_[score[pidx_sorted], thresholds], return_inverse=True)
    r = len(values)
    rank = inverse[:len(pidx)].astype(np.int64)                             # [p]
    rank_thr = inverse[len(pidx):].astype(np.int64)                         # [T]
    running = np.maximum.accumulate(sid * r + rank)                         # [p] resets per object
    query = np.arange(s)[:, None] * r + rank_thr[None, :]                   # [S, T]
    pos = np.searchsorted(running, query, side="left")                      # [S, T]
    ok = pos < (first + length)[:, None]
    return np.where(ok, pidx_sorted[np.minimum(pos, len(pidx) - 1)], -1)


def _assign_in_rounds(start: np.ndarray, length: np.ndarray, frame: np.ndarray, pair_det: np.ndarray,
                      key: np.ndarray, score: np.ndarray, thresholds: np.ndarray | None,
                      num_det: int) -> np.ndarray:
    """Competing objects: round r resolves the r-th competing object of every frame at once.

    Args:
        start, length: [S] pair ranges of the objects, in file order.
        frame: [S] their frames.

    Returns:
        [S, T] chosen pair index or -1.
    """
    s = len(start)
    t = 1 if thresholds is None else len(thresholds)
    first_of_frame = np.r_[True, frame[1:] != frame[:-1]]
    idx = np.arange(s)
    rnd = idx - np.maximum.accumulate(np.where(first_of_frame, idx, 0))     # [S] rank within frame
    assigned = np.zeros((num_det, t), bool)
    chosen = np.full((s, t), -1, np.int64)
    keyf = key.astype(np.float64)
    for r in range(int(rnd.max()) + 1):
        segs = np.flatnonzero(rnd == r)
        lens = length[segs]
        pidx = _ranges(start[segs], lens)                                   # [p_r]
        loc = np.cumsum(lens) - lens                                        # [s_r] local starts
        av = ~assigned[pair_det[pidx]]                                      # [p_r, T]
        if thresholds is not None:
            av &= score[pidx][:, None] >= thresholds[None, :]
        k = np.where(av, keyf[pidx][:, None], -np.inf)
        best = np.maximum.reduceat(k, loc, axis=0)                          # [s_r, T]
        hit = av & (k == np.repeat(best, lens, axis=0))
        pos = np.where(hit, np.arange(len(pidx))[:, None], len(pidx))
        firsthit = np.minimum.reduceat(pos, loc, axis=0)                    # [s_r, T]
        ok = firsthit < len(pidx)
        pick = np.where(ok, pidx[np.minimum(firsthit, len(pidx) - 1)], -1)
        chosen[segs] = pick
        rows, cols = np.nonzero(ok)
        assigned[pair_det[pick[rows, cols]], cols] = True
    return chosen


@dataclasses.dataclass
class Statistics:
    """Counts per threshold, summed over frames (the devkit's `tPrData` totals).

    Attributes:
        thresholds: [T] score thresholds.
        tp, fp, fn: [T] int64.
        similarity: [T] float64 sum of (1 + cos(delta alpha)) / 2 over true positives.
    """

    thresholds: np.ndarray
    tp: np.ndarray
    fp: np.ndarray
    fn: np.ndarray
    similarity: np.ndarray


def first_pass_scores(pair_gt, pair_det, gt_flag, det_flag, det_score, gt_frame) -> np.ndarray:
    """Pass 1: scores of the true positives when each object takes its highest-scoring candidate.

    Args:
        pair_gt, pair_det: [P] candidate pairs (overlap > threshold; detections taking part).
        gt_flag: [G] 0 valid / 1 ignored.
        det_flag: [D] 0 valid / 1 ignored.
        det_score: [D].
        gt_frame: [G].

    Returns:
        [K] scores of the matches of valid objects with valid detections.
    """
    seg_gt, chosen = greedy_assign(pair_gt, pair_det, det_score[pair_det], det_score[pair_det], None, gt_frame,
                                   len(det_flag))
    c = chosen[:, 0]
    m = c >= 0
    d = pair_det[c[m]]
    tp = (gt_flag[seg_gt[m]] == 0) & (det_flag[d] == 0)
    return det_score[d[tp]]


def second_pass(pair_gt, pair_det, overlap_rank, gt_flag, det_flag, det_score, gt_alpha, det_alpha,
                gt_frame, thresholds, det_dontcare) -> Statistics:
    """Pass 2 at every threshold: TP, FP, FN and orientation similarity.

    Args:
        pair_gt, pair_det: [P] candidate pairs (overlap > threshold; detections taking part).
        overlap_rank: [P] rank of the pair among its object's pairs by decreasing overlap
            (ties: file order), 0 = largest.
        gt_flag: [G] 0 valid / 1 ignored.   det_flag: [D] 0 valid / 1 ignored / -1 not taking part.
        det_score: [D].   gt_alpha: [G].   det_alpha: [D].   gt_frame: [G].
        thresholds: [T] score thresholds.
        det_dontcare: [D] bool, the detection overlaps a DontCare region beyond the threshold.

    Returns:
        `Statistics` over all frames.
    """
    thresholds = np.asarray(thresholds, np.float64)
    p = len(pair_gt)
    big = float(p + 1)
    # valid candidates by overlap, before any ignored one (then the first ignored in file order)
    valid_pair = det_flag[pair_det] == 0
    key = np.where(valid_pair, 2 * big - overlap_rank, big - np.arange(p))
    seg_gt, chosen = greedy_assign(pair_gt, pair_det, key, det_score[pair_det], thresholds, gt_frame,
                                   len(det_flag))
    took = chosen >= 0                                                       # [S, T]
    cd = pair_det[np.where(took, chosen, 0)]                                 # [S, T] chosen detection
    g_valid = (gt_flag[seg_gt] == 0)[:, None]
    d_valid = took & (det_flag[cd] == 0)
    is_tp = g_valid & d_valid
    tp = is_tp.sum(0)
    n_valid_gt = int((gt_flag == 0).sum())
    fn = n_valid_gt - (g_valid & took).sum(0)
    sim_each = (1.0 + np.cos(gt_alpha[seg_gt][:, None] - det_alpha[cd])) / 2.0
    similarity = np.where(is_tp, sim_each, 0.0).sum(0)
    # FP: valid detections above the threshold, not assigned, not swallowed by DontCare
    vd = det_flag == 0
    above = np.sort(det_score[vd])
    n_above = len(above) - np.searchsorted(above, thresholds, side="left")    # score >= thr
    dc_scores = np.sort(det_score[vd & det_dontcare])
    n_dc = len(dc_scores) - np.searchsorted(dc_scores, thresholds, side="left")
    assigned_valid = d_valid.sum(0)
    assigned_dc = (d_valid & det_dontcare[cd]).sum(0)
    fp = n_above - assigned_valid - (n_dc - assigned_dc)
    return Statistics(thresholds, tp.astype(np.int64), fp.astype(np.int64), fn.astype(np.int64), similarity)


def overlap_ranks(pair_gt: np.ndarray, overlap: np.ndarray) -> np.ndarray:
    """[P] rank of each pair among its object's pairs by decreasing overlap, ties by position."""
    p = len(pair_gt)
    order = np.lexsort((np.arange(p), -overlap, pair_gt))                    # [P]
    seg_start, seg_len = _segments(pair_gt[order])
    within = np.arange(p) - np.repeat(seg_start, seg_len)
    rank = np.empty(p, np.int64)
    rank[order] = within
    return rank

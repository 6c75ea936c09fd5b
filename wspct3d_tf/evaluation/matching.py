"""The devkit's greedy ground-truth / detection matching, vectorised over all frames at once.

The devkit (`computeStatistics`) walks each frame's ground truth in file order; each object takes
one still-unassigned candidate detection (overlap > threshold):

- pass 1 (`compute_fp = false`, for the score thresholds): the candidate with the highest score;
- pass 2 (`compute_fp = true`, once per threshold, detections below it removed): the valid
  candidate with the largest overlap, or, when there is none, the first ignored one.

Ties go to the detection that comes first in the file. Order matters only where two objects of a
frame compete for one detection, so this module works on the sparse list of candidate pairs of
all frames together: objects whose candidates nobody else wants are matched in one vectorised
step; competing objects are resolved in rounds (round r takes the r-th competing object of every
frame), and pass 2 carries all thresholds as a second axis. No Python loop over frames or pairs.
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


def greedy_assign(pair_gt: np.ndarray, pair_det: np.ndarray, key: np.ndarray, available: np.ndarray,
                  gt_frame: np.ndarray, num_det: int) -> tuple[np.ndarray, np.ndarray]:
    """Sequential greedy assignment (each object in order takes its best free candidate).

    Args:
        pair_gt: [P] object index of each candidate pair, sorted ascending (objects in file order).
        pair_det: [P] detection index; within an object's pairs, in file order.
        key: [P] preference (higher wins; ties: the earlier pair).
        available: [P, T] whether the pair may be used at each of T thresholds.
        gt_frame: [G] frame of each object (objects of one frame are consecutive).
        num_det: number of detections (range of pair_det).

    Returns:
        seg_gt: [S] the objects that have at least one pair.
        chosen: [S, T] chosen pair index, -1 where the object took nothing.
    """
    p, t = available.shape
    seg_start, seg_len = _segments(pair_gt)
    seg_gt = pair_gt[seg_start]
    chosen = np.full((len(seg_start), t), -1, np.int64)
    if p == 0:
        return seg_gt, chosen
    # objects that compete for a detection with another object must go in file order
    shared = np.bincount(pair_det, minlength=num_det)[pair_det] > 1         # [P]
    competing = np.logical_or.reduceat(shared, seg_start)                   # [S]
    fr = gt_frame[seg_gt]
    c = competing.astype(np.int64)
    before = np.cumsum(c) - c                                               # competing objects before
    first_of_frame = np.r_[True, fr[1:] != fr[:-1]]
    base = np.maximum.accumulate(np.where(first_of_frame, before, 0))
    rnd = np.where(competing, before - base, 0)                             # [S] round of each object
    assigned = np.zeros((num_det, t), bool)
    keyf = key.astype(np.float64)
    for r in range(int(rnd.max()) + 1):
        segs = np.flatnonzero(rnd == r)
        lens = seg_len[segs]
        pidx = _ranges(seg_start[segs], lens)                               # [p_r]
        loc = np.cumsum(lens) - lens                                        # [s_r] local starts
        av = available[pidx] & ~assigned[pair_det[pidx]]                    # [p_r, T]
        k = np.where(av, keyf[pidx][:, None], -np.inf)
        best = np.maximum.reduceat(k, loc, axis=0)                          # [s_r, T]
        hit = av & (k == np.repeat(best, lens, axis=0))
        pos = np.where(hit, np.arange(len(pidx))[:, None], len(pidx))
        first = np.minimum.reduceat(pos, loc, axis=0)                       # [s_r, T]
        ok = first < len(pidx)
        pick = np.where(ok, pidx[np.minimum(first, len(pidx) - 1)], -1)
        chosen[segs] = pick
        rows, cols = np.nonzero(ok)
        assigned[pair_det[pick[rows, cols]], cols] = True
    return seg_gt, chosen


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
    avail = np.ones((len(pair_gt), 1), bool)
    seg_gt, chosen = greedy_assign(pair_gt, pair_det, det_score[pair_det], avail, gt_frame, len(det_flag))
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
    t = len(thresholds)
    p = len(pair_gt)
    big = float(p + 1)
    # valid candidates by overlap, before any ignored one (then the first ignored in file order)
    valid_pair = det_flag[pair_det] == 0
    key = np.where(valid_pair, 2 * big - overlap_rank, big - np.arange(p))
    avail = det_score[pair_det][:, None] >= thresholds[None, :]              # [P, T]
    seg_gt, chosen = greedy_assign(pair_gt, pair_det, key, avail, gt_frame, len(det_flag))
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

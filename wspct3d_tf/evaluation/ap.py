"""Score thresholds, interpolated precision and AP (R11, R40), as the KITTI devkit computes them.

The devkit does not sweep every score. From the scores of the true positives of a first,
score-greedy matching pass it picks (`getThresholds`) at most 41 scores whose recall lies
closest to 0, 1/40, 2/40, ...; precision is then measured at those scores only, stored at
positions 0, 1, 2, ... of a 41-slot array (slots past the number of thresholds stay 0),
interpolated as the max over later slots, and averaged over slots 0, 4, ..., 40 (R11) or
1, ..., 40 (R40). With fewer than 41 valid objects every true positive gets its own slot, so
even a perfect detector scores below 100: n objects give R40 = (n - 1) / 40 and
R11 = (1 + floor((n - 1) / 4)) / 11 (e.g. 3 objects: 5.00 and 9.09).
"""

from __future__ import annotations

import numpy as np

from wspct3d_tf.evaluation.protocol import NUM_SAMPLE_PTS, R11_POSITIONS, R40_POSITIONS


def get_thresholds(scores, num_gt: int, num_sample_pts: int = NUM_SAMPLE_PTS) -> np.ndarray:
    """The devkit's `getThresholds`, with its floating-point arithmetic.

    Args:
        scores: [K] scores of the first pass's true positives (any order).
        num_gt: number of valid ground-truth objects (recall denominator).
        num_sample_pts: recall positions (41).

    Returns:
        [T] float64 thresholds, T <= num_sample_pts, in decreasing order.
    """
    v = np.sort(np.asarray(scores, np.float64))[::-1]   # [K] descending
    n = len(v)
    if n == 0 or num_gt <= 0:
        return np.zeros((0,), np.float64)
    i = np.arange(n)
    l_recall = (i + 1) / float(num_gt)
    r_recall = np.where(i < n - 1, (i + 2) / float(num_gt), l_recall)
    not_last = i < n - 1
    step = 1.0 / (num_sample_pts - 1.0)
    current = 0.0
    out = []
    start = 0
    while start < n and len(out) < num_sample_pts:
        # a score is skipped while the next one's recall lies closer to the current step
        skip = ((r_recall[start:] - current) < (current - l_recall[start:])) & not_last[start:]
        j = start + int(np.argmin(skip))   # first not skipped (the last score never is)
        out.append(v[j])
        current += step
        start = j + 1
    return np.asarray(out, np.float64)


def interpolate(values: np.ndarray) -> np.ndarray:
    """[..., S] -> [..., S] max over this and every later slot (the devkit's filter)."""
    return np.maximum.accumulate(np.asarray(values)[..., ::-1], axis=-1)[..., ::-1]


def average_precision(precision: np.ndarray, metric: str) -> np.ndarray:
    """AP in percent from interpolated precision slots [..., 41].

    Args:
        precision: [..., NUM_SAMPLE_PTS] interpolated precision (or orientation similarity).
        metric: "R11" (slots 0, 4, ..., 40) or "R40" (slots 1..40).

    Returns:
        [...] float64 AP in percent.
    """
    p = np.asarray(precision, np.float64)
    if metric == "R11":
        return p[..., list(R11_POSITIONS)].sum(-1) / len(R11_POSITIONS) * 100.0
    if metric == "R40":
        return p[..., list(R40_POSITIONS)].sum(-1) / len(R40_POSITIONS) * 100.0
    raise ValueError(f"metric must be 'R11' or 'R40', got {metric!r}")

"""Angle bins shared by teacher, student and distillation.

Viewpoint / rotation distributions have `n` bins over [-pi, pi) in steps of
2 pi / n (16 bins: steps of pi / 8, VS3D). Bin k is centred at -pi + k * 2 pi / n.

The teacher's viewpoint is KITTI's observation angle alpha (the "local" angle);
`rotation_y = local + pi/2 - atan2(z, x)` (DESIGN.md 4.1), i.e. alpha + atan2(x, z).
"""

from __future__ import annotations

import numpy as np


def bin_centers(n: int = 16) -> np.ndarray:
    """[n] bin centres in [-pi, pi)."""
    return -np.pi + np.arange(n) * (2 * np.pi / n)


def circular_mean(probs: np.ndarray, n: int | None = None) -> np.ndarray:
    """[..., n] bin probabilities -> [...] angle atan2(sum p sin b, sum p cos b)."""
    probs = np.asarray(probs, dtype=np.float64)
    b = bin_centers(n or probs.shape[-1])
    return np.arctan2((probs * np.sin(b)).sum(-1), (probs * np.cos(b)).sum(-1))


def soft_bin_target(angle: np.ndarray, n: int = 16, variance: float = 0.1) -> np.ndarray:
    """Gaussian soft target `exp(-d^2 / (2 variance))` over the circular bin distance, normalised
    (ours; VS3D's rot_to_prob is `exp(-d^2 / variance)`: training.losses.soft_bin_target(form="vs3d")).

    Args:
        angle: [...] angles in radians.
        n: number of bins.
        variance: Gaussian variance in rad^2 (0.1).

    Returns:
        [..., n] float64 rows summing to 1.
    """
    a = np.asarray(angle, dtype=np.float64)[..., None]
    d = np.angle(np.exp(1j * (a - bin_centers(n))))  # circular distance in (-pi, pi]
    w = np.exp(-(d ** 2) / (2 * variance))
    return w / w.sum(-1, keepdims=True)


def local_to_rotation_y(local, x, z) -> np.ndarray:
    """Observation angle (alpha) + camera-frame position -> rotation_y, wrapped to [-pi, pi)."""
    ry = np.asarray(local) + np.pi / 2 - np.arctan2(z, x)
    return (ry + np.pi) % (2 * np.pi) - np.pi


def rotation_y_to_local(rotation_y, x, z) -> np.ndarray:
    """Inverse of `local_to_rotation_y` (KITTI's alpha), wrapped to [-pi, pi)."""
    a = np.asarray(rotation_y) - np.pi / 2 + np.arctan2(z, x)
    return (a + np.pi) % (2 * np.pi) - np.pi

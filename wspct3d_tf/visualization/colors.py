"""Colours shared by every picture (RGB tuples, 0..255) and a height colour map."""

from __future__ import annotations

import cv2
import numpy as np

GT = (60, 220, 60)            # ground-truth boxes
PREDICTION = (240, 60, 60)    # detections
PROPOSAL = (250, 210, 40)     # proposals / anchors
DONTCARE = (150, 150, 150)    # KITTI DontCare regions
TEXT = (255, 255, 255)
BEV_BACKGROUND = (12, 12, 16)
BEV_GRID = (48, 48, 56)

CLASS_COLORS = {
    "Car": (60, 220, 60),
    "Van": (40, 200, 200),
    "Truck": (40, 140, 230),
    "Pedestrian": (230, 80, 230),
    "Person_sitting": (200, 100, 200),
    "Cyclist": (250, 150, 40),
    "Tram": (120, 120, 230),
    "Misc": (190, 190, 120),
    "DontCare": DONTCARE,
}


def class_color(name: str) -> tuple[int, int, int]:
    """Colour of a KITTI class (grey for unknown names)."""
    return CLASS_COLORS.get(str(name), DONTCARE)


def height_colors(values: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """[N] values -> [N, 3] uint8 RGB on the turbo colour map (vmin blue .. vmax red)."""
    v = np.clip((np.asarray(values, np.float64) - vmin) / max(vmax - vmin, 1e-9), 0.0, 1.0)
    idx = np.round(v * 255).astype(np.uint8)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[:, None], cv2.COLORMAP_TURBO)[:, 0, ::-1]  # [256, 3]
    return lut[idx]

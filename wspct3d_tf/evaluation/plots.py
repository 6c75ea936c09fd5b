"""Precision-recall curves as PNG, drawn with OpenCV (headless; no matplotlib).

Like the devkit's plots: x = recall position i / 40, y = interpolated precision (or orientation
similarity for AOS) at that position; one curve per difficulty.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from wspct3d_tf.evaluation.kitti_eval import EvalResult

_COLORS = {"easy": (46, 160, 44), "moderate": (31, 119, 180), "hard": (214, 39, 40)}  # RGB
_SIZE = (480, 640)        # image h, w in px
_MARGIN = (40, 60, 50, 20)  # top, left, bottom, right


def draw_pr_curve(precision: np.ndarray, title: str) -> np.ndarray:
    """[3, 41] curves (easy, moderate, hard) -> [H, W, 3] uint8 RGB plot."""
    import cv2

    h, w = _SIZE
    top, left, bottom, right = _MARGIN
    img = np.full((h, w, 3), 255, np.uint8)
    pw, ph = w - left - right, h - top - bottom

    def px(x, y):
        return int(round(left + x * pw)), int(round(top + (1 - y) * ph))

    for t in np.linspace(0, 1, 11):
        cv2.line(img, px(t, 0), px(t, 1), (225, 225, 225), 1)
        cv2.line(img, px(0, t), px(1, t), (225, 225, 225), 1)
        cv2.putText(img, f"{t:.1f}", (px(t, 0)[0] - 10, h - bottom + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.putText(img, f"{t:.1f}", (8, px(0, t)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.rectangle(img, px(0, 1), px(1, 0), (0, 0, 0), 1)
    x = np.arange(precision.shape[1]) / (precision.shape[1] - 1)
    for (name, color), curve in zip(_COLORS.items(), np.asarray(precision)):
        pts = np.array([px(a, b) for a, b in zip(x, curve)], np.int32)
        cv2.polylines(img, [pts], False, color, 2, cv2.LINE_AA)
    for i, (name, color) in enumerate(_COLORS.items()):
        y = top + 20 + 18 * i
        cv2.line(img, (w - right - 120, y), (w - right - 95, y), color, 2)
        cv2.putText(img, name, (w - right - 90, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(img, title, (left, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    cv2.putText(img, "recall", (left + pw // 2 - 20, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    return img


def save_pr_curves(result: EvalResult, out_dir: str | Path) -> list[Path]:
    """One PNG per class, IoU and kind: `{class}_iou{iou}_{kind}.png`. Returns the paths."""
    from wspct3d_tf.data.kitti import write_image

    out_dir = Path(out_dir)
    paths = []
    for cls, per_iou in result.curves.items():
        for iou, per_kind in per_iou.items():
            for kind, c in per_kind.items():
                if c is None:  # AOS not computed
                    continue
                ylabel = "orientation similarity" if kind == "aos" else "precision"
                img = draw_pr_curve(np.asarray(c["precision"]), f"{cls} {kind} IoU {iou}: {ylabel} vs recall")
                p = out_dir / f"{cls.lower()}_iou{iou}_{kind}.png"
                write_image(p, img)
                paths.append(p)
    return paths


SERIES_COLORS = ((31, 119, 180), (214, 39, 40), (46, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207))


def draw_line_chart(series: dict, title: str, xlabel: str, y_max: float | None = None,
                    x_max: float | None = None) -> np.ndarray:
    """{name: (x, y)} -> [H, W, 3] uint8 RGB line chart (x and y from 0; None values are gaps).

    Used for learning curves (`evaluation.learning_curve`); one colour per series, a legend.
    `x_max` / `y_max` fix the axes (default: from the data), so a curve still being measured
    is drawn on its final scale.
    """
    import cv2

    h, w = _SIZE
    top, left, bottom, right = _MARGIN
    img = np.full((h, w, 3), 255, np.uint8)
    pw, ph = w - left - right, h - top - bottom
    xs = [float(v) for x, _ in series.values() for v in x]
    ys = [float(v) for _, y in series.values() for v in y if v is not None]
    x_max = float(x_max) if x_max else (max(xs) if xs and max(xs) > 0 else 1.0)
    y_top = float(y_max) if y_max is not None else (max(ys) * 1.1 if ys and max(ys) > 0 else 1.0)

    def px(x, y):
        return int(round(left + x / x_max * pw)), int(round(top + (1 - y / y_top) * ph))

    for t in np.linspace(0, 1, 6):
        cv2.line(img, px(t * x_max, 0), px(t * x_max, y_top), (225, 225, 225), 1)
        cv2.line(img, px(0, t * y_top), px(x_max, t * y_top), (225, 225, 225), 1)
        cv2.putText(img, f"{t * x_max:g}", (px(t * x_max, 0)[0] - 12, h - bottom + 18),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        cv2.putText(img, f"{t * y_top:.3g}", (6, px(0, t * y_top)[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 0, 0), 1)
    cv2.rectangle(img, px(0, y_top), px(x_max, 0), (0, 0, 0), 1)
    for k, (name, (x, y)) in enumerate(series.items()):
        color = SERIES_COLORS[k % len(SERIES_COLORS)]
        pts = [px(float(a), min(float(b), y_top)) for a, b in zip(x, y) if b is not None]
        if len(pts) > 1:
            cv2.polylines(img, [np.array(pts, np.int32)], False, color, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 3, color, -1, cv2.LINE_AA)
        ly = top + 16 + 18 * k
        cv2.line(img, (left + 10, ly), (left + 35, ly), color, 2)
        cv2.putText(img, name, (left + 40, ly + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1)
    cv2.putText(img, title, (left, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1)
    cv2.putText(img, xlabel, (left + pw // 2 - 20, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    return img

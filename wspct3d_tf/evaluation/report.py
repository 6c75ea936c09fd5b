"""Text tables (the paper's layout) and JSON of evaluation results.

One block per metric (R11 / R40); rows are class x IoU, columns bbox / bev / 3d / aos x
Easy / Moderate / Hard. Every row names its class, IoU and metric, so a single copied line is
still unambiguous. Classes that are not numbers say why ("not trained", "not evaluated: no
ground truth"); a difficulty without valid objects prints "n/a".
"""

from __future__ import annotations

from pathlib import Path

from wspct3d_tf.evaluation.kitti_eval import EvalResult
from wspct3d_tf.evaluation.protocol import KINDS
from wspct3d_tf.utils.io import atomic_write_json

KIND_TITLES = {"bbox": "AP2D (bbox)", "bev": "AP BEV", "3d": "AP3D", "aos": "AOS"}
_CELL = 7


def _fmt(v) -> str:
    return f"{v:{_CELL}.2f}" if v is not None else f"{'n/a':>{_CELL}}"


def format_table(result: EvalResult) -> str:
    """The AP table as text (see module docstring)."""
    lines = []
    first = next((c for c in result.ap.values() if c), None)
    ious = list(first) if first else []
    metrics = list(first[ious[0]]) if first else []
    kinds = [k for k in KINDS if first and k in first[ious[0]][metrics[0]]]
    label_w = max([len(c) for c in result.ap] + [5]) + len(" @IoU 0.50 (R11)")
    group_w = 3 * _CELL + 2
    for metric in metrics:
        npts = 11 if metric == "R11" else 40
        lines.append(f"KITTI AP in % ({metric}: {npts} recall positions), {result.num_frames} frames")
        lines.append(" " * label_w + " | " + " | ".join(f"{KIND_TITLES[k]:^{group_w}}" for k in kinds))
        sub = " ".join(f"{d:>{_CELL}}" for d in ("Easy", "Mod", "Hard"))
        lines.append(" " * label_w + " | " + " | ".join(sub for _ in kinds))
        for cls, per_iou in result.ap.items():
            if per_iou is None:
                lines.append(f"{cls:<{label_w}} | {result.status.get(cls, 'not evaluated')}")
                continue
            for iou, per_metric in per_iou.items():
                label = f"{cls} @IoU {iou} ({metric})"
                cells = []
                for k in kinds:
                    vals = per_metric[metric][k]
                    cells.append(" ".join(_fmt(v) for v in vals) if vals is not None
                                 else f"{'not computed':^{group_w}}")
                lines.append(f"{label:<{label_w}} | " + " | ".join(cells))
        lines.append("")
    counts = ", ".join(f"{c} {n[0]}/{n[1]}/{n[2]}" for c, n in result.num_gt.items())
    lines.append(f"valid objects (easy/moderate/hard): {counts}")
    lines += [f"note: {n}" for n in result.notes]
    return "\n".join(lines)


def write_json(result: EvalResult, path: str | Path, include_curves: bool = True) -> None:
    """Write the result (AP, counts, status, notes, optionally curves) as JSON, atomically."""
    data = result.to_dict()
    if not include_curves:
        data.pop("curves")
    data["protocol"] = ("KITTI devkit evaluate_object_3d_offline: 41 recall positions, R11 = slots 0,4..40, "
                        "R40 = slots 1..40; AP in percent")
    atomic_write_json(path, data)


def flat_metrics(result: EvalResult, prefix: str = "") -> dict:
    """{f"{prefix}{cls}_{kind}_{metric}_iou{iou}_{difficulty}": AP} for Keras logs / CSV (numbers only)."""
    out = {}
    names = ("easy", "moderate", "hard")
    for cls, per_iou in result.ap.items():
        if per_iou is None:
            continue
        for iou, per_metric in per_iou.items():
            for metric, per_kind in per_metric.items():
                for kind, vals in per_kind.items():
                    for d, v in zip(names, vals or ()):
                        if v is not None:
                            out[f"{prefix}{cls.lower()}_{kind}_{metric.lower()}_iou{iou}_{d}"] = float(v)
    return out

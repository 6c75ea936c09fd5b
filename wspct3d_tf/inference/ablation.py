"""The five-variant ablation (Tables 1 and 2 of the paper; DESIGN.md section 8).

For each requested variant: train the student (or reuse a finished run folder),
detect on the val split, evaluate (R11 and R40, IoU 0.3 and 0.5), and print the rows
of the tables next to the paper's. Two reference rows are always added so users see
what distillation buys: the *untrained* student (same architecture, random weights)
and the *raw proposals* (cached test proposals as detections, ranked by the best
label-free score we have: the order of the proposal module's own NMS, UPM votes x D_c x
face fit, UVPM its score from objectness, D_c, face fit and votes; not the density score,
which is ~1 for hundreds of anchors a frame).

Student rows come first with the paper's yaw (the student's own rotation, VS3D), then
the same student with the diagnostic yaw modes (`snapped`, `geometric`, `proposal`),
named "(diagnostic)".

Tables are written as Markdown and JSON (atomic).
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from wspct3d_tf.config import (YAW_OPTIONS_OF_OURS, Config, format_options_of_ours, load_config, options_of_ours,
                               value_text)
from wspct3d_tf.data.dataset import KittiDataset
from wspct3d_tf.utils.io import atomic_write_json, atomic_write_text

log = logging.getLogger(__name__)

# (column name, IoU, evaluation kind): the columns of the paper's tables.
COLUMNS = (("AP2D@0.3", 0.3, "bbox"), ("AP3D@0.3", 0.3, "3d"), ("AP2D@0.5", 0.5, "bbox"),
           ("APBEV@0.5", 0.5, "bev"), ("AP3D@0.5", 0.5, "3d"))

# Paper figures, Car, KITTI val, LiDAR input, AP in % (Easy, Moderate, Hard), R11 (DESIGN.md
# section 8: VS3D's numbers are 11-point AP and the WSPCT3D tables compare against them).
PAPER_ROWS = {
    "VS3D LiDAR (paper)": {"AP2D@0.3": (78.64, 74.41, 66.24), "AP3D@0.3": (65.96, 59.76, 49.78),
                           "AP2D@0.5": (74.54, 66.71, 57.55), "APBEV@0.5": None,
                           "AP3D@0.5": (40.32, 37.36, 31.09)},
    "variant 4 (paper)": {"AP2D@0.3": (83.02, 78.10, 69.02), "AP3D@0.3": (75.34, 65.15, 55.51),
                          "AP2D@0.5": (78.24, 72.35, 63.65), "APBEV@0.5": (62.25, 53.52, 45.41),
                          "AP3D@0.5": (52.82, 43.10, 36.12)},
    "variant 5 (paper)": {"AP2D@0.3": (84.21, 79.65, 70.35), "AP3D@0.3": (74.04, 64.27, 54.70),
                          "AP2D@0.5": (80.15, 72.66, 64.98), "APBEV@0.5": (64.27, 53.46, 46.98),
                          "AP3D@0.5": (51.24, 44.35, 35.32)},
}


@dataclasses.dataclass
class Row:
    """One table row: a name and, per metric (R11 / R40), per column, (E, M, H) or None."""

    name: str
    values: dict  # {metric: {column: (e, m, h) | None}}
    reference: bool = False  # a paper row (not measured here)


def row_values(results: dict, metrics=("R11", "R40"), cls: str = "Car") -> dict:
    """Nested evaluation results -> {metric: {column: (E, M, H)}} (None where not evaluated)."""
    out = {}
    per_iou = (results or {}).get(cls) or {}
    for metric in metrics:
        cols = {}
        for name, iou, kind in COLUMNS:
            by_metric = per_iou.get(f"{iou:g}") or per_iou.get(iou) or {}
            vals = (by_metric.get(metric) or {}).get(kind)
            cols[name] = None if vals is None else tuple(None if v is None else float(v) for v in vals)
        out[metric] = cols
    return out


def paper_rows() -> list[Row]:
    return [Row(name, {"R11": dict(cols)}, reference=True) for name, cols in PAPER_ROWS.items()]


def _cell(vals) -> str:
    if vals is None:
        return "-"
    return " ".join("-" if v is None else f"{v:.2f}" for v in vals)


def format_table(rows: list[Row], metric: str) -> str:
    """A Markdown table of `rows` for one metric (paper rows appear under R11 only)."""
    head = "| | " + " | ".join(c[0] for c in COLUMNS) + " |"
    lines = [f"AP ({metric}, Car, val; Easy Moderate Hard, %)", "", head,
             "| --- |" + " --- |" * len(COLUMNS)]
    for r in rows:
        cols = r.values.get(metric)
        if cols is None:
            continue
        lines.append(f"| {r.name} | " + " | ".join(_cell(cols.get(c[0])) for c in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def write_tables(rows: list[Row], out_dir: str | Path, metrics=("R11", "R40"), extra: dict | None = None,
                 notes=()) -> str:
    """Write `ablation.md` and `ablation.json` (atomic); return the Markdown (`notes`: lines after the tables)."""
    out = Path(out_dir)
    md = "\n".join(format_table(rows, m) for m in metrics)
    if notes:
        md += "\n" + "\n\n".join(notes) + "\n"
    atomic_write_text(out / "ablation.md", md)
    atomic_write_json(out / "ablation.json", {"rows": [dataclasses.asdict(r) for r in rows], **(extra or {}),
                                              **({"notes": list(notes)} if notes else {})})
    return md


# --------------------------------------------------------------------------- measuring rows

def evaluate_labels(dataset: KittiDataset, detections: dict, cfg: Config) -> dict:
    from wspct3d_tf.inference.detector import evaluate_detections

    return evaluate_detections(dataset, detections, cfg)


def student_row(name: str, student, cfg: Config, val: KittiDataset, cache_dir: Path, proposer=None,
                results_dir: Path | None = None, rotation: str | None = None,
                predictions: dict | None = None, decode: str | None = None) -> Row:
    """Detect with a student on the val frames, evaluate, make a row (rotation, predictions, decode: see Detector)."""
    from wspct3d_tf.inference.detector import Detector

    det = Detector(student, cfg, proposer=proposer, cache_dir=cache_dir, rotation=rotation,
                   predictions=predictions, decode=decode)
    dets = det.detect(val, out_dir=results_dir, show_progress=True)
    return Row(name, row_values(evaluate_labels(val, dets, cfg), cfg.eval.metrics))


PAPER_ROTATION = "student"  # the paper's method: the student's own yaw (VS3D)
PAPER_DECODE = "mean"  # ... read off its bins by VS3D's circular mean (prob_to_rot)
DIAGNOSTIC_ROTATIONS = ("snapped", "geometric", "proposal")


def rotation_row_label(rotation: str, decode: str, yaw_options: dict | None = None) -> str:
    """How a yaw row is named: the paper's method, our decode of the same student yaw, or diagnostic.

    `yaw_options` are the options of ours that change what the student's own yaw is
    (`config.YAW_OPTIONS_OF_OURS` set away from VS3D's value): with any, the row is not the paper's.
    """
    if rotation == PAPER_ROTATION:
        if decode != PAPER_DECODE:
            return "ours"
        if yaw_options:
            return "the student's own yaw with options of ours: " + ", ".join(
                f"{k}={value_text(v)}" for k, v in yaw_options.items())
        return "paper's method, VS3D"
    return "diagnostic"


def rotation_rows(name: str, student, cfg: Config, val: KittiDataset, cache_dir: Path, proposer=None,
                  results_dir: Path | None = None, modes=None, axial_row: bool = True) -> list[Row]:
    """One row per detection yaw: the config's first (its results written), then the others.

    The paper's yaw is named "(paper's method, VS3D)"; with `axial_row`, the student's own yaw read
    by the other decode (`distill.rotation_decode`) follows it as "..., axial decode (ours)"; the other
    yaw sources are "(diagnostic)". All rows share one student pass per frame.
    """
    first = cfg.distill.detect_rotation
    modes = list(modes or (PAPER_ROTATION,) + DIAGNOSTIC_ROTATIONS)
    modes = [first] + [m for m in modes if m != first]
    own = cfg.distill.rotation_decode
    specs = [(m, own) for m in modes]
    if axial_row and PAPER_ROTATION in modes:
        other = "axial" if own == "mean" else "mean"
        specs.insert(modes.index(PAPER_ROTATION) + 1, (PAPER_ROTATION, other))
    rows = []
    shared: dict = {}  # the student runs once per frame (and anchor mode) for all the yaw rows
    yaw_options = options_of_ours(cfg, YAW_OPTIONS_OF_OURS)
    for k, (m, dec) in enumerate(specs):
        label = rotation_row_label(m, dec, yaw_options)
        suffix = f", {dec} decode" if label == "ours" else ""
        rows.append(student_row(f"{name}, rotation {m}{suffix} ({label})", student, cfg, val,
                                cache_dir, proposer, results_dir=results_dir if k == 0 else None, rotation=m,
                                predictions=shared, decode=dec))
    return rows


UVPM_RANKS = {"anchors": "votes x D_c x fit x vote evidence", "clusters+seeds": "objectness, D_c, fit and votes",
              "clusters": "objectness, D_c, fit and votes"}  # uvpm.candidates -> its label-free order


def nms_rank_scores(count: int) -> np.ndarray:
    """Scores [count] that keep the cached NMS order: 1 for the first, down to 0.1 for the last.

    Test proposals are cached in the order of their module's own NMS (UPM: votes x D_c x
    face fit; UVPM: its score, `UVPM_RANKS`), the best
    label-free ranking we have; the values stay above the detector's `min_score` (0.05) so
    that no proposal is dropped for its rank.
    """
    if count <= 1:
        return np.ones(count, np.float64)
    return 1.0 - 0.9 * np.arange(count) / (count - 1)


def ranked_detections(props, calib, image_shape, cfg: Config):
    """Proposals as detections in their order (`nms_rank_scores`), each with its own yaw and alignment."""
    from wspct3d_tf.geometry.angles import rotation_y_to_local
    from wspct3d_tf.geometry.boxes import Box3D
    from wspct3d_tf.inference.detector import decode_detections

    b = np.asarray(props.boxes, np.float64).reshape(-1, 7)
    local = rotation_y_to_local(b[:, Box3D.RY], b[:, Box3D.X], b[:, Box3D.Z]) if len(props) else np.zeros(0)
    score = nms_rank_scores(len(props))
    return decode_detections(props, score, local, calib, image_shape, cfg, score_override=score)


def ranked_proposal_detections(dataset: KittiDataset, frame_id: str, cfg: Config, cache_dir: Path, module: str):
    """A frame's raw cached test proposals as detections (`ranked_detections`)."""
    from wspct3d_tf.training.pipeline import load_proposals

    props = load_proposals(Path(cache_dir), module, "test", frame_id)
    return ranked_detections(props, dataset.calib(frame_id), dataset.image_shape(frame_id), cfg)


def proposals_row(name: str, cfg: Config, val: KittiDataset, cache_dir: Path, module: str) -> Row:
    """Raw cached test proposals as detections, ranked by their module's own NMS order (label-free)."""
    dets = {fid: ranked_proposal_detections(val, fid, cfg, cache_dir, module) for fid in val.frame_ids}
    rank = "votes x D_c x fit" if module == "upm" else UVPM_RANKS[cfg.uvpm.candidates]
    return Row(f"{name} (ranked by {rank})", row_values(evaluate_labels(val, dets, cfg), cfg.eval.metrics))


def untrained_student(cfg: Config):
    """The config's student with freshly initialised (seeded) weights."""
    import keras

    from wspct3d_tf.training.student_trainer import build_student_model

    keras.utils.set_random_seed(cfg.seed)
    return build_student_model(cfg)


def variant_config(variant: int, overrides: dict | None = None) -> Config:
    return load_config(f"variant{int(variant)}", overrides)


def ablate(variants, data_root: str | Path, out_dir: str | Path, teacher=None, steps: int | None = None,
           reuse: bool = False, overrides: dict | None = None, cache_dir: str | Path | None = None,
           uvpm_model=None, baselines: bool = True) -> list[Row]:
    """Train (or reuse) and evaluate each variant; write the tables; return the rows.

    Args:
        variants: variant numbers (1..5; 0 = VS3D's student).
        data_root: KITTI root with the val split's labels (evaluation only).
        out_dir: ablation folder; each variant trains in `out_dir/variantN`.
        teacher: trained teacher (`.keras` path or model); not needed with `reuse` and
            finished runs, or when the teacher outputs are cached.
        steps: training steps per variant (default: config distill.steps).
        reuse: keep a finished `variantN/student.keras` instead of retraining.
        overrides: dotted config overrides for every variant (e.g. small crops).
        cache_dir: prepared cache (maps, planes, UPM / UVPM proposals).
        uvpm_model: UVPM network or path, for the val proposals of variant 5 when they are
            not cached.
        baselines: add the untrained-student and raw-proposal rows.
    """
    from wspct3d_tf.inference.detector import load_student
    from wspct3d_tf.training.pipeline import cache_dir_for
    from wspct3d_tf.training.student_trainer import STUDENT_FILE, train_student

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[Row] = []
    modules_seen, notes = [], []
    for v in variants:
        cfg = variant_config(v, overrides)
        notes.append(f"Variant {v}: {format_options_of_ours(cfg)}")
        cfg.data.root = str(data_root)
        cache = cache_dir_for(cfg, data_root, cache_dir)
        run = out / f"variant{v}"
        if reuse and (run / STUDENT_FILE).is_file():
            log.info("variant %d: reusing %s", v, run / STUDENT_FILE)
            student = load_student(run / STUDENT_FILE)
        else:
            student = train_student(cfg, run, teacher=teacher, data_root=data_root, cache_dir=cache,
                                    steps=steps, evaluate=False).student_path
            student = load_student(student)
        val = KittiDataset(data_root, split=cfg.data.val_split)
        proposer = _uvpm_proposer(uvpm_model, cfg) if cfg.student.proposals == "uvpm" else None
        rows += rotation_rows(f"variant {v} (ours)", student, cfg, val, cache, proposer, run / "results")
        if baselines:
            if len([r for r in rows if r.name.startswith("untrained")]) == 0:
                rows.append(student_row(f"untrained student (variant {v})", untrained_student(cfg), cfg, val,
                                        cache, proposer))
            if cfg.student.proposals not in modules_seen:
                modules_seen.append(cfg.student.proposals)
                rows.append(proposals_row(f"raw {cfg.student.proposals.upper()} proposals", cfg, val, cache,
                                          cfg.student.proposals))
        write_tables(rows + paper_rows(), out, notes=notes)  # after each variant, so a crash keeps what is done
    md = write_tables(rows + paper_rows(), out, extra={"steps": steps, "variants": list(variants),
                                                       "data_root": str(data_root)}, notes=notes)
    print(md)
    return rows + paper_rows()


def _uvpm_proposer(uvpm_model, cfg: Config):
    if uvpm_model is None:
        return None
    from wspct3d_tf.proposals.uvpm_module import make_uvpm_proposer

    return make_uvpm_proposer(uvpm_model, cfg)


def beats(row: Row, other: Row, column: str = "AP3D@0.5", metric: str = "R11") -> bool | None:
    """Whether `row` has a higher moderate AP than `other` in `column` (None if not evaluated)."""
    a = (row.values.get(metric) or {}).get(column)
    b = (other.values.get(metric) or {}).get(column)
    if a is None or b is None or a[1] is None or b[1] is None:
        return None
    return bool(np.greater(a[1], b[1]))

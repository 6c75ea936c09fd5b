"""Learning curves: a student's AP3D, rotation error and class precision every N steps (issue 13).

    python tools/learning_curve.py --run D [--variants 0 4] [--signals teacher oracle]
        [--steps 2000] [--every 200] [--out D/curves]

D is a finished `tools/demo.py` folder (its synthetic data, caches and teacher are reused).
For each (variant, signal) one student trains `steps` steps as `train_student` does, and
after every `every` steps (and before the first) a point is measured:

* AP3D@0.5 R11 Easy / Moderate / Hard on the val split with the paper's yaw (the student's
  own rotation, VS3D's circular mean of its bins), and the same student's yaw read by the
  axial decode (ours, `distill.rotation_decode`; one student pass serves both);
* on the training proposals (`evaluation.diagnosis`, labels read for diagnosis only): the
  student's rotation median error on the positives (and modulo pi; both decodes), its class
  precision at 0.5;
* on the val split's test-time proposals near a labelled car (the demo's "val yaw",
  `wspct3d diagnose --mode test --split val`): the paper's yaw median error, modulo pi, and
  the share with the direction right, so that a reader sees whether the heading learnt on
  the training cars carries to unseen ones; and the same on the paper's detections matched
  to the val cars (`diagnosis.matched_detection_yaw`, from the AP pass's student outputs).

Signals: "teacher" (the demo's teacher; weak supervision) and "oracle" (labels in place of
the teacher, `diagnosis.write_oracle_cache`; an upper bound of the student side, always
named ORACLE). Points are appended to `OUT/v{V}_{signal}/curve.json` atomically as they are
measured, so an interrupted curve resumes (training resumes from its backup, measured points
are kept). `OUT/curves.md` (a table) and `OUT/curves_*.png` (one plot per measure) are
written after each point.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import keras

from wspct3d_tf.utils.io import atomic_write_json, atomic_write_text

CURVE_FILE = "curve.json"
SIGNALS = ("teacher", "oracle")
MEASURES = (  # key, plot title, y max (None: from the data)
    ("ap3d_moderate", "AP3D@0.5 R11 Moderate (val, paper's yaw)", 100.0),
    ("ap3d_axial_moderate", "AP3D@0.5 R11 Moderate (val, student yaw, axial decode, ours)", 100.0),
    ("rotation_median_deg", "student yaw median error, deg (train positives)", 180.0),
    ("precision_at_0.5", "student class precision at 0.5 (train proposals)", 1.0),
    ("val_rotation_median_deg", "val yaw median error, deg (proposals near a car)", 180.0),
    ("val_matched_median_deg", "val yaw median error, deg (matched detections)", 180.0),
)
VAL_YAW_CELLS = (  # label, median, modulo-pi and direction-right keys of a point's two val-yaw cells
    ("val", "val_rotation_median_deg", "val_rotation_mod_pi_deg", "val_direction_right"),
    ("matched", "val_matched_median_deg", "val_matched_mod_pi_deg", "val_matched_direction_right"),
)


def curve_point(student, cfg, train, val, cache: Path, step: int) -> dict:
    """One point of the curve (see module docstring); labels are read for evaluation only."""
    from wspct3d_tf.evaluation.diagnosis import diagnose
    from wspct3d_tf.inference.ablation import PAPER_DECODE, PAPER_ROTATION, student_row
    from wspct3d_tf.inference.detector import Detector

    shared: dict = {}
    point = {"step": int(step)}
    for decode, tag in ((PAPER_DECODE, ""), ("axial", "axial_")):
        row = student_row(f"step {step}", student, cfg, val, cache, rotation=PAPER_ROTATION, predictions=shared,
                          decode=decode)
        for d, v in zip(("easy", "moderate", "hard"), row.values["R11"]["AP3D@0.5"]):
            point[f"ap3d_{tag}{d}"] = v
    st = diagnose(train, cache, cfg, student=student).get("student", {})
    by_decode = st.get("rotation_positives_by_decode", {})
    rot, axial = by_decode.get(PAPER_DECODE, {}), by_decode.get("axial", {})
    # the paper's detections reuse the AP pass's student outputs (`shared`): no new pass on the test anchors
    paper = Detector(student, cfg, cache_dir=cache, rotation=PAPER_ROTATION, predictions=shared, decode=PAPER_DECODE)
    held_out = diagnose(val, cache, cfg, mode="test", detector=paper).get("student", {})
    val_rot = held_out.get("rotation_positives_by_decode", {}).get(PAPER_DECODE, {})
    matched = held_out.get("rotation_matched_detections", {})
    return {**point, "rotation_median_deg": rot.get("median_deg"), "rotation_mod_pi_deg": rot.get("median_mod_pi_deg"),
            "rotation_axial_median_deg": axial.get("median_deg"),
            "rotation_axial_mod_pi_deg": axial.get("median_mod_pi_deg"),
            "precision_at_0.5": st.get("precision_at_0.5"),
            "val_rotation_median_deg": val_rot.get("median_deg"), "val_rotation_mod_pi_deg": val_rot.get("median_mod_pi_deg"),
            "val_direction_right": val_rot.get("direction_right"),
            "val_matched_median_deg": matched.get("median_deg"), "val_matched_mod_pi_deg": matched.get("median_mod_pi_deg"),
            "val_matched_direction_right": matched.get("direction_right"), "protocol": "R11, IoU 0.5, val"}


def read_curve(path: Path) -> list[dict]:
    return json.loads(path.read_text())["points"] if path.is_file() else []


class CurvePointCallback(keras.callbacks.Callback):
    """After every epoch (= `every` steps), measure a point unless the curve already has it."""

    def __init__(self, measure, path: Path, steps_per_epoch: int, meta: dict, on_point=None):
        super().__init__()
        self.measure, self.path, self.spe = measure, Path(path), int(steps_per_epoch)
        self.meta, self.on_point = dict(meta), on_point

    def add_point(self, student, step: int) -> None:
        points = read_curve(self.path)
        if any(p["step"] == step for p in points):
            return  # measured before an interruption
        points.append(self.measure(student, step))
        points.sort(key=lambda p: p["step"])
        atomic_write_json(self.path, {**self.meta, "points": points})
        if self.on_point is not None:
            self.on_point()

    def on_epoch_end(self, epoch: int, logs=None) -> None:
        self.add_point(self.model.student, (epoch + 1) * self.spe)


def format_curves(curves: dict) -> str:
    """{name: points} -> one Markdown table (a row per step, a column group per curve)."""
    names = list(curves)
    steps = sorted({p["step"] for pts in curves.values() for p in pts})
    head = "| step | " + " | ".join(f"{n}: AP3D@0.5 R11 E / M / H, yaw median (mod pi) deg, precision@0.5"
                                     f" [; axial decode (ours): AP3D, yaw] [; val yaw (mod pi), direction right] [; matched val detections: the same]"
                                     for n in names) + " |"
    lines = [head, "| --- |" + " --- |" * len(names)]

    def cell(p):
        if p is None:
            return "-"
        f = lambda v, fmt: "-" if v is None else fmt.format(v)  # noqa: E731
        ap = " / ".join(f(p[k], "{:.2f}") for k in ("ap3d_easy", "ap3d_moderate", "ap3d_hard"))
        text = (f"{ap}, {f(p['rotation_median_deg'], '{:.0f}')} ({f(p['rotation_mod_pi_deg'], '{:.0f}')}), "
                f"{f(p['precision_at_0.5'], '{:.2f}')}")
        if p.get("ap3d_axial_moderate") is not None:  # points measured before the axial decode lack it
            axial = " / ".join(f(p.get(k), "{:.2f}") for k in ("ap3d_axial_easy", "ap3d_axial_moderate",
                                                                 "ap3d_axial_hard"))
            text += (f"; axial: {axial}, {f(p.get('rotation_axial_median_deg'), '{:.0f}')} "
                     f"({f(p.get('rotation_axial_mod_pi_deg'), '{:.0f}')})")
        for label, median, mod_pi, right_key in VAL_YAW_CELLS:  # older points lack them
            if p.get(median) is not None:
                right = p.get(right_key)
                text += (f"; {label}: {p[median]:.0f} ({f(p.get(mod_pi), '{:.0f}')}), "
                         f"{'-' if right is None else f'{100 * right:.0f}%'}")
        return text

    for s in steps:
        by = {n: next((p for p in curves[n] if p["step"] == s), None) for n in names}
        lines.append(f"| {s} | " + " | ".join(cell(by[n]) for n in names) + " |")
    return "\n".join(lines) + "\n"


def write_curve_outputs(out: Path, curves: dict, steps: int | None = None) -> list[Path]:
    """curves.md and one PNG per measure (headless, OpenCV); x axis up to `steps`."""
    from wspct3d_tf.data.kitti import write_image
    from wspct3d_tf.evaluation.plots import draw_line_chart

    atomic_write_text(out / "curves.md", format_curves(curves))
    paths = []
    for key, title, y_max in MEASURES:
        series = {n: ([p["step"] for p in pts if p.get(key) is not None], [p[key] for p in pts if p.get(key) is not None])
                  for n, pts in curves.items()}  # points measured before a measure existed lack it
        p = out / f"curves_{key.replace('.', '')}.png"
        write_image(p, draw_line_chart(series, title, "student steps", y_max=y_max, x_max=steps))
        paths.append(p)
    return paths


def run_learning_curves(run_dir, variants=(0, 4), signals=SIGNALS, steps: int = 2000, every: int = 200,
                        out_dir=None, seed: int = 0, stream=None) -> dict:
    """Train and measure every (variant, signal) curve; returns {name: points}."""
    import sys

    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.errors import ConfigError
    from wspct3d_tf.evaluation.diagnosis import write_oracle_cache
    from wspct3d_tf.inference.demo import DemoSize, demo_config
    from wspct3d_tf.training.student_trainer import run_state, train_student

    run, stream = Path(run_dir), stream or sys.stderr
    out = Path(out_dir) if out_dir else run / "curves"
    bad = [s for s in signals if s not in SIGNALS]
    if bad or steps < 1 or every < 1 or steps % every:
        raise ConfigError(f"learning curve: signals must be in {SIGNALS} (got {list(signals)}), steps a "
                          f"multiple of every (got {steps}, {every})")
    teacher = run / "teacher" / "teacher.keras"
    if not teacher.is_file():
        raise ConfigError(f"{run}: not a finished demo folder (no {teacher}); run tools/demo.py --out {run} first")
    curves = {}
    for variant in variants:
        size = dataclasses.replace(DemoSize(), student_steps=steps)
        cfg = demo_config(variant, size, run)
        cfg.seed = seed
        cfg.distill.steps_per_epoch = every
        train, val = KittiDataset(run / "data", split=cfg.data.train_split), KittiDataset(run / "data", split=cfg.data.val_split)
        cache = run / "cache"
        for signal in signals:
            name = f"variant {variant}, {'ORACLE teacher (labels)' if signal == 'oracle' else 'teacher'}"
            folder = out / f"v{variant}_{signal}"
            # the oracle writer is idempotent and per proposal module (UPM for 0-4, UVPM for 5)
            student_cache = write_oracle_cache(train, cache, out / "oracle_cache", cfg, stream=stream) \
                if signal == "oracle" else cache
            path = folder / CURVE_FILE

            def refresh():
                curves_now = {**curves, name: read_curve(path)}
                write_curve_outputs(out, curves_now, steps)

            cb = CurvePointCallback(lambda s, k: curve_point(s, cfg, train, val, cache, k), path, every,
                                    {"name": name, "variant": variant, "signal": signal, "steps": steps,
                                     "every": every, "oracle": signal == "oracle"}, on_point=refresh)
            if not read_curve(path):  # step 0: the untrained student of this seed
                from wspct3d_tf.inference.ablation import untrained_student

                keras.utils.set_random_seed(seed)
                cb.add_point(untrained_student(cfg), 0)
            stream.write(f"[curve] {name}: {steps} steps, a point every {every}\n")
            if run_state(folder / "run") != "finished":
                train_student(cfg, folder / "run", teacher=teacher if signal == "teacher" else None,
                              data_root=run / "data", cache_dir=student_cache, steps=steps, evaluate=False,
                              extra_callbacks=[cb], verbose=1)
            curves[name] = read_curve(path)
            refresh()
    return curves

"""Issue 13 item 3: VS3D's student training and test path against ours, on a small synthetic set.

Builds the demo's data, teacher and UPM cache at a reduced size, then trains a UPM
student (`--variant`, default 4) twice from the same teacher (same seed, same steps):

* "VS3D": `train_anchors: all`, `rotation_loss: vs3d`, `lr_staircase: false` (the defaults);
* "ours (before issue 13)": `train_anchors: proposals`, `rotation_loss: categorical`,
  `lr_staircase: true`;

and detects on the val frames with both test paths (`detect_anchors: all`, VS3D's, and
`proposals`, ours), yaw from the student (the paper's method). Prints and writes
OUT/student_options.{json,md}: AP3D@0.5 and APBEV@0.5 (R11, Easy / Moderate / Hard), student
training seconds, detection seconds per frame. Labels are read by the evaluation only.

    python benchmarks/student_training_options.py --out /tmp/s13 --frames 16 --steps 100
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import sys
import time
from pathlib import Path

OPTIONS = {
    "VS3D": {"train_anchors": "all", "rotation_loss": "vs3d", "lr_staircase": False},
    "ours (before issue 13)": {"train_anchors": "proposals", "rotation_loss": "categorical", "lr_staircase": True},
}


def _ap(results: dict) -> dict:
    from wspct3d_tf.inference.detector import flatten_ap

    flat = flatten_ap(results)
    return {k: [round(flat.get(f"{k}_R11_0.5_{d}", float("nan")), 2) for d in ("easy", "moderate", "hard")]
            for k in ("AP3D", "APBEV")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--teacher-epochs", type=int, default=4)
    p.add_argument("--max-anchors", type=int, default=128)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variant", type=int, default=4, help="UPM variant: 0 (VS3D's student) .. 4")
    a = p.parse_args(argv)

    import keras

    from wspct3d_tf.data.crops import generate_crops_from_scenes
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.data.synthetic import generate_dataset
    from wspct3d_tf.inference.demo import DemoSize, demo_config
    from wspct3d_tf.inference.detector import Detector, evaluate_detections, proposal_detections
    from wspct3d_tf.proposals.prepare import prepare_dataset
    from wspct3d_tf.training.student_trainer import train_student
    from wspct3d_tf.training.teacher_trainer import train_teacher

    out = Path(a.out)
    size = DemoSize(frames=a.frames, teacher_epochs=a.teacher_epochs, student_steps=a.steps,
                    max_anchors=a.max_anchors, detect_rotation="student")
    cfg = demo_config(a.variant, size, out)
    cfg.seed = a.seed
    data, cache = out / "data", out / "cache"
    times = {}
    t = time.perf_counter()
    if not (data / "ImageSets").is_dir():
        generate_dataset(data, frames=a.frames, seed=a.seed, val_fraction=0.5, cfg=cfg.synthetic, show_progress=False)
    teacher_path = out / "teacher" / "teacher.keras"
    if not teacher_path.is_file():
        generate_crops_from_scenes(data, out / "crops", split=cfg.data.train_split, seed=a.seed,
                                   crop_size=cfg.teacher.crop_size)
        train_teacher(cfg.teacher, out / "crops", out / "teacher", seed=a.seed, verbose=0)
    train, val = KittiDataset(data, split=cfg.data.train_split), KittiDataset(data, split=cfg.data.val_split)
    prepare_dataset(train, cfg, cache, modes=("train",), show_progress=False)
    prepare_dataset(val, cfg, cache, modes=("test",), show_progress=False)
    times["data_teacher_prepare_s"] = round(time.perf_counter() - t, 1)

    rows = {"raw UPM proposals (density score)": {
        **_ap(evaluate_detections(val, {f: proposal_detections(val, f, cfg, cache) for f in val.frame_ids}, cfg))}}
    for name, opts in OPTIONS.items():
        c = copy.deepcopy(cfg)
        for k, v in opts.items():
            setattr(c.distill, k, v)
        run_cache = out / f"cache_{opts['train_anchors']}"  # teacher files differ per anchor set
        if not run_cache.is_dir():
            shutil.copytree(cache, run_cache)
        keras.utils.set_random_seed(a.seed)
        t = time.perf_counter()
        res = train_student(c, out / f"student_{opts['train_anchors']}", teacher=teacher_path, data_root=data,
                            cache_dir=run_cache, steps=a.steps, evaluate=False, verbose=0)
        train_s = round(time.perf_counter() - t, 1)
        for mode in ("all", "proposals"):
            c.distill.detect_anchors = mode
            det = Detector(res.student_path, c, cache_dir=run_cache)
            det.detect(val, val.frame_ids[:1], show_progress=False)  # trace once, outside the timing
            t = time.perf_counter()
            dets = det.detect(val, show_progress=False)
            per_frame = (time.perf_counter() - t) / len(val)
            rows[f"{name}, detect_anchors {mode}"] = {
                **_ap(evaluate_detections(val, dets, c)), "train_s (incl. teacher scoring)": train_s,
                "detect_s_per_frame": round(per_frame, 2),
                "detections_per_frame": round(sum(len(d) for d in dets.values()) / len(val), 1)}
        print(json.dumps(rows, indent=1), flush=True)
    summary = {"size": vars(a), "times": times, "rows": rows,
               "protocol": "KITTI R11, IoU 0.5, Car, Easy / Moderate / Hard; student yaw (the paper's method)"}
    (out / "student_options.json").write_text(json.dumps(summary, indent=1))
    lines = ["| row | AP3D@0.5 R11 E / M / H | APBEV@0.5 R11 E / M / H | train s | detect s / frame |",
             "| --- | --- | --- | --- | --- |"]
    for name, r in rows.items():
        lines.append(f"| {name} | {' / '.join(map(str, r['AP3D']))} | {' / '.join(map(str, r['APBEV']))} | "
                     f"{r.get('train_s (incl. teacher scoring)', '')} | {r.get('detect_s_per_frame', '')} |")
    (out / "student_options.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The end-to-end demo (`make demo`): synthetic data -> teacher -> (UVPM) -> student -> AP.

Stages, each skipped when its marker `OUT/stages/NAME.done` exists (resumable)::

    synthetic   generate a small synthetic KITTI folder (OUT/data)
    prepare     XYZ maps, planes, UPM proposals (train: training mode, val: test mode; label-free)
    crops       image-level teacher crops from the train scenes, shaped and placed like
                proposals (OUT/crops; 2D boxes, class and alpha only)
    teacher     train the teacher (OUT/teacher/teacher.keras)
    uvpm        (variant 5) train UVPM briefly, cache its proposals
    student     distil the teacher into the student (OUT/student, label_2 never read)
    diagnose    the training signal against the labels (diagnosis only): teacher precision
                and viewpoint error, sampling, student yaw -> OUT/diagnosis.json, printed
    oracle      (only with `DemoSize.oracle`) an ORACLE student trained from the labels in
                place of the teacher (OUT/oracle_cache, OUT/oracle_student), rows "ORACLE"
    evaluate    detect on val, KITTI AP of the student (first row: its own yaw, the paper's
                method; then diagnostic yaw rows), the untrained student and the raw
                proposals -> OUT/table.md, OUT/table.json, OUT/results/
    pictures    BEV + image overlays of a few val frames (OUT/pictures/)

Sizes are chosen for 2 CPU cores (small crops, few steps); `quick` shrinks them
further (tests). The numbers of such a short run are a smoke check of the pipeline,
not the paper's figures.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from wspct3d_tf.config import (Config, changed_keys, config_to_dict, format_options_of_ours, load_config,
                               save_config)
from wspct3d_tf.errors import ConfigError
from wspct3d_tf.utils.io import atomic_write_json, atomic_write_text
from wspct3d_tf.variants import variant_spec

log = logging.getLogger(__name__)

# The paper's method: the student's own yaw (VS3D); the table's first row, then the diagnostic yaw rows.
PAPER_ROTATION = "student"

STAGES = ("synthetic", "prepare", "crops", "teacher", "uvpm", "student", "diagnose", "oracle", "evaluate",
          "pictures")


@dataclasses.dataclass
class DemoSize:
    """How big the demo is (frames, training lengths, crop sizes)."""

    frames: int = 48             # synthetic frames (half train, half val; 24 val frames: R11 steps finer than 1/11)
    # Teacher: ~2,250 proposal-like crops from the 24 train frames (~190 centred ones before, whose
    # teacher gave a near-constant viewpoint on proposals), 1e-4 (1e-3 on the small set learned no
    # viewpoint). Measured (docs/results.md, issue 13): precision above 0.7 / viewpoint median on
    # the train proposals 92% / 13 deg after 1 epoch, 87% / 10 deg after 2, 89% / 10 deg after 5.
    # 1 epoch (was 2; thirty-ninth session): the teacher kept is the best-validation epoch, and in all 14
    # demo teachers of the thirty-fifth to thirty-eighth sessions (seeds 0 / 1 / 2) that was epoch 1, so the
    # second epoch (about 70 s on 2 cores) was computed and thrown away. One epoch gives the same teacher to
    # the bit (seed 0, checked; tests/test_teacher.py::test_first_epoch_does_not_depend_on_the_planned_epoch_count).
    teacher_epochs: int = 1
    teacher_architecture: str = "vs3d"  # VS3D's normalised teacher: learns from scratch in minutes
    # VS3D's teacher has no dropout (teacher/model.py). Until the twenty-seventh session the demo's ran with
    # TeacherConfig's VGG default 0.5 (ours, unnamed); three fresh demos with 0 (docs/results.md, issue 13):
    # the paper's method above raw UPM in 9 of 9 seed-difficulty cells (0.5: 8 of 9), the student's yaw on the
    # teacher's TPs 1.15x / 1.0x / 1.25x (0.5: 1.06x / 1.1x / 1.61x); the teacher scores fewer positives above 0.7.
    teacher_dropout: float = 0.0
    teacher_lr: float = 1e-4            # (VGG16 without ImageNet weights barely moves in 8 CPU epochs)
    teacher_crops: str = "proposals"    # crop style (data.crops.CROP_STYLES): proposal-like boxes + hard negatives
    # The distillation reads the teacher on each crop and its mirror image (distill.teacher_flip, ours;
    # VS3D one look). Twelfth session, the same teachers: viewpoint median on the train proposals 16 / 12 /
    # 24 -> 14 / 10 / 19 deg (seeds 0 / 1 / 2), the paper's method from 1 to 9 of 9 cells above raw UPM;
    # fresh demos 7 of 9; about 1 min more scoring (docs/results.md, issue 13).
    teacher_flip: bool = True
    uvpm_epochs: int = 3
    # Student: the heading needs steps (seed 0, docs/results.md issue 13: yaw median on the train
    # proposals 43 deg after 200 steps of 64 + 64, 29 after 400; the paper's method passes raw UPM
    # at 400, not at 200). 32 + 32 samples halve a CPU step (1.3 vs 2.6 s) and reached 31 deg /
    # 32.97 / 47.61 / 40.55 AP3D@0.5 at 400 steps (64 + 64: 38.84 / 41.20 / 35.60), so the demo
    # trains 32 + 32 (ours; VS3D samples 64 + 64 over 160k steps). 600 steps (fourteenth session, fresh
    # demos, seeds 0 / 1 / 2, with the mirror): the paper's method above raw UPM in 9 of 9 cells (400: 8 of 9),
    # the student's yaw on the teacher's true positives 1.43x / 1.2x / 1.6x the teacher's (400: 1.57x / 1.31x / 2.06x).
    student_steps: int = 600
    # Adam 3e-4 (ours; VS3D 1e-4 over 160k steps): 400 steps are 1/400 of VS3D's schedule. Seed 0
    # (docs/results.md, issue 13, seventh session): 1e-4 -> 3e-4 took the student's yaw median on
    # the train proposals from 53 to 31 deg and the paper's method from 1.67 / 5.64 / 3.94 to
    # 24.01 / 34.29 / 29.71 AP3D@0.5; 1e-3 broke the class head (every AP 0).
    student_lr: float = 3e-4
    student_samples: int = 32         # positives and as many negatives sampled a step (VS3D 64 + 64)
    # distill.rotation_weight (ours; VS3D's loss weights 1 / 5 / 2). At 5 the student's yaw on the teacher's
    # true positives reached 1.65x the teacher's (seed 2, twenty-ninth session; issue 13 asks at most 1.5x) and
    # the paper's method led raw UVPM by 0.63 points on seed 0 Easy. 25, the same three folders' student stage
    # (thirtieth session): 1.24x / 0.96x / 1.19x, every cell above raw by 4.99 or more. Two rounds of three fresh
    # demos with 25 (thirty-first session, docs/results.md issue 13): ratios 0.96x-1.16x (1.0x-1.43x over three
    # rounds at 5), 18 of 18 cells above both raw rows, by 1.68 or more. The AP gain on the mean (about 1-2
    # points) is within the rounds' own spread; the ratio's is not.
    student_rotation_weight: float = 25.0
    student_crop_jitter: float = 0.0  # distill.crop_jitter (ours; 0 = VS3D's fixed crops)
    # No mirrored frames (distill.mirror_augment 0, VS3D): a mirror turns right-hand traffic into
    # left-hand traffic, against the position input below. Thirteenth session (no position input), seed 0:
    # mirror 0.5 lifted the paper's method from 30.12 / 39.92 / 32.61 to 37.50 / 46.69 / 39.93 AP3D@0.5;
    # nineteenth session, seed 2: mirror 0 alone 27.72 / 31.97 / 30.61 and 1.48x, with the position
    # input 37.90 / 52.04 / 44.51 and 1.41x (mirror 0.5 without: 36.17 / 48.44 / 42.18, 1.93x).
    student_mirror: float = 0.0
    # The student read on the map and its mirror at test time (distill.student_flip, ours): measured
    # no better on the same folder (30.06 / 40.60 / 35.21, and its training yaw 27 -> 49 deg), so off.
    student_flip: bool = False
    student_world_rotation: float = 0.0  # distill.world_rotation, rad (ours; 0 = VS3D: never turned)
    # student.position_input (ours; the paper: off): the heads also read where the car stands, which
    # on a street says much about which way it faces. Nineteenth session (docs/results.md, issue 13),
    # with mirror 0: the student's yaw on the teacher's train TPs 1.41x (seed 2, was 1.93x) and 1.14x
    # (seed 1, was 1.29x). Variant 0 (VS3D's student) has no such input.
    student_position_input: bool = True
    student_crop: int = 32       # per-proposal XYZ crop (paper 128; 32 keeps ResNet50 fast on a CPU)
    mask_size: int = 16
    sa_grid: int = 8
    max_anchors: int = 256       # training anchors kept per frame (VS3D 1024)
    # Detection yaw: the paper's method (the student's own yaw, VS3D); the table adds `snapped`,
    # `geometric` and `proposal` as diagnostic rows.
    detect_rotation: str = PAPER_ROTATION
    snap_directions: int = 2
    pictures: int = 3            # val frames drawn
    picture_boxes: int = 8       # best-scoring detections drawn per picture
    oracle: bool = False         # also train an ORACLE student (labels as teacher; an upper bound, labelled)


QUICK = DemoSize(frames=8, teacher_epochs=2, uvpm_epochs=1, student_steps=6, pictures=1)


def demo_config(variant: int, size: DemoSize, out: Path, overrides: dict | None = None) -> Config:
    """The demo's config: variant N at the demo's sizes; `overrides` (a user's `--set`) win."""
    cfg = load_config(f"variant{int(variant)}", {
        "data.root": str(out / "data"), "data.cache_dir": str(out / "cache"),
        "student.crop_size": size.student_crop, "student.mask_size": size.mask_size,
        "student.sa_grid": size.sa_grid, "distill.max_anchors": size.max_anchors,
        "distill.steps_per_epoch": max(1, size.student_steps // 4), "distill.eval_every_epochs": 0,
        "teacher.epochs": size.teacher_epochs, "teacher.architecture": size.teacher_architecture,
        "teacher.learning_rate": size.teacher_lr, "teacher.dropout": size.teacher_dropout,
        "distill.learning_rate": size.student_lr, "distill.rotation_weight": size.student_rotation_weight,
        "distill.num_positives": size.student_samples, "distill.num_negatives": size.student_samples,
        "distill.crop_jitter": size.student_crop_jitter, "distill.teacher_flip": size.teacher_flip,
        "distill.mirror_augment": size.student_mirror, "distill.student_flip": size.student_flip,
        "distill.world_rotation": size.student_world_rotation,
        # VS3D's student has no position input (the config rejects one for its backbone)
        "student.position_input": bool(size.student_position_input) and variant_spec(variant).backbone != "vs3d",
        "distill.detect_rotation": size.detect_rotation, "distill.snap_directions": size.snap_directions, "uvpm.epochs": size.uvpm_epochs,
        "synthetic.frames": size.frames, **(overrides or {})})
    if cfg.student.proposals == "uvpm":  # recorded in the run folders, so `detect --model RUN` finds it
        cfg.uvpm.model_path = str((out / "uvpm" / "uvpm.keras").resolve())
    return cfg


class _Stages:
    def __init__(self, out: Path, stream):
        self.dir = out / "stages"
        self.stream = stream
        self.times = {}

    def done(self, name: str) -> bool:
        return (self.dir / f"{name}.done").is_file()

    def run(self, name: str, fn):
        if self.done(name):
            self.stream.write(f"[demo] {name}: done before, skipped\n")
            return
        self.stream.write(f"[demo] {name} ...\n")
        self.stream.flush()
        t = time.perf_counter()
        fn()
        self.times[name] = time.perf_counter() - t
        atomic_write_text(self.dir / f"{name}.done", f"{self.times[name]:.1f} s\n")
        self.stream.write(f"[demo] {name}: {self.times[name]:.1f} s\n")
        self.stream.flush()


def _check_resume(out: Path, cfg: Config) -> None:
    """A demo folder resumes only with the config it started with: finished stages would not match."""
    saved = out / "config.yaml"
    if not saved.is_file() or not any((out / "stages").glob("*.done")):
        return
    changed = [k for k, _, _ in changed_keys(cfg, config_to_dict(load_config(saved)))]  # defaults filled in
    if changed:
        raise ConfigError(f"{out} was started with another config ({', '.join(changed[:8])} differ); "
                          "resume it with the same --variant/--seed/--set values, or give another --out")


def run_demo(out_dir: str | Path, variant: int = 5, size: DemoSize | None = None, seed: int = 0,
             stream=None, overrides: dict | None = None) -> dict:
    """Run (or resume) every stage; returns the table rows as a dict and stage times.

    `overrides` are config values (`--set KEY=VALUE`) applied over the demo's own; a folder
    resumes only with the config it was started with.
    """
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.training.seeding import seed_run

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stream = stream or sys.stderr
    size = size or DemoSize()
    cfg = demo_config(variant, size, out, overrides)
    cfg.seed = seed
    _check_resume(out, cfg)
    seed_run(cfg)  # performance.deterministic: op determinism and one inter-op thread before the first stage
    save_config(cfg, out / "config.yaml")
    data, cache = out / "data", out / "cache"
    st = _Stages(out, stream)
    teacher_path = out / "teacher" / "teacher.keras"
    uvpm_path = out / "uvpm" / "uvpm.keras"
    t0 = time.perf_counter()

    def synthetic():
        from wspct3d_tf.data.synthetic import generate_dataset

        generate_dataset(data, frames=size.frames, seed=seed, val_fraction=0.5, cfg=cfg.synthetic,
                         show_progress=True)

    def crops():
        from wspct3d_tf.data.crops import generate_crops_from_scenes

        # Crop locations include the train frames' UPM proposals (unsupervised, cached by
        # `prepare`), labelled by 2D-box overlap only: the teacher learns on what it scores.
        generate_crops_from_scenes(data, out / "crops", split=cfg.data.train_split, seed=seed,
                                   crop_size=cfg.teacher.crop_size, style=size.teacher_crops,
                                   proposal_cache=cache if size.teacher_crops == "proposals" else None)

    def teacher():
        from wspct3d_tf.training.teacher_trainer import train_teacher

        train_teacher(cfg.teacher, out / "crops", out / "teacher", seed=seed, verbose=2)

    def prepare():
        from wspct3d_tf.proposals.prepare import prepare_dataset

        # Proposal yaw from UPM's geometric rotation: running the teacher on every anchor's
        # crop here would cost more than the whole student training on 2 CPU cores. The
        # teacher scores the kept anchors once, at distillation (pipeline.precompute_...).
        # Variant 5 also caches the train frames' test-mode UPM proposals: train_uvpm reads them
        # (proposal_cache) instead of re-proposing with the teacher rotating every anchor (~18 s
        # a frame on 2 cores); its pseudo targets still take the teacher's score and viewpoint.
        train_modes = ("train", "test") if cfg.student.proposals == "uvpm" else ("train",)
        prepare_dataset(KittiDataset(data, split=cfg.data.train_split), cfg, cache, modes=train_modes)
        prepare_dataset(KittiDataset(data, split=cfg.data.val_split), cfg, cache, modes=("test",))

    def uvpm():
        from wspct3d_tf.proposals.uvpm_module import make_uvpm_proposer
        from wspct3d_tf.training.pipeline import cache_proposals
        from wspct3d_tf.training.uvpm_trainer import train_uvpm

        train_uvpm(cfg, data, out / "uvpm", split=cfg.data.train_split, teacher_path=teacher_path,
                   cache_dir=out / "uvpm" / "cache", proposal_cache=cache, verbose=2)
        proposer = make_uvpm_proposer(uvpm_path, cfg)
        # Proposal yaw: UVPM's own rotation head (no teacher on the proposals: the teacher's
        # viewpoint, 28.6 deg median error in an earlier 24-frame demo, made the boxes miss at IoU 0.5).
        cache_proposals(KittiDataset(data, split=cfg.data.train_split), cfg, cache, proposer, "uvpm",
                        modes=("train",))
        cache_proposals(KittiDataset(data, split=cfg.data.val_split), cfg, cache, proposer, "uvpm",
                        modes=("test",))

    def student():
        from wspct3d_tf.training.student_trainer import train_student

        train_student(cfg, out / "student", teacher=teacher_path, data_root=data, cache_dir=cache,
                      steps=size.student_steps, evaluate=False)

    def diagnose():
        from wspct3d_tf.evaluation.diagnosis import diagnose as diagnose_signal
        from wspct3d_tf.evaluation.diagnosis import format_summary

        rep = diagnose_signal(KittiDataset(data, split=cfg.data.train_split), cache, cfg,
                              student=out / "student" / "student.keras")
        atomic_write_json(out / "diagnosis.json", rep)
        stream.write(format_summary(rep, "signal diagnosis (train proposals; labels read for diagnosis only)"))

    def oracle():
        from wspct3d_tf.evaluation.diagnosis import write_oracle_cache
        from wspct3d_tf.training.student_trainer import train_student

        oracle_cache = write_oracle_cache(KittiDataset(data, split=cfg.data.train_split), cache,
                                          out / "oracle_cache", cfg, stream=stream)
        train_student(cfg, out / "oracle_student", teacher=None, data_root=data, cache_dir=oracle_cache,
                      steps=size.student_steps, evaluate=False)

    def evaluate():
        from wspct3d_tf.inference.ablation import (paper_rows, proposals_row, rotation_rows, student_row,
                                                   untrained_student, write_tables)
        from wspct3d_tf.inference.detector import load_student

        val = KittiDataset(data, split=cfg.data.val_split)
        trained = load_student(out / "student" / "student.keras")
        name = f"variant {variant} student ({size.student_steps} steps)"
        # First row: the configured yaw (default the paper's, the student's own), its results kept.
        rows = rotation_rows(name, trained, cfg, val, cache, results_dir=out / "results" / "data")
        if size.oracle and (out / "oracle_student" / "student.keras").is_file():
            rows += rotation_rows(f"ORACLE teacher (labels): variant {variant} student ({size.student_steps} steps)",
                                  load_student(out / "oracle_student" / "student.keras"), cfg, val, cache,
                                  modes=(cfg.distill.detect_rotation, "snapped"))
        untrained, shared = untrained_student(cfg), {}
        rows += [student_row(f"untrained student, rotation {m}", untrained, cfg, val, cache, rotation=m,
                             predictions=shared) for m in ("student", "snapped")]
        rows.append(proposals_row(f"raw {cfg.student.proposals.upper()} proposals", cfg, val, cache,
                                  cfg.student.proposals))
        if cfg.student.proposals != "upm":
            rows.append(proposals_row("raw UPM proposals", cfg, val, cache, "upm"))
        md = write_tables(rows + paper_rows(), out, extra={"size": dataclasses.asdict(size), "variant": variant},
                          notes=[format_options_of_ours(cfg)])
        atomic_write_text(out / "table.md", md)
        atomic_write_text(out / "table.json", (out / "ablation.json").read_text())
        stream.write(md)

    def pictures():
        from wspct3d_tf.data.kitti import read_labels
        from wspct3d_tf.visualization import colors
        from wspct3d_tf.visualization.overlay import frame_picture, save_picture

        val = KittiDataset(data, split=cfg.data.val_split)
        for fid in val.frame_ids[: size.pictures]:
            det = read_labels(out / "results" / "data" / f"{fid}.txt")
            det = det.select(np.argsort(-det.score, kind="stable")[: size.picture_boxes])  # readable
            pic = frame_picture(val.points(fid), val.image(fid), val.calib(fid), labels=val.labels(fid),
                                extra_boxes=[(det.boxes3d(), colors.PREDICTION,
                                              f"student, top {len(det)} (score >= {det.score.min():.2f})"
                                              if len(det) else "student (none)")])
            save_picture(out / "pictures" / f"{fid}.png", pic)

    order = [("synthetic", synthetic), ("prepare", prepare), ("crops", crops), ("teacher", teacher)]
    if cfg.student.proposals == "uvpm":
        order.append(("uvpm", uvpm))
    order += [("student", student), ("diagnose", diagnose)]
    if size.oracle:
        order.append(("oracle", oracle))
    order += [("evaluate", evaluate), ("pictures", pictures)]
    for name, fn in order:
        st.run(name, fn)
    total = time.perf_counter() - t0
    summary = {"stage_seconds": st.times, "total_seconds": total,
               "table": json.loads((out / "table.json").read_text())}
    atomic_write_json(out / "demo_summary.json", summary)
    stream.write(f"[demo] finished in {total:.0f} s; table: {out / 'table.md'}, pictures: {out / 'pictures'}\n")
    return summary

"""Per-stage timings of the pipeline on real or synthetic frames (`tools/benchmark.py`).

Each stage times one public API call per frame (or per repeat), `repeats` times per
frame after one untimed warm-up call (tracing, caches), and reports the median and
90th percentile in ms plus the process's peak resident memory (VmHWM from
/proc/self/status; reset before each stage where the kernel allows, so the peak is
that stage's own high-water mark when stages run one after another).

Stages and what they time (the inputs are those of the other modules' own
benchmarks: `proposals.upm.benchmark_upm`, `models.factory.benchmark_student`
inputs, `evaluation.benchmark.synthetic_annotations`):

    xyz_map        proposals.xyz_map.build_xyz_map on the frame's scan (N points)
    plane          proposals.plane.fit_ground_plane (RANSAC) on the scan
    upm            UPM.propose, test mode (score, rotation, alignment, D_c, NMS)
    uvpm           UVPMProposer.propose (randomly initialised network: speed only)
    teacher_crops  the frame's UPM proposals through `TeacherRotation.predict` (crops + the
                   config's teacher, read twice with `distill.teacher_flip`), as the distillation
                   scores its training proposals
    student        the config's student on the frame's proposals (padded to max_proposals)
    nms            geometry.nms.nms_2d on the image boxes of the anchors scoring > 0.8
    evaluation     evaluation.kitti_eval.evaluate on `frames` synthetic annotated frames
    end_to_end     inference.end_to_end.EndToEndDetector.detect (points -> boxes in one graph,
                   UPM proposals, the config's student with random weights)
    train_step     (no frames needed) the full distillation train step per variant, ms and
                   steps / s on synthetic frames of different proposal counts, with the
                   config's `performance` options (benchmarks.train_bench.time_train_step)
    input_pipeline (no frames needed) batches / s of the train input pipeline alone, model
                   replaced by a no-op ("memory" and "tfrecord" on synthetic frames)
    teacher_train  (no frames needed) the config's teacher, one `train_on_batch` step of
                   `teacher.batch_size` random crops (teacher_trainer.benchmark_teacher)
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from wspct3d_tf.config import Config
from wspct3d_tf.utils.memory import reset_peak_memory, vm_hwm_mb

FRAME_STAGES = ("xyz_map", "plane", "upm", "uvpm", "teacher_crops", "student", "nms", "evaluation", "end_to_end")
TRAIN_STAGES = ("train_step", "input_pipeline", "teacher_train")  # synthetic, sized by the config alone
STAGES = FRAME_STAGES + TRAIN_STAGES
DEFAULT_IMAGE_SHAPE = (375, 1242)  # KITTI (H, W) when a frame has no image


# --------------------------------------------------------------------------- results

@dataclasses.dataclass
class StageResult:
    """Timings of one stage.

    Attributes:
        stage: stage name.
        input: what one timed call got (e.g. "6 frames, median 120k points").
        times_ms: every timed call, ms.
        peak_mb: VmHWM after the stage, MiB (None off Linux).
        extra: stage-specific counts (points, proposals, ...).
    """

    stage: str
    input: str
    times_ms: list
    peak_mb: float | None
    extra: dict = dataclasses.field(default_factory=dict)

    @property
    def median_ms(self) -> float:
        return float(np.median(self.times_ms))

    @property
    def p90_ms(self) -> float:
        return float(np.percentile(self.times_ms, 90))

    def as_dict(self) -> dict:
        return {"stage": self.stage, "input": self.input, "median_ms": round(self.median_ms, 2),
                "p90_ms": round(self.p90_ms, 2), "calls": len(self.times_ms),
                "peak_mb": None if self.peak_mb is None else round(self.peak_mb, 1), **self.extra}

    def line(self) -> str:
        peak = "-" if self.peak_mb is None else f"{self.peak_mb:.0f}"
        return f"{self.stage:<14} {self.input:<44} {self.median_ms:>10.1f} {self.p90_ms:>10.1f} {peak:>8}"


def format_table(results) -> str:
    """One line per stage: stage, input, median ms, p90 ms, peak MB."""
    head = f"{'stage':<14} {'input':<44} {'median_ms':>10} {'p90_ms':>10} {'peak_MB':>8}"
    return "\n".join([head, "-" * len(head)] + [r.line() for r in results])


def _time(fn, repeats: int, warmup: int = 1) -> list:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(1e3 * (time.perf_counter() - t))
    return out


# --------------------------------------------------------------------------- frames

@dataclasses.dataclass
class Frame:
    """What the stages need of one frame (loaded once, outside the timings)."""

    frame_id: str
    points: np.ndarray  # [N, 4]
    calib: object
    image: np.ndarray | None  # [H, W, 3] uint8
    image_shape: tuple
    plane: np.ndarray | None = None  # filled by the plane stage or on demand
    xyz_map: np.ndarray | None = None
    proposals: object = None


def load_frames(dataset, frame_ids) -> list[Frame]:
    """Frames of a `KittiDataset` (images when image_2/ exists)."""
    has_img = (dataset.dir / "image_2").is_dir()
    out = []
    for fid in frame_ids:
        img = dataset.image(fid) if has_img else None
        out.append(Frame(fid, dataset.points(fid), dataset.calib(fid), img,
                         tuple(img.shape[:2]) if img is not None else DEFAULT_IMAGE_SHAPE))
    return out


def synthetic_dataset(out: str | Path, frames: int, seed: int = 0):
    """A freshly generated synthetic KITTI folder (data.synthetic) with `frames` frames."""
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.data.synthetic import generate_dataset

    generate_dataset(out, frames=frames, seed=seed, val_fraction=0.5)
    return KittiDataset(out, split=None)


# --------------------------------------------------------------------------- stages

class _Bench:
    """Stage runners sharing frames and lazily derived per-frame data."""

    def __init__(self, frames: list[Frame], cfg: Config, repeats: int, eval_frames: int):
        self.frames = frames
        self.cfg = cfg
        self.repeats = repeats
        self.eval_frames = eval_frames
        self._upm = None
        n = np.median([len(f.points) for f in frames]) if frames else 0
        self.desc = f"{len(frames)} frames, ~{n / 1000:.0f}k points"

    @property
    def upm(self):
        if self._upm is None:
            from wspct3d_tf.proposals.upm import UPM

            self._upm = UPM(self.cfg.upm, self.cfg.xyz_map)
        return self._upm

    def _map(self, f: Frame) -> np.ndarray:
        if f.xyz_map is None:
            from wspct3d_tf.proposals.xyz_map import build_xyz_map

            f.xyz_map = build_xyz_map(f.points, self.cfg.xyz_map)
        return f.xyz_map

    def _plane(self, f: Frame) -> np.ndarray:
        if f.plane is None:
            from wspct3d_tf.proposals.plane import fit_ground_plane

            f.plane = fit_ground_plane(f.points, f.calib, self.cfg.plane).plane
        return f.plane

    def _props(self, f: Frame):
        if f.proposals is None:
            f.proposals = self.upm.propose(self._map(f), self._plane(f), f.calib, f.image_shape, training=False)
        return f.proposals

    def per_frame(self, fn) -> list:
        times = []
        for f in self.frames:
            times += _time(lambda: fn(f), self.repeats)
        return times

    # each returns (input description, times, extra)
    def xyz_map(self):
        from wspct3d_tf.proposals.xyz_map import build_xyz_map

        return self.desc, self.per_frame(lambda f: build_xyz_map(f.points, self.cfg.xyz_map)), {}

    def plane(self):
        from wspct3d_tf.proposals.plane import fit_ground_plane

        return self.desc, self.per_frame(lambda f: fit_ground_plane(f.points, f.calib, self.cfg.plane)), {}

    def upm_stage(self):
        for f in self.frames:
            self._map(f), self._plane(f)
        times = self.per_frame(lambda f: self.upm.propose(f.xyz_map, f.plane, f.calib, f.image_shape,
                                                          training=False))
        counts = [len(self._props(f)) for f in self.frames]
        return f"{len(self.frames)} XYZ maps {self.cfg.xyz_map.height}x{self.cfg.xyz_map.width}", times, {
            "proposals_median": float(np.median(counts))}

    def uvpm(self):
        from wspct3d_tf.models.uvpm import build_uvpm
        from wspct3d_tf.proposals.uvpm_module import make_uvpm_proposer

        proposer = make_uvpm_proposer(build_uvpm(self.cfg.uvpm), self.cfg)
        for f in self.frames:
            self._map(f), self._plane(f)
        times = self.per_frame(lambda f: proposer.propose(f.xyz_map, f.plane, f.calib, f.image_shape))
        return f"{len(self.frames)} maps, {self.cfg.uvpm.num_input_points} anchor pts", times, {}

    def teacher_crops(self):
        from wspct3d_tf.models.teacher import TeacherRotation, build_teacher

        tc = self.cfg.teacher
        provider = TeacherRotation(build_teacher(tc.architecture, tc.crop_size, tc.viewpoint_bins),
                                   batch_size=self.cfg.distill.teacher_batch, flip=self.cfg.distill.teacher_flip)
        frames = [f for f in self.frames if f.image is not None]
        if not frames:
            raise ValueError("teacher_crops needs camera images (image_2/)")
        for f in frames:
            self._props(f)
        times = []
        for f in frames:
            times += _time(lambda: provider.predict(f.image, self._props(f).image_boxes), self.repeats)
        median = float(np.median([len(self._props(f)) for f in frames]))
        looks = "two looks" if provider.flip else "one look"
        return f"{median:.0f} crops {tc.crop_size}px/frame, {tc.architecture}, {looks}", times, {
            "proposals_median": median}

    def student(self):
        import tensorflow as tf

        from wspct3d_tf.models.factory import build_student

        sc = self.cfg.student
        mc = self.cfg.xyz_map
        model = build_student(sc, (mc.height, mc.width, len(mc.channels)))
        forward = tf.function(lambda x: model(x, training=False), reduce_retracing=True)
        pad = self.cfg.upm.max_proposals

        def inputs(f):
            p = self._props(f)
            boxes = np.tile(np.array([[0.0, 0.0, 0.1, 0.1]], np.float32), (pad, 1))
            centers = np.zeros((pad, 3), np.float32)
            k = min(len(p), pad)
            boxes[:k], centers[:k] = p.map_boxes[:k], p.bottom_centers_velo[:k]
            return {"xyz_map": tf.constant(self._map(f)[None].astype(np.float32)), "boxes": tf.constant(boxes),
                    "box_indices": tf.zeros([pad], tf.int32), "bottom_centers": tf.constant(centers)}

        feeds = [inputs(f) for f in self.frames]
        times = []
        for x in feeds:
            times += _time(lambda: np.asarray(forward(x)["class_prob"]), self.repeats)
        return (f"variant {sc.variant}, {pad} props, crop {sc.crop_size}", times,
                {"params": int(model.count_params())})

    def nms(self):
        from wspct3d_tf.geometry.boxes import project_boxes_to_image
        from wspct3d_tf.geometry.nms import nms_2d

        u = self.cfg.upm
        sets = []
        for f in self.frames:
            anchors = self.upm.score_anchors(self._map(f), self._plane(f), f.calib)
            keep = np.nonzero(anchors.scores > u.test_score_threshold)[0]
            boxes = self.upm.initial_boxes(anchors.centers[keep], u.box_size)
            img, ok = project_boxes_to_image(boxes, f.calib.P2, f.image_shape)
            sets.append((img[ok], anchors.scores[keep][ok]))
        times = []
        for b, s in sets:
            times += _time(lambda: nms_2d(b, s, u.nms_iou, u.max_proposals), self.repeats)
        n = np.median([len(b) for b, _ in sets])
        return f"~{n:.0f} anchor boxes/frame, IoU {u.nms_iou}", times, {}

    def end_to_end(self):
        import tensorflow as tf

        from wspct3d_tf.inference.end_to_end import EndToEndDetector, calib_inputs
        from wspct3d_tf.models.factory import build_student

        sc, mc = self.cfg.student, self.cfg.xyz_map
        module = EndToEndDetector(build_student(sc, (mc.height, mc.width, len(mc.channels))), self.cfg)
        feeds = [dict(points=tf.constant(f.points), **calib_inputs(f.calib),
                      image_shape=tf.constant(f.image_shape, tf.int32),
                      plane=tf.constant(self._plane(f), tf.float64)) for f in self.frames]
        times = []
        for x in feeds:
            times += _time(lambda: module.detect(**x)["scores"].numpy(), self.repeats)
        return f"{len(self.frames)} scans, student variant {sc.variant} crop {sc.crop_size}", times, {}

    def evaluation(self):
        from wspct3d_tf.evaluation.benchmark import synthetic_annotations
        from wspct3d_tf.evaluation.kitti_eval import evaluate

        gts, dts = synthetic_annotations(self.eval_frames, self.cfg.seed)
        times = _time(lambda: evaluate(gts, dts, classes=("Car",), iou_thresholds=(0.3, 0.5),
                                       metrics=("R11", "R40"), kinds=("bbox", "bev", "3d", "aos")),
                      self.repeats, warmup=0)
        return f"{self.eval_frames} frames, Car, all kinds, R11+R40", times, {}


def run_benchmark(dataset, frame_ids, cfg: Config, stages=STAGES, repeats: int = 3,
                  eval_frames: int = 3769, log=print, variants=None,
                  input_modes=("memory", "tfrecord")) -> list[StageResult]:
    """Time each stage (module doc) and return its results, in the order given.

    Args:
        dataset: `KittiDataset` (real or synthetic frames).
        frame_ids: frames to use.
        cfg: project config (map, plane, UPM, UVPM, teacher, student settings).
        stages: stage names (subset of `STAGES`).
        repeats: timed calls per frame (evaluation: timed calls in total).
        eval_frames: synthetic annotated frames for the evaluation stage (KITTI val: 3769).
        log: called with each stage's table line as it finishes (None: quiet).
        variants: train_step: the variants to time (default: the config's).
        input_modes: input_pipeline: the pipelines to time.
    """
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise ValueError(f"unknown stages {unknown}; known: {', '.join(STAGES)}")
    results = []
    for name in [s for s in stages if s in TRAIN_STAGES]:
        for r in train_stage_results(name, cfg, repeats, variants or [cfg.student.variant], input_modes):
            results.append(r)
            if log is not None:
                log(r.line())
    stages = [s for s in stages if s not in TRAIN_STAGES]
    if not stages:
        return results
    bench = _Bench(load_frames(dataset, frame_ids), cfg, repeats, eval_frames)
    runners = {"xyz_map": bench.xyz_map, "plane": bench.plane, "upm": bench.upm_stage, "uvpm": bench.uvpm,
               "teacher_crops": bench.teacher_crops, "student": bench.student, "nms": bench.nms,
               "evaluation": bench.evaluation, "end_to_end": bench.end_to_end}
    for name in stages:
        reset_peak_memory()
        desc, times, extra = runners[name]()
        results.append(StageResult(name, desc, times, vm_hwm_mb(), extra))
        if log is not None:
            log(results[-1].line())
    return results


def train_stage_results(name: str, cfg: Config, repeats: int, variants, input_modes) -> list[StageResult]:
    """StageResults of the train_step (one per variant) or input_pipeline (one per mode) stage."""
    import copy

    from wspct3d_tf.benchmarks import train_bench as tb
    from wspct3d_tf.models.factory import variant_student_config

    out = []
    if name == "train_step":
        for v in variants:
            c = copy.deepcopy(cfg)
            s = c.student
            arch = ("variant", "proposals", "backbone", "num_sa_blocks")  # what the variant fixes
            c.student = variant_student_config(v, **{f.name: getattr(s, f.name) for f in dataclasses.fields(s)
                                                     if f.name not in arch})
            reset_peak_memory()
            r = tb.time_train_step(c, calls=max(1, repeats))
            p = c.performance
            out.append(StageResult(
                f"train_step v{v}", f"crop {s.crop_size}, {r.proposals} props, {p.precision}"
                f"{', XLA' if p.jit_compile else ''}", r.step_ms, vm_hwm_mb(),
                {key: val for key, val in r.as_dict().items() if key != "step_ms"}))
    elif name == "teacher_train":
        from wspct3d_tf.training.teacher_trainer import benchmark_teacher

        tc = cfg.teacher
        reset_peak_memory()
        r = benchmark_teacher(tc.architecture, tc.crop_size, tc.batch_size, repeats=max(1, repeats),
                              train_steps=max(1, repeats), seed=cfg.seed)
        out.append(StageResult("teacher_train", f"{tc.batch_size} crops {tc.crop_size}px, {tc.architecture}",
                               r["train_step_ms"], vm_hwm_mb(), {k: v for k, v in r.items() if k != "train_step_ms"}))
    else:
        for mode in input_modes:
            reset_peak_memory()
            r = tb.time_input_pipeline(copy.deepcopy(cfg), mode, repeats=max(1, repeats))
            # times_ms: ms per batch of each repeat, so median_ms is the time a batch takes
            out.append(StageResult(f"input_{mode}", f"{r['source']}, {r['max_anchors']} anchors",
                                   [1e3 / x for x in r["all_batches_per_s"]], vm_hwm_mb(), r))
    return out

"""Library side of `tools/detect.py`: model resolution, raw-frame sources, frame loop, pictures.

The loop's error policy (documented for users and tested in tests/test_hardening.py):
a frame whose input is bad (a truncated or empty `.bin`, a malformed calib, a missing
file) is reported with the error, which names the file, and skipped: no result file
is written for it (one left by an earlier run is removed, so evaluation never scores
a stale file), the other frames are still processed, and the command exits
non-zero listing the failed frames. Errors writing results (disk full, permission)
stop the run at once: the result file being written is never left half-written
(`utils.io.atomic_write_text`), and files from earlier frames stay intact.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np

from wspct3d_tf.config import Config, load_config
from wspct3d_tf.data.calibration import Calibration, read_calibration
from wspct3d_tf.data.dataset import frame_fingerprint
from wspct3d_tf.data.kitti import ObjectLabels, read_image, read_velodyne, validate_frame_id
from wspct3d_tf.errors import CheckpointError, DataFormatError, MissingDataError

log = logging.getLogger(__name__)

STUDENT_FILE = "student.keras"  # what train_student writes into its run folder
CONFIG_FILE = "config.yaml"  # the resolved config train_student writes next to it
KITTI_IMAGE_SHAPE = (375, 1242)  # (H, W) of most KITTI object frames; raw frames without an image


# --------------------------------------------------------------------------- model + config

def resolve_model(model: str | Path) -> tuple[Path, Path | None]:
    """A student `.keras` file or a train_student run folder -> (student file, config file or None).

    Args:
        model: `RUN_DIR` (holding student.keras and config.yaml) or a `.keras` file
            (its folder's config.yaml is used when present).

    Raises:
        CheckpointError: neither a `.keras` file nor a folder holding student.keras.
    """
    p = Path(model)
    if p.is_dir():
        student = p / STUDENT_FILE
        if not student.is_file():
            raise CheckpointError(f"run folder {p} holds no {STUDENT_FILE} (expected the folder "
                                  "tools/train_student.py --out wrote, or a .keras file)")
    elif p.is_file():
        student = p
    else:
        raise CheckpointError(f"student model not found: {p} (a .keras file or a train_student run folder)")
    cfg = student.parent / CONFIG_FILE
    return student, (cfg if cfg.is_file() else None)


def resolve_config(config: str | Path | None, model_config: Path | None, overrides: dict | None = None,
                   proposals: str | None = None) -> Config:
    """The detector's config: `--config`, else the run folder's config.yaml, else defaults.

    `proposals` ("upm" / "uvpm") overrides `student.proposals` (the defaults say "uvpm",
    variant 5).
    """
    cfg = load_config(config if config is not None else model_config, overrides)
    if proposals is not None:
        cfg.student.proposals = proposals
    return cfg


def make_detector(model: str | Path, cfg: Config, cache_dir: str | Path | None = None,
                  uvpm_model: str | Path | None = None):
    """A `Detector` on the student at `model` (file or run folder) with the config's proposer.

    Args:
        model: student `.keras` file (or run folder).
        cfg: resolved config.
        cache_dir: derived-data cache (maps, planes, proposals), or None.
        uvpm_model: trained `uvpm.keras` for `student.proposals == "uvpm"` (default
            `cfg.uvpm.model_path`); without one, cached UVPM test proposals are needed.
    """
    from wspct3d_tf.inference.detector import Detector, load_student

    student_path, model_cfg = resolve_model(model)
    model_cfg_dir = model_cfg.parent if model_cfg is not None else None
    student = load_student(student_path)
    proposer = None
    if cfg.student.proposals == "uvpm":
        path = uvpm_model or cfg.uvpm.model_path
        if path and not uvpm_model and model_cfg_dir is not None and not Path(path).is_absolute():
            path = model_cfg_dir / path  # a run folder's config.yaml names its UVPM model relative to itself
        if path:
            from wspct3d_tf.proposals.upm import UPM
            from wspct3d_tf.proposals.uvpm_module import UVPMProposer
            from wspct3d_tf.training.uvpm_trainer import load_uvpm

            proposer = UVPMProposer(load_uvpm(path), cfg.uvpm, UPM(cfg.upm, cfg.xyz_map))
        elif cache_dir is None:
            raise MissingDataError("UVPM proposals (student.proposals = uvpm) need --uvpm-model (a trained "
                                   "uvpm.keras) or --cache-dir holding cached UVPM test proposals "
                                   "(tools/prepare_data.py); or pass --proposals upm")
    return Detector(student, cfg, proposer=proposer, cache_dir=cache_dir)


# --------------------------------------------------------------------------- raw frames

class RawFrameSource:
    """A single frame from a `.bin` + calib pair (and optional image): no KITTI layout needed.

    Has the part of `KittiDataset`'s interface the detector and pictures use.

    Args:
        bin_path: velodyne `.bin` (float32 x4 per point).
        calib_path: KITTI calib file.
        image_path: camera image (PNG), or None (image boxes clipped to 375 x 1242).
        frame_id: result file name; default the `.bin` stem.
    """

    has_labels = False
    has_planes = False
    subset = "raw"

    def __init__(self, bin_path: str | Path, calib_path: str | Path, image_path: str | Path | None = None,
                 frame_id: str | None = None):
        self.bin_path = Path(bin_path)
        self.calib_path = Path(calib_path)
        self.image_path = Path(image_path) if image_path else None
        for p in (self.bin_path, self.calib_path) + ((self.image_path,) if self.image_path else ()):
            if not p.is_file():
                raise MissingDataError(f"file not found: {p}")
        # a raw file's name need not be a frame id ("my frame.v2.bin"): its result file gets a safe stem
        self.frame_ids = [validate_frame_id(frame_id or raw_frame_id(self.bin_path))]
        # Detector looks for DIR/image_2 to decide whether images exist; the raw frame has none there
        self.dir = self.bin_path.parent / ".no-kitti-layout"
        self._image_shape = None

    def __len__(self) -> int:
        return 1

    def _check(self, frame_id: str) -> None:
        if frame_id != self.frame_ids[0]:
            raise MissingDataError(f"raw frame source holds only {self.frame_ids[0]!r}, not {frame_id!r}")

    def points(self, frame_id: str) -> np.ndarray:
        self._check(frame_id)
        return read_velodyne(self.bin_path)

    def calib(self, frame_id: str) -> Calibration:
        self._check(frame_id)
        return read_calibration(self.calib_path)

    @property
    def has_image(self) -> bool:
        return self.image_path is not None

    def image(self, frame_id: str) -> np.ndarray:
        self._check(frame_id)
        if self.image_path is None:
            raise MissingDataError(f"no image given for raw frame {frame_id} (pass --image)")
        return read_image(self.image_path)

    def image_shape(self, frame_id: str) -> tuple[int, int]:
        self._check(frame_id)
        if self.image_path is None:
            return KITTI_IMAGE_SHAPE
        if self._image_shape is None:
            self._image_shape = tuple(self.image(frame_id).shape[:2])
        return self._image_shape

    def source_fingerprint(self, frame_id: str) -> str:
        self._check(frame_id)
        return frame_fingerprint(self.bin_path, self.calib_path)

    def plane(self, frame_id: str) -> None:
        return None  # estimated by RANSAC (fallback y = 1.73 m)

    def labels(self, frame_id: str) -> ObjectLabels:
        raise MissingDataError(f"raw frame {frame_id} has no labels")


def raw_frame_id(bin_path: str | Path) -> str:
    """A frame id (result file stem) from any `.bin` name: characters other than letters,
    digits, '_' and '-' become '_' ("my frame.v2.bin" -> "my_frame_v2")."""
    import re

    stem = re.sub(r"[^A-Za-z0-9_\-]", "_", Path(bin_path).stem)[:64]
    return stem if stem.strip("_") else "frame"


def source_has_image(source) -> bool:
    """Whether the source (KittiDataset or RawFrameSource) has camera images."""
    if isinstance(source, RawFrameSource):
        return source.has_image
    return (source.dir / "image_2").is_dir()


# --------------------------------------------------------------------------- frame loop

@dataclasses.dataclass
class DetectReport:
    """What a detection run did.

    Attributes:
        written: {frame_id: result file}.
        detections: {frame_id: number of detections}.
        pictures: written picture files.
        failed: {frame_id: error message (names the offending file)}.
    """

    written: dict = dataclasses.field(default_factory=dict)
    detections: dict = dataclasses.field(default_factory=dict)
    pictures: list = dataclasses.field(default_factory=list)
    failed: dict = dataclasses.field(default_factory=dict)


def detect_frames(detector, source, frame_ids, out_dir: str | Path, pictures: bool = False,
                  picture_dir: str | Path | None = None, show_progress: bool = True) -> DetectReport:
    """Detect, write one KITTI result file per frame (16 fields, atomic), optionally pictures.

    Bad input of one frame (DataFormatError / MissingDataError naming the file) is
    recorded in `failed` and that frame skipped (module doc); write errors propagate.

    Args:
        detector: `inference.detector.Detector`.
        source: `KittiDataset` or `RawFrameSource`.
        frame_ids: frames to run.
        out_dir: folder for NNNNNN.txt result files.
        pictures: also write OUT/pictures/NNNNNN.png (camera + BEV overlay).
        picture_dir: where pictures go (default OUT/pictures).
        show_progress: progress bar.

    Returns:
        `DetectReport`.
    """
    from wspct3d_tf.inference.detector import write_results
    from wspct3d_tf.utils.progress import progress

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pic_dir = Path(picture_dir) if picture_dir else out / "pictures"
    report = DetectReport()
    ids = list(frame_ids)
    for fid in (progress(ids, desc="detect") if show_progress else ids):
        try:
            labels, props = detector.detect_frame(source, fid, return_proposals=True)
        except (DataFormatError, MissingDataError) as e:
            log.error("frame %s skipped: %s", fid, e)
            report.failed[fid] = str(e)
            stale = out / f"{fid}.txt"
            if stale.is_file():  # an earlier run's result for this frame: evaluate would score it
                stale.unlink()
                log.warning("removed %s from an earlier run (frame %s failed now)", stale, fid)
            continue
        report.written[fid] = write_results(out, fid, labels)
        report.detections[fid] = len(labels)
        if pictures:
            pic = detection_picture(source, fid, labels, props)
            if pic is not None:
                from wspct3d_tf.visualization.overlay import save_picture

                report.pictures.append(save_picture(pic_dir / f"{fid}.png", pic))
    return report


def detection_picture(source, frame_id: str, detections: ObjectLabels | None = None, proposals=None,
                      show_labels: bool = True, width: int | None = None) -> np.ndarray | None:
    """Camera overlay above a BEV of one frame: GT (if labels exist), proposals, detections.

    Without a camera image the picture is the BEV alone.

    Returns:
        [H, W, 3] uint8 RGB.
    """
    from wspct3d_tf.visualization import colors
    from wspct3d_tf.visualization.bev import draw_bev
    from wspct3d_tf.visualization.overlay import frame_picture

    points = source.points(frame_id)
    calib = source.calib(frame_id)
    labels = source.labels(frame_id) if (show_labels and source.has_labels) else None
    extra = []
    if proposals is not None and len(proposals):
        extra.append((np.asarray(proposals.boxes, np.float64), colors.PROPOSAL, f"proposals ({len(proposals)})"))
    if detections is not None and len(detections):
        extra.append((detections.boxes3d(), colors.PREDICTION, f"detections ({len(detections)})"))
    if not source_has_image(source):
        entries = ([(labels.boxes3d(), colors.GT, f"GT ({len(labels)})")] if labels is not None and len(labels)
                   else [])
        return draw_bev(points, calib, entries + extra)
    return frame_picture(points, source.image(frame_id), calib, labels=labels, extra_boxes=extra, width=width)


def frame_proposals(source, frame_id: str, cfg: Config, cache_dir: str | Path | None = None,
                    module: str = "upm"):
    """Test-mode proposals of a frame: the cache's when present, else UPM's (then cached).

    Args:
        module: "upm" or "uvpm" (UVPM proposals must be cached: tools/prepare_data.py).
    """
    from wspct3d_tf.proposals.cache import FrameCache

    cache = FrameCache(cache_dir, source=source) if cache_dir is not None else None
    if cache is not None:
        props = cache.load_proposals(module, "test", frame_id)
        if props is not None:
            return props
    if module != "upm":
        raise MissingDataError(f"no cached {module} test proposals for {frame_id} under {cache_dir} "
                               "(run tools/prepare_data.py)")
    from wspct3d_tf.proposals.plane import ground_plane
    from wspct3d_tf.proposals.upm import UPM
    from wspct3d_tf.proposals.xyz_map import build_xyz_map

    points, calib = source.points(frame_id), source.calib(frame_id)
    xyz = cache.load_xyz_map(frame_id) if cache is not None else None
    if xyz is None:
        xyz = build_xyz_map(points, cfg.xyz_map)
        if cache is not None:
            cache.save_xyz_map(frame_id, xyz)
    plane = ground_plane(source, frame_id, cfg.plane, cache=cache, points=points, calib=calib)
    props = UPM(cfg.upm, cfg.xyz_map).propose(xyz, plane, calib, source.image_shape(frame_id), training=False)
    if cache is not None:
        cache.save_proposals(module, "test", frame_id, props)
    return props


def overview_picture(source, frame_id: str, detections: ObjectLabels | None = None, proposals=None,
                     width: int = 1242, px_per_m: float = 8.0) -> np.ndarray:
    """Camera overlay of everything above two BEVs side by side: GT + proposals | GT + detections.

    GT (when the frame has labels) is green, proposals yellow, detections red.

    Args:
        source: `KittiDataset` or `RawFrameSource`.
        frame_id: frame.
        detections: the frame's detections (e.g. read from a result folder), or None.
        proposals: the frame's `Proposals`, or None.
        width: picture width in pixels.
        px_per_m: BEV resolution.

    Returns:
        [H, width, 3] uint8 RGB.
    """
    from wspct3d_tf.visualization import colors
    from wspct3d_tf.visualization.bev import draw_bev
    from wspct3d_tf.visualization.overlay import (draw_boxes_2d, draw_boxes_on_image, fit_width, side_by_side,
                                                  stack_vertical)

    points, calib = source.points(frame_id), source.calib(frame_id)
    gt = []
    if source.has_labels:
        labels = source.labels(frame_id)
        care = labels.select(labels.type != "DontCare")
        if len(care):
            gt = [(care.boxes3d(), colors.GT, f"GT ({len(care)})")]
    props = ([(np.asarray(proposals.boxes, np.float64), colors.PROPOSAL, f"proposals ({len(proposals)})")]
             if proposals is not None else [])
    dets = ([(detections.boxes3d(), colors.PREDICTION, f"detections ({len(detections)})")]
            if detections is not None else [])
    panels = [draw_bev(points, calib, gt + props, px_per_m=px_per_m)]
    if detections is not None:
        panels.append(draw_bev(points, calib, gt + dets, px_per_m=px_per_m))
    bev = fit_width(side_by_side(panels), width) if len(panels) > 1 else panels[0]
    if not source_has_image(source):
        return bev
    top = source.image(frame_id).copy()
    if source.has_labels:
        dc = labels.select(labels.type == "DontCare")
        top = draw_boxes_2d(top, dc.bbox, colors.DONTCARE)
    for boxes, color, _ in gt + props + dets:
        top = draw_boxes_on_image(top, boxes, calib.P2, color, thickness=1 if color == colors.PROPOSAL else 2)
    return stack_vertical([fit_width(top, width), bev if bev.shape[1] <= width else fit_width(bev, width)])


def visualize_frames(source, frame_ids, out_dir: str | Path, cfg: Config, results_dir: str | Path | None = None,
                     show_proposals: bool = False, cache_dir: str | Path | None = None, module: str = "upm",
                     color_bits: int = 8, width: int = 1242) -> list[Path]:
    """Write OUT/NNNNNN.png overview pictures (see `overview_picture`) of the frames.

    Args:
        results_dir: folder of KITTI result files (NNNNNN.txt) to draw as detections;
            a frame without a file has no detections.
        show_proposals: draw the frame's test proposals (cached, else UPM's).
        color_bits: bits per channel kept in the PNG (fewer = smaller files).

    Returns:
        written picture paths.
    """
    from wspct3d_tf.data.kitti import read_labels
    from wspct3d_tf.visualization.overlay import save_picture

    written = []
    for fid in frame_ids:
        dets = None
        if results_dir is not None:
            p = Path(results_dir) / f"{validate_frame_id(fid)}.txt"
            dets = read_labels(p) if p.is_file() else ObjectLabels.empty()
        props = frame_proposals(source, fid, cfg, cache_dir, module) if show_proposals else None
        pic = overview_picture(source, fid, dets, props, width=width)
        written.append(save_picture(Path(out_dir) / f"{fid}.png", pic, color_bits=color_bits))
    return written


def run_detect(model, out_dir, data_root=None, split=None, frame_ids=None, subset: str = "training",
               bin_path=None, calib_path=None, image_path=None, config=None, overrides=None,
               proposals: str | None = None, cache_dir=None, uvpm_model=None, pictures: bool = False,
               show_progress: bool = True) -> DetectReport:
    """`tools/detect.py` as a function: dataset or raw `.bin` + calib -> result files (+ pictures).

    Raises:
        WSPCT3DError: bad model / config / data root (before any frame runs).
    """
    from wspct3d_tf.data.dataset import KittiDataset

    _, model_cfg = resolve_model(model)
    cfg = resolve_config(config, model_cfg, overrides, proposals)
    if bin_path is not None:
        if calib_path is None:
            raise MissingDataError("--bin needs --calib (the frame's KITTI calib file)")
        source = RawFrameSource(bin_path, calib_path, image_path)
        ids = source.frame_ids
    else:
        if data_root is None:
            raise MissingDataError("give --data-root D (KITTI layout) or --bin F.bin --calib C.txt")
        source = KittiDataset(data_root, split=None if frame_ids else split, subset=subset, frame_ids=frame_ids)
        ids = source.frame_ids
    if cache_dir is not None:
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
    detector = make_detector(model, cfg, cache_dir=cache_dir, uvpm_model=uvpm_model)
    return detect_frames(detector, source, ids, out_dir, pictures=pictures, show_progress=show_progress)


__all__ = ["DetectReport", "RawFrameSource", "detect_frames", "detection_picture", "frame_proposals",
           "make_detector", "overview_picture", "resolve_config", "resolve_model", "run_detect", "visualize_frames"]

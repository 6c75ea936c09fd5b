"""Proposal diagnostics: recall of labelled cars, proposals and time per frame, BEV pictures.

Labels (`label_2`) are read here for diagnostics only; no training path imports this module.

A proposal module is a function in `PROPOSAL_MODULES` (name -> fn), so other modules
plug in with `register_proposal_module("uvpm", fn)`::

    fn(dataset, frame_id, cfg, cache, mode) -> Proposals

where `cache` is a `proposals.cache.FrameCache` or None and mode is "train" / "test".
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np

from wspct3d_tf.config import Config
from wspct3d_tf.geometry.boxes import Box3D, points_in_boxes
from wspct3d_tf.proposals.types import Proposals

ProposalFn = Callable[..., Proposals]
PROPOSAL_MODULES: dict[str, ProposalFn] = {}

IOU_THRESHOLDS = (0.3, 0.5)       # BEV IoU recall thresholds (the paper's Car IoUs)
DISTANCE_THRESHOLDS = (1.0, 2.0)  # m, BEV centre distance recall thresholds
NEAR_MAX_DISTANCE = 40.0          # m, "near" cars: within 40 m ...
NEAR_MIN_POINTS = 50              # ... with at least 50 LiDAR points


def register_proposal_module(name: str, fn: ProposalFn) -> None:
    """Make `fn` available as `--module name` in tools/proposals.py."""
    PROPOSAL_MODULES[name] = fn


def frame_inputs(dataset, frame_id: str, cfg: Config, cache=None):
    """What a proposal module needs of a frame: (XYZ map, ground plane, calib).

    The map comes from the cache when there, else is built from the points (which the
    plane fit then reuses, so the cloud is read once).
    """
    from wspct3d_tf.proposals.plane import ground_plane
    from wspct3d_tf.proposals.xyz_map import build_xyz_map, stored_channels

    mc = cfg.xyz_map
    xyz = cache.load_xyz_map(frame_id, (mc.height, mc.width, len(stored_channels(mc)))) if cache is not None else None
    points = None
    if xyz is None:
        points = dataset.points(frame_id)
        xyz = build_xyz_map(points, mc)
    calib = dataset.calib(frame_id)
    plane = ground_plane(dataset, frame_id, cfg.plane, cache=cache, points=points, calib=calib)
    return xyz, plane, calib


def upm_proposals(dataset, frame_id: str, cfg: Config, cache=None, mode: str = "test", upm=None) -> Proposals:
    """UPM proposals of a frame: from the cache when there, else computed (map and plane cached too)."""
    from wspct3d_tf.proposals.prepare import _image_shape, frame_rng
    from wspct3d_tf.proposals.upm import UPM

    if cache is not None:
        cached = cache.load_proposals("upm", mode, frame_id)
        if cached is not None:
            return cached
    xyz, plane, calib = frame_inputs(dataset, frame_id, cfg, cache)
    upm = upm or UPM(cfg.upm, cfg.xyz_map)
    return upm.propose(xyz, plane, calib, _image_shape(dataset, frame_id), training=mode == "train",
                       rng=frame_rng(cfg.seed, frame_id), max_anchors=cfg.distill.max_anchors)


register_proposal_module("upm", upm_proposals)


def _load_optional_modules() -> None:
    """Let other proposal modules register themselves (e.g. UVPM), if they exist."""
    import importlib

    for mod in ("wspct3d_tf.proposals.uvpm",):
        try:
            importlib.import_module(mod)
        except ImportError:
            pass


# --------------------------------------------------------------------------- matching

def _bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[M, 7] x [N, 7] -> [M, N] rotated BEV IoU (geometry.iou, the KITTI devkit's)."""
    from wspct3d_tf.geometry.iou import rotated_iou_bev

    sel = [Box3D.X, Box3D.Z, Box3D.L, Box3D.W, Box3D.RY]
    return rotated_iou_bev(np.asarray(a, np.float64)[:, sel], np.asarray(b, np.float64)[:, sel])


def match_gt(gt_boxes: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Best proposal of each ground-truth box.

    Args:
        gt_boxes: [M, 7].
        boxes: [P, 7] proposals.

    Returns:
        best_iou: [M] max BEV IoU over proposals (0 when none).
        best_dist: [M] min BEV centre distance (inf when none).
    """
    g = np.asarray(gt_boxes, np.float64).reshape(-1, 7)
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    if len(g) == 0 or len(b) == 0:
        return np.zeros(len(g)), np.full(len(g), np.inf)
    iou = _bev_iou(g, b)  # [M, P]
    d = np.hypot(g[:, None, Box3D.X] - b[None, :, Box3D.X], g[:, None, Box3D.Z] - b[None, :, Box3D.Z])
    return iou.max(1), d.min(1)


def car_labels(dataset, frame_id: str, points: np.ndarray | None = None):
    """Labelled cars of a frame: boxes [M, 7], their LiDAR point counts [M], distances [M]."""
    lab = dataset.labels(frame_id)
    cars = lab.select(lab.type == "Car")
    boxes = cars.boxes3d()
    if len(boxes) == 0:
        return boxes.reshape(0, 7), np.zeros(0, np.int64), np.zeros(0)
    pts = points if points is not None else dataset.points(frame_id)
    rect = dataset.calib(frame_id).velo_to_rect_points(pts[:, :3])
    counts = points_in_boxes(rect, boxes).sum(1)
    dist = np.hypot(boxes[:, Box3D.X], boxes[:, Box3D.Z])
    return boxes, counts, dist


def proposal_recall(dataset, cfg: Config, module: str = "upm", cache=None, mode: str = "test",
                    frame_ids=None, near_max_distance: float = NEAR_MAX_DISTANCE,
                    near_min_points: int = NEAR_MIN_POINTS, show_progress: bool = False) -> dict:
    """Recall of labelled cars by the proposals of `module`.

    Args:
        dataset: `KittiDataset` with `label_2`.
        cfg: project config.
        module: a name in `PROPOSAL_MODULES`.
        cache: optional `FrameCache` (cached proposals are used when present).
        mode: "test" or "train" proposals.
        frame_ids: frames (default: the dataset's).
        near_max_distance, near_min_points: the "near" subset (cars within 40 m with >= 50 points).

    Returns:
        dict with "frames", "cars", "near_cars", "proposals_per_frame", "seconds_per_frame"
        (median, of computing or loading), and for both subsets ("all", "near") the recall
        at BEV IoU 0.3 / 0.5 and centre distance 1 m / 2 m, e.g. result["near"]["iou_0.3"];
        "per_frame" lists each frame's numbers.
    """
    from wspct3d_tf.utils.progress import progress

    _load_optional_modules()
    if module not in PROPOSAL_MODULES:
        raise KeyError(f"unknown proposal module {module!r}; known: {sorted(PROPOSAL_MODULES)}")
    fn = PROPOSAL_MODULES[module]
    ids = list(frame_ids if frame_ids is not None else dataset.frame_ids)
    ious, dists, near, n_props, secs, per_frame = [], [], [], [], [], []
    it = progress(ids, desc=f"recall ({module})") if show_progress else ids
    for fid in it:
        t = time.perf_counter()
        props = fn(dataset, fid, cfg, cache, mode)
        secs.append(time.perf_counter() - t)
        gt, counts, dist = car_labels(dataset, fid)
        iou, d = match_gt(gt, props.boxes)
        ious.append(iou)
        dists.append(d)
        near.append((dist <= near_max_distance) & (counts >= near_min_points))
        n_props.append(len(props))
        per_frame.append({"frame": fid, "proposals": len(props), "cars": len(gt),
                          "best_iou": [round(float(v), 3) for v in iou],
                          "best_distance": [round(float(v), 2) for v in d]})
    iou = np.concatenate(ious) if ious else np.zeros(0)
    d = np.concatenate(dists) if dists else np.zeros(0)
    nr = np.concatenate(near).astype(bool) if near else np.zeros(0, bool)

    def rec(mask):
        out = {}
        for t in IOU_THRESHOLDS:
            out[f"iou_{t}"] = float((iou[mask] >= t).mean()) if mask.any() else float("nan")
        for t in DISTANCE_THRESHOLDS:
            out[f"dist_{t:g}m"] = float((d[mask] <= t).mean()) if mask.any() else float("nan")
        out["count"] = int(mask.sum())
        return out

    return {"module": module, "mode": mode, "frames": len(ids), "cars": int(len(iou)), "near_cars": int(nr.sum()),
            "proposals_per_frame": float(np.mean(n_props)) if n_props else 0.0,
            "seconds_per_frame": float(np.median(secs)) if secs else 0.0,
            "all": rec(np.ones(len(iou), bool)), "near": rec(nr), "per_frame": per_frame}


# --------------------------------------------------------------------------- pictures

def draw_proposals_bev(points_velo: np.ndarray, calib, proposals: Proposals, gt_boxes=None,
                       px_per_m: float = 8.0, z_range=(0.0, 70.0), x_range=(-40.0, 40.0)) -> np.ndarray:
    """BEV picture of proposals (yellow) over the points, with ground-truth cars (green).

    Returns:
        [H, W, 3] uint8 RGB.
    """
    from wspct3d_tf.visualization import colors
    from wspct3d_tf.visualization.bev import draw_bev

    entries = [(proposals.boxes, colors.PROPOSAL, f"proposals ({len(proposals)})")]
    if gt_boxes is not None and len(gt_boxes):
        entries.append((np.asarray(gt_boxes).reshape(-1, 7), colors.GT, f"GT cars ({len(gt_boxes)})"))
    return draw_bev(points_velo, calib, entries, x_range=x_range, z_range=z_range, px_per_m=px_per_m)


def save_proposals_bev(path: str | Path, dataset, frame_id: str, proposals: Proposals, with_labels: bool = True,
                       **kwargs) -> Path:
    """Write `draw_proposals_bev` of a frame as an image (atomic)."""
    from wspct3d_tf.data.kitti import write_image

    gt = car_labels(dataset, frame_id)[0] if with_labels and dataset.has_labels else None
    img = draw_proposals_bev(dataset.points(frame_id), dataset.calib(frame_id), proposals, gt, **kwargs)
    write_image(path, img)
    return Path(path)

"""UPM vs UVPM proposals, and UVPM's pseudo targets, against labels (diagnostics).

Reads `label_2` (evaluation only; no training path imports this module).

* `compare_modules`: both modules on the same frames in the same run (interleaved):
  recall of near cars at BEV IoU 0.3 within the top k proposals of each frame (both
  return proposals best first: UPM in its NMS order votes x D_c x fit, UVPM by its score:
  with `uvpm.candidates: anchors` (default) UPM's order x the vote evidence, with
  `clusters+seeds` (objectness x D_c x fit x vote support)^(1/4)), raw AP (the proposals as detections,
  each ranked by its own label-free `score`, as `inference.ablation.proposals_row`) and the
  seconds of `propose` per frame (wall and process CPU).
* `pseudo_target_precision`: share of each pseudo-target source's targets within 1 m
  (BEV) of a labelled car, per source ("standalone": D_c rule, "teacher": teacher-scored).

Run::

    python -m wspct3d_tf.proposals.uvpm_eval --data-root D --split val --model RUN/uvpm.keras [--json OUT.json]
    python -m wspct3d_tf.proposals.uvpm_eval --data-root D --precision-split train --teacher T.keras
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from wspct3d_tf.config import Config
from wspct3d_tf.proposals.recall import NEAR_MAX_DISTANCE, NEAR_MIN_POINTS

DEFAULT_KS = (1, 2, 3, 5, 8, 10, 15, 20, 30, 50, 128)


EVALUATED_MAX_TRUNCATION = 0.5  # KITTI's Hard: cars truncated more count in no difficulty
RECALL_IOU = 0.3                # BEV IoU of a hit (the paper's Car 0.3)


def recall_at_k(dataset, cfg: Config, proposal_fn, frame_ids=None, ks=DEFAULT_KS, iou: float = RECALL_IOU,
                near_max_distance: float = NEAR_MAX_DISTANCE, near_min_points: int = NEAR_MIN_POINTS,
                max_truncation: float | None = None) -> dict:
    """Recall of "near" cars (within 40 m, >= 50 points) at BEV IoU >= `iou` by the top-k proposals.

    `max_truncation` (e.g. `EVALUATED_MAX_TRUNCATION`) also leaves out the cars truncated more (by
    the image border), which KITTI's AP does not count; None keeps every near car (the headline).

    Args:
        dataset: `KittiDataset` with label_2.
        cfg: project config.
        proposal_fn: `fn(dataset, frame_id) -> Proposals`, best first.
        frame_ids: frames (default: the dataset's).
        ks: proposal budgets per frame.
        iou: BEV IoU threshold (the paper's Car 0.3).

    Returns:
        {"recall_at_k": {k: recall}, "proposals_per_frame" (all returned), "recall" (all
         returned), "near_cars", "frames"}.
    """
    hits = _near_car_hits(dataset, proposal_fn, frame_ids, ks, iou, near_max_distance, near_min_points)
    return _recall_summary(hits, ks, max_truncation)


def _near_car_hits(dataset, proposal_fn, frame_ids, ks, iou, near_max_distance, near_min_points) -> dict:
    """One pass over the frames: per near car, whether the top k proposals hit it (for each k) and
    whether any does, and its truncation (labels in `car_labels`' order); proposals per frame."""
    from wspct3d_tf.proposals.recall import _bev_iou, car_labels

    ids = list(frame_ids if frame_ids is not None else dataset.frame_ids)
    best = {k: [] for k in ks}  # per near car, hit within top k
    full, trunc, counts = [], [], []
    for fid in ids:
        props = proposal_fn(dataset, fid)
        gt, npts, dist = car_labels(dataset, fid)
        near = (dist <= near_max_distance) & (npts >= near_min_points)
        gt = gt[near]
        counts.append(len(props))
        if len(gt) == 0:
            continue
        lab = dataset.labels(fid)
        trunc.append(np.asarray(lab.truncated, np.float64)[lab.type == "Car"][near])
        if len(props) == 0:
            ov = np.zeros((len(gt), 0))
        else:
            ov = _bev_iou(np.asarray(gt, np.float64), np.asarray(props.boxes, np.float64))  # [G, P]
        for k in ks:
            sub = ov[:, :k]
            best[k].append(sub.max(1) >= iou if sub.shape[1] else np.zeros(len(gt), bool))
        full.append(ov.max(1) >= iou if ov.shape[1] else np.zeros(len(gt), bool))
    cat = lambda parts, dtype: np.concatenate(parts) if parts else np.zeros(0, dtype)  # noqa: E731
    return {"frames": len(ids), "counts": counts, "full": cat(full, bool), "truncation": cat(trunc, np.float64),
            "best": {k: cat(v, bool) for k, v in best.items()}}


def _recall_summary(hits: dict, ks, max_truncation: float | None = None) -> dict:
    """`recall_at_k`'s figures from `_near_car_hits`, over the near cars truncated <= `max_truncation`."""
    keep = (hits["truncation"] <= max_truncation if max_truncation is not None
            else np.ones(len(hits["full"]), bool))
    n = int(keep.sum())
    counts = hits["counts"]
    return {"frames": hits["frames"], "near_cars": n,
            "proposals_per_frame": float(np.mean(counts)) if counts else 0.0,
            "recall": float(hits["full"][keep].mean()) if n else float("nan"),
            "recall_at_k": {int(k): (float(hits["best"][k][keep].mean()) if n else float("nan")) for k in ks}}


def target_precision(targets: list, cars: list, max_distance: float = 1.0) -> dict:
    """Share of pseudo targets within `max_distance` (BEV x, z) of a labelled car.

    Args:
        targets: per frame, [T, 3] target centres (camera frame).
        cars: per frame, [G, 3+] labelled car boxes or centres (x, y, z first).
        max_distance: m.

    Returns:
        {"precision" (nan without targets), "targets", "correct", "frames"}.
    """
    hits = []
    for t, g in zip(targets, cars):
        t = np.asarray(t, np.float64).reshape(-1, 3)
        g = np.asarray(g, np.float64)
        g = g.reshape(len(g), -1) if g.size else np.zeros((0, 3))
        if len(t) == 0:
            continue
        if len(g) == 0:
            hits.append(np.zeros(len(t), bool))
            continue
        d = np.hypot(t[:, None, 0] - g[None, :, 0], t[:, None, 2] - g[None, :, 2]).min(1)
        hits.append(d <= max_distance)
    h = np.concatenate(hits) if hits else np.zeros(0, bool)
    return {"precision": float(h.mean()) if len(h) else float("nan"), "targets": int(len(h)),
            "correct": int(h.sum()), "frames": len(targets)}


def pseudo_target_precision(dataset, cfg: Config, cache=None, teacher=None, frame_ids=None,
                            max_distance: float = 1.0) -> dict:
    """Precision of each pseudo-target source on `dataset`'s frames (module doc).

    The targets are made exactly as `training.uvpm_trainer.prepare_frame` makes them (UPM
    test proposals, cached when `cache` has them; `pseudo_targets`); only this function's
    scoring reads the labels.

    Returns:
        {source: target_precision(...) + "targets_per_frame"} for "standalone" and, with a
        teacher, "teacher".
    """
    from wspct3d_tf.proposals.prepare import _image_shape
    from wspct3d_tf.proposals.recall import car_labels, frame_inputs
    from wspct3d_tf.proposals.upm import UPM
    from wspct3d_tf.training.uvpm_trainer import pseudo_targets

    upm = UPM(cfg.upm, cfg.xyz_map)
    ids = list(frame_ids if frame_ids is not None else dataset.frame_ids)
    per = {"standalone": []} | ({"teacher": []} if teacher is not None else {})
    cars = []
    for fid in ids:
        props = cache.load_proposals("upm", "test", fid) if cache is not None else None
        image = dataset.image(fid) if teacher is not None else None
        if props is None:
            xyz, plane, calib = frame_inputs(dataset, fid, cfg, cache)
            props = upm.propose(xyz, plane, calib, _image_shape(dataset, fid), image=image,
                                rotation_provider=teacher, training=False)
        per["standalone"].append(pseudo_targets(props, cfg.uvpm).centers)
        if teacher is not None:
            from wspct3d_tf.models.teacher import teacher_score

            if len(props):
                out = teacher.predict(image, props.image_boxes)
                per["teacher"].append(pseudo_targets(props, cfg.uvpm, teacher_score(out), out["viewpoint"]).centers)
            else:
                per["teacher"].append(np.zeros((0, 3), np.float32))
        cars.append(car_labels(dataset, fid)[0])
    res = {}
    for name, targets in per.items():
        r = target_precision(targets, cars, max_distance)
        r["targets_per_frame"] = r["targets"] / max(len(ids), 1)
        res[name] = r
    return res


def raw_ap(dataset, cfg: Config, proposals: dict) -> dict:
    """KITTI AP of {frame_id: Proposals} used as detections, each frame's proposals ranked
    by their order (their module's own NMS order: UPM votes x D_c x fit, UVPM its score),
    exactly as `inference.ablation.proposals_row` ranks the cached ones, and not by
    `Proposals.score` (UPM's is the density score, about 1 for hundreds of anchors);
    flat {"AP3D_R11_0.5_moderate": %, ...}."""
    from wspct3d_tf.inference.ablation import ranked_detections
    from wspct3d_tf.inference.detector import evaluate_detections, flatten_ap
    from wspct3d_tf.proposals.prepare import _image_shape

    dets = {fid: ranked_detections(p, dataset.calib(fid), _image_shape(dataset, fid), cfg)
            for fid, p in proposals.items()}
    return flatten_ap(evaluate_detections(dataset, dets, cfg))


def compare_modules(dataset, cfg: Config, proposer, frame_ids=None, cache=None, ks=(3, 5, 8, 10, 15, 20)) -> dict:
    """UPM and UVPM on the same frames, same run (module doc).

    Returns:
        {"upm": {...}, "uvpm": {...}} each with "recall_at_k", "recall", "near_cars",
        "proposals_per_frame", "ap" (flat raw AP), "propose_ms" / "propose_cpu_ms" (median
        per frame), plus "frames".
    """
    import time

    from wspct3d_tf.proposals.prepare import _image_shape
    from wspct3d_tf.proposals.recall import frame_inputs
    from wspct3d_tf.proposals.upm import UPM

    upm = UPM(cfg.upm, cfg.xyz_map)
    ids = list(frame_ids if frame_ids is not None else dataset.frame_ids)
    props = {"upm": {}, "uvpm": {}}
    wall = {"upm": [], "uvpm": []}
    cpu = {"upm": [], "uvpm": []}
    fns = {"upm": upm.propose, "uvpm": proposer.propose}
    for i, fid in enumerate(ids):
        xyz, plane, calib = frame_inputs(dataset, fid, cfg, cache)
        shape = _image_shape(dataset, fid)
        if i == 0:
            proposer.propose(xyz, plane, calib, shape)  # traces the network once (not timed)
        for name, fn in fns.items():
            t, c = time.perf_counter(), time.process_time()
            props[name][fid] = fn(xyz, plane, calib, shape)
            wall[name].append(1e3 * (time.perf_counter() - t))
            cpu[name].append(1e3 * (time.process_time() - c))
    res = {"frames": len(ids)}
    for name in fns:
        hits = _near_car_hits(dataset, lambda d, f, n=name: props[n][f], ids, ks, RECALL_IOU, NEAR_MAX_DISTANCE,
                              NEAR_MIN_POINTS)
        r = _recall_summary(hits, ks)
        ev = _recall_summary(hits, ks, EVALUATED_MAX_TRUNCATION)  # the same pass, the cars KITTI counts
        r["evaluated"] = {"max_truncation": EVALUATED_MAX_TRUNCATION, "near_cars": ev["near_cars"],
                          "recall_at_k": ev["recall_at_k"]}
        r["ap"] = raw_ap(dataset, cfg, props[name])
        r["propose_ms"] = float(np.median(wall[name]))
        r["propose_cpu_ms"] = float(np.median(cpu[name]))
        res[name] = r
    return res


def main(argv=None) -> int:
    from wspct3d_tf.cli.common import add_set_argument, run_tool

    p = argparse.ArgumentParser(prog="python -m wspct3d_tf.proposals.uvpm_eval", description=__doc__.splitlines()[0])
    p.add_argument("--data-root", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--model", help="trained uvpm.keras (module comparison)")
    p.add_argument("--precision-split", help="measure pseudo-target precision on this split (e.g. train)")
    p.add_argument("--teacher", help="teacher .keras for the teacher-scored source")
    p.add_argument("--max-frames", type=int)
    p.add_argument("--no-cache", action="store_true", help="ignore DATA_ROOT/cache")
    p.add_argument("--json")
    p.add_argument("--config")
    add_set_argument(p)
    args = p.parse_args(argv)
    return run_tool(p.prog, lambda: _run(args))  # bad input: one line naming the file, exit 1


def _run(args) -> int:
    from wspct3d_tf.cli.common import config_overrides
    from wspct3d_tf.config import load_config
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.proposals.cache import FrameCache, default_cache_dir
    from wspct3d_tf.utils.io import atomic_write_json

    cfg = load_config(args.config, config_overrides(args))
    cdir = default_cache_dir(args.data_root, cfg.data.cache_dir)
    source = KittiDataset(args.data_root, split=None)  # the frames' fingerprints (any split: same files)
    cache = FrameCache(cdir, source=source) if (cdir.is_dir() and not args.no_cache) else None
    res = {}
    if args.precision_split:
        ds = KittiDataset(args.data_root, split=args.precision_split)
        ids = ds.frame_ids[: args.max_frames] if args.max_frames else ds.frame_ids
        teacher = None
        if args.teacher:
            from wspct3d_tf.models.teacher import TeacherRotation

            teacher = TeacherRotation(args.teacher)
        res["precision"] = pseudo_target_precision(ds, cfg, cache, teacher, ids)
        for name, r in res["precision"].items():
            print(f"pseudo targets '{name}' on {args.precision_split} ({r['frames']} frames): precision "
                  f"{r['precision']:.3f} within 1 m of a labelled car ({r['correct']}/{r['targets']}, "
                  f"{r['targets_per_frame']:.1f} per frame)")
    if args.model:
        from wspct3d_tf.proposals.uvpm_module import make_uvpm_proposer

        ds = KittiDataset(args.data_root, split=None if args.split == "all" else args.split)
        ids = ds.frame_ids[: args.max_frames] if args.max_frames else ds.frame_ids
        proposer = make_uvpm_proposer(args.model, cfg)
        res["compare"] = compare_modules(ds, cfg, proposer, ids, cache)
        print(f"{len(ids)} frames of {args.split}; objectness threshold {proposer.objectness_threshold:.4f}")
        for name in ("upm", "uvpm"):
            r = res["compare"][name]
            ks = " ".join(f"@{k}:{v:.3f}" for k, v in r["recall_at_k"].items())
            ap = " / ".join(f"{r['ap'].get(f'AP3D_R11_0.5_{d}', float('nan')):.2f}" for d in ("easy", "moderate", "hard"))
            print(f"{name}: {r['proposals_per_frame']:.1f} proposals/frame, near cars n={r['near_cars']} "
                  f"(BEV IoU 0.3) top-k {ks}; raw AP3D@0.5 R11 E/M/H {ap}; propose {r['propose_ms']:.0f} ms wall, "
                  f"{r['propose_cpu_ms']:.0f} ms CPU (median per frame)")
            ev = r["evaluated"]
            ks = " ".join(f"@{k}:{v:.3f}" for k, v in ev["recall_at_k"].items())
            print(f"{name}: near cars truncated <= {ev['max_truncation']} (those KITTI's AP counts) "
                  f"n={ev['near_cars']} top-k {ks}")
    if args.json:
        atomic_write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())

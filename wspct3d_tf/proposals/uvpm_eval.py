"""UPM vs UVPM proposals: recall of labelled cars against proposals per frame (diagnostics).

Reads `label_2` (evaluation only; no training path imports this module). Both modules
return proposals best first (UPM: NMS order votes x D_c, UVPM: objectness x D_c), so
"the top k proposals of each frame" is a fair common operating point: the recall at
k = 1, 2, ... shows how many proposals each module needs for a given recall.

Run::

    python -m wspct3d_tf.proposals.uvpm_eval --data-root D --split val --model RUN/uvpm.keras \\
        [--set uvpm.num_input_points=...] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from wspct3d_tf.config import Config

DEFAULT_KS = (1, 2, 3, 5, 8, 10, 15, 20, 30, 50, 128)


def recall_at_k(dataset, cfg: Config, proposal_fn, frame_ids=None, ks=DEFAULT_KS, iou: float = 0.3,
                near_max_distance: float = 40.0, near_min_points: int = 50) -> dict:
    """Recall of "near" cars (within 40 m, >= 50 points) at BEV IoU >= `iou` by the top-k proposals.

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
    from wspct3d_tf.proposals.recall import _bev_iou, car_labels

    ids = list(frame_ids if frame_ids is not None else dataset.frame_ids)
    best = {k: [] for k in ks}  # per near car, hit within top k
    full, counts = [], []
    for fid in ids:
        props = proposal_fn(dataset, fid)
        gt, npts, dist = car_labels(dataset, fid)
        near = (dist <= near_max_distance) & (npts >= near_min_points)
        gt = gt[near]
        counts.append(len(props))
        if len(gt) == 0:
            continue
        if len(props) == 0:
            ov = np.zeros((len(gt), 0))
        else:
            ov = _bev_iou(np.asarray(gt, np.float64), np.asarray(props.boxes, np.float64))  # [G, P]
        for k in ks:
            sub = ov[:, :k]
            best[k].append(sub.max(1) >= iou if sub.shape[1] else np.zeros(len(gt), bool))
        full.append(ov.max(1) >= iou if ov.shape[1] else np.zeros(len(gt), bool))
    n = int(sum(len(b) for b in full))
    return {"frames": len(ids), "near_cars": n,
            "proposals_per_frame": float(np.mean(counts)) if counts else 0.0,
            "recall": float(np.concatenate(full).mean()) if n else float("nan"),
            "recall_at_k": {int(k): (float(np.concatenate(best[k]).mean()) if n else float("nan")) for k in ks}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m wspct3d_tf.proposals.uvpm_eval", description=__doc__.splitlines()[0])
    p.add_argument("--data-root", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--model", required=True, help="trained uvpm.keras")
    p.add_argument("--max-frames", type=int)
    p.add_argument("--json")
    p.add_argument("--config")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    from wspct3d_tf.config import load_config, parse_override
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.proposals.recall import upm_proposals
    from wspct3d_tf.proposals.upm import UPM
    from wspct3d_tf.proposals.uvpm_module import make_uvpm_proposer, uvpm_proposals
    from wspct3d_tf.utils.io import atomic_write_json

    cfg = load_config(args.config, dict(parse_override(s) for s in args.set))
    ds = KittiDataset(args.data_root, split=args.split)
    ids = ds.frame_ids[: args.max_frames] if args.max_frames else ds.frame_ids
    upm = UPM(cfg.upm, cfg.xyz_map)
    proposer = make_uvpm_proposer(args.model, cfg)
    res = {"upm": recall_at_k(ds, cfg, lambda d, f: upm_proposals(d, f, cfg, None, "test", upm), ids),
           "uvpm": recall_at_k(ds, cfg, lambda d, f: uvpm_proposals(d, f, cfg, None, "test", proposer), ids)}
    for name, r in res.items():
        ks = " ".join(f"@{k}:{v:.3f}" for k, v in r["recall_at_k"].items())
        print(f"{name}: {r['proposals_per_frame']:.1f} proposals/frame, recall {r['recall']:.3f} "
              f"(near cars n={r['near_cars']}, BEV IoU 0.3); top-k {ks}")
    if args.json:
        atomic_write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())

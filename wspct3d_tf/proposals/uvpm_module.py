"""UVPM proposals: `UVPMProposer.propose` has UPM's signature and returns the same `Proposals`.

Pipeline for one frame (DESIGN.md 4.2):

1. UPM's anchor grid and density scores (`UPM.score_anchors`); the anchors above the
   threshold (> 0.9 training, > 0.8 test) become the pseudo cloud with 58 features
   (`uvpm_features.build_pseudo_cloud`).
2. The UVPM network (PointNet++ -> votes -> K clusters) predicts per cluster a centre,
   an objectness and a rotation distribution.
3. Candidates (`candidates`: the vote clusters and the seeds' votes) with objectness above
   the threshold (calibrated on the training frames, `uvpm_trainer.calibrate_objectness`)
   are kept; each centre is projected onto the road plane (bottom centre) and gets the car
   size (1.45, 1.55, 4.00).
4. Rotate and align (the paper: "we make the centers rotate and align"), every box:
   initial yaw from UPM's `GeometricRotation` (`uvpm.rotation_source` = "geometric",
   measured better than the network's rotation head, issue 14; "head" keeps the head's
   circular mean; a rotation provider (teacher) overrides both), then UPM's point
   alignment, merge of boxes aligned onto the same spot, rotation alignment; D_c, face
   fit, the D_c < delta and wholeness checks, as in `UPM.propose`. Optional (ours, off by
   default, `retry_faces`): a box whose face fit is below `uvpm.face_retry_fit` is aligned
   again from a quarter turn on and replaced when that one passes the checks with a better
   D_c x fit, since the votes of one car share one centre and so one geometric yaw, and
   the rotation alignment searches only +-0.12 rad. At 0.8 it moved recall at 20
   proposals by +2, +2 and -2 cars on three synthetic frame sets (issue 14,
   docs/results.md), so it is not the default.
3'. `uvpm.candidates = "anchors"` (ours, the default since the fifteenth session, issue 14; the
   paper: UVPM "selects preset anchors of the highest quality"): the boxes are UPM's own, every anchor above the threshold rotated,
   aligned, merged and checked (`UPM.aligned_boxes`, shared), and the network only re-ranks
   them: score = votes x D_c x fit (UPM's NMS order) x the vote evidence at the box (the
   largest objectness of the clusters and seeds' votes within `uvpm.evidence_radius` m,
   `vote_evidence`), then the image-box NMS. Steps 4-5 below do not apply. With evidence 1
   everywhere it is UPM exactly; the product was picked on the demo folders' *training* frames
   against (evidence x D_c x fit x vote support)^(1/4) and square-root / floored weights
   (docs/results.md, issue 14). Steps 3-5 are `clusters+seeds` / `clusters`, an option.
5. Score (label-free, `proposal_score`) = (objectness x D_c x face fit x vote support)^(1/4),
   vote support = 1 - exp(-votes / 4), votes = candidates merged onto the box: the network's
   evidence that it is a car, UPM's evidence that the box is well aligned, and how many
   seeds voted for it (on 20 synthetic val frames this ranked near cars better than
   (objectness x D_c x fit)^(1/3): recall in the top 3 0.28 against 0.18, issue 14).
   Test only: NMS on the projected image boxes (IoU 0.3) in score order, at most 128 (VS3D).

The network runs in one `tf.function` with a fixed input signature ([1, N, 3], [1, N, F],
[1, N]): every frame is padded to N, so it is traced once per proposer (`trace_count`).
"""

from __future__ import annotations

import time
from pathlib import Path

import keras
import numpy as np
import tensorflow as tf

from wspct3d_tf.config import Config, UVPMConfig
from wspct3d_tf.geometry.angles import circular_mean, local_to_rotation_y
from wspct3d_tf.geometry.boxes import Box3D, project_boxes_to_image, wrap_angle
from wspct3d_tf.proposals.types import Proposals
from wspct3d_tf.proposals.uvpm_features import PseudoCloud, build_pseudo_cloud


def candidates(out: dict, which: str = "clusters+seeds") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Box candidates from one frame's network outputs (batch axis removed).

    "clusters": the K vote clusters' centres with their objectness and rotation bins.
    "clusters+seeds" (ours): also every valid seed's vote (the anchor moved to
    the centre it votes for) with its vote score (the 4th voting channel, sigmoid) and a
    uniform rotation distribution: the 64 clusters alone left near cars uncovered (recall
    at 20 proposals 0.62 on synthetic val, issue 14), the votes cover every object with
    seeds, and rotate-and-align plus the merge of boxes aligned onto the same spot
    reduce them again.
    "anchors": the same candidates as "clusters+seeds"; there they give the vote evidence
    that re-ranks UPM's boxes (module doc, step 3') instead of boxes of their own.

    Returns:
        centres [P, 3] float64, objectness [P] float64, rotation_prob [P, n].
    """
    cm = out["cluster_mask"] > 0.5
    centers = [out["center"][cm]]
    obj = [out["objectness"][cm]]
    rot = [out["rotation_prob"][cm]]
    if which in ("clusters+seeds", "anchors"):
        sm = out["seed_mask"] > 0.5
        n = out["rotation_prob"].shape[-1]
        centers.append(out["vote_xyz"][sm])
        obj.append(1.0 / (1.0 + np.exp(-out["vote_score_logits"][sm].astype(np.float64))))
        rot.append(np.full((int(sm.sum()), n), 1.0 / n, np.float32))
    elif which != "clusters":
        raise ValueError(f"uvpm.candidates must be 'anchors', 'clusters' or 'clusters+seeds', got {which!r}")
    return (np.concatenate(centers).astype(np.float64), np.concatenate(obj).astype(np.float64),
            np.concatenate(rot))


def proposal_score(objectness, density, fit, votes, vote_scale: float = 4.0) -> np.ndarray:
    """Label-free UVPM score (module doc, step 5): the geometric mean of the network's
    objectness, UPM's D_c and face fit, and the vote support 1 - exp(-votes / vote_scale)
    (votes = candidates that rotate-and-align merged onto the box), so the score stays a
    [0, 1] number comparable across frames (AP ranks by it) and each factor counts alike."""
    support = 1.0 - np.exp(-np.asarray(votes, np.float64) / vote_scale)
    return (np.asarray(objectness, np.float64) * density * fit * support) ** 0.25


def vote_evidence(boxes: np.ndarray, centers: np.ndarray, objectness: np.ndarray, radius: float) -> np.ndarray:
    """[P] the network's evidence for each box: the largest objectness of the candidate centres
    (vote clusters and seeds' votes) within `radius` m of the box's bottom centre in BEV (x, z),
    0 where none is: how strongly the Hough votes say a car is centred there."""
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    c = np.asarray(centers, np.float64).reshape(-1, 3)
    if len(b) == 0 or len(c) == 0:
        return np.zeros(len(b), np.float64)
    d2 = (b[:, None, Box3D.X] - c[None, :, 0]) ** 2 + (b[:, None, Box3D.Z] - c[None, :, 2]) ** 2
    near = d2 <= float(radius) ** 2
    return np.where(near, np.asarray(objectness, np.float64)[None, :], 0.0).max(1)


def anchor_score(evidence, density, fit, votes) -> np.ndarray:
    """Score of UPM's aligned anchor boxes under `uvpm.candidates = "anchors"` (module doc, step
    3'): UPM's own NMS order votes x D_c x fit, weighted by the network's vote evidence (0-1)."""
    return np.asarray(votes, np.float64) * density * fit * np.asarray(evidence, np.float64)


class UVPMProposer:
    """The UVPM proposal module, a drop-in for `UPM` wherever proposals are made.

    Args:
        model: the UVPM network (`models.uvpm.build_uvpm` or `load_uvpm`).
        cfg: UVPM config section.
        upm: a `proposals.upm.UPM` (anchors, scores, alignment, density, NMS settings).
    """

    def __init__(self, model: keras.Model, cfg: UVPMConfig, upm):
        self.model = model
        self.cfg = cfg
        self.upm = upm
        n = int(model.input["xyz"].shape[1]) if isinstance(model.input, dict) else cfg.num_input_points
        if n != cfg.num_input_points:
            raise ValueError(f"model takes {n} points but uvpm.num_input_points = {cfg.num_input_points}")
        f = int(model.input["features"].shape[-1]) if isinstance(model.input, dict) else cfg.feature_channels
        self.objectness_threshold = max(float(cfg.objectness_threshold), 0.0)  # see make_uvpm_proposer
        self.trace_count = 0  # Python side effect: runs only when tf.function traces
        spec = {"xyz": tf.TensorSpec((1, n, 3), tf.float32), "features": tf.TensorSpec((1, n, f), tf.float32),
                "mask": tf.TensorSpec((1, n), tf.float32)}

        def run(x):
            self.trace_count += 1
            return model(x, training=False)

        self._forward = tf.function(run, input_signature=[spec])

    def pseudo_cloud(self, xyz_map: np.ndarray, plane: np.ndarray, calib, training: bool = False,
                     anchors=None) -> PseudoCloud:
        """The frame's padded anchor pseudo cloud (step 1); `anchors`: its `UPM.score_anchors`
        when already computed."""
        anchors = anchors if anchors is not None else self.upm.score_anchors(xyz_map, plane, calib)
        return build_pseudo_cloud(xyz_map, anchors.centers, anchors.scores, plane, calib,
                                  self.upm.map_cfg, self.upm.cfg, self.cfg, training=training)

    def forward(self, cloud: PseudoCloud) -> dict:
        """Network outputs for one cloud, batch axis removed (numpy)."""
        out = self._forward({k: tf.constant(v) for k, v in cloud.as_inputs().items()})
        return {k: np.asarray(v)[0] for k, v in out.items()}

    def _align(self, frame, boxes: np.ndarray, scores: np.ndarray, plane: np.ndarray):
        """UPM's alignment chain, as in `UPM.propose`: point alignment, merge of boxes moved
        onto the same spot (best score kept; votes = candidates merged there), rotation alignment.

        Returns:
            boxes [P', 7], scores [P'], votes [P'].
        """
        boxes = self.upm.point_align(frame, boxes, plane)
        sel, votes = self.upm.dedupe(boxes, scores)
        boxes, scores = boxes[sel], scores[sel]
        return self.upm.rotation_align(frame, boxes), scores, votes.astype(np.float64)

    def retry_faces(self, frame, boxes: np.ndarray, checked, plane, calib, image_shape):
        """Boxes with face fit < `face_retry_fit` re-aligned from yaw + pi/2 (module doc, step 4).

        A retried box replaces the first one where it passes the checks and either has the
        larger D_c x fit or the first one failed them.

        Returns:
            boxes [P, 7] and (D_c, fit, ok, image boxes) as `UPM.box_checks`, for the kept boxes.
        """
        dens, fit, ok, img = (np.array(a, copy=True) for a in checked)
        boxes = boxes.copy()
        weak = np.nonzero(fit < self.cfg.face_retry_fit)[0]
        if len(weak) == 0:
            return boxes, (dens, fit, ok, img)
        alt = boxes[weak].copy()
        alt[:, Box3D.RY] = wrap_angle(alt[:, Box3D.RY] + np.pi / 2)
        alt = self.upm.rotation_align(frame, self.upm.point_align(frame, alt, plane))
        d2, f2, ok2, img2 = self.upm.box_checks(frame, alt, calib, image_shape)
        better = ok2 & ((d2 * f2 > dens[weak] * fit[weak]) | ~ok[weak])
        w = weak[better]
        boxes[w], dens[w], fit[w], ok[w], img[w] = alt[better], d2[better], f2[better], True, img2[better]
        return boxes, (dens, fit, ok, img)

    def initial_boxes(self, frame, centers: np.ndarray, rotation_prob: np.ndarray, image, image_shape,
                      calib, rotation_provider=None) -> np.ndarray:
        """[P, 7] car boxes at the voted bottom centres with their initial yaw (step 4)."""
        from wspct3d_tf.proposals.rotation import GeometricRotation

        ucfg = self.upm.cfg
        boxes = self.upm.initial_boxes(centers, ucfg.box_size)
        first = self.upm.initial_boxes(centers, ucfg.first_crop_size)
        if rotation_provider is not None:
            first_img, _ = project_boxes_to_image(first, calib.P2, image_shape)
            local = np.asarray(rotation_provider(image, first_img.astype(np.float32), first), np.float64)
            boxes[:, Box3D.RY] = local_to_rotation_y(local.reshape(-1), centers[:, 0], centers[:, 2])
        elif self.cfg.rotation_source == "geometric":
            boxes[:, Box3D.RY] = GeometricRotation(frame, ucfg).rotation_y(first)
        elif self.cfg.rotation_source == "head":
            boxes[:, Box3D.RY] = circular_mean(rotation_prob)
        else:
            raise ValueError(f"uvpm.rotation_source must be 'geometric' or 'head', got {self.cfg.rotation_source!r}")
        return boxes

    def propose(self, xyz_map: np.ndarray, plane: np.ndarray, calib, image_shape: tuple[int, int],
                image: np.ndarray | None = None, rotation_provider=None, training: bool = False,
                timings: dict | None = None) -> Proposals:
        """Proposals of one frame (module doc); same arguments and result as `UPM.propose`.

        Args:
            xyz_map: [H, W, C] dense XYZ map.
            plane: [4] ground plane (camera frame).
            calib: `Calibration`.
            image_shape: (H, W) of the camera image.
            image: [H, W, 3] RGB image for a teacher provider, or None.
            rotation_provider: see proposals.rotation.RotationProvider; None = the
                network's rotation head.
            training: anchor threshold 0.9 and no NMS (as UPM) instead of 0.8 + NMS.
            timings: optional dict receiving per-stage seconds.

        Returns:
            `Proposals` (possibly empty), best first; `score` as in the module doc (step 5).
        """
        t0 = time.perf_counter()
        stamp: dict = {}
        anchors = self.upm.score_anchors(xyz_map, plane, calib)
        cloud = self.pseudo_cloud(xyz_map, plane, calib, training, anchors=anchors)
        stamp["features"] = time.perf_counter() - t0
        if cloud.mask.sum() == 0:
            return Proposals.empty()
        t = time.perf_counter()
        out = self.forward(cloud)
        stamp["network"] = time.perf_counter() - t
        t = time.perf_counter()
        if self.cfg.candidates == "anchors":
            proposals = self._propose_anchors(out, anchors, xyz_map, plane, calib, image_shape, image,
                                              rotation_provider, training)
        else:
            proposals = self._propose_votes(out, xyz_map, plane, calib, image_shape, image, rotation_provider,
                                            training)
        stamp["postprocess"] = time.perf_counter() - t
        if timings is not None:
            timings.update(stamp)
        return proposals

    def _propose_votes(self, out, xyz_map, plane, calib, image_shape, image, rotation_provider,
                       training) -> Proposals:
        """`uvpm.candidates = "clusters+seeds"` / "clusters" (module doc, steps 3-5): a box at every
        candidate above the objectness threshold, rotated, aligned and checked."""
        from wspct3d_tf.proposals.plane import plane_height_at

        centers, obj, rot_prob = candidates(out, self.cfg.candidates)
        keep = obj > self.objectness_threshold
        centers, obj, rot_prob = centers[keep], obj[keep], rot_prob[keep]
        if len(centers) == 0:
            return Proposals.empty()
        centers[:, 1] = plane_height_at(plane, centers[:, 0], centers[:, 2])
        frame = self.upm.frame_map(xyz_map, calib)
        boxes = self.initial_boxes(frame, centers, rot_prob, image, image_shape, calib, rotation_provider)
        boxes, obj, votes = self._align(frame, boxes, obj, plane)
        checked = self.upm.box_checks(frame, boxes, calib, image_shape)
        if self.cfg.face_retry_fit > 0:
            boxes, checked = self.retry_faces(frame, boxes, checked, plane, calib, image_shape)
        dens, fit, ok, img_boxes = checked
        score = proposal_score(obj, dens, fit, votes, self.cfg.vote_scale)
        return self._proposals(boxes[ok], score[ok], dens[ok], img_boxes[ok], calib, training)

    def _proposals(self, boxes, score, dens, img_boxes, calib, training: bool) -> Proposals:
        """Checked boxes -> `Proposals`, best first; test mode: image-box NMS by `score` (UPM's IoU, cap)."""
        from wspct3d_tf.proposals.upm import nms_2d
        from wspct3d_tf.proposals.xyz_map import boxes_to_map_boxes

        if not training and len(boxes):
            sel = nms_2d(img_boxes, score, self.upm.cfg.nms_iou, self.upm.cfg.max_proposals)
            boxes, score, dens, img_boxes = boxes[sel], score[sel], dens[sel], img_boxes[sel]
        if len(boxes) == 0:
            return Proposals.empty()
        f = np.float32
        return Proposals(
            boxes=boxes.astype(f), score=score.astype(f), density=dens.astype(f),
            image_boxes=img_boxes.astype(f), map_boxes=boxes_to_map_boxes(boxes, calib, self.upm.map_cfg),
            bottom_centers_velo=calib.rect_to_velo_points(boxes[:, Box3D.CENTER]).astype(f))

    def _propose_anchors(self, out, anchors, xyz_map, plane, calib, image_shape, image, rotation_provider,
                         training) -> Proposals:
        """`uvpm.candidates = "anchors"` (module doc, step 3'): UPM's own aligned anchor boxes,
        each scored by the network's vote evidence at its centre."""
        centers, obj, _ = candidates(out, "anchors")
        chain = self.upm.aligned_boxes(xyz_map, plane, calib, image_shape, image, rotation_provider, training,
                                       anchors=anchors)
        ok = chain.ok
        evidence = vote_evidence(chain.boxes[ok], centers, obj, self.cfg.evidence_radius)
        score = anchor_score(evidence, chain.density[ok], chain.fit[ok], chain.votes[ok])
        return self._proposals(chain.boxes[ok], score, chain.density[ok], chain.image_boxes[ok], calib, training)


CALIBRATION_SUFFIX = ".calibration.json"  # uvpm.keras -> uvpm.calibration.json (tools/train_uvpm.py)


def calibration_path(model_path: str | Path) -> Path:
    """Where the objectness calibration of a saved UVPM network lives."""
    p = Path(model_path)
    return p.with_name(p.stem + CALIBRATION_SUFFIX)


def resolve_objectness_threshold(cfg: UVPMConfig, model_path: str | Path | None) -> float:
    """`uvpm.objectness_threshold` when >= 0, else the training-frame calibration saved
    beside the model, else 0 (keep every cluster; the score still ranks them)."""
    import json

    if cfg.objectness_threshold >= 0:
        return float(cfg.objectness_threshold)
    if model_path is not None:
        cp = calibration_path(model_path)
        if cp.is_file():
            try:
                return float(json.loads(cp.read_text())["objectness_threshold"])
            except (ValueError, KeyError, TypeError) as e:
                from wspct3d_tf.errors import DataFormatError

                raise DataFormatError(cp, f"bad UVPM calibration file ({e})") from None
    return 0.0


def make_uvpm_proposer(model: keras.Model | str | Path, cfg: Config) -> UVPMProposer:
    """A UVPMProposer from a network (or a saved `.keras` path) and the project config."""
    from wspct3d_tf.proposals.upm import UPM
    from wspct3d_tf.training.uvpm_trainer import load_uvpm

    path = model if isinstance(model, (str, Path)) else None
    net = load_uvpm(model) if path is not None else model
    prop = UVPMProposer(net, cfg.uvpm, UPM(cfg.upm, cfg.xyz_map))
    prop.objectness_threshold = resolve_objectness_threshold(cfg.uvpm, path)
    return prop


_PROPOSERS: dict = {}  # (model path, mtime) -> UVPMProposer, so a run loads the network once


def uvpm_proposals(dataset, frame_id: str, cfg: Config, cache=None, mode: str = "test",
                   proposer: UVPMProposer | None = None, use_cached: bool = True) -> Proposals:
    """UVPM proposals of a frame, the `proposals.recall` module signature.

    From the cache (`proposals_uvpm_{mode}/ID.npz`) when there, else computed with the
    network at `cfg.uvpm.model_path` (or `proposer`); the cache's XYZ map and plane are
    reused. `use_cached=False` ignores cached proposals (they are never written here;
    `cache_uvpm_proposals` writes them).

    Raises:
        MissingDataError: no cached proposals and no `uvpm.model_path`.
    """
    from wspct3d_tf.errors import MissingDataError
    from wspct3d_tf.proposals.prepare import _image_shape
    from wspct3d_tf.proposals.recall import frame_inputs

    if cache is not None and use_cached:
        cached = cache.load_proposals("uvpm", mode, frame_id)
        if cached is not None:
            return cached
    if proposer is None:
        if not cfg.uvpm.model_path:
            raise MissingDataError("UVPM proposals need a trained network: set uvpm.model_path "
                                   "(e.g. --set uvpm.model_path=RUN/uvpm.keras from tools/train_uvpm.py)")
        p = Path(cfg.uvpm.model_path)
        key = (str(p.resolve()), p.stat().st_mtime if p.is_file() else 0.0)
        if key not in _PROPOSERS:
            _PROPOSERS[key] = make_uvpm_proposer(p, cfg)
        proposer = _PROPOSERS[key]
    xyz, plane, calib = frame_inputs(dataset, frame_id, cfg, cache)
    return proposer.propose(xyz, plane, calib, _image_shape(dataset, frame_id), training=mode == "train")


def cache_uvpm_proposals(dataset, cfg: Config, cache, proposer: UVPMProposer, modes=("train", "test"),
                         frame_ids=None, overwrite: bool = False, show_progress: bool = True) -> int:
    """Compute and cache `proposals_uvpm_{mode}/ID.npz` for the distillation trainer / detector.

    Args:
        dataset: `KittiDataset`.
        cfg: project config.
        cache: a `proposals.cache.FrameCache`.
        proposer: the trained `UVPMProposer`.
        modes: subset of ("train", "test").
        frame_ids: frames (default: the dataset's).
        overwrite: recompute frames already cached (after retraining the network).

    Returns:
        number of (frame, mode) files written.
    """
    from wspct3d_tf.utils.progress import progress

    ids = list(frame_ids if frame_ids is not None else dataset.frame_ids)
    written = 0
    for fid in (progress(ids, desc="uvpm proposals") if show_progress else ids):
        for mode in modes:
            if not overwrite and cache.proposals_path("uvpm", mode, fid).is_file():
                continue
            props = uvpm_proposals(dataset, fid, cfg, cache, mode, proposer=proposer, use_cached=False)
            cache.save_proposals("uvpm", mode, fid, props)
            written += 1
    return written


def benchmark_uvpm(cfg: Config, model: keras.Model | str | Path | None = None, dataset=None,
                   frame_ids=None, repeats: int = 5) -> dict:
    """CPU median times (ms) of UVPM on real or synthetic frames.

    Args:
        cfg: project config (the network is built from cfg.uvpm when `model` is None).
        model: a UVPM network or a saved path; None = freshly initialised weights (speed only).
        dataset: a `KittiDataset`; None = one synthetic frame (data.synthetic).
        frame_ids: frames to time (default: the first 3 of the dataset).
        repeats: forward passes per frame (the first, tracing, is excluded).

    Returns:
        {"forward_ms" (network only, median), "features_ms", "propose_ms" (whole
         propose, median), "anchors" (pseudo-cloud points, median), "proposals"}.
    """
    from wspct3d_tf.models.uvpm import build_uvpm
    from wspct3d_tf.proposals.plane import fit_ground_plane
    from wspct3d_tf.proposals.xyz_map import build_xyz_map

    net = build_uvpm(cfg.uvpm) if model is None else model
    proposer = make_uvpm_proposer(net, cfg)
    frames = []
    if dataset is None:
        from wspct3d_tf.data.synthetic.generate import generate_frame

        fr = generate_frame(cfg.seed, 0, cfg.synthetic, render=False)
        frames.append((fr.points, fr.calib, fr.plane, (cfg.synthetic.image_height, cfg.synthetic.image_width)))
    else:
        for fid in (frame_ids or dataset.frame_ids[:3]):
            pts, calib = dataset.points(fid), dataset.calib(fid)
            plane = dataset.plane(fid)
            if plane is None:
                plane = fit_ground_plane(pts, calib, cfg.plane).plane
            frames.append((pts, calib, plane, (375, 1242)))
    rec: dict = {"forward_ms": [], "features_ms": [], "propose_ms": [], "anchors": [], "proposals": []}
    for pts, calib, plane, shape in frames:
        m = build_xyz_map(pts, cfg.xyz_map)
        t = time.perf_counter()
        cloud = proposer.pseudo_cloud(m, plane, calib)
        rec["features_ms"].append(1e3 * (time.perf_counter() - t))
        rec["anchors"].append(float(cloud.mask.sum()))
        proposer.forward(cloud)  # trace
        for _ in range(repeats):
            t = time.perf_counter()
            proposer.forward(cloud)
            rec["forward_ms"].append(1e3 * (time.perf_counter() - t))
        t = time.perf_counter()
        props = proposer.propose(m, plane, calib, shape)
        rec["propose_ms"].append(1e3 * (time.perf_counter() - t))
        rec["proposals"].append(len(props))
    return {k: float(np.median(v)) for k, v in rec.items()}

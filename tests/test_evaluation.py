"""KITTI evaluation: hand-worked AP cases, each devkit rule, a loop-by-loop devkit reference,
GT-as-detections (100 with >= 41 objects; 5.00 / 9.09 on the kitti_sample cars), and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from wspct3d_tf.data.kitti import ObjectLabels, read_labels
from wspct3d_tf.errors import LabelFormatError, MissingDataError
from wspct3d_tf.evaluation import protocol as P
from wspct3d_tf.evaluation.ap import average_precision, get_thresholds, interpolate
from wspct3d_tf.evaluation.kitti_eval import evaluate, evaluate_detailed
from wspct3d_tf.geometry.iou import iou_2d, iou_3d, rotated_iou_bev

from eval_helpers import ap_of, car, objs


# --------------------------------------------------------------------------- a loop-by-loop devkit port

def _overlap(kind, det, gt, criterion="union"):
    if kind == "bbox":
        return iou_2d(det.bbox, gt.bbox, criterion)
    if kind == "bev":
        b = lambda o: np.c_[o.location[:, 0], o.location[:, 2], o.dimensions[:, 2], o.dimensions[:, 1], o.rotation_y]
        return rotated_iou_bev(b(det), b(gt), criterion)
    return iou_3d(det.boxes3d(), gt.boxes3d(), criterion)


# the devkit's constants, written out again here so that a wrong value in `protocol` is caught
DEVKIT_MIN_HEIGHT = (40, 25, 25)
DEVKIT_MAX_OCCLUSION = (0, 1, 2)
DEVKIT_MAX_TRUNCATION = (0.15, 0.3, 0.5)


def devkit_reference(gts, dts, cls, diff, kind, thr):
    """Straight transcription of cleanData / computeStatistics / eval_class (slow, tiny inputs)."""
    cls = cls.lower()
    frames = []
    n_gt = 0
    v = []
    for gt, det in zip(gts, dts):
        names = np.char.lower(gt.type.astype(str))
        ign_gt = []
        for i in range(len(gt)):
            h = gt.bbox[i, 3] - gt.bbox[i, 1]
            if names[i] == cls:
                valid = 1
            elif (cls == "pedestrian" and names[i] == "person_sitting") or (cls == "car" and names[i] == "van"):
                valid = 0
            else:
                valid = -1
            # cleanData: `height<=MIN_HEIGHT[difficulty]` (a GT box exactly 40 / 25 px tall is ignored)
            ignore = (gt.occluded[i] > DEVKIT_MAX_OCCLUSION[diff] or gt.truncated[i] > DEVKIT_MAX_TRUNCATION[diff]
                      or h <= DEVKIT_MIN_HEIGHT[diff])
            if valid == 1 and not ignore:
                ign_gt.append(0)
                n_gt += 1
            elif valid == 0 or (ignore and valid == 1):
                ign_gt.append(1)
            else:
                ign_gt.append(-1)
        dc = gt.select(names == "dontcare")
        dnames = np.char.lower(det.type.astype(str))
        ign_det = []
        for j in range(len(det)):
            h = int(abs(det.bbox[j, 1] - det.bbox[j, 3]))  # int32_t height = fabs(...): truncated
            ign_det.append(1 if h < DEVKIT_MIN_HEIGHT[diff] else (0 if dnames[j] == cls else -1))
        ov = _overlap(kind, det, gt) if len(det) and len(gt) else np.zeros((len(det), len(gt)))
        dcov = (_overlap("bbox", det, dc, "a") if kind == "bbox" and len(det) and len(dc)
                else np.zeros((len(det), len(dc))))
        frames.append((gt, det, ign_gt, ign_det, ov, dcov))
        tp, _, _, _, vv = _stats(gt, det, ign_gt, ign_det, ov, dcov, False, thr, 0.0)
        v += vv
    thresholds = get_thresholds(np.array(v), n_gt)
    tp = np.zeros(len(thresholds))
    fp = np.zeros(len(thresholds))
    sim = np.zeros(len(thresholds))
    for t, th in enumerate(thresholds):
        for f in frames:
            a, b, _, s, _ = _stats(*f, True, thr, th)
            tp[t] += a
            fp[t] += b
            if s != -1:
                sim[t] += s
    prec = np.zeros(P.NUM_SAMPLE_PTS)
    aos = np.zeros(P.NUM_SAMPLE_PTS)
    for i in range(len(thresholds)):
        prec[i] = tp[i] / (tp[i] + fp[i])
        aos[i] = sim[i] / (tp[i] + fp[i])
    for i in range(len(thresholds)):
        prec[i] = prec[i:].max()
        aos[i] = aos[i:].max()
    return prec, aos


def _stats(gt, det, ign_gt, ign_det, ov, dcov, compute_fp, thr, thresh):
    NO = -10000000
    assigned = [False] * len(det)
    below = [compute_fp and det.score[j] < thresh for j in range(len(det))]
    tp = fp = fn = 0
    v, delta = [], []
    for i in range(len(gt)):
        if ign_gt[i] == -1:
            continue
        det_idx, valid_det, max_ov, assigned_ign = -1, NO, 0.0, False
        for j in range(len(det)):
            if ign_det[j] == -1 or assigned[j] or below[j]:
                continue
            o = ov[j, i]
            if not compute_fp and o > thr and det.score[j] > valid_det:
                det_idx, valid_det = j, det.score[j]
            elif compute_fp and o > thr and (o > max_ov or assigned_ign) and ign_det[j] == 0:
                max_ov, det_idx, valid_det, assigned_ign = o, j, 1, False
            elif compute_fp and o > thr and valid_det == NO and ign_det[j] == 1:
                det_idx, valid_det, assigned_ign = j, 1, True
        if valid_det == NO and ign_gt[i] == 0:
            fn += 1
        elif valid_det != NO and (ign_gt[i] == 1 or ign_det[det_idx] == 1):
            assigned[det_idx] = True
        elif valid_det != NO:
            tp += 1
            v.append(det.score[det_idx])
            delta.append(gt.alpha[i] - det.alpha[det_idx])
            assigned[det_idx] = True
    sim = 0.0
    if compute_fp:
        for j in range(len(det)):
            if not (assigned[j] or ign_det[j] == -1 or ign_det[j] == 1 or below[j]):
                fp += 1
        nstuff = 0
        for k in range(dcov.shape[1]):
            for j in range(len(det)):
                if assigned[j] or ign_det[j] in (-1, 1) or below[j]:
                    continue
                if dcov[j, k] > thr:
                    assigned[j] = True
                    nstuff += 1
        fp -= nstuff
        sim = sum((1 + np.cos(d)) / 2 for d in delta) if (tp > 0 or fp > 0) else -1
    return tp, fp, fn, sim, v


def _random_scene(rng, n_frames=12):
    """Crowded frames full of edge cases: ties, vans, tiny boxes, other classes, DontCare, and
    heights / truncations exactly on the difficulty boundaries."""
    gts, dts = [], []
    for _ in range(n_frames):
        rows = []
        for _ in range(rng.integers(0, 6)):
            x1, y1 = rng.uniform(0, 300), rng.uniform(0, 100)
            h = rng.choice([20.0, 25.0, 30.0, 40.0, 45.0, 80.0])
            rows.append({"type": rng.choice(["Car", "Car", "Van", "Pedestrian", "DontCare"]),
                         "bbox": (x1, y1, x1 + rng.uniform(20, 90), y1 + h),
                         "loc": (rng.uniform(-4, 4), rng.uniform(1.5, 1.9), rng.uniform(10, 16)),
                         "dims": (rng.uniform(1.3, 1.7), rng.uniform(1.4, 1.8), rng.uniform(3.5, 4.5)),
                         "ry": rng.uniform(-np.pi, np.pi), "alpha": rng.uniform(-np.pi, np.pi),
                         "trunc": rng.choice([0.0, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6]), "occ": int(rng.integers(0, 4))})
        gt = objs(rows)
        gts.append(gt)
        drows = []
        for r in rows:
            for _ in range(rng.integers(0, 3)):  # duplicates -> competition and ties
                b = np.array(r["bbox"]) + rng.normal(0, 6, 4) * rng.integers(0, 2)
                drows.append({**r, "type": rng.choice(["Car", "Car", "Car", "Pedestrian"]), "bbox": tuple(b),
                              "loc": tuple(np.array(r["loc"]) + rng.normal(0, 0.4, 3) * rng.integers(0, 2)),
                              "alpha": r["alpha"] + rng.normal(0, 0.5),
                              "score": float(rng.choice([0.3, 0.5, 0.9, rng.uniform()]))})
        for _ in range(rng.integers(0, 3)):
            x1, y1 = rng.uniform(0, 300), rng.uniform(0, 100)
            drows.append({"type": "Car", "bbox": (x1, y1, x1 + 50, y1 + rng.choice([22.0, 24.9, 25.0, 39.9, 40.0, 50.0])),
                          "loc": (rng.uniform(-4, 4), 1.7, rng.uniform(10, 16)), "score": float(rng.uniform())})
        dts.append(objs(drows))
    return gts, dts


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_matches_loop_by_loop_devkit_port(seed):
    rng = np.random.default_rng(seed)
    gts, dts = _random_scene(rng, n_frames=20)
    res = evaluate_detailed(gts, dts, classes=("Car", "Pedestrian"), iou_thresholds=(0.3, 0.5))
    checked = 0
    for cls in ("Car", "Pedestrian"):
        if res.ap[cls] is None:
            continue
        for thr in (0.3, 0.5):
            for kind in ("bbox", "bev", "3d"):
                for diff in range(3):
                    prec, aos = devkit_reference(gts, dts, cls, diff, kind, thr)
                    got = np.array(res.curves[cls][P.iou_key(thr)][kind]["precision"][diff])
                    np.testing.assert_allclose(got, prec, atol=1e-12, err_msg=f"{cls} {thr} {kind} {diff}")
                    if kind == "bbox":
                        got_aos = np.array(res.curves[cls][P.iou_key(thr)]["aos"]["precision"][diff])
                        np.testing.assert_allclose(got_aos, aos, atol=1e-12)
                    checked += prec.any()
    assert checked >= 8  # the scenes produce real, non-trivial curves


# --------------------------------------------------------------------------- hand-worked AP

def test_thresholds_sampling_hand_cases():
    # 3 objects, 3 TPs: every TP is a threshold (recall steps 1/3 > 1/40)
    np.testing.assert_array_equal(get_thresholds([0.9, 0.2, 0.5], 3), [0.9, 0.5, 0.2])
    # 80 objects, 80 TPs: each pushed threshold moves recall 1/40 = 2 objects -> every 2nd score
    s = np.arange(80, 0, -1) / 80.0
    t = get_thresholds(s, 80)
    assert len(t) == 41
    np.testing.assert_array_equal(t[:3], s[[0, 1, 3]])
    assert get_thresholds([], 5).shape == (0,)


def test_ap_formulas():
    p = np.zeros(41)
    p[:3] = 1.0
    assert average_precision(p, "R11") == pytest.approx(100 / 11)
    assert average_precision(p, "R40") == pytest.approx(100 * 2 / 40)
    np.testing.assert_array_equal(interpolate(np.array([0.2, 0.5, 0.1, 0.3, 0.0])), [0.5, 0.5, 0.3, 0.3, 0.0])


def test_hand_worked_precision_recall():
    # 4 cars in one frame; detections: TP .9, FP .8, TP .7, TP .6 (car 3 missed)
    gt = objs([car(i) for i in range(4)])
    dt = objs([car(0, score=0.9), car(7, score=0.8), car(1, score=0.7), car(2, score=0.6)])
    res = evaluate_detailed([gt], [dt], iou_thresholds=(0.5,), kinds=("bbox",))
    # 4 GT: thresholds at each TP score .9, .7, .6 -> precisions 1/1, 2/3, 3/4 at slots 0, 1, 2
    prec = np.array(res.curves["Car"]["0.5"]["bbox"]["precision"][0])
    np.testing.assert_allclose(prec[:4], [1.0, 0.75, 0.75, 0.0])
    np.testing.assert_allclose(res.curves["Car"]["0.5"]["bbox"]["recall"][0], [0.25, 0.5, 0.75])
    assert ap_of(res.ap, metric="R11")[0] == pytest.approx(100 / 11)
    assert ap_of(res.ap, metric="R40")[0] == pytest.approx(100 * 1.5 / 40)


def _perfect_scene(n, n_frames=None):
    """n easy cars spread over frames, detected exactly with distinct scores."""
    n_frames = n_frames or max(1, n // 5)
    gts, dts = [], []
    k = 0
    for f in range(n_frames):
        m = n // n_frames + (1 if f < n % n_frames else 0)
        rows = [car(i) for i in range(m)]
        gts.append(objs(rows))
        dts.append(objs([{**r, "score": 1.0 - 0.001 * (k + j)} for j, r in enumerate(rows)]))
        k += m
    return gts, dts


def test_gt_as_detections_100_with_many_objects():
    gts, dts = _perfect_scene(60)
    res = evaluate(gts, dts, iou_thresholds=(0.7,))
    for metric in ("R11", "R40"):
        for kind in ("bbox", "bev", "3d", "aos"):
            np.testing.assert_allclose(ap_of(res, kind, 0.7, metric), [100.0] * 3)


@pytest.mark.parametrize("n,r40,r11", [(3, 5.0, 100 / 11), (40, 97.5, 1000 / 11), (41, 100.0, 100.0)])
def test_gt_as_detections_few_objects(n, r40, r11):
    gts, dts = _perfect_scene(n)
    res = evaluate(gts, dts, iou_thresholds=(0.5,), kinds=("bbox",))
    assert ap_of(res, "bbox", 0.5, "R40")[1] == pytest.approx(r40)
    assert ap_of(res, "bbox", 0.5, "R11")[1] == pytest.approx(r11)


@pytest.mark.large
def test_kitti_sample_gt_as_detections(kitti_sample):
    """The C++ devkit gives 5.00 (R40) / 9.09 (R11) for the 3 moderate cars of the sample when the
    label files are fed as results; any score gives the same (every TP is its own threshold)."""
    label_dir = kitti_sample / "training" / "label_2"
    files = sorted(label_dir.glob("*.txt"))
    gts = [read_labels(p) for p in files]
    for scores in ("ones", "distinct"):
        dts = [ObjectLabels(**{**g.__dict__, "score": (np.ones(len(g)) if scores == "ones"
                                                       else np.linspace(0.9, 0.1, len(g)))}) for g in gts]
        res = evaluate_detailed(gts, dts, classes=("Car",), iou_thresholds=(0.7, 0.5))
        assert res.num_gt["Car"] == [1, 3, 3]
        for iou in (0.7, 0.5):
            for kind in ("bbox", "bev", "3d"):
                r40 = ap_of(res.ap, kind, iou, "R40")
                r11 = ap_of(res.ap, kind, iou, "R11")
                assert f"{r40[1]:.2f}" == "5.00" and f"{r11[1]:.2f}" == "9.09"
                assert f"{r40[2]:.2f}" == "5.00" and f"{r11[2]:.2f}" == "9.09"
                assert r40[0] == 0.0 and f"{r11[0]:.2f}" == "9.09"  # one easy car
            # DontCare lines carry alpha = -10: the devkit then skips AOS
            assert ap_of(res.ap, "aos", iou, "R40") is None


# --------------------------------------------------------------------------- each rule


def _one_frame(gt_rows, dt_rows, **kw):
    return evaluate_detailed([objs(gt_rows)], [objs(dt_rows)], **kw)


def test_difficulty_rules_height_occlusion_truncation():
    # 5 easy cars + one that differs in one attribute; perfect detections of all six
    extra = [("tall", {}, [6, 6, 6]),
             ("height 30", {"bbox": (400, 100, 450, 130)}, [5, 6, 6]),
             ("height 24", {"bbox": (400, 100, 450, 124)}, [5, 5, 5]),
             ("occluded 1", {"occ": 1}, [5, 6, 6]),
             ("occluded 2", {"occ": 2}, [5, 5, 6]),
             ("truncated 0.2", {"trunc": 0.2}, [5, 6, 6]),
             ("truncated 0.4", {"trunc": 0.4}, [5, 5, 6]),
             ("truncated 0.6", {"trunc": 0.6}, [5, 5, 5])]
    for name, change, expected in extra:
        rows = [car(i) for i in range(5)] + [car(5, **change)]
        res = _one_frame(rows, rows, iou_thresholds=(0.5,), kinds=("bbox",))
        assert res.num_gt["Car"] == expected, name
        # the ignored car's detection is matched to it: neither TP nor FP -> still perfect
        # at the difficulties that ignore it (precision 1 at every sampled threshold)
        prec = np.array(res.curves["Car"]["0.5"]["bbox"]["precision"])
        for d in range(3):
            np.testing.assert_allclose(prec[d][:expected[d]], 1.0, err_msg=name)


def test_dontcare_swallows_detection_only_for_bbox():
    gt = [car(0), {"type": "DontCare", "bbox": (300, 100, 400, 160), "loc": (-1000, -1000, -1000),
                   "dims": (-1, -1, -1), "ry": -10, "alpha": -10, "trunc": -1, "occ": -1}]
    fp_in_dc = {"type": "Car", "bbox": (310, 105, 390, 155), "loc": (10.0, 1.7, 30.0), "score": 0.95}
    res = _one_frame(gt, [car(0, score=0.9), fp_in_dc], iou_thresholds=(0.5,))
    # bbox: the FP lies inside DontCare -> ignored -> precision 1
    assert ap_of(res.ap, "bbox", 0.5, "R11")[0] == pytest.approx(100 / 11)
    # bev / 3d: no DontCare in BEV (devkit: location -1000) -> the FP counts: precision 1/2
    assert ap_of(res.ap, "bev", 0.5, "R11")[0] == pytest.approx(50 / 11)
    # the same FP outside the DontCare region counts in bbox too
    far = {**fp_in_dc, "bbox": (600, 105, 680, 155)}
    res2 = _one_frame(gt, [car(0, score=0.9), far], iou_thresholds=(0.5,))
    assert ap_of(res2.ap, "bbox", 0.5, "R11")[0] == pytest.approx(50 / 11)


def test_van_is_ignored_for_car():
    gt = [car(0), car(1, type="Van")]
    on_van = car(1, score=0.95)
    res = _one_frame(gt, [car(0, score=0.9), on_van], iou_thresholds=(0.5,))
    assert res.num_gt["Car"] == [1, 1, 1]
    # the detection on the van is neither TP nor FP: precision stays 1
    assert ap_of(res.ap, "bbox", 0.5, "R11")[0] == pytest.approx(100 / 11)
    # a truck is not a neighbour: the same detection on a truck is a FP
    res2 = _one_frame([car(0), car(1, type="Truck")], [car(0, score=0.9), on_van], iou_thresholds=(0.5,))
    assert ap_of(res2.ap, "bbox", 0.5, "R11")[0] == pytest.approx(50 / 11)


def test_person_sitting_is_ignored_for_pedestrian():
    ped = lambda i, **kw: car(i, **{"type": "Pedestrian", **kw})
    gt = [ped(0), ped(1, type="Person_sitting")]
    res = _one_frame(gt, [ped(0, score=0.9), ped(1, score=0.95)], classes=("Pedestrian",), iou_thresholds=(0.5,))
    assert res.num_gt["Pedestrian"] == [1, 1, 1]
    assert ap_of(res.ap, "bbox", 0.5, "R11", cls="Pedestrian")[0] == pytest.approx(100 / 11)
    # Person_sitting is not a neighbour of Car
    res2 = _one_frame([car(0), ped(1, type="Person_sitting")], [car(0, score=0.9), car(1, score=0.95)],
                      iou_thresholds=(0.5,))
    assert ap_of(res2.ap, "bbox", 0.5, "R11")[0] == pytest.approx(50 / 11)


def test_small_detections_are_ignored():
    rows = [car(0)]
    small_fp = {"type": "Car", "bbox": (600, 100, 650, 124.9), "loc": (10.0, 1.7, 30.0), "score": 0.99}
    res = _one_frame(rows, [car(0, score=0.9), small_fp], iou_thresholds=(0.5,), kinds=("bbox",))
    assert ap_of(res.ap, "bbox", 0.5, "R11") == pytest.approx([100 / 11] * 3)
    # 30 px: ignored for easy (< 40), a FP at moderate / hard
    mid_fp = {**small_fp, "bbox": (600, 100, 650, 130)}
    res2 = _one_frame(rows, [car(0, score=0.9), mid_fp], iou_thresholds=(0.5,), kinds=("bbox",))
    assert ap_of(res2.ap, "bbox", 0.5, "R11") == pytest.approx([100 / 11, 50 / 11, 50 / 11])


def test_rotated_bev_overlap_decides_match():
    # same centre and size, turned 90 deg: BEV IoU of a 4 x 1.6 box with itself turned = 1.6^2 / (2*6.4 - 2.56)
    iou = 1.6 ** 2 / (2 * 4 * 1.6 - 1.6 ** 2)  # 0.25
    res = _one_frame([car(0)], [car(0, ry=np.pi / 2, score=0.9)], iou_thresholds=(0.2, 0.3), kinds=("bbox", "bev"))
    assert iou == pytest.approx(0.25)
    assert ap_of(res.ap, "bev", 0.2, "R11")[0] == pytest.approx(100 / 11)  # 0.25 > 0.2: TP
    assert ap_of(res.ap, "bev", 0.3, "R11")[0] == 0.0                      # 0.25 < 0.3: miss + FP
    assert ap_of(res.ap, "bbox", 0.3, "R11")[0] == pytest.approx(100 / 11)  # 2D boxes identical


def test_aos_isolated():
    gts, dts = _perfect_scene(60)
    flipped = [ObjectLabels(**{**d.__dict__, "alpha": d.alpha + np.pi}) for d in dts]
    half = [ObjectLabels(**{**d.__dict__, "alpha": d.alpha + np.pi / 2}) for d in dts]
    r_same = evaluate(gts, dts, iou_thresholds=(0.5,))
    r_flip = evaluate(gts, flipped, iou_thresholds=(0.5,))
    r_half = evaluate(gts, half, iou_thresholds=(0.5,))
    for m in ("R11", "R40"):
        assert ap_of(r_flip, "bbox", 0.5, m) == ap_of(r_same, "bbox", 0.5, m)
        np.testing.assert_allclose(ap_of(r_same, "aos", 0.5, m), 100.0)
        np.testing.assert_allclose(ap_of(r_flip, "aos", 0.5, m), 0.0, atol=1e-9)   # (1 + cos pi) / 2
        np.testing.assert_allclose(ap_of(r_half, "aos", 0.5, m), 50.0)             # (1 + cos pi/2) / 2


def test_no_ground_truth_and_not_trained_are_not_zeros():
    gts, dts = _perfect_scene(10)
    res = evaluate_detailed(gts, dts, classes=("Car", "Cyclist"), trained_classes=("Car",))
    assert res.ap["Cyclist"] is None and res.status["Cyclist"] == "not trained"
    res = evaluate_detailed(gts, dts, classes=("Car", "Cyclist"))
    assert res.ap["Cyclist"] is None and res.status["Cyclist"].startswith("not evaluated")
    assert any("Cyclist" in n for n in res.notes)
    # a difficulty without valid objects is null, not 0
    res = _one_frame([car(0, occ=2)], [car(0, score=0.5)], iou_thresholds=(0.5,), kinds=("bbox",))
    assert ap_of(res.ap, "bbox", 0.5, "R40")[0] is None and ap_of(res.ap, "bbox", 0.5, "R40")[2] is not None
    # a trained class with GT but no detections is a real 0
    res = evaluate(gts, [ObjectLabels.empty()] * len(gts), iou_thresholds=(0.5,))
    assert ap_of(res, "3d", 0.5, "R40") == [0.0, 0.0, 0.0]


def test_frame_count_mismatch():
    with pytest.raises(ValueError):
        evaluate([ObjectLabels.empty()], [])


# --------------------------------------------------------------------------- CLI


def _write(d, name, text):
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_text(text)


def test_cli_end_to_end_and_errors(tmp_path, capsys):
    from wspct3d_tf.cli.evaluate import main
    from wspct3d_tf.evaluation.kitti_eval import run_evaluation

    labels, results = tmp_path / "label_2", tmp_path / "results"
    gts, dts = _perfect_scene(12, n_frames=3)
    for i, (g, d) in enumerate(zip(gts, dts)):
        _write(labels, f"{i:06d}.txt", g.to_text())
        if i < 2:
            _write(results, f"{i:06d}.txt", d.to_text(with_score=True))
    _write(labels, "000003.txt", "")
    _write(results, "000003.txt", "")  # empty result file: fine
    out_json = tmp_path / "ap.json"
    rc = main(["--label-dir", str(labels), "--result-dir", str(results), "--json", str(out_json),
               "--iou", "0.5", "--metric", "both", "--classes", "Car", "Pedestrian", "--plot-dir",
               str(tmp_path / "plots")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "R11" in text and "R40" in text and "IoU 0.5" in text and "not trained" in text
    data = json.loads(out_json.read_text())
    # frame 2 has no result file -> its 4 cars are missed: 8 of 12 found, precision 1
    r40 = data["ap"]["Car"]["0.5"]["R40"]["bbox"][0]
    assert r40 == pytest.approx(100 * 7 / 40)  # 8 TPs -> 8 thresholds (slots 0..7) of precision 1
    assert data["ap"]["Pedestrian"] is None
    assert len(list((tmp_path / "plots").glob("*.png"))) >= 4

    # malformed line -> LabelFormatError naming file and line (the CLI prints it, exits 1)
    _write(results, "000001.txt", d.to_text(with_score=True) + "Car 0 0 0 1 2 3\n")
    with pytest.raises(LabelFormatError) as e:
        run_evaluation(labels, results)
    assert "000001.txt" in str(e.value) and e.value.line == len(d) + 1
    assert main(["--label-dir", str(labels), "--result-dir", str(results)]) == 1
    assert f"000001.txt:{len(d) + 1}" in capsys.readouterr().err

    # no result file for any frame of the split -> clear error, not a table of zeros
    split = tmp_path / "split.txt"
    split.write_text("000002\n")
    with pytest.raises(MissingDataError, match="no result file"):
        run_evaluation(labels, results, split=split)
    assert main(["--label-dir", str(labels), "--result-dir", str(results), "--split", str(split)]) == 1
    assert "no result file" in capsys.readouterr().err


def test_keras_callback_writes_ap_into_logs():
    from wspct3d_tf.evaluation.callback import KittiEvalCallback

    gts, dts = _perfect_scene(60)
    calls = []

    def annos():
        calls.append(1)
        return gts, dts

    cb = KittiEvalCallback(annos, every_n_epochs=2, iou_thresholds=(0.5,), kinds=("3d",))
    logs = {"loss": 1.0}
    cb.on_epoch_end(0, logs)            # epoch 1: not a multiple of 2
    assert calls == [] and list(logs) == ["loss"]
    cb.on_epoch_end(1, logs)            # epoch 2: evaluates
    assert calls == [1]
    assert logs["val_ap_car_3d_r40_iou0.5_moderate"] == pytest.approx(100.0)
    assert logs["val_ap_car_3d_r11_iou0.5_easy"] == pytest.approx(100.0)
    with pytest.raises(ValueError):
        KittiEvalCallback(annos, every_n_epochs=0)


def test_objects_are_matched_in_file_order():
    # a Van (ignored) listed first and a Car both overlap the one detection; the devkit walks the
    # objects in file order, so the Van takes it (although the Car overlaps more) and the Car is missed
    van = car(0, type="Van", loc=(0.8, 1.7, 20.0))
    gt_car = car(0)
    det = car(0, loc=(0.1, 1.7, 20.0), score=0.9)
    res = _one_frame([van, gt_car], [det], iou_thresholds=(0.5,), kinds=("bev",))
    assert ap_of(res.ap, "bev", 0.5, "R11")[0] == 0.0
    res = _one_frame([gt_car, van], [det], iou_thresholds=(0.5,), kinds=("bev",))
    assert ap_of(res.ap, "bev", 0.5, "R11")[0] == pytest.approx(100 / 11)


def test_small_detection_quirks_of_the_devkit():
    # BEV: a detection too small in the image (20 px, ignored) sits exactly on the car; a valid one
    # overlaps it less. Pass 2 prefers the valid one, but pass 1 takes the highest score: when that
    # is the small one, no true positive sets a threshold and AP is 0 (devkit behaviour).
    gt = [car(0)]
    valid = car(0, loc=(0.6, 1.7, 20.0))
    for small_type in ("Car", "Pedestrian"):  # any class: small detections are "ignored", not "other"
        small = car(0, type=small_type, bbox=(10, 100, 60, 120))
        res = _one_frame(gt, [{**small, "score": 0.9}, {**valid, "score": 0.8}], iou_thresholds=(0.5,),
                         kinds=("bev",))
        assert ap_of(res.ap, "bev", 0.5, "R11")[0] == 0.0, small_type
        res = _one_frame(gt, [{**small, "score": 0.7}, {**valid, "score": 0.8}], iou_thresholds=(0.5,),
                         kinds=("bev",))
        assert ap_of(res.ap, "bev", 0.5, "R11")[0] == pytest.approx(100 / 11), small_type


def test_benchmark_function_runs_on_a_few_frames():
    from wspct3d_tf.evaluation.benchmark import benchmark_evaluation, synthetic_annotations

    gts, dts = synthetic_annotations(8, seed=3)
    assert len(gts) == len(dts) == 8 and sum(len(g) for g in gts) > 0
    out = benchmark_evaluation(num_frames=8, seed=3)
    assert out["frames"] == 8 and out["wall_s"] > 0 and out["peak_rss_mb"] > 0
    assert 0.0 <= out["ap_moderate_3d_R40_0.5"] <= 100.0

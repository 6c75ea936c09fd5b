"""Every threshold the KITTI protocol compares against, with a value exactly on it and one on each
side: GT height (<= 40 / 25 px ignored), truncation (> 0.15 / 0.30 / 0.50), occlusion (> 0 / 1 / 2),
the detection height filter (int(height) < 40 / 25), neighbour classes, DontCare overlap, score
ties, IoU exactly at the threshold and the R11 / R40 sample points. Expected values are worked by
hand from the devkit's `cleanData`, `computeStatistics`, `getThresholds` and AP sums
(`evaluate_object_3d_offline.cpp`); the short rule: n valid objects, all found, no false
positive, give thresholds at every true positive, so R40 = (n - 1) / 40 and
R11 = (1 + floor((n - 1) / 4)) / 11. Also the documented differences from the devkit."""

from __future__ import annotations

import numpy as np
import pytest

from wspct3d_tf.data.kitti import parse_labels
from wspct3d_tf.evaluation.ap import average_precision
from wspct3d_tf.evaluation.kitti_eval import evaluate_detailed, run_evaluation
from wspct3d_tf.geometry.iou import iou_2d

from eval_helpers import ap_of, car, objs

R11_ONE = 100 / 11  # precision 1 at slot 0 only
R11_HALF = 50 / 11  # precision 1/2 at slot 0 only


def _r40(n):
    return 100.0 * (n - 1) / 40


def _r11(n):
    return 100.0 * (1 + (n - 1) // 4) / 11


def _perfect(gt_rows, cls="Car", iou=0.5, kinds=("bbox",)):
    """Evaluate gt_rows detected by exact copies (distinct scores, file order = score order)."""
    dt_rows = [{**r, "score": 0.9 - 0.01 * i} for i, r in enumerate(gt_rows)]
    return evaluate_detailed([objs(gt_rows)], [objs(dt_rows)], classes=(cls,), iou_thresholds=(iou,), kinds=kinds)


def _one_frame(gt_rows, dt_rows, **kw):
    return evaluate_detailed([objs(gt_rows)], [objs(dt_rows)], **kw)


# --------------------------------------------------------------------------- the case

def test_minimal_case_objects_exactly_40_and_25_px_tall():
    """Four 100 px cars and one exactly 40 px (not Easy); two 60 px pedestrians and one exactly 25 px
    (neither Moderate nor Hard). Devkit at IoU 0.5, bbox: Car R11 Easy 9.09, R40 Easy 7.5;
    Pedestrian R40 Moderate / Hard 2.5 / 2.5 (the old `<` gave 18.18, 10.0 and 5.0 / 5.0)."""
    cars = [{"type": "Car", "bbox": (10 + 60 * i, 100, 60 + 60 * i, 200), "score": s}
            for i, s in enumerate((0.90, 0.85, 0.80, 0.75))]
    cars.append({"type": "Car", "bbox": (300, 100, 350, 140), "score": 0.6})           # 40 px
    peds = [{"type": "Pedestrian", "bbox": (400 + 40 * i, 100, 430 + 40 * i, 160), "score": s}
            for i, s in enumerate((0.9, 0.8))]
    peds.append({"type": "Pedestrian", "bbox": (500, 100, 520, 125), "score": 0.7})    # 25 px
    rows = cars + peds
    res = _one_frame(rows, rows, classes=("Car", "Pedestrian"), iou_thresholds=(0.5,), kinds=("bbox",))
    assert res.num_gt["Car"] == [4, 5, 5]
    assert res.num_gt["Pedestrian"] == [2, 2, 2]
    assert ap_of(res.ap, "bbox", 0.5, "R11")[0] == pytest.approx(100 / 11)       # 9.09
    assert ap_of(res.ap, "bbox", 0.5, "R40")[0] == pytest.approx(7.5)
    # the 40 px car is a Moderate / Hard object: 5 valid there -> R11 2/11, R40 4/40
    assert ap_of(res.ap, "bbox", 0.5, "R11")[1:] == pytest.approx([200 / 11] * 2)
    assert ap_of(res.ap, "bbox", 0.5, "R40")[1:] == pytest.approx([10.0] * 2)
    ped = ap_of(res.ap, "bbox", 0.5, "R40", cls="Pedestrian")
    assert ped == pytest.approx([2.5, 2.5, 2.5])
    assert f"{ap_of(res.ap, 'bbox', 0.5, 'R11')[0]:.2f}" == "9.09"


# --------------------------------------------------------------------------- ground-truth rules

FIVE = [car(i) for i in range(5)]  # 60 px tall, truncation 0, occlusion 0: valid everywhere


@pytest.mark.parametrize("height,expected", [
    (40.25, [6, 6, 6]),
    (40.0, [5, 6, 6]),     # exactly 40: not Easy (height <= 40)
    (39.75, [5, 6, 6]),
    (25.25, [5, 6, 6]),
    (25.0, [5, 5, 5]),     # exactly 25: neither Moderate nor Hard (height <= 25)
    (24.75, [5, 5, 5]),
])
def test_gt_height_boundary(height, expected):
    rows = FIVE + [car(5, bbox=(310, 100, 360, 100 + height))]
    res = _perfect(rows)
    assert res.num_gt["Car"] == expected
    # the ignored car's own detection is matched to it (neither TP nor FP)
    np.testing.assert_allclose(ap_of(res.ap, "bbox", 0.5, "R40"), [_r40(n) for n in expected])
    np.testing.assert_allclose(ap_of(res.ap, "bbox", 0.5, "R11"), [_r11(n) for n in expected])


@pytest.mark.parametrize("trunc,expected", [
    ("0.14", [6, 6, 6]), ("0.15", [6, 6, 6]), ("0.16", [5, 6, 6]),
    ("0.30", [5, 6, 6]), ("0.31", [5, 5, 6]),
    ("0.50", [5, 5, 6]), ("0.51", [5, 5, 5]),
])
def test_gt_truncation_boundary(trunc, expected):
    # through the label parser, as the devkit reads it (%lf): "0.15" is not > 0.15
    line = f"Car {trunc} 0 0.00 310.00 100.00 360.00 160.00 1.50 1.60 4.00 25.00 1.70 20.00 0.00"
    gt = parse_labels(objs(FIVE).to_text() + line + "\n")
    dt = objs([{**r, "score": 0.9 - 0.01 * i} for i, r in enumerate(FIVE + [car(5)])])
    res = evaluate_detailed([gt], [dt], iou_thresholds=(0.5,), kinds=("bbox",))
    assert res.num_gt["Car"] == expected
    np.testing.assert_allclose(ap_of(res.ap, "bbox", 0.5, "R40"), [_r40(n) for n in expected])


@pytest.mark.parametrize("occ,expected", [(0, [6, 6, 6]), (1, [5, 6, 6]), (2, [5, 5, 6]), (3, [5, 5, 5])])
def test_gt_occlusion_boundary(occ, expected):
    res = _perfect(FIVE + [car(5, occ=occ)])
    assert res.num_gt["Car"] == expected
    np.testing.assert_allclose(ap_of(res.ap, "bbox", 0.5, "R40"), [_r40(n) for n in expected])


# --------------------------------------------------------------------------- detection height filter

@pytest.mark.parametrize("height,expected", [
    (24.9, [R11_ONE] * 3),                     # int(24.9) = 24 < 25: ignored everywhere
    (25.0, [R11_ONE, R11_HALF, R11_HALF]),     # 25 is not < 25: a false positive at Moderate / Hard
    (25.9, [R11_ONE, R11_HALF, R11_HALF]),
    (39.9, [R11_ONE, R11_HALF, R11_HALF]),     # int(39.9) = 39 < 40: ignored at Easy
    (40.0, [R11_HALF] * 3),                    # 40 is not < 40: a false positive everywhere
    (-30.0, [R11_ONE, R11_HALF, R11_HALF]),    # y2 < y1: |height| = 30
])
def test_detection_height_boundary(height, expected):
    # one car found (0.9) and one false positive (0.99, elsewhere) of the given 2D height:
    # threshold 0.9 -> precision 1/2 if the false positive counts, 1 if it is ignored
    fp = {"type": "Car", "bbox": (600, 100, 650, 100 + height), "loc": (10.0, 1.7, 30.0), "score": 0.99}
    res = _one_frame([car(0)], [car(0, score=0.9), fp], iou_thresholds=(0.5,), kinds=("bbox",))
    np.testing.assert_allclose(ap_of(res.ap, "bbox", 0.5, "R11"), expected)


# --------------------------------------------------------------------------- neighbour classes

@pytest.mark.parametrize("cls,other,kw,expected", [
    ("Car", "Van", {}, R11_ONE),                  # neighbour: its detection counts neither way
    ("Car", "van", {}, R11_ONE),                  # names compare case-insensitively (strcasecmp)
    ("Car", "Van", {"occ": 3, "trunc": 0.9}, R11_ONE),  # a neighbour is ignored whatever its difficulty
    ("Car", "Truck", {}, R11_HALF),               # not a neighbour: the detection is a false positive
    ("Car", "Person_sitting", {}, R11_HALF),
    ("Pedestrian", "Person_sitting", {}, R11_ONE),
    ("Pedestrian", "Van", {}, R11_HALF),
    ("Pedestrian", "Cyclist", {}, R11_HALF),
    ("Cyclist", "Person_sitting", {}, R11_HALF),  # Cyclist has no neighbour class
    ("Cyclist", "Van", {}, R11_HALF),
])
def test_neighbour_classes(cls, other, kw, expected):
    gt = [car(0, type=cls), car(1, type=other, **kw)]
    dets = [car(0, type=cls, score=0.9), car(1, type=cls, score=0.95)]
    res = _one_frame(gt, dets, classes=(cls,), iou_thresholds=(0.5,), kinds=("bbox",))
    assert res.num_gt[cls] == [1, 1, 1]  # a neighbour never counts in recall
    assert ap_of(res.ap, "bbox", 0.5, "R11", cls=cls)[0] == pytest.approx(expected)


# --------------------------------------------------------------------------- DontCare

DC = {"type": "DontCare", "loc": (-1000, -1000, -1000), "dims": (-1, -1, -1), "ry": -10, "alpha": -10,
      "trunc": -1, "occ": -1}
FP_100x60 = {"type": "Car", "bbox": (300, 100, 400, 160), "loc": (10.0, 1.7, 30.0), "score": 0.95}


@pytest.mark.parametrize("dc_bbox,expected", [
    ((350, 90, 500, 170), R11_HALF),   # half the detection's area inside: 0.5 is not > 0.5 -> still FP
    ((349, 90, 500, 170), R11_ONE),    # 51 % inside: swallowed
    ((0, 0, 1242, 375), R11_ONE),      # IoU tiny, but overlap is over the detection's own area: 1
    ((401, 90, 500, 170), R11_HALF),   # beside it
])
def test_dontcare_overlap_boundary(dc_bbox, expected):
    gt = [car(0), {**DC, "bbox": dc_bbox}]
    res = _one_frame(gt, [car(0, score=0.9), FP_100x60], iou_thresholds=(0.5,), kinds=("bbox",))
    assert ap_of(res.ap, "bbox", 0.5, "R11")[0] == pytest.approx(expected)


def test_dontcare_is_bbox_only_even_with_a_real_3d_box():
    # intended difference (as OpenPCDet): a DontCare line with a real 3D box on the false positive
    # would swallow it in the devkit's BEV / 3D too; here DontCare applies to bbox (and AOS) only
    dc = {**DC, "bbox": (290, 90, 410, 170), "loc": FP_100x60["loc"], "dims": (1.5, 1.6, 4.0), "ry": 0.0}
    res = _one_frame([car(0), dc], [car(0, score=0.9), FP_100x60], iou_thresholds=(0.5,), kinds=("bbox", "bev", "3d"))
    assert ap_of(res.ap, "bbox", 0.5, "R11")[0] == pytest.approx(R11_ONE)
    assert ap_of(res.ap, "bev", 0.5, "R11")[0] == pytest.approx(R11_HALF)
    assert ap_of(res.ap, "3d", 0.5, "R11")[0] == pytest.approx(R11_HALF)


# --------------------------------------------------------------------------- score ties

@pytest.mark.parametrize("fp_score,r11,r40", [
    (0.9, 100 * (2 / 3) / 11, 100 * (2 / 3) / 40),   # tie with the top threshold: counted at both
    (0.8999, R11_ONE, 100 * (2 / 3) / 40),           # counted at threshold 0.7 only
    (0.7, R11_ONE, 100 * (2 / 3) / 40),              # tie with threshold 0.7: score >= threshold counts
    (0.6999, R11_ONE, 2.5),                          # below every threshold
])
def test_score_tie_with_a_threshold(fp_score, r11, r40):
    # two cars found with 0.9 and 0.7 -> thresholds 0.9, 0.7. At 0.9: 1 TP (+ FP if score >= 0.9);
    # at 0.7: 2 TP (+ FP if score >= 0.7). Precision slots then take the max over later slots.
    fp = {**FP_100x60, "bbox": (600, 100, 650, 160), "score": fp_score}
    res = _one_frame([car(0), car(1)], [car(0, score=0.9), car(1, score=0.7), fp], iou_thresholds=(0.5,),
                     kinds=("bbox",))
    assert ap_of(res.ap, "bbox", 0.5, "R11")[0] == pytest.approx(r11)
    assert ap_of(res.ap, "bbox", 0.5, "R40")[0] == pytest.approx(r40)


@pytest.mark.parametrize("small_first,expected", [(True, 0.0), (False, R11_ONE)])
def test_equal_scores_first_pass_takes_the_first_detection(small_first, expected):
    # BEV: a detection too small in the image (20 px: ignored) and a valid one, same score 0.8, both
    # overlap the car. Pass 1 keeps the first of equal scores (`score > best` is strict): the small
    # one first -> no true positive, no threshold, AP 0; the valid one first -> a threshold, AP 9.09
    small = car(0, bbox=(10, 100, 60, 120), score=0.8)
    valid = car(0, loc=(0.6, 1.7, 20.0), score=0.8)
    dets = [small, valid] if small_first else [valid, small]
    res = _one_frame([car(0)], dets, iou_thresholds=(0.5,), kinds=("bev",))
    assert ap_of(res.ap, "bev", 0.5, "R11")[0] == pytest.approx(expected)


@pytest.mark.parametrize("right_first,expected", [(True, R11_HALF), (False, 0.0)])
def test_equal_overlap_goes_to_the_first_detection(right_first, expected):
    # two identical boxes (same overlap, same score), one with the car's heading and one turned by pi:
    # the first in the file is the TP, the other a FP. AOS = similarity / (TP + FP) at slot 0:
    # (1 + cos 0) / 2 / 2 = 1/2, or (1 + cos pi) / 2 / 2 = 0
    right, turned = car(0, alpha=0.0, score=0.8), car(0, alpha=np.pi, score=0.8)
    dets = [right, turned] if right_first else [turned, right]
    res = _one_frame([car(0, alpha=0.0)], dets, iou_thresholds=(0.5,), kinds=("bbox", "aos"))
    assert ap_of(res.ap, "bbox", 0.5, "R11")[0] == pytest.approx(R11_HALF)
    assert ap_of(res.ap, "aos", 0.5, "R11")[0] == pytest.approx(expected, abs=1e-12)


# --------------------------------------------------------------------------- IoU at the threshold

@pytest.mark.parametrize("det_bbox,iou,expected", [
    ((100, 100, 200, 150), 0.5, [R11_ONE, 0.0]),      # IoU exactly 0.5: > 0.3, not > 0.5
    ((100, 100, 200, 150.5), 0.505, [R11_ONE, R11_ONE]),
    ((100, 100, 130, 200), 0.3, [0.0, 0.0]),          # IoU exactly 0.3: not > 0.3
    ((100, 100, 130.5, 200), 0.305, [R11_ONE, 0.0]),
])
def test_iou_exactly_at_the_threshold_is_no_match(det_bbox, iou, expected):
    gt_box = (100, 100, 200, 200)
    assert iou_2d(np.array([det_bbox], float), np.array([gt_box], float))[0, 0] == pytest.approx(iou, abs=1e-15)
    res = _one_frame([car(0, bbox=gt_box)], [car(0, bbox=det_bbox, score=0.9)], iou_thresholds=(0.3, 0.5),
                     kinds=("bbox",))
    got = [ap_of(res.ap, "bbox", t, "R11")[0] for t in (0.3, 0.5)]
    assert got == pytest.approx(expected)


# --------------------------------------------------------------------------- recall sample points

@pytest.mark.parametrize("slot,r11,r40", [
    (0, 100 / 11, 0.0),     # R40 starts at 1/40
    (1, 0.0, 2.5),
    (3, 0.0, 2.5),
    (4, 100 / 11, 2.5),     # R11 takes 0, 0.1, ..., 1 = slots 0, 4, ..., 40
    (5, 0.0, 2.5),
    (39, 0.0, 2.5),
    (40, 100 / 11, 2.5),
])
def test_r11_r40_sample_points(slot, r11, r40):
    p = np.zeros(41)
    p[slot] = 1.0
    assert average_precision(p, "R11") == pytest.approx(r11)
    assert average_precision(p, "R40") == pytest.approx(r40)


@pytest.mark.parametrize("n,r11,r40", [(1, 100 / 11, 0.0), (2, 100 / 11, 2.5), (4, 100 / 11, 7.5),
                                       (5, 200 / 11, 10.0)])
def test_perfect_detector_reaches_a_new_sample_point(n, r11, r40):
    # n TPs fill slots 0..n-1: the 5th reaches R11's second point (slot 4), the 2nd R40's first
    res = _perfect([car(i) for i in range(n)])
    assert ap_of(res.ap, "bbox", 0.5, "R11")[0] == pytest.approx(r11)
    assert ap_of(res.ap, "bbox", 0.5, "R40")[0] == pytest.approx(r40)


# --------------------------------------------------------------------------- documented differences

def test_threshold_without_tp_or_fp_gives_precision_0_not_nan():
    """Pass 1 (by score): the Van, listed first, takes D1 (0.9) and the car takes D2 (0.8), a TP:
    threshold 0.8. Pass 2 (by overlap): the Van takes D2 (IoU 0.538 > 0.517), D1 does not reach the
    car (0.073) and lies inside a DontCare region: 0 TP, 0 FP. The devkit divides 0 / 0 (NaN);
    we record precision 0."""
    van = {"type": "Van", "bbox": (100, 100, 200, 200)}
    gt_car = {"type": "Car", "bbox": (160, 100, 260, 200), "loc": (3.0, 1.7, 20.0)}
    dc = {**DC, "bbox": (50, 90, 180, 210)}
    d1 = {"type": "Car", "bbox": (55, 100, 175, 200), "score": 0.9}
    d2 = {"type": "Car", "bbox": (130, 100, 230, 200), "score": 0.8}
    res = _one_frame([van, gt_car, dc], [d1, d2], iou_thresholds=(0.5,), kinds=("bbox",))
    curve = res.curves["Car"]["0.5"]["bbox"]
    assert curve["recall"][0] == [0.0]             # one threshold, the car missed
    assert curve["precision"][0] == [0.0] * 41
    assert ap_of(res.ap, "bbox", 0.5, "R11") == [0.0, 0.0, 0.0]
    # without the DontCare region D1 is a plain FP: the same 0, reached as 0 / 1
    res2 = _one_frame([van, gt_car], [d1, d2], iou_thresholds=(0.5,), kinds=("bbox",))
    assert res2.curves["Car"]["0.5"]["bbox"]["recall"][0] == [0.0]


def test_difficulty_without_valid_objects_is_none_not_zero():
    # one car with occlusion 2: no Easy / Moderate object (the devkit prints 0 there)
    res = _perfect([car(0, occ=2)])
    assert res.num_gt["Car"] == [0, 0, 1]
    assert ap_of(res.ap, "bbox", 0.5, "R11") == [None, None, pytest.approx(100 / 11)]


def test_15_field_result_line_reads_with_score_1(tmp_path):
    # the devkit's fscanf wants 16 fields and drops such a line; we read it with score 1
    (tmp_path / "label_2").mkdir()
    (tmp_path / "res").mkdir()
    line = "Car 0.00 0 0.00 100.00 100.00 200.00 160.00 1.50 1.60 4.00 0.00 1.70 20.00 0.00\n"
    (tmp_path / "label_2" / "000000.txt").write_text(line)
    (tmp_path / "res" / "000000.txt").write_text(line)
    res = run_evaluation(tmp_path / "label_2", tmp_path / "res", iou_thresholds=(0.5,), kinds=("bbox",))
    assert ap_of(res.ap, "bbox", 0.5, "R11") == pytest.approx([100 / 11] * 3)

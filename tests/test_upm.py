"""UPM: anchor grid and score, density, point / rotation alignment, proposals, cache, prepare_data, recall."""

from __future__ import annotations

import numpy as np
import pytest

from wspct3d_tf.config import Config, UPMConfig, XYZMapConfig
from wspct3d_tf.data.calibration import Calibration
from wspct3d_tf.geometry.boxes import Box3D
from wspct3d_tf.proposals.alignment import density, rotation_alignment, wholeness_ratio
from wspct3d_tf.proposals.rotation import GeometricRotation
from wspct3d_tf.proposals.upm import UPM
from wspct3d_tf.proposals.xyz_map import build_xyz_map

# Camera = velodyne axes permuted (x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo), no offset:
# the road 1.73 m below the sensor is camera y = 1.73, so geometry can be checked by hand.
CALIB = Calibration(P2=np.array([[700.0, 0, 620, 0], [0, 700.0, 190, 0], [0, 0, 1, 0]]), R0_rect=np.eye(3),
                    Tr_velo_to_cam=np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]]))
PLANE = np.array([0.0, -1.0, 0.0, 1.73])  # y = 1.73
MAP = XYZMapConfig()
SIZE = (1.45, 1.55, 4.00)  # UPM's car cube, so an aligned box can fit the synthetic car exactly
IMAGE = (375, 1242)


def _scan(cars, road=PLANE) -> np.ndarray:
    """Ray-cast one ray per XYZ-map cell centre against the road and box-shaped cars.

    Args:
        cars: [M, 7] camera-frame boxes.
        road: [4] road plane (a, b, c, d), camera frame (default: flat, y = 1.73).

    Returns:
        [N, 4] velodyne points (reflectance 0.5).
    """
    rows = np.arange(MAP.height) + 0.5
    cols = np.arange(MAP.width) + 0.5
    el = (MAP.zero_row - rows) * MAP.v_res  # [H]
    az = (MAP.center_col - cols) * MAP.h_res  # [W]
    el, az = np.meshgrid(el, az, indexing="ij")
    d_velo = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
    d = np.stack([-d_velo[:, 1], -d_velo[:, 2], d_velo[:, 0]], -1)  # camera-frame directions [R, 3]
    ra, rb, rc, rd = road
    denom = ra * d[:, 0] + rb * d[:, 1] + rc * d[:, 2]  # ray t d meets a x + b y + c z + d = 0 at -d / denom
    with np.errstate(divide="ignore"):
        t_road = -rd / denom
    t = np.where(np.isfinite(t_road) & (t_road > 0), t_road, np.inf)  # road hit
    for box in np.asarray(cars, np.float64).reshape(-1, 7):
        c, s = np.cos(box[Box3D.RY]), np.sin(box[Box3D.RY])
        o = -box[Box3D.CENTER]  # ray origin (0) in box-centred coordinates
        # local axes: u along length, v along width, y down (as geometry.boxes.points_in_boxes)
        ou, ov, oy = c * o[0] - s * o[2], s * o[0] + c * o[2], o[1]
        du, dv, dy = c * d[:, 0] - s * d[:, 2], s * d[:, 0] + c * d[:, 2], d[:, 1]
        lo = np.array([-box[Box3D.L] / 2, -box[Box3D.W] / 2, -box[Box3D.H]])
        hi = np.array([box[Box3D.L] / 2, box[Box3D.W] / 2, 0.0])
        tmin, tmax = np.zeros(len(d)), np.full(len(d), np.inf)
        for oo, dd, a, b in ((ou, du, lo[0], hi[0]), (ov, dv, lo[1], hi[1]), (oy, dy, lo[2], hi[2])):
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (a - oo) / dd, (b - oo) / dd
            t1 = np.where(np.abs(dd) < 1e-12, np.where((oo >= a) & (oo <= b), -np.inf, np.inf), t1)
            t2 = np.where(np.abs(dd) < 1e-12, np.where((oo >= a) & (oo <= b), np.inf, -np.inf), t2)
            tmin = np.maximum(tmin, np.minimum(t1, t2))
            tmax = np.minimum(tmax, np.maximum(t1, t2))
        hit = (tmax >= tmin) & (tmin > 0)
        t = np.where(hit & (tmin < t), tmin, t)
    ok = np.isfinite(t) & (t < 80)
    p = d_velo[ok] * t[ok, None]
    return np.concatenate([p, np.full((len(p), 1), 0.5)], 1).astype(np.float32)


def _car(x, z, ry):
    return np.array([x, 1.73, z, *SIZE, ry])


@pytest.fixture(scope="module")
def scene():
    """One car right of centre, 15 m ahead, its length along z (rear and left side visible)."""
    car = _car(3.0, 15.0, np.pi / 2)
    xyz = build_xyz_map(_scan(car[None]), MAP)
    upm = UPM(UPMConfig(), MAP)
    return car, xyz, upm, upm.frame_map(xyz, CALIB)


def test_anchor_grid_count_and_plane_height():
    upm = UPM(UPMConfig(), MAP)
    plane = np.array([0.02, -1.0, 0.0, 1.6])  # y = 0.02 x + 1.6
    a = upm.anchor_grid(plane)
    assert a.shape == (122_500, 3)  # 350 x 350 (VS3D)
    assert a[:, 0].min() == pytest.approx(-35.0) and a[:, 0].max() == pytest.approx(34.8)
    assert a[:, 2].min() == pytest.approx(0.0) and a[:, 2].max() == pytest.approx(69.8)
    np.testing.assert_allclose(a[:, 1], 0.02 * a[:, 0] + 1.6)


def test_anchor_score_high_behind_a_car_face_and_low_on_empty_road(scene):
    car, xyz, upm, _ = scene
    anchors = upm.score_anchors(xyz, PLANE, CALIB)
    c, s = anchors.centers, anchors.scores
    # the rear face is at z = 13; anchors ~1.5 m behind it (z ~ 14.5) score ~1
    behind = (np.abs(c[:, 0] - car[0]) < 0.5) & (np.abs(c[:, 2] - 14.5) < 0.3)
    assert s[behind].max() > 0.95
    # the same check by hand for one anchor: probe 0.4 m up, range to the face vs to the anchor
    i = np.nonzero(behind)[0][np.argmax(s[behind])]
    assert 13.9 < c[i, 2] < 15.1
    road = (np.abs(c[:, 0] + 6.0) < 1.0) & (np.abs(c[:, 2] - 15.0) < 1.0)  # empty road, same distance
    assert s[road].max() < 0.05
    assert (s > 0.9).sum() < 400  # only around the car
    outside = c[:, 2] < 2.0  # below the map's lowest elevation: never probed
    assert np.all(s[outside] == 0)


def test_anchor_score_values_behind_a_flat_wall():
    """Score values by hand (DESIGN.md 4.1, VS3D anchor_filter.filt / filt_shift).

    A flat wall faces the sensor at camera z = 10 m. An anchor at (0, road, z) is probed
    at lifts 0.2, 0.4, 0.6 m above the road; the ray through the probe point p meets the
    wall at range |p| * 10 / p_z, so r_map is known in closed form and the score is
    max over lifts of exp(-(r_map + 1.5 - |p|)^2 / (2 * 0.5^2)).
    """
    wall_z = 10.0
    wall = np.array([0.0, 1.73, wall_z + 0.5, 6.0, 1.0, 10.0, 0.0])  # h 6, w 1 (along z), l 10 (along x)
    xyz = build_xyz_map(_scan(wall[None]), MAP)
    cfg = UPMConfig(grid_step=0.5)  # z on a 0.5 m grid: anchors at 11.0, 11.5, 12.0, 12.5
    anchors = UPM(cfg, MAP).score_anchors(xyz, PLANE, CALIB)
    zs = np.array([11.0, 11.5, 12.0, 12.5])
    idx = [int(np.nonzero((np.abs(anchors.centers[:, 0]) < 1e-6) & (np.abs(anchors.centers[:, 2] - z) < 1e-6))[0][0])
           for z in zs]
    np.testing.assert_allclose(anchors.centers[idx, 1], 1.73)  # on the road plane

    def by_hand(z):
        e_per_lift = []
        for lift in (0.2, 0.4, 0.6):
            p = np.array([0.0, 1.73 - lift, z])  # camera y points down: "up" is -y
            r_anchor = np.linalg.norm(p)
            r_map = r_anchor * wall_z / z  # the ray's hit on the plane z = 10
            e_per_lift.append(r_map + 1.5 - r_anchor)
        e = np.array(e_per_lift)
        return np.exp(-(e ** 2) / (2 * 0.5 ** 2)).max(), e[1]

    want, e_mid = map(np.array, zip(*(by_hand(z) for z in zs)))
    # these anchors lie about 0.5 m in front of, 0, 0.5 and 1 m behind the ideal spot
    np.testing.assert_allclose(e_mid, [0.5, 0.0, -0.5, -1.0], atol=0.05)
    np.testing.assert_allclose(anchors.scores[idx], want, atol=5e-4)
    assert want[1] > 0.99 and 0.55 < want[2] < 0.7 and 0.1 < want[3] < 0.2  # ~1, exp(-1/2), exp(-2)


def test_point_alignment_on_a_tilted_road_puts_the_bottom_on_the_plane():
    # road y = 1.73 + 0.05 (x - 3) + 0.04 (z - 15): a x + b y + c z + d = 0 with (0.05, -1, 0.04, 0.98)
    tilted = np.array([0.05, -1.0, 0.04, 0.98])
    from wspct3d_tf.proposals.plane import plane_height_at

    def road_y(x, z):
        return 1.73 + 0.05 * (x - 3.0) + 0.04 * (z - 15.0)

    car = _car(3.0, 15.0, np.pi / 2)  # bottom centre on the tilted road (y = 1.73 there)
    xyz = build_xyz_map(_scan(car[None], road=tilted), MAP)
    upm = UPM(UPMConfig(), MAP)
    frame = upm.frame_map(xyz, CALIB)
    box = car.copy()
    box[Box3D.X] += 0.4
    box[Box3D.Z] += 0.8
    box[Box3D.Y] = road_y(box[Box3D.X], box[Box3D.Z])  # an anchor sits on the road where it starts
    out = upm.point_align(frame, box[None], tilted)[0]
    assert np.hypot(out[0] - car[0], out[2] - car[2]) < 0.15
    assert out[Box3D.Y] == pytest.approx(road_y(out[Box3D.X], out[Box3D.Z]), abs=1e-9)
    assert plane_height_at(tilted, out[Box3D.X], out[Box3D.Z]) == pytest.approx(out[Box3D.Y], abs=1e-9)
    assert abs(out[Box3D.Y] - box[Box3D.Y]) > 0.03  # it moved down the slope with the box


def test_density_counts_the_car_not_the_road(scene):
    car, xyz, upm, frame = scene
    boxes = np.stack([car, _car(-6.0, 15.0, np.pi / 2)])
    d = density(frame, boxes, 32, UPMConfig().ground_margin)
    assert d[0] > 0.3 and d[1] == 0.0  # road points under an empty box do not count
    assert np.allclose(upm.density(xyz, boxes, CALIB), d)
    # the (1 + epsilon) box round a whole car holds about as many points; round half a car, more
    half = car.copy()
    half[Box3D.Z] += 2.0  # box shifted half a car back: the enlarged box reaches more of it
    r = wholeness_ratio(frame, np.stack([car, half]), 16, 0.2, 0.2)
    assert r[0] < 1.3
    assert r[1] > r[0]


def test_face_fit_prefers_the_box_whose_near_faces_hold_the_points(scene):
    from wspct3d_tf.proposals.alignment import density_and_fit

    car, _, _, frame = scene
    inward = car.copy()
    inward[Box3D.Z] -= 0.7  # box pushed 0.7 m toward the sensor: the rear face points sit inside it
    d, fit = density_and_fit(frame, np.stack([car, inward]), 32, 0.2, 0.2)
    np.testing.assert_allclose(d, density(frame, np.stack([car, inward]), 32, 0.2))
    assert fit[0] > 0.9  # every inside point of the true box lies on its rear or left face
    assert fit[1] < fit[0] - 0.3


@pytest.mark.parametrize("offset", [(0.4, 0.8), (-0.3, -0.6)])
def test_point_alignment_moves_an_offset_box_onto_the_car(scene, offset):
    car, _, upm, frame = scene
    box = car.copy()
    box[Box3D.X] += offset[0]
    box[Box3D.Z] += offset[1]  # too far back / too near
    out = upm.point_align(frame, box[None], PLANE)[0]  # align_iterations passes of point_alignment
    err0 = np.hypot(box[0] - car[0], box[2] - car[2])
    err = np.hypot(out[0] - car[0], out[2] - car[2])
    assert err < 0.15 < err0
    assert out[Box3D.Y] == pytest.approx(1.73)
    assert out[Box3D.RY] == box[Box3D.RY] and np.all(out[Box3D.SIZE] == box[Box3D.SIZE])


def test_rotation_alignment_and_geometric_rotation_recover_a_known_yaw():
    true_ry = np.pi / 2 + 0.3  # oblique: rear and side both visible
    car = _car(-2.5, 12.0, true_ry)
    xyz = build_xyz_map(_scan(car[None]), MAP)
    upm = UPM(UPMConfig(), MAP)
    frame = upm.frame_map(xyz, CALIB)

    def err_deg(a, b):  # yaw error modulo pi (heading is not observable from geometry)
        return np.degrees(np.abs((a - b + np.pi / 2) % np.pi - np.pi / 2))

    # VS3D rotation_align: candidates r + k 0.03, k in -4..4, counts of normals within cos > 0.8
    # (37 deg) of a face normal, count-weighted mean. At the true yaw it stays put; a yaw whose
    # faces' normals sit near the 37 deg edge is pulled toward the truth (at most 4 x 0.03 rad).
    start = np.stack([car, car, car])
    start[:, Box3D.RY] = true_ry + np.array([0.0, -0.62, 0.62])  # 0, -35.5, +35.5 deg
    out = rotation_alignment(frame, start, 16, 0.2, 0.03, 4, 0.8)
    assert err_deg(out[0, Box3D.RY], true_ry) < 0.5
    for i in (1, 2):
        assert err_deg(out[i, Box3D.RY], true_ry) < err_deg(start[i, Box3D.RY], true_ry) - 2.5
    # with a sharp criterion (cos > 0.9995, ~1.8 deg) it converges on the true yaw in a few passes
    b = car.copy()[None]
    b[0, Box3D.RY] = true_ry - 0.09
    for _ in range(3):
        b = rotation_alignment(frame, b, 16, 0.2, 0.03, 4, 0.9995)
    assert err_deg(b[0, Box3D.RY], true_ry) < 1.5
    est = GeometricRotation(frame, UPMConfig()).rotation_y(car[None])[0]
    assert err_deg(est, true_ry) < 3.0
    # as a provider it returns the local angle (alpha)
    from wspct3d_tf.geometry.angles import local_to_rotation_y

    alpha = GeometricRotation(frame, UPMConfig())(None, np.zeros((1, 4)), car[None])
    assert err_deg(local_to_rotation_y(alpha, car[0], car[2])[0], true_ry) < 3.0


def test_propose_test_mode_fields_and_nms(scene):
    from wspct3d_tf.geometry.iou import iou_2d

    car, xyz, upm, _ = scene
    p = upm.propose(xyz, PLANE, CALIB, IMAGE, training=False)
    assert 1 <= len(p) <= UPMConfig().max_proposals
    for name, width in (("boxes", 7), ("image_boxes", 4), ("map_boxes", 4), ("bottom_centers_velo", 3)):
        arr = getattr(p, name)
        assert arr.shape == (len(p), width) and arr.dtype == np.float32
    assert p.score.shape == p.density.shape == (len(p),)
    assert np.all(p.score > 0.8) and np.all(p.density >= UPMConfig().density_threshold)
    np.testing.assert_allclose(p.boxes[:, 3:6], np.tile(SIZE, (len(p), 1)), rtol=1e-6)
    assert np.all(p.image_boxes[:, [0, 2]] <= IMAGE[1] - 1) and np.all(p.image_boxes >= 0)
    assert np.all((p.map_boxes >= 0) & (p.map_boxes <= 1))
    # bottom centres in velodyne: (x, y, z)_velo = (z, -x, -y)_cam here
    np.testing.assert_allclose(p.bottom_centers_velo, np.stack([p.boxes[:, 2], -p.boxes[:, 0], -p.boxes[:, 1]], -1),
                               atol=1e-5)
    iou = iou_2d(p.image_boxes, p.image_boxes)
    np.fill_diagonal(iou, 0)
    assert iou.max() <= 0.3 + 1e-6
    best = np.hypot(p.boxes[:, 0] - car[0], p.boxes[:, 2] - car[2]).min()
    assert best < 0.3
    # the speed knob: aligning every 2nd anchor along x and z still finds the car
    fast = UPM(UPMConfig(test_anchor_stride=2), MAP).propose(xyz, PLANE, CALIB, IMAGE)
    assert np.hypot(fast.boxes[:, 0] - car[0], fast.boxes[:, 2] - car[2]).min() < 0.3


def test_propose_training_mode_no_nms_and_max_anchors(scene):
    car, xyz, upm, _ = scene
    full = upm.propose(xyz, PLANE, CALIB, IMAGE, training=True)
    assert len(full) > 5 and np.all(full.score > 0.9)
    few = upm.propose(xyz, PLANE, CALIB, IMAGE, training=True, max_anchors=20, rng=np.random.default_rng(1))
    assert len(few) <= 20
    again = upm.propose(xyz, PLANE, CALIB, IMAGE, training=True, max_anchors=20, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(few.boxes, again.boxes)
    # a custom rotation provider is used (local angle -> rotation_y), before rotation alignment
    calls = []

    def provider(image, image_boxes, boxes):
        calls.append(len(boxes))
        assert image_boxes.shape == (len(boxes), 4)
        return np.zeros(len(boxes))

    upm.propose(xyz, PLANE, CALIB, IMAGE, training=True, rotation_provider=provider)
    assert calls and calls[0] > 0


@pytest.mark.parametrize("training, thr", [(True, 0.9), (False, 0.8)])
def test_propose_score_threshold_is_exclusive(scene, monkeypatch, training, thr):
    """Anchors need score > 0.9 (training) / > 0.8 (test); a score exactly on it is dropped."""
    from wspct3d_tf.proposals.upm import AnchorSet

    car, xyz, upm, _ = scene
    real = upm.score_anchors(xyz, PLANE, CALIB)
    near = real.scores > 0.5  # the anchors around the car, which survive alignment

    def forced(value):
        scores = np.where(near, np.float32(value), np.float32(0)).astype(np.float32)
        monkeypatch.setattr(upm, "score_anchors", lambda *a, **k: AnchorSet(real.centers, scores))
        return upm.propose(xyz, PLANE, CALIB, IMAGE, training=training)

    assert len(forced(thr)) == 0
    above = forced(np.nextafter(np.float32(thr), np.float32(1)))
    assert len(above) > 0 and np.all(above.score > np.float32(thr))


def test_propose_density_threshold_is_inclusive(scene, monkeypatch):
    """Boxes need D_c >= delta; exactly delta passes, one float step below does not."""
    from wspct3d_tf.proposals import upm as upm_mod

    car, xyz, upm, _ = scene
    real = upm_mod.density_and_fit
    delta = UPMConfig().density_threshold

    def run(value):
        def fake(*args, **kwargs):
            dens, fit = real(*args, **kwargs)
            return np.full(dens.shape, value, np.float64), fit
        monkeypatch.setattr(upm_mod, "density_and_fit", fake)
        return upm.propose(xyz, PLANE, CALIB, IMAGE, training=True)

    assert len(run(delta)) > 0
    assert len(run(np.nextafter(delta, 0))) == 0


def test_empty_scene_gives_empty_proposals():
    xyz = build_xyz_map(_scan(np.zeros((0, 7))), MAP)
    p = UPM(UPMConfig(), MAP).propose(xyz, PLANE, CALIB, IMAGE)
    assert len(p) == 0 and p.boxes.shape == (0, 7)


# --------------------------------------------------------------------------- cache and prepare_data

def test_cache_round_trip_and_bad_files(tmp_path, scene):
    from wspct3d_tf.errors import DataFormatError
    from wspct3d_tf.proposals.cache import FrameCache

    _, xyz, upm, _ = scene
    cache = FrameCache(tmp_path)
    assert cache.load_xyz_map("000001") is None and cache.load_proposals("upm", "test", "000001") is None
    cache.save_xyz_map("000001", xyz)
    np.testing.assert_array_equal(cache.load_xyz_map("000001", xyz.shape), xyz)
    with pytest.raises(DataFormatError, match="shape"):
        cache.load_xyz_map("000001", (64, 512, 3))
    cache.xyz_map_path("000002").write_bytes(b"not a numpy file")
    assert cache.load_xyz_map("000002") is None  # damaged: removed (with a warning) so it is rebuilt
    assert not cache.xyz_map_path("000002").exists()
    props = upm.propose(xyz, PLANE, CALIB, IMAGE)
    cache.save_proposals("upm", "test", "000001", props)
    back = cache.load_proposals("upm", "test", "000001")
    np.testing.assert_array_equal(back.boxes, props.boxes)
    with pytest.raises(ValueError):
        cache.proposals_path("upm", "val", "000001")
    assert not list(tmp_path.rglob("*.tmp"))  # atomic writes leave no temporaries


def test_prepare_data_resumes_and_never_reads_labels(kitti_sample, tmp_path, monkeypatch):
    from wspct3d_tf.cli.prepare_data import main
    from wspct3d_tf.data import dataset as dataset_mod
    from wspct3d_tf.data import kitti

    def no_labels(*a, **k):
        raise AssertionError("prepare_data read label_2")

    monkeypatch.setattr(kitti, "read_labels", no_labels)
    monkeypatch.setattr(dataset_mod, "read_labels", no_labels)
    split = tmp_path / "two.txt"
    split.write_text("000003\n000004\n")
    cache = tmp_path / "cache"
    args = ["--data-root", str(kitti_sample), "--split", str(split), "--cache-dir", str(cache), "--quiet",
            "--modes", "train", "test"]
    assert main(args + ["--workers", "2"]) == 0  # a process pool over the two frames
    files = sorted(p for p in cache.rglob("*") if p.is_file())
    names = {p.relative_to(cache).as_posix() for p in files}
    assert {"xyz_map/000003.npy", "planes/000004.txt", "proposals_upm_train/000003.npz",
            "proposals_upm_test/000004.npz", "sources/000003.txt", "sources/000004.txt"} <= names
    assert len(files) == 10 and not list(cache.rglob("*.tmp"))  # map, plane, 2 proposals, source: x 2 frames
    stamps = {p: p.stat().st_mtime_ns for p in files}
    assert main(args) == 0  # second run: everything skipped, nothing rewritten
    assert {p: p.stat().st_mtime_ns for p in files} == stamps
    (cache / "proposals_upm_test" / "000004.npz").unlink()  # an interrupted run: one file missing
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.proposals.prepare import prepare_dataset

    res = prepare_dataset(KittiDataset(kitti_sample, split=split), Config(), cache, modes=("train", "test"),
                          show_progress=False)
    assert res["computed"] == 1 and res["skipped"] == 1
    assert (cache / "proposals_upm_test" / "000004.npz").is_file()
    assert stamps[cache / "xyz_map" / "000004.npy"] == (cache / "xyz_map" / "000004.npy").stat().st_mtime_ns


# --------------------------------------------------------------------------- real and synthetic recall

@pytest.mark.large
def test_kitti_sample_recall_of_its_five_cars(kitti_sample, tmp_path):
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.proposals.recall import proposal_recall

    ds = KittiDataset(kitti_sample, split=None)
    res = proposal_recall(ds, Config(), "upm", None, "test", frame_ids=["000001", "000002", "000003", "000004"])
    assert res["cars"] == 5
    assert res["all"]["dist_2m"] >= 0.8  # >= 4 of 5 within 2 m (measured: 4 of 5, the 58 m car is missed)
    assert res["proposals_per_frame"] <= 128


def test_proposals_cli_writes_numbers_and_pictures(kitti_sample, tmp_path):
    from wspct3d_tf.cli.proposals import main

    out = tmp_path / "plots"
    js = tmp_path / "r.json"
    assert main(["--data-root", str(kitti_sample), "--split", "all", "--max-frames", "1", "--no-cache",
                 "--plot-dir", str(out), "--json", str(js)]) == 0
    assert (out / "upm_000000.png").stat().st_size > 1000
    import json

    r = json.loads(js.read_text())
    assert r["frames"] == 1 and "iou_0.3" in r["near"]


def test_unknown_module_is_a_clear_error(kitti_sample, capsys):
    from wspct3d_tf.cli.proposals import main

    assert main(["--data-root", str(kitti_sample), "--split", "all", "--module", "nope", "--max-frames", "1",
                 "--no-cache"]) == 1
    assert "unknown proposal module" in capsys.readouterr().err


@pytest.mark.large
def test_synthetic_val_recall_lower_bound(synthetic_root):
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.proposals.recall import proposal_recall

    ds = KittiDataset(synthetic_root, split="val")
    res = proposal_recall(ds, Config(), "upm", None, "test")
    assert res["near_cars"] >= 5
    # measured: 9 of these 10 near cars (0.90); 0.931 on a 50-frame val split (seed 7, tools/proposals.py);
    # a lower bound here, since 3 frames are few
    assert res["near"]["iou_0.3"] >= 0.7


def test_benchmark_upm_reports_every_stage(kitti_sample):
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.proposals.upm import benchmark_upm

    ds = KittiDataset(kitti_sample, split=None)
    r = benchmark_upm(ds, ["000003"], Config(), repeats=1, clock="cpu")
    for k in ("xyz_map_ms", "plane_ms", "score_ms", "rotation_ms", "align_ms", "density_ms", "nms_ms",
              "score_align_ms", "upm_test_ms", "upm_train_ms"):
        assert r[k] > 0.0, k  # every stage does work; process_time has ns resolution
    stages = sum(r[f"{k}_ms"] for k in ("score", "rotation", "align", "density", "nms"))
    assert 0.5 * r["upm_test_ms"] <= stages <= r["upm_test_ms"] + 1e-6  # the laps cover the call
    assert r["score_align_ms"] == pytest.approx(r["score_ms"] + r["rotation_ms"] + r["align_ms"])
    assert r["points"] > 100_000 and r["proposals"] >= 1
    with pytest.raises(ValueError):
        benchmark_upm(ds, ["000003"], Config(), clock="gpu")

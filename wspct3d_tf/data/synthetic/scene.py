"""Random street scenes in KITTI's rectified camera frame: road, cars, vans, people, buildings.

A scene is a road plane plus a list of `SceneObject`s. Every object is a union of
oriented boxes ("parts", the project's `Box3D` layout: bottom centre x, y, z, h, w, l, ry)
inside its label box, so that the ray caster, the renderer and the labels agree
exactly. Cars and vans are two boxes (lower body + cabin), pedestrians three (legs,
torso, head), cyclists three (bike, rider, head).

The street runs along its own z axis, turned by a small random `street_yaw` from
the camera's (forward): lanes of `lane_width`, parking strips, sidewalks, then
building blocks. Right-hand traffic: lanes left of the ego lane carry oncoming cars.

Layout numbers (lanes, distances, shares, building sizes) are `SyntheticConfig`
values; the proportions inside one object (cabin length, wheel places, crown
blobs) are fixed in its builder.

Geometry values are rounded to 0.01 (the precision of a KITTI label line), so a label
written to text describes exactly the object that was ray-cast and rendered.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from wspct3d_tf.config import SyntheticConfig
from wspct3d_tf.data.calibration import Calibration
from wspct3d_tf.geometry.boxes import BEV, Box3D, bev_corners

LABELLED_KINDS = ("Car", "Van", "Pedestrian", "Cyclist")

# Part styles: how the renderer paints a part and how the LiDAR sees it.
STYLE_PLAIN, STYLE_BODY, STYLE_CABIN, STYLE_BUILDING, STYLE_SKIN, STYLE_DARK, STYLE_FOLIAGE = range(7)

# Car paint palette (RGB): the common KITTI colours (white, silver, grey, black, ...).
CAR_COLORS = np.array([
    [225, 225, 222], [178, 180, 184], [112, 113, 118], [32, 32, 36], [28, 48, 105],
    [150, 24, 24], [28, 66, 40], [196, 186, 156], [18, 28, 58], [118, 146, 186],
], np.float64)
CLOTH_COLORS = np.array([
    [40, 40, 48], [70, 60, 50], [150, 30, 30], [30, 60, 120], [200, 200, 195], [90, 110, 60],
], np.float64)
BUILDING_COLORS = np.array([
    [168, 150, 128], [190, 180, 160], [140, 120, 105], [120, 118, 115], [200, 192, 178], [150, 90, 70],
], np.float64)

EGO_BEV = np.array([0.0, -1.2, 5.0, 2.4, 0.0])  # x, z, l, w, ry: ego car seen from its camera


@dataclasses.dataclass
class SceneObject:
    """One object of a scene.

    Attributes:
        kind: "Car", "Van", "Pedestrian", "Cyclist", "Building", "Pole", "Clutter", "Tree" or "Wall".
        box: [7] bounding box (Box3D layout); the label box of labelled kinds.
        parts: [P, 7] boxes whose union is the object (each inside `box`).
        styles: [P] int part styles (STYLE_*).
        color: [3] base RGB colour (0..255).
        reflectance: base LiDAR reflectance of the surface (0..1).
    """

    kind: str
    box: np.ndarray
    parts: np.ndarray
    styles: np.ndarray
    color: np.ndarray
    reflectance: float

    @property
    def labelled(self) -> bool:
        return self.kind in LABELLED_KINDS


@dataclasses.dataclass
class RoadLayout:
    """Lateral layout of the street (camera x, metres; the street runs along z).

    Attributes:
        lane_lines: [K] x of dashed lines between lanes.
        edge_lines: [2] x of the solid lines at the outer lanes' edges.
        road_edges: [2] x of the kerbs (left < 0 < right); the road includes parking strips.
        sidewalk_edges: [2] x where the sidewalks end (buildings may start beyond).
        dash_phase: offset (m) of the dash pattern along z.
    """

    lane_lines: np.ndarray
    edge_lines: np.ndarray
    road_edges: np.ndarray
    sidewalk_edges: np.ndarray
    dash_phase: float


@dataclasses.dataclass
class Scene:
    """A road plane (camera frame, `a x + b y + c z + d = 0`, b < 0) and objects.

    The street layout (`road`) lives in the street frame: the camera frame turned
    by `street_yaw` about y (the street runs along street z).
    """

    plane: np.ndarray
    road: RoadLayout
    objects: list
    street_yaw: float = 0.0

    def road_y(self, x, z) -> np.ndarray:
        """Camera y of the road surface below camera (x, z)."""
        a, b, c, d = self.plane
        return -(a * np.asarray(x) + c * np.asarray(z) + d) / b

    def to_camera(self, xs, zs) -> tuple[np.ndarray, np.ndarray]:
        """Street (x, z) -> camera (x, z); a street-frame yaw becomes yaw + street_yaw."""
        c, s = np.cos(self.street_yaw), np.sin(self.street_yaw)
        xs, zs = np.asarray(xs), np.asarray(zs)
        return c * xs + s * zs, -s * xs + c * zs

    def to_street(self, x, z) -> tuple[np.ndarray, np.ndarray]:
        """Camera (x, z) -> street (x, z)."""
        c, s = np.cos(self.street_yaw), np.sin(self.street_yaw)
        x, z = np.asarray(x), np.asarray(z)
        return c * x - s * z, s * x + c * z


# --------------------------------------------------------------------------- geometry helpers

def _part(box: np.ndarray, dx: float, dy_bottom: float, dz: float, h: float, w: float, l: float) -> np.ndarray:
    """Part box at object-frame offset (dx along length, dz along width), bottom raised by dy_bottom."""
    ry = box[Box3D.RY]
    c, s = np.cos(ry), np.sin(ry)
    x = box[Box3D.X] + c * dx + s * dz
    z = box[Box3D.Z] - s * dx + c * dz
    return np.array([x, box[Box3D.Y] - dy_bottom, z, h, w, l, ry])


def bev_overlaps(cand: np.ndarray, others: np.ndarray, margin: float = 0.3) -> bool:
    """Whether BEV rectangle `cand` [5] (x, z, l, w, ry) overlaps any of `others` [K, 5].

    Separating-axis test on the rectangles grown by `margin` (m) in length and width.
    """
    if len(others) == 0:
        return False
    rects = np.concatenate([cand[None], others], 0).astype(np.float64)  # [1+K, 5]
    rects[:, BEV.L] += margin
    rects[:, BEV.W] += margin
    corners = bev_corners(rects)  # [1+K, 4, 2]
    a, b = corners[0][None], corners[1:]  # [1, 4, 2], [K, 4, 2]
    ang = np.concatenate([np.broadcast_to(rects[:1, BEV.RY], (len(b), 1)), rects[1:, BEV.RY][:, None]], 1)
    axes = np.concatenate([np.stack([np.cos(ang), -np.sin(ang)], -1),
                           np.stack([np.sin(ang), np.cos(ang)], -1)], 1)  # [K, 4, 2]
    pa = np.einsum("kad,kcd->kac", axes, np.broadcast_to(a, b.shape))  # [K, 4 axes, 4 corners]
    pb = np.einsum("kad,kcd->kac", axes, b)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))  # [K, 4]
    return bool((~separated.any(-1)).any())


def inset_parts(parts: np.ndarray, box: np.ndarray, margin: float) -> np.ndarray:
    """Shrink parts by `margin` (m) on each side and at the top of the label box.

    Annotators draw boxes around the whole object; with the surfaces a few cm
    inside, LiDAR returns with range noise still fall inside the label box.
    """
    out = parts.copy()
    out[:, Box3D.L] = np.maximum(out[:, Box3D.L] - 2 * margin, 0.05)
    out[:, Box3D.W] = np.maximum(out[:, Box3D.W] - 2 * margin, 0.05)
    top = box[Box3D.Y] - box[Box3D.H]
    at_top = np.abs((out[:, Box3D.Y] - out[:, Box3D.H]) - top) < 1e-6
    out[at_top, Box3D.H] = np.maximum(out[at_top, Box3D.H] - margin, 0.05)
    return out


def _round(box: np.ndarray) -> np.ndarray:
    return np.round(box, 2)


def _size(rng: np.random.Generator, mean, std) -> np.ndarray:
    z = np.clip(rng.standard_normal(3), -2.0, 2.0)
    return np.maximum(np.asarray(mean) + z * np.asarray(std), 0.1)


# --------------------------------------------------------------------------- object builders

def make_vehicle(kind: str, box: np.ndarray, rng: np.random.Generator, margin: float,
                 cabin_setback) -> SceneObject:
    """Car or van: lower body + cabin (shorter, set back, a little narrower).

    A car's cabin centre sits `cabin_setback` (a [min, max] range, fractions of the length;
    `SyntheticConfig.car_cabin_setback`) behind the body's centre, capped flush with the rear; a
    van's cabin is flush with the rear. That offset is the LiDAR shape's only front / back cue.
    """
    h, w, l = box[Box3D.H], box[Box3D.W], box[Box3D.L]
    if kind == "Van":
        hb = h * rng.uniform(0.42, 0.5)
        lc = l * rng.uniform(0.72, 0.85)
        dx = -(l - lc) / 2  # flush with the rear
    else:
        hb = h * rng.uniform(0.46, 0.56)
        lc = l * rng.uniform(0.45, 0.58)
        dx = -rng.uniform(float(cabin_setback[0]), float(cabin_setback[1])) * l
        dx = max(dx, -(l - lc) / 2)
    wc = w * rng.uniform(0.86, 0.94)
    parts = inset_parts(np.stack([_part(box, 0.0, 0.0, 0.0, hb, w, l), _part(box, dx, hb, 0.0, h - hb, wc, lc)]),
                        box, margin)
    color = CAR_COLORS[rng.integers(len(CAR_COLORS))] + rng.normal(0, 6, 3)
    return SceneObject(kind, box, parts, np.array([STYLE_BODY, STYLE_CABIN]), np.clip(color, 0, 255),
                       float(rng.uniform(0.1, 0.45)))


def make_person(kind: str, box: np.ndarray, rng: np.random.Generator, margin: float = 0.0) -> SceneObject:
    """Pedestrian (legs, torso, head) or cyclist (bike, rider, head)."""
    h, w, l = box[Box3D.H], box[Box3D.W], box[Box3D.L]
    if kind == "Cyclist":
        parts = [_part(box, 0.0, 0.0, 0.0, 0.5 * h, 0.3 * w, l),
                 _part(box, -0.1 * l, 0.5 * h, 0.0, 0.37 * h, 0.9 * w, 0.4 * l),
                 _part(box, 0.0, 0.87 * h, 0.0, 0.13 * h, 0.4 * w, 0.25 * l)]
    else:
        parts = [_part(box, 0.0, 0.0, 0.0, 0.47 * h, 0.6 * w, 0.45 * l),
                 _part(box, 0.0, 0.47 * h, 0.0, 0.4 * h, w, 0.6 * l),
                 _part(box, 0.0, 0.87 * h, 0.0, 0.13 * h, 0.4 * w, 0.3 * l)]
    color = CLOTH_COLORS[rng.integers(len(CLOTH_COLORS))]
    styles = [STYLE_DARK if kind == "Cyclist" else STYLE_PLAIN, STYLE_PLAIN, STYLE_SKIN]  # bike frame is dark
    return SceneObject(kind, box, inset_parts(np.stack(parts), box, margin), np.array(styles),
                       color, float(rng.uniform(0.15, 0.4)))


def make_tree(x: float, y: float, z: float, rng: np.random.Generator) -> SceneObject:
    """Trunk + a crown of 4-6 randomly yawed cubes (irregular returns, like foliage)."""
    diameter = rng.uniform(2.0, 4.0)
    trunk_h = rng.uniform(2.3, 3.5)
    height = trunk_h + rng.uniform(1.5, 4.0)
    box = _round(np.array([x, y, z, height, diameter, diameter, 0.0]))
    parts = [_part(box, 0.0, 0.0, 0.0, trunk_h + 0.4, 0.3, 0.3)]
    for _ in range(int(rng.integers(4, 7))):
        s = rng.uniform(0.4, 0.65) * min(diameter, height - trunk_h)
        reach = max((diameter - s * 1.42) / 2, 0.0)
        blob = _part(box, rng.uniform(-reach, reach), rng.uniform(trunk_h, height - s), rng.uniform(-reach, reach),
                     s, s, s)
        blob[Box3D.RY] = rng.uniform(-np.pi, np.pi)
        parts.append(blob)
    color = np.clip(rng.normal([62, 100, 48], 10), 0, 255)
    styles = [STYLE_DARK] + [STYLE_FOLIAGE] * (len(parts) - 1)
    return SceneObject("Tree", box, np.stack(parts), np.array(styles), color, float(rng.uniform(0.1, 0.3)))


def _plain(kind: str, box: np.ndarray, color, reflectance: float, style: int = STYLE_PLAIN) -> SceneObject:
    return SceneObject(kind, box, box[None].copy(), np.array([style]), np.asarray(color, np.float64),
                       reflectance)


# --------------------------------------------------------------------------- sampling

def sample_road(rng: np.random.Generator, cfg: SyntheticConfig) -> RoadLayout:
    lw = cfg.lane_width
    n_left = int(rng.integers(cfg.lanes_left[0], cfg.lanes_left[1] + 1))
    n_right = int(rng.integers(cfg.lanes_right[0], cfg.lanes_right[1] + 1))
    lane_lines = np.array([-(k + 0.5) * lw for k in range(n_left)] + [(k + 0.5) * lw for k in range(n_right)])
    edges = np.array([-(n_left + 0.5) * lw, (n_right + 0.5) * lw])
    lane_lines = lane_lines[(lane_lines > edges[0] + 0.1) & (lane_lines < edges[1] - 0.1)]
    road = edges + np.array([-cfg.parking_width, cfg.parking_width])
    sidewalk = road + np.array([-rng.uniform(*cfg.sidewalk_width), rng.uniform(*cfg.sidewalk_width)])
    return RoadLayout(lane_lines=lane_lines, edge_lines=edges, road_edges=road, sidewalk_edges=sidewalk,
                      dash_phase=float(rng.uniform(0, 12)))


def sample_plane(rng: np.random.Generator, cfg: SyntheticConfig, calib: Calibration) -> np.ndarray:
    """Road plane with a small random tilt, `sensor_height` (+- offset) below the LiDAR."""
    tilt = np.deg2rad(rng.uniform(-cfg.max_road_tilt_deg, cfg.max_road_tilt_deg, 2))
    n = np.array([np.tan(tilt[0]), -1.0, np.tan(tilt[1])])
    n /= np.linalg.norm(n)
    lidar = calib.velo_to_rect_points(np.zeros((1, 3)))[0]
    below = lidar + np.array([0.0, cfg.sensor_height + rng.uniform(-cfg.max_road_offset, cfg.max_road_offset),
                              0.0])
    return np.concatenate([n, [-n @ below]])


class _Placer:
    """Rejection sampler keeping objects apart in BEV."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self.rects = [EGO_BEV]

    def try_add(self, make, propose, tries: int = 25) -> bool:
        """Place `make(box)` at the first of `tries` street-frame proposals (x, z, size, ry) that is free."""
        for _ in range(tries):
            xs, zs, size, ry = propose()
            h, w, l = size
            x, z = (float(v) for v in self.scene.to_camera(xs, zs))
            y = float(self.scene.road_y(x, z))
            box = _round(np.array([x, y, z, h, w, l, _wrap(ry + self.scene.street_yaw)]))
            rect = box[[Box3D.X, Box3D.Z, Box3D.L, Box3D.W, Box3D.RY]]
            if not bev_overlaps(rect, np.array(self.rects)):
                self.rects.append(rect)
                self.scene.objects.append(make(box))
                return True
        return False


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def sample_scene(rng: np.random.Generator, cfg: SyntheticConfig, calib: Calibration) -> Scene:
    """Draw one street scene.

    Args:
        rng: the frame's generator (all randomness of the frame comes from it).
        cfg: synthetic-scene config.
        calib: calibration (places the road under the LiDAR).

    Returns:
        A `Scene`: labelled objects first (in placement order), then poles, clutter,
        trees, walls and buildings.
    """
    road = sample_road(rng, cfg)
    scene = Scene(plane=sample_plane(rng, cfg, calib), road=road, objects=[],
                  street_yaw=float(np.deg2rad(rng.uniform(-cfg.max_street_yaw_deg, cfg.max_street_yaw_deg))))
    placer = _Placer(scene)
    lw = cfg.lane_width
    lanes = np.arange(-int(round(-road.edge_lines[0] / lw - 0.5)), int(round(road.edge_lines[1] / lw - 0.5)) + 1) * lw
    parking = np.array([road.edge_lines[0] - cfg.parking_width / 2, road.edge_lines[1] + cfg.parking_width / 2])

    def z_sample() -> float:
        if rng.random() < cfg.behind_fraction:
            return float(-rng.uniform(cfg.min_distance, cfg.behind_max_distance))
        return float(rng.uniform(cfg.min_distance, cfg.max_distance))

    def vehicle_proposal(kind: str):
        mean = cfg.van_size_mean if kind == "Van" else cfg.car_size_mean
        std = cfg.van_size_std if kind == "Van" else cfg.car_size_std

        def propose():
            size = _size(rng, mean, std)
            z = z_sample()
            r = rng.random()
            if r < cfg.random_yaw_fraction:
                x = rng.uniform(road.edge_lines[0] - cfg.parking_width, road.edge_lines[1] + cfg.parking_width)
                return x, z, size, rng.uniform(-np.pi, np.pi)
            if r < cfg.random_yaw_fraction + cfg.driving_fraction:  # driving in a lane
                x = lanes[rng.integers(len(lanes))] + rng.normal(0, 0.25)
                heading = np.pi / 2 if x < -lw / 2 else -np.pi / 2  # oncoming on the left
            else:  # parked
                x = parking[rng.integers(2)] + rng.normal(0, 0.15)
                heading = -np.pi / 2 if rng.random() < cfg.parked_forward_fraction else np.pi / 2
            return x, z, size, _wrap(heading + rng.normal(0, 0.04))
        return propose

    n_cars = int(rng.integers(cfg.cars_per_frame[0], cfg.cars_per_frame[1] + 1))
    n_vans = int(rng.integers(cfg.vans_per_frame[0], cfg.vans_per_frame[1] + 1))
    for kind, n in (("Van", n_vans), ("Car", n_cars)):
        for _ in range(n):
            placer.try_add(lambda b, k=kind: make_vehicle(k, b, rng, cfg.label_margin, cfg.car_cabin_setback),
                           vehicle_proposal(kind))

    def person_proposal():
        size = _size(rng, cfg.pedestrian_size_mean, cfg.pedestrian_size_std)
        side = int(rng.integers(2))
        if rng.random() >= cfg.crossing_fraction:  # on a sidewalk
            x = rng.uniform(*sorted([road.road_edges[side], road.sidewalk_edges[side]]))
        else:  # crossing
            x = rng.uniform(road.edge_lines[0], road.edge_lines[1])
        return x, float(rng.uniform(cfg.min_distance, cfg.person_max_distance)), size, rng.uniform(-np.pi, np.pi)

    def cyclist_proposal():
        size = _size(rng, cfg.cyclist_size_mean, cfg.cyclist_size_std)
        side = int(rng.integers(2))
        x = road.edge_lines[side] + (0.8 if side == 0 else -0.8) + rng.normal(0, 0.2)
        heading = np.pi / 2 if side == 0 else -np.pi / 2
        return (x, float(rng.uniform(cfg.min_distance, cfg.person_max_distance)), size,
                _wrap(heading + rng.normal(0, 0.1)))

    for _ in range(int(rng.integers(cfg.pedestrians_per_frame[0], cfg.pedestrians_per_frame[1] + 1))):
        placer.try_add(lambda b: make_person("Pedestrian", b, rng, cfg.label_margin), person_proposal)
    for _ in range(int(rng.integers(cfg.cyclists_per_frame[0], cfg.cyclists_per_frame[1] + 1))):
        placer.try_add(lambda b: make_person("Cyclist", b, rng, cfg.label_margin), cyclist_proposal)

    # --- unlabelled street furniture
    def pole_proposal():
        side = int(rng.integers(2))
        x = road.road_edges[side] + (-0.4 if side == 0 else 0.4)
        return x, float(rng.uniform(*cfg.furniture_z_range)), np.array([rng.uniform(*cfg.pole_height), 0.22, 0.22]), 0.0

    def clutter_proposal():
        side = int(rng.integers(2))
        lo, hi = sorted([road.road_edges[side], road.sidewalk_edges[side]])
        if rng.random() < 0.5:  # bin / box / bollard
            size = np.array([rng.uniform(0.6, 1.3), rng.uniform(0.4, 0.9), rng.uniform(0.4, 1.2)])
        else:  # hedge / bush
            size = np.array([rng.uniform(0.5, 1.5), rng.uniform(0.6, 1.4), rng.uniform(1.0, 4.0)])
        x = np.clip(rng.uniform(lo, hi), lo + size[1] / 2, hi - size[1] / 2)
        return x, float(rng.uniform(*cfg.furniture_z_range)), size, _wrap(-np.pi / 2 + rng.normal(0, 0.1))

    for _ in range(int(rng.integers(cfg.poles_per_frame[0], cfg.poles_per_frame[1] + 1))):
        placer.try_add(lambda b: _plain("Pole", b, [120, 122, 118], 0.35), pole_proposal, tries=5)
    for _ in range(int(rng.integers(cfg.clutter_per_frame[0], cfg.clutter_per_frame[1] + 1))):
        bush = rng.random() < 0.5
        color = rng.normal([60, 95, 45], 10) if bush else rng.normal([90, 90, 85], 20)
        placer.try_add(lambda b, c=color: _plain("Clutter", b, np.clip(c, 0, 255), float(rng.uniform(0.1, 0.5))),
                       clutter_proposal, tries=5)

    for _ in range(int(rng.integers(cfg.trees_per_frame[0], cfg.trees_per_frame[1] + 1))):
        side = int(rng.integers(2))
        lo, hi = sorted([road.road_edges[side], road.sidewalk_edges[side]])
        for _try in range(5):  # only the trunk must stay clear: crowns overhang cars and poles
            x, z = (float(v) for v in scene.to_camera(rng.uniform(lo + 0.5, hi - 0.5),
                                                      rng.uniform(*cfg.furniture_z_range)))
            trunk = np.round(np.array([x, z, 0.6, 0.6, 0.0]), 2)
            if not bev_overlaps(trunk, np.array(placer.rects)):
                placer.rects.append(trunk)
                scene.objects.append(make_tree(x, float(scene.road_y(x, z)), z, rng))
                break

    # --- buildings (or a low wall) along both sides, no overlap check needed beyond the sidewalk
    for side in (0, 1):
        sign = -1.0 if side == 0 else 1.0
        edge = road.sidewalk_edges[side]
        if rng.random() < cfg.wall_fraction:
            h = rng.uniform(0.8, 2.0)
            z0, z1 = -60.0, 100.0
            x, z = scene.to_camera(edge + sign * 0.2, 20.0)
            box = _round(np.array([x, scene.road_y(x, z), z, h, 0.4, z1 - z0, -np.pi / 2 + scene.street_yaw]))
            scene.objects.append(_plain("Wall", box, rng.normal([150, 145, 135], 10), 0.3))
            edge = edge + sign * rng.uniform(3.0, 10.0)
        z = -60.0
        while z < 110.0:
            length = rng.uniform(*cfg.building_length)
            depth = rng.uniform(*cfg.building_depth)
            setback = rng.uniform(*cfg.building_setback)
            h = rng.uniform(*cfg.building_height)
            x, zc = scene.to_camera(edge + sign * (setback + depth / 2), z + length / 2)
            box = _round(np.array([x, scene.road_y(x, zc), zc, h, depth, length, -np.pi / 2 + scene.street_yaw]))
            color = BUILDING_COLORS[rng.integers(len(BUILDING_COLORS))] + rng.normal(0, 8, 3)
            scene.objects.append(_plain("Building", box, np.clip(color, 0, 255), float(rng.uniform(0.15, 0.4)),
                                        STYLE_BUILDING))
            z += length + (rng.uniform(1.0, 10.0) if rng.random() < 0.5 else 0.3)
    return scene

"""The camera image of a synthetic scene through KITTI's P2 (1242 x 375).

Sky gradient; the ground textured per pixel (each pixel's ray meets the road
plane: asphalt with blotches and lane marks, sidewalk, grass, distance haze); then
the objects' box faces, far to near (painter's order), Lambertian-shaded by face
normal with a per-object colour. Cars carry orientation cues a 64x64 crop shows:
dark glass on the cabin, a lighter roof, white-yellow headlights and a dark grille
at the front, red tail lights and a plate at the back, dark wheels on the sides.
A uint16 object-id buffer drawn in the same order gives each object's visible
pixels (KITTI's occlusion levels).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from wspct3d_tf.config import SyntheticConfig
from wspct3d_tf.data.calibration import Calibration
from wspct3d_tf.data.synthetic.lidar import (SURF_ASPHALT, SURF_GRASS, SURF_MARKING, SURF_SIDEWALK,
                                             road_surface)
from wspct3d_tf.data.synthetic.scene import (STYLE_BODY, STYLE_BUILDING, STYLE_CABIN, STYLE_DARK, STYLE_SKIN,
                                             Scene)
from wspct3d_tf.geometry.boxes import Box3D, corners_3d, rotation_y_matrix

SHIFT = 4  # cv2 sub-pixel bits for polygon vertices
NEAR = 0.3  # m, polygons are clipped to depth >= NEAR before projection
SUN = np.array([0.35, -1.0, -0.45]) / np.linalg.norm([0.35, -1.0, -0.45])  # towards the sun (camera frame)
AMBIENT = 0.45
SHADOW_DEPTH = 0.55  # contact shadows darken the road under objects by up to 55 %
SKY_TOP, SKY_HORIZON = np.array([110, 150, 205.0]), np.array([215, 225, 235.0])
HAZE = np.array([190, 195, 200.0])
GROUND_COLORS = {SURF_ASPHALT: (92, 92, 96), SURF_MARKING: (225, 225, 215), SURF_SIDEWALK: (150, 146, 140),
                 SURF_GRASS: (88, 110, 62)}
GLASS = np.array([28, 34, 44.0])
WHEEL = np.array([22, 22, 22.0])
HEADLIGHT = np.array([245, 240, 200.0])
TAILLIGHT = np.array([200, 20, 20.0])
GRILLE = np.array([30, 30, 32.0])
PLATE = np.array([230, 230, 225.0])
SKIN = np.array([200, 160, 130.0])
DARK = np.array([52, 44, 40.0])  # bike frames, tree trunks

# Faces of the box corner order (geometry.boxes): (c0, c1, c2, c3) with c0->c1 along
# the face horizontally and c0->c3 upwards; local outward normal (object frame).
FACES = {
    "front": ((0, 1, 5, 4), (1.0, 0.0, 0.0)),
    "back": ((2, 3, 7, 6), (-1.0, 0.0, 0.0)),
    "left": ((3, 0, 4, 7), (0.0, 0.0, 1.0)),
    "right": ((1, 2, 6, 5), (0.0, 0.0, -1.0)),
    "top": ((7, 4, 5, 6), (0.0, -1.0, 0.0)),
}


def camera_center(P2: np.ndarray) -> np.ndarray:
    """[3] optical centre of P2 in the rect frame (P2 = K [I | t] -> C = -K^-1 p4)."""
    return -np.linalg.solve(P2[:, :3], P2[:, 3])


def _clip_near(poly: np.ndarray, near: float = NEAR) -> np.ndarray:
    """Clip a convex 3D polygon [V, 3] to z >= near (Sutherland-Hodgman, one plane)."""
    z = poly[:, 2]
    if (z >= near).all():
        return poly
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ia, ib = a[2] >= near, b[2] >= near
        if ia:
            out.append(a)
        if ia != ib:
            f = (near - a[2]) / (b[2] - a[2])
            out.append(a + f * (b - a))
    return np.array(out) if len(out) >= 3 else np.zeros((0, 3))


def _project(P2: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """[V, 3] rect points -> [V, 2] pixels."""
    h = pts @ P2[:, :3].T + P2[:, 3]
    return h[:, :2] / h[:, 2:3]


def _fill(img, uv: np.ndarray, color, aa: bool = True) -> None:
    pts = np.round(uv * (1 << SHIFT)).astype(np.int32)
    if np.abs(pts).max() > 2 ** 28:  # far outside after near clipping; cv2 would overflow
        pts = np.clip(pts, -2 ** 28, 2 ** 28)
    cv2.fillConvexPoly(img, pts, color, cv2.LINE_AA if aa else cv2.LINE_8, SHIFT)


@functools.lru_cache(maxsize=4)
def _pixel_rays(P2_bytes: bytes, h: int, w: int) -> np.ndarray:
    P2 = np.frombuffer(P2_bytes).reshape(3, 4)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)  # [H*W, 3]
    return pix @ np.linalg.inv(P2[:, :3]).T  # rays (not normalised), z component 1


def _value_noise(rng: np.random.Generator, size: int = 128, blur: float = 2.0) -> np.ndarray:
    """[size, size] tileable smooth noise (zero mean, unit std): blurred with wrap-around padding."""
    n = rng.random((size, size)).astype(np.float32)
    pad = int(np.ceil(3 * blur))
    n = cv2.GaussianBlur(np.pad(n, pad, mode="wrap"), (0, 0), blur)[pad:pad + size, pad:pad + size]
    n = (n - n.mean()) / (n.std() + 1e-6)
    return n


def render_background(scene: Scene, P2: np.ndarray, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """[H, W, 3] float32 sky + textured ground (before objects)."""
    h, w = shape
    rays = _pixel_rays(np.ascontiguousarray(P2, np.float64).tobytes(), h, w)  # [H*W, 3]
    cam = camera_center(P2)
    n, d = scene.plane[:3], scene.plane[3]
    denom = rays @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -(n @ cam + d) / denom
    ground = (t > 0) & (t < 2000.0)
    # sky: gradient by row, plus a little column-wise variation
    vfrac = (np.arange(h, dtype=np.float32) / h)[:, None, None]
    img = np.broadcast_to(SKY_TOP + (SKY_HORIZON - SKY_TOP) * np.clip(vfrac * 2.2, 0, 1), (h, w, 3)).astype(np.float32)
    img = img.reshape(-1, 3).copy()
    gi = np.nonzero(ground)[0]
    tg = t[gi]
    p = cam[None] + tg[:, None] * rays[gi]  # [G, 3]
    surf = road_surface(scene, p[:, 0], p[:, 2])
    base = np.array([GROUND_COLORS[k] for k in range(4)], np.float32)[surf]  # [G, 3]
    noise = _value_noise(rng)
    fine = _value_noise(rng, blur=0.8)
    ix = np.floor(p[:, 0] / 0.6).astype(np.int64) % 128
    iz = np.floor(p[:, 2] / 0.6).astype(np.int64) % 128
    jx = np.floor(p[:, 0] / 0.1).astype(np.int64) % 128
    jz = np.floor(p[:, 2] / 0.1).astype(np.int64) % 128
    tex = 1.0 + 0.07 * noise[ix, iz] + 0.05 * fine[jx, jz]
    grass = surf == SURF_GRASS
    tex[grass] += 0.12 * fine[jx[grass], jz[grass]]
    col = base * tex[:, None]
    dist = np.linalg.norm(p - cam[None], axis=1)
    fog = (1.0 - np.exp(-dist / 250.0))[:, None].astype(np.float32)
    img[gi] = col * (1 - fog) + HAZE * fog
    return img.reshape(h, w, 3)


def _shade(normal: np.ndarray) -> float:
    return AMBIENT + (1.0 - AMBIENT) * max(0.0, float(normal @ SUN))


def _sub_quad(face: np.ndarray, u0, u1, v0, v1) -> np.ndarray:
    """Points of a face [4, 3] (c0, c1, c2, c3) at fractions u (c0->c1) and v (c0->c3)."""
    c0, c1, c3 = face[0], face[1], face[3]
    eu, ev = c1 - c0, c3 - c0
    return np.array([c0 + u0 * eu + v0 * ev, c0 + u1 * eu + v0 * ev, c0 + u1 * eu + v1 * ev, c0 + u0 * eu + v1 * ev])


def _details(kind: str, style: int, face_name: str, part: np.ndarray, color: np.ndarray):
    """(sub-quad fractions (u0, u1, v0, v1), colour) painted over a face."""
    out = []
    if style == STYLE_BODY:
        if face_name == "front":
            out += [((0.06, 0.26, 0.6, 0.85), HEADLIGHT), ((0.74, 0.94, 0.6, 0.85), HEADLIGHT),
                    ((0.3, 0.7, 0.45, 0.8), GRILLE)]
        elif face_name == "back":
            out += [((0.04, 0.22, 0.55, 0.85), TAILLIGHT), ((0.78, 0.96, 0.55, 0.85), TAILLIGHT),
                    ((0.38, 0.62, 0.3, 0.55), PLATE)]
        elif face_name in ("left", "right"):
            out += [((0.12, 0.3, 0.0, 0.55), WHEEL), ((0.7, 0.88, 0.0, 0.55), WHEEL)]
            out += [((0.0, 1.0, 0.9, 1.0), color * 0.75)]  # belt line
    elif style == STYLE_CABIN:
        if kind == "Van" and face_name in ("left", "right"):
            out += [((0.05, 0.95, 0.45, 0.9), GLASS)]
        elif face_name in ("left", "right"):
            out += [((0.08, 0.45, 0.08, 0.92), GLASS), ((0.53, 0.92, 0.08, 0.92), GLASS)]
        elif face_name in ("front", "back"):
            out += [((0.06, 0.94, 0.08, 0.9), GLASS)]
    elif style == STYLE_BUILDING and face_name != "top":
        h, length = part[Box3D.H], part[Box3D.W] if face_name in ("front", "back") else part[Box3D.L]
        n_floor, n_col = max(int(h // 3.0), 1), max(int(length // 2.5), 1)
        fu = (np.arange(n_col) + 0.25) / n_col
        fv = (np.arange(n_floor) + 0.3) / n_floor
        for v in fv:
            for u in fu:
                out.append(((u, u + 0.5 / n_col, v, v + 0.45 / n_floor), GLASS * 1.6))
    return out


def _draw_shadows(img: np.ndarray, scene: Scene, P2: np.ndarray) -> None:
    """Darken the road under vehicles and people (contact shadows), before any object is drawn."""
    shadow = np.zeros(img.shape[:2], np.uint8)
    for obj in scene.objects:
        if not obj.labelled:
            continue
        grown = obj.box.copy()
        grown[[Box3D.W, Box3D.L]] += 0.3
        poly = _clip_near(corners_3d(grown)[0, :4])
        if len(poly) >= 3:
            _fill(shadow, _project(P2, poly), 255, aa=True)
    if shadow.any():
        a = cv2.GaussianBlur(shadow, (0, 0), 2.0).astype(np.float32)[..., None] * (SHADOW_DEPTH / 255.0)
        img *= 1.0 - a


def render_image(scene: Scene, calib: Calibration, cfg: SyntheticConfig, rng: np.random.Generator):
    """Render the scene through P2.

    Args:
        scene: the scene (camera frame).
        calib: calibration (P2).
        cfg: image size and noise.
        rng: the frame's generator.

    Returns:
        rgb: [H, W, 3] uint8.
        ids: [H, W] uint16 index + 1 of the visible object per pixel (0 = background).
        own: [num_objects] int number of pixels each object covers ignoring occluders.
    """
    h, w = cfg.image_height, cfg.image_width
    P2 = calib.P2
    img = render_background(scene, P2, (h, w), rng)
    ids = np.zeros((h, w), np.uint16)
    own = np.zeros(len(scene.objects), np.int64)
    cam = camera_center(P2)
    dist = np.array([np.hypot(o.box[Box3D.X] - cam[0], o.box[Box3D.Z] - cam[2]) for o in scene.objects])
    scratch = np.zeros((h, w), np.uint8)
    _draw_shadows(img, scene, P2)
    for oi in np.argsort(-dist, kind="stable"):
        obj = scene.objects[oi]
        corners = corners_3d(obj.parts)  # [P, 8, 3]
        if (corners[..., 2] < NEAR).all():
            continue
        rot = rotation_y_matrix(obj.parts[:, Box3D.RY])  # [P, 3, 3]
        scratch_used = False
        for pi_, part in enumerate(obj.parts):
            style = obj.styles[pi_]
            base = SKIN if style == STYLE_SKIN else (DARK if style == STYLE_DARK else obj.color)
            for name, (idx, n_local) in FACES.items():
                face = corners[pi_][list(idx)]  # [4, 3]
                normal = rot[pi_] @ np.array(n_local)
                if (face.mean(0) - cam) @ normal >= 0:  # back face
                    continue
                poly = _clip_near(face)
                if len(poly) < 3:
                    continue
                uv = _project(P2, poly)
                if uv[:, 0].max() < 0 or uv[:, 0].min() >= w or uv[:, 1].max() < 0 or uv[:, 1].min() >= h:
                    continue
                shade = _shade(normal)
                col = base * (1.25 if name == "top" and style == STYLE_CABIN else 1.0)
                _fill(img, uv, tuple(float(c) for c in np.clip(col * shade, 0, 255)))
                _fill(ids, uv, int(oi) + 1, aa=False)
                if obj.labelled:
                    _fill(scratch, uv, 1, aa=False)
                    scratch_used = True
                if (face[:, 2] < NEAR).any():
                    continue  # details on clipped faces skipped
                for (u0, u1, v0, v1), dcol in _details(obj.kind, style, name, part, obj.color):
                    q = _project(P2, _sub_quad(face, u0, u1, v0, v1))
                    _fill(img, q, tuple(float(c) for c in np.clip(np.asarray(dcol) * (0.5 + 0.5 * shade), 0, 255)))
        if scratch_used:
            own[oi] = int(np.count_nonzero(scratch))
            scratch[:] = 0
    # sensor: slight blur, noise, quantisation
    img = cv2.GaussianBlur(img, (3, 3), 0.6)
    img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(cfg.image_noise)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8), ids, own

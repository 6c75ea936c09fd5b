"""Teacher crops: the crop-folder format, its tf.data pipeline, and crop extraction.

Crop folder format (the project's own, DESIGN.md section 5)::

    FOLDER/labels.csv        header: file,class,full,azimuth
    FOLDER/<file>            crop images (PNG or JPEG, any size, RGB)

- `file`: path relative to FOLDER (or absolute).
- `class`: 1 = car, 0 = background.
- `full`: 1 = the whole object is in the crop, 0 = a part of it (or background).
  Empty for background means 0.
- `azimuth`: the viewpoint, KITTI's observation angle alpha in radians (the local
  angle the teacher predicts). Required for cars; NaN or empty for background.

Horizontal flip and the viewpoint: mirroring the scene (x -> -x in the camera
frame) turns a car's yaw `ry` into `pi - ry` (its heading (cos ry, -sin ry) in
(x, z) becomes (-cos ry, -sin ry)) and its ray angle `atan2(x, z)` into
`-atan2(x, z)`, so alpha = ry - atan2(x, z) becomes `pi - alpha` (wrapped), the
same rule VS3D's teacher trainer applies when it flips a crop.

`generate_crops_from_scenes` builds such a folder from a (synthetic) KITTI-format
scene folder using its `label_2` boxes as *image-level crop labels*: they stand in
for the Pascal3D+/ImageNet crops VS3D trained its teacher on. This is the teacher's
own supervision (class, full, viewpoint of 2D crops), allowed for the teacher; it
is never a 3D-box training signal for the student, whose code paths never read
`label_2`. Its default style (`ProposalCropConfig`) cuts crops shaped and placed like the
proposals the teacher will score (jittered car-shaped boxes, partial cars, hard negatives,
optionally the frames' own unsupervised proposal boxes), labelled by 2D-box overlap alone.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np
import tensorflow as tf

from wspct3d_tf.errors import DataFormatError, MissingDataError

CSV_NAME = "labels.csv"
CSV_COLUMNS = ("file", "class", "full", "azimuth")


# --------------------------------------------------------------------------- index

@dataclasses.dataclass
class CropIndex:
    """A validated crop folder.

    Attributes:
        folder: the crop folder.
        paths: [N] absolute file paths (str).
        cls: [N] int64, 1 car / 0 background.
        full: [N] int64, 1 whole object / 0 partial or background.
        azimuth: [N] float32 viewpoint (alpha) in radians; NaN for background.
    """

    folder: Path
    paths: np.ndarray
    cls: np.ndarray
    full: np.ndarray
    azimuth: np.ndarray

    def __len__(self) -> int:
        return len(self.paths)

    def select(self, idx) -> "CropIndex":
        return CropIndex(self.folder, self.paths[idx], self.cls[idx], self.full[idx], self.azimuth[idx])


def _parse_flag(text: str, column: str, path: Path, line: int, empty_default: int | None) -> int:
    t = text.strip()
    if t == "" and empty_default is not None:
        return empty_default
    try:
        v = float(t)
    except ValueError:
        raise DataFormatError(path, f"column '{column}': expected 0 or 1, got {text!r}", line) from None
    if v not in (0.0, 1.0):
        raise DataFormatError(path, f"column '{column}': expected 0 or 1, got {text!r}", line)
    return int(v)


def load_crop_index(folder: str | Path, csv_name: str = CSV_NAME) -> CropIndex:
    """Read and validate a crop folder BEFORE any training starts.

    Raises:
        MissingDataError: no folder / no labels.csv / crop files that do not exist
            (all missing files are listed).
        DataFormatError: a missing column (named, with the file), a bad value
            (file and line), a car without azimuth, an empty CSV.
    """
    folder = Path(folder)
    csv_path = folder / csv_name
    if not folder.is_dir():
        raise MissingDataError(f"crop folder not found: {folder}")
    if not csv_path.is_file():
        raise MissingDataError(f"crop label file not found: {csv_path} (expected columns {','.join(CSV_COLUMNS)})")
    with open(csv_path, newline="") as f:
        reader = csv.DictReader(f)
        header = [h.strip() for h in (reader.fieldnames or [])]
        missing_cols = [c for c in CSV_COLUMNS if c not in header]
        if missing_cols:
            raise DataFormatError(csv_path, f"missing column(s) {', '.join(repr(c) for c in missing_cols)}; "
                                  f"header is {header}, expected {','.join(CSV_COLUMNS)}", 1)
        reader.fieldnames = header
        files, cls, full, az = [], [], [], []
        for line, row in enumerate(reader, start=2):
            name = (row["file"] or "").strip()
            if not name:
                raise DataFormatError(csv_path, "empty 'file'", line)
            c = _parse_flag(row["class"] or "", "class", csv_path, line, None)
            fu = _parse_flag(row["full"] or "", "full", csv_path, line, 0)
            a_text = (row["azimuth"] or "").strip()
            try:
                a = float(a_text) if a_text else math.nan
            except ValueError:
                raise DataFormatError(csv_path, f"column 'azimuth': not a number: {a_text!r}", line) from None
            if c == 1 and not math.isfinite(a):
                raise DataFormatError(csv_path, "car crop (class 1) needs a finite 'azimuth' (radians)", line)
            files.append(name)
            cls.append(c)
            full.append(fu if c == 1 else 0)
            az.append(a if c == 1 else math.nan)
    if not files:
        raise DataFormatError(csv_path, "no crops listed")
    paths = [str(p if (p := Path(n)).is_absolute() else folder / n) for n in files]
    missing = [p for p in paths if not Path(p).is_file()]
    if missing:
        shown = "\n  ".join(missing[:20]) + (f"\n  ... and {len(missing) - 20} more" if len(missing) > 20 else "")
        raise MissingDataError(f"{csv_path}: {len(missing)} crop file(s) listed but not found:\n  {shown}")
    return CropIndex(folder, np.asarray(paths), np.asarray(cls, np.int64), np.asarray(full, np.int64),
                     np.asarray(az, np.float32))


def write_crop_index(folder: str | Path, files, cls, full, azimuth, csv_name: str = CSV_NAME) -> Path:
    """Write labels.csv (atomically) for crops already saved under `folder`."""
    from wspct3d_tf.utils.io import atomic_write_text

    lines = [",".join(CSV_COLUMNS)]
    for f, c, fu, a in zip(files, cls, full, azimuth):
        a_text = "" if not np.isfinite(a) else f"{float(a):.6f}"
        lines.append(f"{f},{int(c)},{int(fu)},{a_text}")
    path = Path(folder) / csv_name
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def split_crop_index(index: CropIndex, val_fraction: float, seed: int = 0) -> tuple[CropIndex, CropIndex]:
    """Random (seeded) train / validation split of a crop index."""
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    perm = np.random.default_rng(seed).permutation(len(index))
    n_val = max(1, int(round(val_fraction * len(index))))
    return index.select(np.sort(perm[n_val:])), index.select(np.sort(perm[:n_val]))


# --------------------------------------------------------------------------- angles

def mirror_azimuth(alpha):
    """Viewpoint (KITTI alpha) after a horizontal image flip: wrap(pi - alpha) (module docstring)."""
    a = np.pi - np.asarray(alpha, dtype=np.float64)
    return (a + np.pi) % (2 * np.pi) - np.pi


def mirror_azimuth_tf(alpha):
    """TF version of `mirror_azimuth`."""
    from wspct3d_tf.models.teacher import wrap_angle_tf

    return wrap_angle_tf(math.pi - alpha)


# --------------------------------------------------------------------------- tf.data

@dataclasses.dataclass
class CropAugment:
    """Training augmentation (seeded TF ops). Values are ours; VS3D jittered crops similarly.

    Attributes:
        flip_prob: horizontal flip probability (azimuth mirrored).
        brightness_delta: max additive brightness change, 0..255 scale.
        scale_jitter: zoom in by up to this fraction (crop side in [1 - j, 1]).
    """

    flip_prob: float = 0.5
    brightness_delta: float = 32.0
    scale_jitter: float = 0.15


def _decode(path):
    raw = tf.io.read_file(path)
    img = tf.io.decode_image(raw, channels=3, expand_animations=False)  # [h, w, 3] uint8
    img.set_shape([None, None, 3])
    return img


def make_crop_dataset(index: CropIndex, batch_size: int, training: bool, seed: int = 0,
                      crop_size: int = 64, viewpoint_bins: int = 16, viewpoint_variance: float = 0.1,
                      augment: CropAugment | None = None, cache: bool = True) -> tf.data.Dataset:
    """tf.data pipeline over a crop index: decode, (augment), resize, batch, prefetch.

    Args:
        index: from `load_crop_index`.
        batch_size: crops per batch.
        training: shuffle (seeded, reshuffled each epoch) and augment; otherwise the
            index order, no augmentation.
        seed: seeds shuffling and the stateless augmentation ops.
        crop_size: S, output side.
        viewpoint_bins, viewpoint_variance: soft viewpoint target (VS3D: 16, 0.1).
        augment: augmentation settings (defaults: `CropAugment()`).
        cache: keep decoded crops in memory after the first epoch.

    Yields:
        (images [B, S, S, 3] float32 RGB 0..255, targets) with targets
        {"class_prob": [B, 2] one-hot, "full_prob": [B, 2] one-hot,
         "viewpoint_prob": [B, n] soft target, all-zero rows for background so the
         viewpoint cross-entropy is masked to car crops,
         "viewpoint": [B] azimuth, NaN for background (no loss; for the error metric)}.
    """
    from wspct3d_tf.models.teacher import soft_bin_target_tf

    aug = augment or CropAugment()
    az = np.nan_to_num(index.azimuth, nan=0.0).astype(np.float32)
    ds = tf.data.Dataset.from_tensor_slices((index.paths.astype(str), index.cls.astype(np.int32),
                                             index.full.astype(np.int32), az))
    ds = ds.map(lambda p, c, f, a: (_decode(p), c, f, a), num_parallel_calls=tf.data.AUTOTUNE)
    if cache:
        ds = ds.cache()
    if training:
        ds = ds.shuffle(len(index), seed=seed, reshuffle_each_iteration=True)
        rand = tf.data.Dataset.random(seed=seed, rerandomize_each_iteration=True)
        ds = tf.data.Dataset.zip((ds, rand))
    else:
        ds = ds.map(lambda *x: (x, tf.constant(0, tf.int64)))
    size = tf.constant([crop_size, crop_size], tf.int32)

    def prepare(example, r):
        img, c, f, a = example
        img = tf.cast(img, tf.float32)[None]  # [1, h, w, 3]
        box = tf.constant([[0.0, 0.0, 1.0, 1.0]])
        flip = tf.constant(False)
        if training:
            s0 = tf.stack([r, tf.constant(0, tf.int64)])
            seeds = tf.random.experimental.stateless_split(s0, 5)  # [5, 2]
            side = tf.random.stateless_uniform([], seeds[0], 1.0 - aug.scale_jitter, 1.0)
            off = tf.random.stateless_uniform([2], seeds[1], 0.0, 1.0) * (1.0 - side)  # y1, x1
            box = tf.concat([off, off + side], 0)[None]  # [1, 4] y1, x1, y2, x2
            flip = tf.random.stateless_uniform([], seeds[2]) < aug.flip_prob
            delta = tf.random.stateless_uniform([], seeds[3], -aug.brightness_delta, aug.brightness_delta)
        out = tf.image.crop_and_resize(img, box, tf.zeros([1], tf.int32), size)[0]  # [S, S, 3]
        if training:
            out = tf.where(flip, tf.reverse(out, axis=[1]), out)
            out = tf.clip_by_value(out + delta, 0.0, 255.0)
            a = tf.where(flip, mirror_azimuth_tf(a), a)
        is_car = tf.cast(c, tf.float32)
        targets = {
            "class_prob": tf.one_hot(c, 2),
            "full_prob": tf.one_hot(f, 2),
            "viewpoint_prob": soft_bin_target_tf(a, viewpoint_bins, viewpoint_variance) * is_car,
            "viewpoint": tf.where(c > 0, a, tf.constant(math.nan, tf.float32)),  # metrics only
        }
        return out, targets

    ds = ds.map(prepare, num_parallel_calls=tf.data.AUTOTUNE, deterministic=True)
    return ds.batch(batch_size).prefetch(tf.data.AUTOTUNE)


# --------------------------------------------------------------------------- proposal crops

def image_boxes_to_normalized(image_boxes, height, width):
    """[P, 4] x1, y1, x2, y2 pixels -> [P, 4] y1, x1, y2, x2 normalised for crop_and_resize.

    `tf.image.crop_and_resize` samples normalised y at pixel y * (H - 1), so a pixel
    coordinate p maps to p / (H - 1).
    """
    b = tf.cast(image_boxes, tf.float32)  # [P, 4]
    hm1 = tf.cast(height, tf.float32) - 1.0
    wm1 = tf.cast(width, tf.float32) - 1.0
    return tf.stack([b[:, 1] / hm1, b[:, 0] / wm1, b[:, 3] / hm1, b[:, 2] / wm1], axis=1)


def crop_proposals_batched(images, image_boxes, box_indices, crop_size: int = 64):
    """Crops of proposals from a batch of frames (graph-compatible).

    Args:
        images: [B, H, W, 3] uint8 or float (0..255).
        image_boxes: [N, 4] x1, y1, x2, y2 pixels.
        box_indices: [N] int, the frame of each box.
        crop_size: S.

    Returns:
        [N, S, S, 3] float32 (bilinear; values outside the image are 0).
    """
    images = tf.convert_to_tensor(images)
    if images.dtype != tf.float32:
        images = tf.cast(images, tf.float32)
    shape = tf.shape(images)
    boxes = image_boxes_to_normalized(image_boxes, shape[1], shape[2])  # [N, 4]
    return tf.image.crop_and_resize(images, boxes, tf.cast(box_indices, tf.int32), [crop_size, crop_size])


def crop_proposals(image, image_boxes, crop_size: int = 64):
    """Crops of one frame's proposals, the teacher's input.

    Args:
        image: [H, W, 3] uint8 or float (0..255).
        image_boxes: [P, 4] x1, y1, x2, y2 pixels.
        crop_size: S.

    Returns:
        [P, S, S, 3] float32.
    """
    image_boxes = tf.convert_to_tensor(image_boxes, tf.float32)
    n = tf.shape(image_boxes)[0]
    return crop_proposals_batched(tf.convert_to_tensor(image)[None], image_boxes, tf.zeros([n], tf.int32), crop_size)


def crop_frame_proposals(dataset, frame_id: str, image_boxes, crop_size: int = 64):
    """Crops of a KITTI frame's proposals from its `image_2` picture.

    Args:
        dataset: a `KittiDataset` (with image_2).
        frame_id: the frame.
        image_boxes: [P, 4] x1, y1, x2, y2 pixels (e.g. `Proposals.image_boxes`).
        crop_size: S.

    Returns:
        [P, S, S, 3] float32 RGB 0..255, the teacher's input.

    Raises:
        MissingDataError / ImageFormatError: the image is absent / undecodable (named).
    """
    return crop_proposals(dataset.image(frame_id), image_boxes, crop_size)


# --------------------------------------------------------------------------- generation

@dataclasses.dataclass
class CropGenConfig:
    """How crops are cut from a labelled scene (values ours; VS3D's crops had ~20% margin).

    Attributes:
        crops_per_car: whole-car crops per car (different jitter).
        partial_per_car: partial-car crops per car (a part of the car box, full = 0).
        background_per_frame: background crops per frame.
        context_margin: whole-car crops extend the box by this fraction per side.
        jitter: random shift / scale of whole-car crops, fraction of the box size.
        partial_fraction: partial crops keep [lo, hi] of the box width (one end).
        min_box_height: cars with smaller 2D boxes (pixels) are skipped.
        max_truncation: cars truncated more than this are skipped.
        max_occlusion: cars occluded more than this (KITTI level) are skipped.
        background_max_overlap: a background box may cover at most this fraction of any car box.
    """

    crops_per_car: int = 2
    partial_per_car: int = 1
    background_per_frame: int = 6
    context_margin: float = 0.15
    jitter: float = 0.05
    partial_fraction: tuple = (0.3, 0.55)
    min_box_height: float = 20.0
    max_truncation: float = 0.3
    max_occlusion: int = 1
    background_max_overlap: float = 0.1


def _overlap_fraction(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[A, 4], [B, 4] x1y1x2y2 -> [A, B] area(a & b) / area(b)."""
    x1 = np.maximum(a[:, None, 0], b[None, :, 0])
    y1 = np.maximum(a[:, None, 1], b[None, :, 1])
    x2 = np.minimum(a[:, None, 2], b[None, :, 2])
    y2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / np.maximum(area_b[None, :], 1e-9)


def frame_crop_boxes(car_boxes: np.ndarray, car_alpha: np.ndarray, image_shape: tuple[int, int],
                     rng: np.random.Generator, cfg: CropGenConfig | None = None,
                     avoid_boxes: np.ndarray | None = None):
    """Crop boxes and labels for one frame (vectorised over cars).

    Args:
        car_boxes: [M, 4] x1, y1, x2, y2 of the (kept) cars.
        car_alpha: [M] their observation angles.
        image_shape: (H, W).
        rng: numpy generator (host-side generation, not inside tf.data).
        cfg: generation settings.
        avoid_boxes: [K, 4] boxes background crops must not cover (all cars, DontCare).

    Returns:
        boxes [C, 4] float32 x1, y1, x2, y2; cls [C]; full [C]; azimuth [C] (NaN for background).
    """
    cfg = cfg or CropGenConfig()
    h, w = image_shape
    car_boxes = np.asarray(car_boxes, np.float64).reshape(-1, 4)
    car_alpha = np.asarray(car_alpha, np.float64).reshape(-1)
    out_boxes, out_cls, out_full, out_az = [], [], [], []
    if len(car_boxes):
        bw = car_boxes[:, 2] - car_boxes[:, 0]
        bh = car_boxes[:, 3] - car_boxes[:, 1]
        cx = (car_boxes[:, 0] + car_boxes[:, 2]) / 2
        cy = (car_boxes[:, 1] + car_boxes[:, 3]) / 2
        # Whole cars: square-ish box around the car with context margin and jitter.
        k = cfg.crops_per_car
        m = len(car_boxes)
        side = np.maximum(bw, bh)[:, None] * (1 + 2 * cfg.context_margin) * \
            (1 + rng.uniform(-cfg.jitter, cfg.jitter, (m, k)))  # [M, k]
        jx = cx[:, None] + rng.uniform(-cfg.jitter, cfg.jitter, (m, k)) * bw[:, None]
        jy = cy[:, None] + rng.uniform(-cfg.jitter, cfg.jitter, (m, k)) * bh[:, None]
        whole = np.stack([jx - side / 2, jy - side / 2, jx + side / 2, jy + side / 2], -1).reshape(-1, 4)
        out_boxes.append(whole)
        out_cls.append(np.ones(m * k))
        out_full.append(np.ones(m * k))
        out_az.append(np.repeat(car_alpha, k))
        # Partial cars: one end of the car box (left or right), lo..hi of its width.
        q = cfg.partial_per_car
        if q > 0:
            frac = rng.uniform(*cfg.partial_fraction, (m, q))  # [M, q]
            left = rng.uniform(size=(m, q)) < 0.5
            pw = frac * bw[:, None]
            x1 = np.where(left, car_boxes[:, 0:1], car_boxes[:, 2:3] - pw)
            ps = np.maximum(pw, bh[:, None] * frac)  # square-ish partial crop
            part = np.stack([x1, cy[:, None] - ps / 2, x1 + pw, cy[:, None] + ps / 2], -1).reshape(-1, 4)
            out_boxes.append(part)
            out_cls.append(np.ones(m * q))
            out_full.append(np.zeros(m * q))
            out_az.append(np.repeat(car_alpha, q))
    # Background: random boxes of car-like sizes that barely cover any object.
    nb = cfg.background_per_frame
    if nb > 0:
        cand = 8 * nb
        side = rng.uniform(24.0, max(25.0, min(h, w) * 0.6), cand)
        x1 = rng.uniform(0, np.maximum(w - side, 1))
        y1 = rng.uniform(0, np.maximum(h - side, 1))
        bg = np.stack([x1, y1, x1 + side, y1 + side], -1)
        avoid = car_boxes if avoid_boxes is None else np.asarray(avoid_boxes, np.float64).reshape(-1, 4)
        if len(avoid):
            ok = (_overlap_fraction(bg, avoid) <= cfg.background_max_overlap).all(1)
            bg = bg[ok]
        bg = bg[:nb]
        out_boxes.append(bg)
        out_cls.append(np.zeros(len(bg)))
        out_full.append(np.zeros(len(bg)))
        out_az.append(np.full(len(bg), np.nan))
    if not out_boxes:
        return (np.zeros((0, 4), np.float32), np.zeros(0, np.int64), np.zeros(0, np.int64),
                np.zeros(0, np.float32))
    return (np.concatenate(out_boxes).astype(np.float32), np.concatenate(out_cls).astype(np.int64),
            np.concatenate(out_full).astype(np.int64), np.concatenate(out_az).astype(np.float32))


# --------------------------------------------------------------------------- proposal-like crops

@dataclasses.dataclass
class ProposalCropConfig:
    """Crops that look like what the teacher scores: proposals' image boxes (values ours).

    Every box is labelled by its 2D overlap with the labelled 2D boxes only (image-level
    labels: class, 2D box, alpha), never by a 3D box:

    - IoU >= `positive_iou` with a kept car: a whole car (class 1, full 1, its alpha);
    - `partial_iou` <= IoU < `positive_iou`: a part of a car (class 1, full 0): the
      teacher score min(class, full) stays low on boxes that miss a car;
    - IoU < `partial_iou` and at most `background_max_cover` of any car inside: background;
    - anything else, and boxes overlapping an ignored object (van, small / truncated /
      occluded car, DontCare) by IoU >= `ignore_iou`, is left out (ambiguous).

    Box shapes follow the proposals: a car-sized 3D box (`car_size`, UPM's cube) seen at a
    random yaw projects to a box `(l |sin t| + w |cos t|) / h` times as wide as high, so
    the crop's aspect is drawn that way, around the 2D box's height (its distance).

    Attributes:
        jitter_per_car: boxes around each kept car, offset by up to `max_offset` car
            widths (a car width ~ the 2D box height times w / h) and scaled 0.8-1.3.
        offset_per_car: boxes pushed `offset_range` car widths off each car (hard negatives).
        partial_per_car: boxes over one end of the car (a part of it, full = 0).
        context_per_frame: car-sized boxes at a labelled car's height and road line, moved
            anywhere along the row or up (buildings, walls, poles, trees, road edges).
        proposal_negatives_per_frame: background boxes taken from the frame's unsupervised
            proposals (`generate_crops_from_scenes(proposal_cache=...)`); their car boxes
            are all kept.
        perspective: extra width of a projected box for its near face (uniform 1..this).
    """

    jitter_per_car: int = 8
    offset_per_car: int = 2
    partial_per_car: int = 2
    context_per_frame: int = 16
    proposal_negatives_per_frame: int = 24
    max_offset: float = 1.0
    offset_range: tuple = (1.2, 2.5)
    scale_range: tuple = (0.8, 1.3)
    max_vertical_shift: float = 0.15
    car_size: tuple = (1.45, 1.55, 4.00)  # h, w, l: UPM's car cube (VS3D), not a label
    perspective: float = 1.15
    positive_iou: float = 0.5
    partial_iou: float = 0.25
    background_max_cover: float = 0.3
    ignore_iou: float = 0.25
    min_box_height: float = 20.0
    max_truncation: float = 0.3
    max_occlusion: int = 1
    min_side: float = 8.0


def _iou_and_cover(boxes: np.ndarray, objects: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[N, 4], [M, 4] x1y1x2y2 -> IoU [N, M] and area(box & object) / area(object) [N, M]."""
    if len(objects) == 0 or len(boxes) == 0:
        z = np.zeros((len(boxes), len(objects)))
        return z, z
    cover = _overlap_fraction(boxes, objects)  # [N, M] inter / area(object)
    area_o = (objects[:, 2] - objects[:, 0]) * (objects[:, 3] - objects[:, 1])
    area_b = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    inter = cover * area_o[None, :]
    return inter / np.maximum(area_b[:, None] + area_o[None, :] - inter, 1e-9), cover


def label_crop_boxes(boxes, car_boxes, car_alpha, ignore_boxes=None, cfg: ProposalCropConfig | None = None):
    """Image-level labels of arbitrary boxes by 2D overlap (rules: `ProposalCropConfig`).

    Args:
        boxes: [N, 4] x1, y1, x2, y2 candidate crop boxes.
        car_boxes: [M, 4] the kept cars' 2D boxes; car_alpha: [M] their alpha.
        ignore_boxes: [K, 4] objects neither car nor background (vans, DontCare, ...).

    Returns:
        keep [N] bool (unambiguous), cls [N] int64, full [N] int64, azimuth [N] float32
        (NaN for background; values of dropped boxes are meaningless).
    """
    cfg = cfg or ProposalCropConfig()
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    car_boxes = np.asarray(car_boxes, np.float64).reshape(-1, 4)
    car_alpha = np.asarray(car_alpha, np.float64).reshape(-1)
    ign = np.zeros((0, 4)) if ignore_boxes is None else np.asarray(ignore_boxes, np.float64).reshape(-1, 4)
    n = len(boxes)
    iou, cover = _iou_and_cover(boxes, car_boxes)
    best = iou.argmax(1) if len(car_boxes) else np.zeros(n, np.int64)
    best_iou = iou.max(1) if len(car_boxes) else np.zeros(n)
    max_cover = cover.max(1) if len(car_boxes) else np.zeros(n)
    ign_iou = _iou_and_cover(boxes, ign)[0].max(1) if len(ign) else np.zeros(n)
    positive = best_iou >= cfg.positive_iou
    partial = ~positive & (best_iou >= cfg.partial_iou)
    background = (best_iou < cfg.partial_iou) & (max_cover <= cfg.background_max_cover)
    keep = (positive | partial | background) & (positive | (ign_iou < cfg.ignore_iou))
    cls = (positive | partial).astype(np.int64)
    full = positive.astype(np.int64)
    az = np.where(cls == 1, car_alpha[best] if len(car_boxes) else np.nan, np.nan).astype(np.float32)
    return keep, cls, full, az


def _car_shaped(cx, bottom, height, rng, cfg: ProposalCropConfig) -> np.ndarray:
    """Boxes [N, 4] of car-sized 3D boxes at a random yaw: centre x, bottom y, height given."""
    h, w, l = cfg.car_size
    t = rng.uniform(-np.pi, np.pi, len(cx))
    aspect = (l * np.abs(np.sin(t)) + w * np.abs(np.cos(t))) / h * rng.uniform(1.0, cfg.perspective, len(cx))
    width = height * aspect
    return np.stack([cx - width / 2, bottom - height, cx + width / 2, bottom], -1)


def proposal_like_boxes(car_boxes: np.ndarray, image_shape: tuple[int, int], rng: np.random.Generator,
                        cfg: ProposalCropConfig | None = None) -> np.ndarray:
    """Unlabelled candidate boxes shaped like proposals around and away from the cars (2D boxes only).

    Returns:
        [N, 4] float64 x1, y1, x2, y2, clipped to the image (label them with `label_crop_boxes`).
    """
    cfg = cfg or ProposalCropConfig()
    hgt, wid = image_shape
    cars = np.asarray(car_boxes, np.float64).reshape(-1, 4)
    out = []
    if len(cars):
        bh = cars[:, 3] - cars[:, 1]
        cw = bh * cfg.car_size[1] / cfg.car_size[0]  # one car width in pixels at that distance
        cx = (cars[:, 0] + cars[:, 2]) / 2

        def around(k, lo, hi, sign_random):
            m = len(cars)
            mag = rng.uniform(lo, hi, (m, k))
            if sign_random:
                mag = mag * np.where(rng.uniform(size=(m, k)) < 0.5, -1.0, 1.0)
            x = (cx[:, None] + mag * cw[:, None]).reshape(-1)
            bottom = (cars[:, 3:4] + rng.uniform(-1, 1, (m, k)) * cfg.max_vertical_shift * bh[:, None]).reshape(-1)
            height = (bh[:, None] * rng.uniform(*cfg.scale_range, (m, k))).reshape(-1)
            return _car_shaped(x, bottom, height, rng, cfg)

        if cfg.jitter_per_car:
            out.append(around(cfg.jitter_per_car, -cfg.max_offset, cfg.max_offset, False))
        if cfg.offset_per_car:
            out.append(around(cfg.offset_per_car, *cfg.offset_range, True))
        if cfg.partial_per_car:
            m, k = len(cars), cfg.partial_per_car
            bw = cars[:, 2] - cars[:, 0]
            frac = rng.uniform(0.3, 0.6, (m, k))
            left = rng.uniform(size=(m, k)) < 0.5
            x1 = np.where(left, cars[:, 0:1], cars[:, 2:3] - frac * bw[:, None])
            out.append(np.stack([x1, np.broadcast_to(cars[:, 1:2], (m, k)), x1 + frac * bw[:, None],
                                 np.broadcast_to(cars[:, 3:4], (m, k))], -1).reshape(-1, 4))
    nc = cfg.context_per_frame
    if nc:
        if len(cars):  # a car's height and road line, anywhere along the row, sometimes lifted
            j = rng.integers(0, len(cars), nc)
            height = (cars[j, 3] - cars[j, 1]) * rng.uniform(*cfg.scale_range, nc)
            lift = np.where(rng.uniform(size=nc) < 0.3, rng.uniform(0.3, 1.5, nc), 0.0) * height
            bottom = cars[j, 3] - lift
        else:
            height = rng.uniform(25.0, max(26.0, 0.4 * hgt), nc)
            bottom = rng.uniform(0.5 * hgt, hgt, nc)
        out.append(_car_shaped(rng.uniform(0, wid, nc), bottom, height, rng, cfg))
    if not out:
        return np.zeros((0, 4))
    boxes = np.concatenate(out)
    boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0, wid - 1)  # proposals' image boxes are clipped too
    boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0, hgt - 1)
    ok = ((boxes[:, 2] - boxes[:, 0]) >= cfg.min_side) & ((boxes[:, 3] - boxes[:, 1]) >= cfg.min_side)
    return boxes[ok]


def split_label_objects(labels, cfg, classes=("Car",)):
    """Kept cars (box, alpha) and the boxes to ignore, from a frame's `ObjectLabels` (2D fields only)."""
    is_car = np.isin(labels.type, list(classes))
    h_px = labels.bbox[:, 3] - labels.bbox[:, 1]
    keep = (is_car & (h_px >= cfg.min_box_height) & (labels.truncated <= cfg.max_truncation)
            & (labels.occluded <= cfg.max_occlusion))
    ignore = ~keep & (labels.type != "Pedestrian") & (labels.type != "Cyclist")  # vans, DontCare, hard cars
    return labels.bbox[keep], labels.alpha[keep], labels.bbox[ignore]


def proposal_crop_boxes(labels, image_shape, rng, cfg: ProposalCropConfig | None = None, proposal_boxes=None,
                        classes=("Car",)):
    """One frame's proposal-like crop boxes and their image-level labels.

    Args:
        labels: the frame's `ObjectLabels` (only type, truncated, occluded, alpha, bbox are read).
        image_shape: (H, W).
        rng: numpy generator.
        proposal_boxes: [P, 4] image boxes of the frame's unsupervised proposals, or None.

    Returns:
        boxes [C, 4] float32; cls [C]; full [C]; azimuth [C] (NaN for background).
    """
    cfg = cfg or ProposalCropConfig()
    cars, alpha, ignore = split_label_objects(labels, cfg, classes)
    boxes = proposal_like_boxes(cars, image_shape, rng, cfg)
    keep, cls, full, az = label_crop_boxes(boxes, cars, alpha, ignore, cfg)
    parts = [(boxes[keep], cls[keep], full[keep], az[keep])]
    if proposal_boxes is not None and len(proposal_boxes):
        pb = np.asarray(proposal_boxes, np.float64).reshape(-1, 4)
        pk, pc, pf, pa = label_crop_boxes(pb, cars, alpha, ignore, cfg)
        car_idx = np.nonzero(pk & (pc == 1))[0]
        bg_idx = np.nonzero(pk & (pc == 0))[0]
        bg_idx = rng.permutation(bg_idx)[: cfg.proposal_negatives_per_frame]
        sel = np.sort(np.concatenate([car_idx, bg_idx]))
        parts.append((pb[sel], pc[sel], pf[sel], pa[sel]))
    return (np.concatenate([p[0] for p in parts]).astype(np.float32), np.concatenate([p[1] for p in parts]),
            np.concatenate([p[2] for p in parts]), np.concatenate([p[3] for p in parts]).astype(np.float32))


CROP_STYLES = ("proposals", "centred")


def generate_crops_from_scenes(data_root: str | Path, out: str | Path, split: str | None = "train",
                               seed: int = 0, crop_size: int = 64, cfg: CropGenConfig | None = None,
                               classes: tuple = ("Car",), show_progress: bool = True,
                               style: str = "proposals", proposal_cfg: ProposalCropConfig | None = None,
                               proposal_cache: str | Path | None = None,
                               proposal_module: str = "upm") -> CropIndex:
    """Build a crop folder from a labelled KITTI-format scene folder (synthetic scenes).

    Uses `label_2` only as image-level crop labels (class, whole/partial, alpha of 2D
    boxes), the stand-in for Pascal3D+/ImageNet crops; see the module docstring. No 3D
    field of a label is read.

    Args:
        data_root: KITTI-format root with training/{image_2,label_2,calib,velodyne}.
        out: output crop folder (created); crops are `NNNNNN_KKK.png`.
        split: ImageSets split name, or None for all frames.
        seed: seeds the crop boxes.
        crop_size: saved crop side (the pipeline resizes anyway).
        cfg: settings of the "centred" style.
        classes: label types counted as cars.
        style: "proposals" (default: boxes shaped and placed like proposals, hard
            negatives; `ProposalCropConfig`) or "centred" (square crops centred on the
            cars, random background: `CropGenConfig`).
        proposal_cfg: settings of the "proposals" style.
        proposal_cache: a prepared cache folder; with it, the image boxes of the frames'
            training-mode proposals (unsupervised) become crop locations too.
        proposal_module: which cached proposals ("upm" or "uvpm").

    Returns:
        The validated index of the written folder.
    """
    import cv2

    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.utils.io import atomic_write_bytes
    from wspct3d_tf.utils.progress import progress

    if style not in CROP_STYLES:
        raise ValueError(f"crop style must be one of {CROP_STYLES}, got {style!r}")
    cfg = cfg or CropGenConfig()
    pcfg = proposal_cfg or ProposalCropConfig()
    ds = KittiDataset(data_root, split=split, require_images=True)
    if not ds.has_labels:
        raise MissingDataError(f"{Path(data_root) / 'training' / 'label_2'}: crop generation needs "
                               f"image-level labels (label_2) of the scenes")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    files, cls, full, az = [], [], [], []
    frames = progress(ds.frame_ids, desc="crops") if show_progress else ds.frame_ids
    for fid in frames:
        image = ds.image(fid)
        labels = ds.labels(fid)
        if style == "proposals":
            boxes, c, f, a = proposal_crop_boxes(labels, image.shape[:2], rng, pcfg,
                                                 _cached_proposal_boxes(proposal_cache, proposal_module, fid, ds),
                                                 classes)
        else:
            is_car = np.isin(labels.type, list(classes))
            h_px = labels.bbox[:, 3] - labels.bbox[:, 1]
            keep = (is_car & (h_px >= cfg.min_box_height) & (labels.truncated <= cfg.max_truncation)
                    & (labels.occluded <= cfg.max_occlusion))
            boxes, c, f, a = frame_crop_boxes(labels.bbox[keep], labels.alpha[keep], image.shape[:2], rng, cfg,
                                              avoid_boxes=labels.bbox)
        if len(boxes) == 0:
            continue
        crops = crop_proposals(image, boxes, crop_size).numpy()  # [C, S, S, 3] float32
        crops = np.clip(np.round(crops), 0, 255).astype(np.uint8)
        for k in range(len(crops)):  # one PNG per crop (file writes, not a numeric hot path)
            name = f"{fid}_{k:03d}.png"
            ok, buf = cv2.imencode(".png", cv2.cvtColor(crops[k], cv2.COLOR_RGB2BGR))
            if not ok:
                raise DataFormatError(out / name, "cannot encode crop")
            atomic_write_bytes(out / name, buf.tobytes())
            files.append(name)
        cls.append(c)
        full.append(f)
        az.append(a)
    if not files:
        raise DataFormatError(Path(data_root), "no crops could be generated (no frames or no usable cars)")
    write_crop_index(out, files, np.concatenate(cls), np.concatenate(full), np.concatenate(az))
    return load_crop_index(out)


def _cached_proposal_boxes(cache, module: str, frame_id: str, dataset):
    """Image boxes of a frame's cached training-mode proposals of `dataset` (None without a cache)."""
    if cache is None:
        return None
    from wspct3d_tf.proposals.cache import FrameCache

    props = FrameCache(cache, source=dataset).load_proposals(module, "train", frame_id)
    if props is None:
        raise MissingDataError(f"proposals not cached: {FrameCache(cache).proposals_path(module, 'train', frame_id)} "
                               "(run tools/prepare_data.py before cutting crops at proposals)")
    return props.image_boxes

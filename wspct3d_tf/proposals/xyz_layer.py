"""`XYZMapEncoder`: the front-view XYZ map as a Keras layer (same map as `xyz_map.build_xyz_map`).

The geometry is `xyz_map`'s (see its module doc): kept field of view, cells
row = zero_row + floor(-elevation / v_res), col = center_col + floor(-azimuth / h_res),
nearest point per cell (exact range ties: lower point index), dense fill down each
column. Here it runs as TF ops on batches of padded point clouds, so a model or a
`tf.data` pipeline can build maps on the accelerator:

- nearest point per cell: `tf.math.unsorted_segment_min` of the range, then of the
  point index among the points at that minimum;
- dense fill: the previous / next occupied row of every cell as a max / min over
  the rows above / below (H x H comparisons per column; H = 64), then the same
  linear interpolation as numpy.
"""

from __future__ import annotations

import keras
import numpy as np
import tensorflow as tf
from keras import ops

from wspct3d_tf.config import XYZMapConfig

_CHANNELS = ("x", "y", "z", "range", "reflectance", "height")


@keras.saving.register_keras_serializable(package="wspct3d")
class XYZMapEncoder(keras.layers.Layer):
    """Raw LiDAR points -> front-view XYZ map.

    Args:
        height, width: map size (VS3D: 64 x 512).
        h_res, v_res: rad per column / row (VS3D: 1/400, 7.5e-3).
        center_col, zero_row: column of azimuth 0, row of elevation 0 (VS3D: 256, 8).
        max_azimuth, min_elevation, max_elevation, max_x: kept field of view (VS3D).
        channels: channel names, any of x, y, z, range, reflectance, height.
        dense_fill: interpolate empty cells down each column (VS3D).

    Call args:
        points: [N, 4] or [B, N, 4] float (x, y, z, reflectance), velodyne frame.
        num_points: optional [B] int, valid points per cloud (the rest is padding).
        point_mask: optional [B, N] (or [N]) bool, True for real points (not Keras' `mask`,
            which Keras would propagate on its own).

    Returns:
        [H, W, C] (unbatched input) or [B, H, W, C] float32.
    """

    def __init__(self, height: int = 64, width: int = 512, h_res: float = 1.0 / 400.0, v_res: float = 7.5e-3,
                 center_col: int = 256, zero_row: int = 8, max_azimuth: float = 0.64,
                 min_elevation: float = -0.42, max_elevation: float = 0.06, max_x: float = 74.0,
                 channels=("x", "y", "z", "range", "reflectance"), dense_fill: bool = True, **kwargs):
        super().__init__(**kwargs)
        unknown = [c for c in channels if c not in _CHANNELS]
        if unknown:
            raise ValueError(f"XYZMapEncoder: unknown channel(s) {unknown}; known: {list(_CHANNELS)}")
        self.height, self.width = int(height), int(width)
        self.h_res, self.v_res = float(h_res), float(v_res)
        self.center_col, self.zero_row = int(center_col), int(zero_row)
        self.max_azimuth, self.min_elevation, self.max_elevation = (float(max_azimuth), float(min_elevation),
                                                                    float(max_elevation))
        self.max_x = float(max_x)
        self.channels = list(channels)
        self.dense_fill = bool(dense_fill)

    @classmethod
    def from_map_config(cls, cfg: XYZMapConfig, **kwargs) -> "XYZMapEncoder":
        """Build from the project's `XYZMapConfig` (models never see config objects)."""
        return cls(height=cfg.height, width=cfg.width, h_res=cfg.h_res, v_res=cfg.v_res, center_col=cfg.center_col,
                   zero_row=cfg.zero_row, max_azimuth=cfg.max_azimuth, min_elevation=cfg.min_elevation,
                   max_elevation=cfg.max_elevation, max_x=cfg.max_x, channels=list(cfg.channels),
                   dense_fill=cfg.dense_fill, **kwargs)

    def get_config(self) -> dict:
        config = super().get_config()
        config.update(height=self.height, width=self.width, h_res=self.h_res, v_res=self.v_res,
                      center_col=self.center_col, zero_row=self.zero_row, max_azimuth=self.max_azimuth,
                      min_elevation=self.min_elevation, max_elevation=self.max_elevation, max_x=self.max_x,
                      channels=list(self.channels), dense_fill=self.dense_fill)
        return config

    def compute_output_shape(self, input_shape):
        lead = tuple(input_shape[:-2])
        return lead + (self.height, self.width, len(self.channels))

    def call(self, points, num_points=None, point_mask=None):
        points = ops.cast(points, "float32")
        unbatched = len(points.shape) == 2
        if unbatched:
            points = points[None]
            if point_mask is not None:
                point_mask = ops.reshape(point_mask, (1, -1))
        b = ops.shape(points)[0]
        n = ops.shape(points)[1]
        h, w = self.height, self.width
        x, y, z, refl = points[..., 0], points[..., 1], points[..., 2], points[..., 3]  # [B, N]
        rxy = ops.sqrt(x * x + y * y)
        theta = tf.math.atan2(y, x)
        phi = tf.math.atan2(z, rxy)
        rng = ops.sqrt(rxy * rxy + z * z)
        keep = ((x > 0) & (x < self.max_x) & (ops.abs(theta) < self.max_azimuth)
                & (phi > self.min_elevation) & (phi < self.max_elevation))
        point_idx = ops.arange(n, dtype="int32")[None, :] * ops.ones((b, 1), "int32")  # [B, N]
        if num_points is not None:
            keep &= point_idx < ops.reshape(ops.cast(num_points, "int32"), (-1, 1))
        if point_mask is not None:
            keep &= ops.cast(point_mask, "bool")
        row = self.zero_row + ops.cast(ops.floor(-phi / self.v_res), "int32")
        col = self.center_col + ops.cast(ops.floor(-theta / self.h_res), "int32")
        keep &= (row >= 0) & (row < h) & (col >= 0) & (col < w)
        cells = b * h * w
        batch_idx = ops.arange(b, dtype="int32")[:, None] * ops.ones((1, n), "int32")
        seg = ops.where(keep, batch_idx * (h * w) + row * w + col, cells)  # [B, N]; cells = dropped
        seg_f = ops.reshape(seg, (-1,))
        rng_f = ops.reshape(rng, (-1,))
        min_rng = tf.math.unsorted_segment_min(rng_f, seg_f, cells + 1)  # [cells + 1]
        flat_idx = ops.reshape(point_idx + batch_idx * n, (-1,))  # global point index
        big = b * n
        cand = ops.where(ops.take(min_rng, seg_f) == rng_f, flat_idx, big)
        winner = tf.math.unsorted_segment_min(cand, seg_f, cells + 1)[:cells]  # [cells]
        occupied = winner < big
        src = {"x": x, "y": y, "z": z, "height": z, "range": rng, "reflectance": refl}
        feats = ops.stack([ops.reshape(src[c], (-1,)) for c in self.channels], axis=-1)  # [B*N, C]
        values = ops.take(feats, ops.minimum(winner, big - 1), axis=0)  # [cells, C]
        values = ops.where(occupied[:, None], values, 0.0)
        values = ops.reshape(values, (b, h, w, len(self.channels)))
        occupied = ops.reshape(occupied, (b, h, w))
        if self.dense_fill:
            values = self._dense_fill(values, occupied)
        return values[0] if unbatched else values

    def _dense_fill(self, values, filled):
        """[B, H, W, C] values, [B, H, W] bool -> dense map (numpy `dense_fill`'s rule)."""
        h = self.height
        rows = ops.arange(h, dtype="int32")
        r_cell = rows[:, None]  # [H, 1] row of the cell being filled
        r_src = rows[None, :]  # [1, H] candidate source row
        f = filled[:, None, :, :]  # [B, 1, H(src), W]
        above = (r_src <= r_cell)[None, :, :, None]  # [1, H, H, 1]
        below = (r_src >= r_cell)[None, :, :, None]
        src = r_src[None, :, :, None]  # [1, 1, H, 1]
        prev = ops.max(ops.where(f & above, src, -1), axis=2)  # [B, H, W]
        nxt = ops.min(ops.where(f & below, src, h), axis=2)
        has_prev, has_next = prev >= 0, nxt < h
        p = ops.clip(ops.where(has_prev, prev, nxt), 0, h - 1)
        q = ops.clip(ops.where(has_next, nxt, prev), 0, h - 1)
        vp = ops.take_along_axis(values, p[..., None], axis=1)  # [B, H, W, C]
        vn = ops.take_along_axis(values, q[..., None], axis=1)
        span = ops.cast(q - p, "float32")
        t = ops.where(span > 0, ops.cast(r_cell[None] - p, "float32") / ops.maximum(span, 1.0), 0.0)
        out = vp + (vn - vp) * t[..., None]
        any_col = ops.any(filled, axis=1)[:, None, :, None]  # [B, 1, W, 1]
        return ops.where(any_col, out, values)


def encode_numpy(points: np.ndarray, cfg: XYZMapConfig) -> np.ndarray:
    """Convenience: run the layer eagerly on one [N, 4] cloud -> [H, W, C] numpy."""
    return np.asarray(XYZMapEncoder.from_map_config(cfg)(np.asarray(points, np.float32)))

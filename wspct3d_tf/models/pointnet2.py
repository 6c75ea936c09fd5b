"""PointNet++ layers (Qi et al., NeurIPS 2017) for UVPM: shared MLP, set abstraction,
feature propagation. Registered serialisable Keras 3 layers over the plain-TF point ops
of `wspct3d_tf.ops` (no custom compiled ops), so a model using them saves to `.keras`
and loads with `safe_mode=True`.

Every layer takes a validity tensor `valid` [B, N] (1 = real point, 0 = padding) next
to the points, since a frame's anchor pseudo cloud is padded to a fixed N. (It is not
called `mask`, which Keras reserves for its own masking protocol.)
"""

from __future__ import annotations

import keras
from keras import ops

from wspct3d_tf.ops import point_ops


@keras.saving.register_keras_serializable(package="wspct3d")
class SharedMLP(keras.layers.Layer):
    """Per-point MLP (PointNet's 1x1 convolutions): Dense -> BatchNorm -> ReLU per unit count.

    Applies to the last axis of any rank ([B, N, C] or [B, S, K, C]).

    Args:
        units: list of layer widths, e.g. [64, 64, 128].
        batch_norm: BatchNormalization after each Dense (PointNet++ default True).
        final_activation: False = the last layer is linear (no BN / ReLU), for output heads.
    """

    def __init__(self, units, batch_norm: bool = True, final_activation: bool = True, **kwargs):
        super().__init__(**kwargs)
        self.units = [int(u) for u in units]
        if not self.units or min(self.units) < 1:
            raise ValueError(f"units must be a non-empty list of positive ints, got {units!r}")
        self.batch_norm = bool(batch_norm)
        self.final_activation = bool(final_activation)
        self.dense_layers, self.bn_layers = [], []
        for i, u in enumerate(self.units):
            last_linear = (i == len(self.units) - 1) and not self.final_activation
            self.dense_layers.append(keras.layers.Dense(u, use_bias=not (self.batch_norm and not last_linear),
                                                        name=f"dense{i}"))
            self.bn_layers.append(keras.layers.BatchNormalization(name=f"bn{i}")
                                  if self.batch_norm and not last_linear else None)

    def build(self, input_shape):
        shape = tuple(input_shape)
        for dense, bn in zip(self.dense_layers, self.bn_layers):
            dense.build(shape)
            shape = shape[:-1] + (dense.units,)
            if bn is not None:
                bn.build(shape)
        self.built = True

    def call(self, x, training=None):
        for i, (dense, bn) in enumerate(zip(self.dense_layers, self.bn_layers)):
            x = dense(x)
            last_linear = (i == len(self.units) - 1) and not self.final_activation
            if bn is not None:
                x = bn(x, training=training)
            if not last_linear:
                x = ops.relu(x)
        return x

    def compute_output_shape(self, input_shape):
        return tuple(input_shape[:-1]) + (self.units[-1],)

    def get_config(self):
        cfg = super().get_config()
        cfg.update(units=self.units, batch_norm=self.batch_norm, final_activation=self.final_activation)
        return cfg


@keras.saving.register_keras_serializable(package="wspct3d")
class SetAbstraction(keras.layers.Layer):
    """PointNet++ set abstraction: sample (FPS) -> group (ball query) -> shared MLP -> max-pool.

    Args:
        npoint: S, centres sampled by farthest point sampling.
        radius: ball radius (m).
        nsample: K, points per ball (padding repeats the first found, PointNet++).
        mlp: shared MLP widths, e.g. [64, 64, 128].
        use_xyz: concatenate the relative xyz to the grouped features (PointNet++ default).
        normalize_xyz: divide the relative xyz by `radius` (VoteNet's `normalize_xyz`).
        chunk_size: ball-query chunk (memory ~3 x B x chunk x N x 4 bytes).

    Call:
        xyz: [B, N, 3]; features: [B, N, C]; valid: [B, N] 0/1.

    Returns:
        new_xyz [B, S, 3], new_features [B, S, mlp[-1]], new_valid [B, S] (float 0/1),
        fps_idx [B, S] int32 (indices into N).
    """

    def __init__(self, npoint: int, radius: float, nsample: int, mlp, use_xyz: bool = True,
                 normalize_xyz: bool = True, chunk_size: int = point_ops.DEFAULT_CHUNK, **kwargs):
        super().__init__(**kwargs)
        self.npoint, self.radius, self.nsample = int(npoint), float(radius), int(nsample)
        if self.npoint < 1 or self.nsample < 1 or self.radius <= 0:
            raise ValueError(f"SetAbstraction: npoint, nsample must be >= 1 and radius > 0, got "
                             f"{npoint}, {nsample}, {radius}")
        self.mlp = [int(u) for u in mlp]
        self.use_xyz, self.normalize_xyz = bool(use_xyz), bool(normalize_xyz)
        self.chunk_size = int(chunk_size)
        self.shared_mlp = SharedMLP(self.mlp, name="mlp")

    def build(self, xyz_shape, features_shape, valid_shape):
        c = int(features_shape[-1]) + (3 if self.use_xyz else 0)
        self.shared_mlp.build((None, None, None, c))
        self.built = True

    def call(self, xyz, features, valid, training=None):
        fps_idx = point_ops.farthest_point_sample(xyz, self.npoint, valid)  # [B, S]
        new_xyz = point_ops.gather_points(xyz, fps_idx)  # [B, S, 3]
        new_valid = point_ops.gather_points(valid[..., None], fps_idx)[..., 0]  # [B, S]
        idx, _ = point_ops.ball_query(xyz, new_xyz, self.radius, self.nsample, valid,
                                      self.chunk_size)  # [B, S, K]
        rel = point_ops.group_points(xyz, idx) - new_xyz[:, :, None, :]  # [B, S, K, 3]
        if self.normalize_xyz:
            rel = rel / self.radius
        grouped = point_ops.group_points(features, idx)  # [B, S, K, C]
        if self.use_xyz:
            grouped = ops.concatenate([rel, grouped], axis=-1)  # [B, S, K, 3 + C]
        new_features = ops.max(self.shared_mlp(grouped, training=training), axis=2)  # [B, S, C']
        return new_xyz, new_features, new_valid, fps_idx

    def get_config(self):
        cfg = super().get_config()
        cfg.update(npoint=self.npoint, radius=self.radius, nsample=self.nsample, mlp=self.mlp,
                   use_xyz=self.use_xyz, normalize_xyz=self.normalize_xyz, chunk_size=self.chunk_size)
        return cfg


@keras.saving.register_keras_serializable(package="wspct3d")
class FeaturePropagation(keras.layers.Layer):
    """PointNet++ feature propagation: 3-NN inverse-distance (1/d^2) interpolation of the
    sparse level's features onto the dense level, concatenated with the dense level's skip
    features, then a unit (shared) MLP.

    Args:
        mlp: shared MLP widths, e.g. [256, 256].
        chunk_size: 3-NN chunk (memory ~3 x B x chunk x M x 4 bytes).

    Call:
        xyz1 [B, n, 3] dense points; xyz2 [B, m, 3] sparse points; features1 [B, n, C1]
        (skip features of the dense level); features2 [B, m, C2]; valid2 [B, m] 0/1.

    Returns:
        [B, n, mlp[-1]].
    """

    def __init__(self, mlp, chunk_size: int = point_ops.DEFAULT_CHUNK, **kwargs):
        super().__init__(**kwargs)
        self.mlp = [int(u) for u in mlp]
        self.chunk_size = int(chunk_size)
        self.shared_mlp = SharedMLP(self.mlp, name="mlp")

    def build(self, xyz1_shape, xyz2_shape, features1_shape, features2_shape, valid2_shape):
        self.shared_mlp.build((None, None, int(features1_shape[-1]) + int(features2_shape[-1])))
        self.built = True

    def call(self, xyz1, xyz2, features1, features2, valid2, training=None):
        dist2, idx = point_ops.three_nn(xyz1, xyz2, valid2, self.chunk_size)  # [B, n, 3]
        # no gradient through the neighbour search (as PointNet++'s three_nn kernel)
        weight = ops.stop_gradient(point_ops.inverse_distance_weights(dist2))
        interp = point_ops.three_interpolate(features2, idx, weight)  # [B, n, C2]
        return self.shared_mlp(ops.concatenate([interp, features1], axis=-1), training=training)

    def get_config(self):
        cfg = super().get_config()
        cfg.update(mlp=self.mlp, chunk_size=self.chunk_size)
        return cfg

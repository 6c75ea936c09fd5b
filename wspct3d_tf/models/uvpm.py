"""UVPM network (WSPCT3D's Unsupervised Voting Proposal Module): PointNet++ backbone over
the anchor pseudo point cloud, VoteNet voting, vote clustering and a proposal head.

Paper (section "Unsupervised Voting Proposal Module", DESIGN.md 4.2): 4 set-abstraction
layers with ball radii 0.2, 0.4, 0.8, 1.2 m, each MLP [64, 64, 128]; 2 feature-propagation
layers [128, 128], [256, 256]; M seeds with xyz + C features; votes clustered into K groups.

Interpretation (ours, all config values of `UVPMConfig`):
    * Radii. The paper's radii are VoteNet's, chosen for dense indoor scans. Our points are
      anchors on a 0.2 m grid, so a 0.2 m ball holds only the anchor itself plus, at best,
      its 4 axis neighbours (at exactly 0.2 m, on the boundary of the strict `d < r` test).
      The radii are multiplied by `sa_radius_scale` = 1.5, giving 0.3, 0.6, 1.2, 1.8 m: the
      first ball holds the 3 x 3 anchor neighbourhood (diagonal 0.28 m), the last spans most
      of a 4 m car.
    * Levels. FP1 propagates SA4 -> SA3 points, FP2 -> SA2 points; the seeds are SA2's
      points, so M = sa_npoints[1] = 2048 (the paper's "voting output (2048, 4)": 2048 votes
      x (3 offset + 1 vote score)). `num_seeds` is checked against this.
    * Frame. xyz are anchor bottom centres in the rectified camera frame (m), so the
      predicted `center` is a bottom centre too (UVPMProposer projects it to the road).

Inputs (dict): "xyz" [B, N, 3], "features" [B, N, F] (F = 58), "mask" [B, N] (1 = valid).
Outputs (dict): "seed_xyz" [B, M, 3], "seed_mask" [B, M], "vote_xyz" [B, M, 3],
"vote_score_logits" [B, M], "cluster_xyz" [B, K, 3], "cluster_mask" [B, K],
"center" [B, K, 3], "objectness_logits" [B, K], "objectness" [B, K] (sigmoid),
"rotation_logits" [B, K, n], "rotation_prob" [B, K, n] (softmax over 16 bins, VS3D's bins).
"""

from __future__ import annotations

import keras
from keras import ops

from wspct3d_tf.config import UVPMConfig
from wspct3d_tf.errors import ConfigError
from wspct3d_tf.models.pointnet2 import FeaturePropagation, SetAbstraction
from wspct3d_tf.models.votenet import ProposalHead, VoteAggregation, VotingModule


def check_uvpm_config(cfg: UVPMConfig) -> None:
    """Raise ConfigError when the UVPM section is inconsistent."""
    n_sa = len(cfg.sa_npoints)
    if not (len(cfg.sa_radii) == len(cfg.sa_nsamples) == n_sa):
        raise ConfigError(f"uvpm: sa_npoints, sa_radii, sa_nsamples must have the same length, got "
                          f"{cfg.sa_npoints}, {cfg.sa_radii}, {cfg.sa_nsamples}")
    if not 1 <= len(cfg.fp_mlps) < n_sa:
        raise ConfigError(f"uvpm: need 1 <= len(fp_mlps) < len(sa_npoints), got {len(cfg.fp_mlps)}")
    seeds = cfg.sa_npoints[n_sa - len(cfg.fp_mlps) - 1]
    if cfg.num_seeds != seeds:
        raise ConfigError(f"uvpm.num_seeds = {cfg.num_seeds} but the feature propagation ends on SA level "
                          f"{n_sa - len(cfg.fp_mlps)} with {seeds} points (uvpm.sa_npoints)")
    if cfg.num_clusters > cfg.num_seeds:
        raise ConfigError(f"uvpm.num_clusters ({cfg.num_clusters}) > num_seeds ({cfg.num_seeds})")
    if cfg.rotation_bins < 2:
        raise ConfigError(f"uvpm.rotation_bins must be >= 2, got {cfg.rotation_bins}")


@keras.saving.register_keras_serializable(package="wspct3d")
class ObjectnessSigmoid(keras.layers.Layer):
    """Element-wise sigmoid: objectness logits -> probabilities."""

    def call(self, x):
        return ops.sigmoid(x)


@keras.saving.register_keras_serializable(package="wspct3d")
class RotationSoftmax(keras.layers.Layer):
    """Softmax over the last axis: rotation bin logits -> distribution."""

    def call(self, x):
        return ops.softmax(x, axis=-1)


def build_uvpm(cfg: UVPMConfig, num_points: int | None = None, in_features: int | None = None,
               name: str = "uvpm") -> keras.Model:
    """Build the UVPM network as a functional Keras model.

    Args:
        cfg: the UVPM config section.
        num_points: N, padded pseudo-cloud size (default cfg.num_input_points).
        in_features: F, per-anchor channels (default cfg.feature_channels = 58).
        name: model name.

    Returns:
        keras.Model: inputs {"xyz", "features", "mask"}, outputs described in the module doc.

    Raises:
        ConfigError: inconsistent level sizes (see `check_uvpm_config`).
    """
    check_uvpm_config(cfg)
    n = int(num_points or cfg.num_input_points)
    f = int(in_features or cfg.feature_channels)
    xyz_in = keras.Input((n, 3), name="xyz")
    feat_in = keras.Input((n, f), name="features")
    mask_in = keras.Input((n,), name="mask")

    levels = [(xyz_in, feat_in, mask_in)]
    for i, (npoint, radius, nsample) in enumerate(zip(cfg.sa_npoints, cfg.sa_radii, cfg.sa_nsamples)):
        sa = SetAbstraction(npoint, radius * cfg.sa_radius_scale, nsample, cfg.sa_mlp,
                            chunk_size=cfg.chunk_size, name=f"sa{i + 1}")
        x, feats, valid = levels[-1]
        new_xyz, new_feats, new_valid, _ = sa(x, feats, valid)
        levels.append((new_xyz, new_feats, new_valid))

    xyz2, feats2, valid2 = levels[-1]
    for j, mlp in enumerate(cfg.fp_mlps):
        xyz1, feats1, valid1 = levels[len(levels) - 2 - j]
        feats2 = FeaturePropagation(mlp, chunk_size=cfg.chunk_size, name=f"fp{j + 1}")(
            xyz1, xyz2, feats1, feats2, valid2)
        xyz2, valid2 = xyz1, valid1
    seed_xyz, seed_feats, seed_mask = xyz2, feats2, valid2  # [B, M, 3], [B, M, C], [B, M]

    vote_xyz, vote_feats, vote_score = VotingModule(cfg.vote_mlp, name="voting")(seed_xyz, seed_feats)
    cluster_xyz, cluster_feats, cluster_mask = VoteAggregation(
        cfg.num_clusters, cfg.cluster_radius, cfg.cluster_nsample, cfg.cluster_mlp,
        chunk_size=cfg.chunk_size, name="vote_aggregation")(vote_xyz, vote_feats, seed_mask)
    center, obj_logits, rot_logits = ProposalHead(cfg.head_mlp, cfg.rotation_bins, name="head")(
        cluster_xyz, cluster_feats)

    def named(t, layer_name):
        return keras.layers.Identity(name=layer_name)(t)

    outputs = {
        "seed_xyz": named(seed_xyz, "seed_xyz"),
        "seed_mask": named(seed_mask, "seed_mask"),
        "vote_xyz": named(vote_xyz, "vote_xyz"),
        "vote_score_logits": named(vote_score, "vote_score_logits"),
        "cluster_xyz": named(cluster_xyz, "cluster_xyz"),
        "cluster_mask": named(cluster_mask, "cluster_mask"),
        "center": named(center, "center"),
        "objectness_logits": named(obj_logits, "objectness_logits"),
        "objectness": ObjectnessSigmoid(name="objectness")(obj_logits),
        "rotation_logits": named(rot_logits, "rotation_logits"),
        "rotation_prob": RotationSoftmax(name="rotation_prob")(rot_logits),
    }
    return keras.Model({"xyz": xyz_in, "features": feat_in, "mask": mask_in}, outputs, name=name)


def tiny_uvpm_config(**overrides) -> UVPMConfig:
    """A small UVPMConfig for tests and smoke runs (N = 256, narrow MLPs)."""
    base = dict(num_input_points=256, sa_npoints=[128, 64, 32, 16], sa_nsamples=[8, 8, 8, 8],
                sa_mlp=[16, 16, 32], fp_mlps=[[32, 32], [32, 32]], num_seeds=64, vote_mlp=[32, 32],
                num_clusters=16, cluster_nsample=8, cluster_mlp=[32, 32], head_mlp=[32, 32], chunk_size=64)
    base.update(overrides)
    return UVPMConfig(**base)

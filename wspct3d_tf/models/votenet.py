"""VoteNet layers (Qi et al., ICCV 2019) for UVPM: voting, vote aggregation, proposal head.

Registered serialisable Keras 3 layers; point ops from `wspct3d_tf.ops` (plain TF).
"""

from __future__ import annotations

import keras
from keras import ops

from wspct3d_tf.models.pointnet2 import SharedMLP
from wspct3d_tf.ops import point_ops


@keras.saving.register_keras_serializable(package="wspct3d")
class VotingModule(keras.layers.Layer):
    """Each seed votes an xyz offset to its object's centre, a feature residual and a vote
    score (VoteNet's voting MLP plus one logit).

    WSPCT3D's "voting output (2048, 4)" is read as M = 2048 votes x (3 offset coordinates +
    1 score): the score logit says whether the seed lies on a car (trained against the
    pseudo targets), which is what lets UVPM "select the anchors of higher quality".

    Args:
        hidden: hidden MLP widths (VoteNet: [256, 256]).
        normalize_features: L2-normalise the vote features (VoteNet).

    Call:
        seed_xyz [B, M, 3]; seed_features [B, M, C].

    Returns:
        vote_xyz [B, M, 3], vote_features [B, M, C], vote_score_logits [B, M].
    """

    def __init__(self, hidden=(256, 256), normalize_features: bool = True, **kwargs):
        super().__init__(**kwargs)
        self.hidden = [int(u) for u in hidden]
        self.normalize_features = bool(normalize_features)
        self.mlp = SharedMLP(self.hidden, name="mlp")
        self.out = None

    def build(self, seed_xyz_shape, seed_features_shape):
        c = int(seed_features_shape[-1])
        self.out = keras.layers.Dense(3 + c + 1, name="out")
        self.mlp.build((None, None, c))
        self.out.build((None, None, self.hidden[-1]))
        self.built = True

    def call(self, seed_xyz, seed_features, training=None):
        c = ops.shape(seed_features)[-1]
        net = self.out(self.mlp(seed_features, training=training))  # [B, M, 3 + C + 1]
        vote_xyz = seed_xyz + net[..., :3]
        vote_features = seed_features + net[..., 3:3 + c]
        if self.normalize_features:
            vote_features = vote_features / (ops.norm(vote_features, axis=-1, keepdims=True) + 1e-6)
        return vote_xyz, vote_features, net[..., -1]

    def get_config(self):
        cfg = super().get_config()
        cfg.update(hidden=self.hidden, normalize_features=self.normalize_features)
        return cfg


@keras.saving.register_keras_serializable(package="wspct3d")
class VoteAggregation(keras.layers.Layer):
    """Cluster the votes: FPS on vote xyz into K centres, ball-query grouping of the votes
    within `radius`, shared MLP, max-pool (VoteNet's proposal-module set abstraction).

    Args:
        num_clusters: K.
        radius: grouping radius (m).
        nsample: votes per cluster.
        mlp: shared MLP widths (VoteNet: [128, 128, 128]).
        chunk_size: ball-query chunk.

    Call:
        vote_xyz [B, M, 3]; vote_features [B, M, C]; valid [B, M] 0/1.

    Returns:
        cluster_xyz [B, K, 3], cluster_features [B, K, mlp[-1]], cluster_valid [B, K].
    """

    def __init__(self, num_clusters: int, radius: float, nsample: int, mlp=(128, 128, 128),
                 chunk_size: int = point_ops.DEFAULT_CHUNK, **kwargs):
        super().__init__(**kwargs)
        self.num_clusters, self.radius, self.nsample = int(num_clusters), float(radius), int(nsample)
        self.mlp = [int(u) for u in mlp]
        self.chunk_size = int(chunk_size)
        self.shared_mlp = SharedMLP(self.mlp, name="mlp")

    def build(self, vote_xyz_shape, vote_features_shape, valid_shape):
        self.shared_mlp.build((None, None, None, 3 + int(vote_features_shape[-1])))
        self.built = True

    def call(self, vote_xyz, vote_features, valid, training=None):
        idx = point_ops.farthest_point_sample(vote_xyz, self.num_clusters, valid)  # [B, K]
        cluster_xyz = point_ops.gather_points(vote_xyz, idx)  # [B, K, 3]
        cluster_valid = point_ops.gather_points(valid[..., None], idx)[..., 0]  # [B, K]
        g, _ = point_ops.ball_query(vote_xyz, cluster_xyz, self.radius, self.nsample, valid,
                                    self.chunk_size)  # [B, K, S]
        rel = (point_ops.group_points(vote_xyz, g) - cluster_xyz[:, :, None, :]) / self.radius
        grouped = ops.concatenate([rel, point_ops.group_points(vote_features, g)], axis=-1)
        feats = ops.max(self.shared_mlp(grouped, training=training), axis=2)  # [B, K, C']
        return cluster_xyz, feats, cluster_valid

    def get_config(self):
        cfg = super().get_config()
        cfg.update(num_clusters=self.num_clusters, radius=self.radius, nsample=self.nsample,
                   mlp=self.mlp, chunk_size=self.chunk_size)
        return cfg


@keras.saving.register_keras_serializable(package="wspct3d")
class ProposalHead(keras.layers.Layer):
    """Per-cluster head: centre offset (3), objectness logit (1), rotation bin logits (n).

    Args:
        hidden: hidden MLP widths (VoteNet: [128, 128]).
        rotation_bins: n (16 bins over [-pi, pi), VS3D).

    Call:
        cluster_xyz [B, K, 3]; cluster_features [B, K, C].

    Returns:
        center [B, K, 3], objectness_logits [B, K], rotation_logits [B, K, n].
    """

    def __init__(self, hidden=(128, 128), rotation_bins: int = 16, **kwargs):
        super().__init__(**kwargs)
        self.hidden = [int(u) for u in hidden]
        self.rotation_bins = int(rotation_bins)
        self.mlp = SharedMLP(self.hidden + [3 + 1 + self.rotation_bins], final_activation=False,
                             name="mlp")

    def build(self, cluster_xyz_shape, cluster_features_shape):
        self.mlp.build((None, None, int(cluster_features_shape[-1])))
        self.built = True

    def call(self, cluster_xyz, cluster_features, training=None):
        net = self.mlp(cluster_features, training=training)  # [B, K, 4 + n]
        return cluster_xyz + net[..., :3], net[..., 3], net[..., 4:]

    def get_config(self):
        cfg = super().get_config()
        cfg.update(hidden=self.hidden, rotation_bins=self.rotation_bins)
        return cfg

"""Point-set ops in plain TensorFlow (no custom compiled ops): FPS, ball query,
grouping, 3-NN interpolation. Batched, `tf.function`-compatible."""

from wspct3d_tf.ops.point_ops import (ball_query, farthest_point_sample, gather_points,
                                      group_points, inverse_distance_weights, three_interpolate,
                                      three_nn)

__all__ = ["ball_query", "farthest_point_sample", "gather_points", "group_points",
           "inverse_distance_weights", "three_interpolate", "three_nn"]

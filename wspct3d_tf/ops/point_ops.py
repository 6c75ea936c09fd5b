"""PointNet++ point-set ops in plain TensorFlow: FPS, ball query, grouping, 3-NN interpolation.

No custom compiled ops (unlike the CUDA kernels of PointNet++ / VoteNet): everything is
`tf.while_loop`, `tf.map_fn`, `tf.math.top_k` and `tf.gather(..., batch_dims=1)`, so the
ops run on CPU, inside `tf.function` and in a saved Keras model, with static or dynamic
point counts. Every op is batched: points are [B, N, 3]. FPS's sequential loop runs as an
XLA cluster (`jit_compile`, part of every TensorFlow build, CPU and GPU).

Padding: a `mask` [B, N] (1 = valid point, 0 = padding) keeps padded points out of every
result: FPS never picks them while a valid point is unpicked, ball query never returns
them, 3-NN interpolation never reads them.

Memory (float32, B = batch, N = input points, S = queries, K = samples):
    farthest_point_sample: O(B N) (running min-distance [B, N] and one distance row).
    ball_query: O(B * chunk_size * N) for the distance block of one chunk of queries,
        about 3 live [B, chunk, N] float32/int32 tensors: 20,000 points x 256 queries is
        ~61 MB per frame; plus the [B, S, K] int32 result.
    three_nn: O(B * chunk_size * M) likewise (M known points).
    group_points / gather_points: the output size, [B, S, K, C] / [B, S, C].
"""

from __future__ import annotations

import tensorflow as tf

_BIG = 1e10  # "infinite" squared distance (m^2) for padded points
DEFAULT_CHUNK = 256  # queries per distance block; see the memory table above


def _valid_mask(xyz: tf.Tensor, mask) -> tf.Tensor:
    """[B, N] bool from an optional float/bool mask (None = all valid)."""
    if mask is None:
        return tf.ones(tf.shape(xyz)[:2], dtype=tf.bool)
    mask = tf.convert_to_tensor(mask)
    if mask.dtype != tf.bool:
        mask = mask > 0.5
    return mask


def farthest_point_sample(xyz, npoint: int, mask=None, jit: bool = True) -> tf.Tensor:
    """Farthest point sampling (PointNet++), starting from the first valid point.

    Each step picks the point with the largest squared distance to the set picked so far
    (ties: the lowest index, like `argmax`). Padded points are never picked; when fewer
    than `npoint` points are valid, already-picked valid points repeat.

    Args:
        xyz: [B, N, 3] float32 points.
        npoint: S, number of samples (a Python int).
        mask: optional [B, N] (bool or 0/1 float), 1 = valid.
        jit: run the sequential loop as one XLA cluster (the same indices, tested): in
            plain graph mode each of the S steps costs about 50 us of op dispatch, so the
            UVPM network's ~1000 FPS steps were 2/3 of its CPU forward (ours, issue 14).

    Returns:
        [B, S] int32 indices into N.
    """
    xyz = tf.convert_to_tensor(xyz, tf.float32)  # [B, N, 3]
    valid = _valid_mask(xyz, mask)  # [B, N]
    return (_fps_loop_xla if jit else _fps_loop)(xyz, valid, int(npoint))


def _fps_loop(xyz: tf.Tensor, valid: tf.Tensor, npoint: int) -> tf.Tensor:
    """The FPS loop of `farthest_point_sample` on [B, N, 3] points and their [B, N] bool mask."""
    start = tf.argmax(tf.cast(valid, tf.int32), axis=1, output_type=tf.int32)  # [B]
    # invalid points get -1 so argmax never prefers them over a valid one (distances >= 0)
    min_d = tf.where(valid, tf.fill(tf.shape(valid), _BIG), -tf.ones(tf.shape(valid)))  # [B, N]
    out = tf.TensorArray(tf.int32, size=npoint, element_shape=tf.TensorShape([None]))

    def body(i, cur, min_d, out):
        out = out.write(i, cur)
        p = tf.gather(xyz, cur[:, None], batch_dims=1)  # [B, 1, 3]
        d = tf.reduce_sum(tf.square(xyz - p), axis=-1)  # [B, N]
        min_d = tf.minimum(min_d, d)
        nxt = tf.argmax(min_d, axis=1, output_type=tf.int32)  # [B]
        return i + 1, nxt, min_d, out

    _, _, _, out = tf.while_loop(lambda i, *_: i < npoint, body, (tf.constant(0), start, min_d, out))
    return tf.transpose(out.stack())  # [B, S]


_fps_loop_xla = tf.function(_fps_loop, jit_compile=True)


def gather_points(values, idx) -> tf.Tensor:
    """values [B, N, C], idx [B, S] -> [B, S, C] (tf.gather with batch_dims=1)."""
    return tf.gather(values, idx, batch_dims=1)


def group_points(values, idx) -> tf.Tensor:
    """values [B, N, C], idx [B, S, K] -> [B, S, K, C]."""
    return tf.gather(values, idx, batch_dims=1)


def _chunked(queries: tf.Tensor, chunk_size: int, fn, out_dtypes):
    """Apply fn([B, chunk, 3]) -> tensors [B, chunk, ...] over chunks of queries [B, S, 3].

    With a static S the chunks are unrolled (cheaper to trace than a loop); with a
    dynamic S they run in `tf.map_fn`. Either way one chunk's distance block is live
    at a time per op.
    """
    static_s = queries.shape[1]
    if static_s is not None:
        parts: list = []
        for i in range(0, max(static_s, 1), chunk_size):
            # chain the chunks so graph mode runs them one after another (bounded memory)
            with tf.control_dependencies(parts[-1] if parts else []):
                parts.append(fn(queries[:, i:i + chunk_size]))
        return [tf.concat([p[j] for p in parts], axis=1) for j in range(len(out_dtypes))]
    s = tf.shape(queries)[1]
    nc = (s + chunk_size - 1) // chunk_size
    padded = tf.pad(queries, [[0, 0], [0, nc * chunk_size - s], [0, 0]])  # [B, nc*chunk, 3]
    b = tf.shape(queries)[0]
    chunks = tf.transpose(tf.reshape(padded, [b, nc, chunk_size, 3]), [1, 0, 2, 3])  # [nc, B, chunk, 3]
    outs = tf.map_fn(fn, chunks, fn_output_signature=out_dtypes)  # each [nc, B, chunk, ...]
    result = []
    for o in outs:
        o = tf.experimental.numpy.moveaxis(o, 0, 1)  # [B, nc, chunk, ...]
        shp = tf.concat([[b, nc * chunk_size], tf.shape(o)[3:]], 0)
        result.append(tf.reshape(o, shp)[:, :s])
    return result


def _sq_dist(q: tf.Tensor, xyz: tf.Tensor) -> tf.Tensor:
    """q [B, s, 3], xyz [B, N, 3] -> [B, s, N] squared distances by per-axis differences
    (no |a|^2 + |b|^2 - 2ab cancellation, so radius tests are exact to float32)."""
    d2 = tf.square(q[:, :, None, 0] - xyz[:, None, :, 0])
    d2 += tf.square(q[:, :, None, 1] - xyz[:, None, :, 1])
    d2 += tf.square(q[:, :, None, 2] - xyz[:, None, :, 2])
    return d2


def ball_query(xyz, new_xyz, radius: float, nsample: int, mask=None,
               chunk_size: int = DEFAULT_CHUNK) -> tuple[tf.Tensor, tf.Tensor]:
    """Ball query (PointNet++ `query_ball_point`): the first `nsample` points, in index
    order, with squared distance < radius^2 from each query; slots left over repeat the
    first point found (PointNet++'s padding), or index 0 when none is found.

    Args:
        xyz: [B, N, 3] float32 points.
        new_xyz: [B, S, 3] float32 query centres.
        radius: ball radius (m).
        nsample: K, samples per ball.
        mask: optional [B, N] validity of `xyz`; padded points are never returned.
        chunk_size: queries per distance block (memory ~3 x B x chunk x N x 4 bytes).

    Returns:
        idx: [B, S, K] int32 indices into N.
        count: [B, S] int32 number of points found (capped at K).
    """
    xyz = tf.convert_to_tensor(xyz, tf.float32)
    new_xyz = tf.convert_to_tensor(new_xyz, tf.float32)
    valid = _valid_mask(xyz, mask)  # [B, N]
    n = tf.shape(xyz)[1]
    r2 = tf.constant(radius * radius, tf.float32)

    def one(q):  # q [B, chunk, 3]
        d2 = _sq_dist(q, xyz)  # [B, chunk, N]
        inside = (d2 < r2) & valid[:, None, :]
        key = tf.where(inside, tf.range(n, dtype=tf.int32)[None, None, :], n)  # [B, chunk, N]
        # pad with "not found" so top_k works when N < K
        key = tf.concat([key, tf.fill(tf.concat([tf.shape(key)[:2], [nsample]], 0), n)], axis=-1)
        smallest = -tf.math.top_k(-key, k=nsample, sorted=True).values  # [B, chunk, K] ascending
        found = smallest < n
        first = tf.where(found[..., :1], smallest[..., :1], 0)  # [B, chunk, 1]
        idx = tf.where(found, smallest, first)
        return idx, tf.reduce_sum(tf.cast(found, tf.int32), axis=-1)

    idx, count = _chunked(new_xyz, chunk_size, one,
                          (tf.TensorSpec(None, tf.int32), tf.TensorSpec(None, tf.int32)))
    return idx, count


def three_nn(unknown, known, known_mask=None,
             chunk_size: int = DEFAULT_CHUNK) -> tuple[tf.Tensor, tf.Tensor]:
    """The 3 nearest known points of each unknown point.

    Args:
        unknown: [B, n, 3] query points.
        known: [B, m, 3] points with features.
        known_mask: optional [B, m] validity of `known`; padded points are never neighbours.
        chunk_size: queries per distance block (memory ~3 x B x chunk x m x 4 bytes).

    Returns:
        dist2: [B, n, 3] squared distances, ascending (1e10 where fewer than 3 valid).
        idx: [B, n, 3] int32 indices into m.
    """
    unknown = tf.convert_to_tensor(unknown, tf.float32)
    known = tf.convert_to_tensor(known, tf.float32)
    valid = _valid_mask(known, known_mask)  # [B, m]

    def one(q):  # [B, chunk, 3]
        d2 = tf.where(valid[:, None, :], _sq_dist(q, known), _BIG)  # [B, chunk, m]
        d2 = tf.concat([d2, tf.fill(tf.concat([tf.shape(d2)[:2], [3]], 0), 2 * _BIG)], axis=-1)
        top = tf.math.top_k(-d2, k=3, sorted=True)
        m = tf.shape(known)[1]
        return -top.values, tf.minimum(top.indices, m - 1)

    dist2, idx = _chunked(unknown, chunk_size, one,
                          (tf.TensorSpec(None, tf.float32), tf.TensorSpec(None, tf.int32)))
    return dist2, idx


def inverse_distance_weights(dist2) -> tf.Tensor:
    """[B, n, 3] squared distances -> [B, n, 3] weights 1/d^2, normalised to sum 1
    (PointNet++ eq. 2 with p = 2, as its TF code: `1 / max(dist, 1e-10)`)."""
    inv = 1.0 / tf.maximum(dist2, 1e-10)
    return inv / tf.reduce_sum(inv, axis=-1, keepdims=True)


def three_interpolate(features, idx, weight) -> tf.Tensor:
    """features [B, m, C], idx [B, n, 3], weight [B, n, 3] -> [B, n, C] weighted sum."""
    grouped = tf.gather(features, idx, batch_dims=1)  # [B, n, 3, C]
    return tf.reduce_sum(grouped * weight[..., None], axis=2)

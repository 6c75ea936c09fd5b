"""Fast input pipelines for the student's distillation (`performance.train_cache`).

`pipeline.make_train_dataset` ("files") reads each frame's npz files through a Python
`numpy_function` on every visit: Python-bound, one frame at a time under the GIL.
The two pipelines here feed the same batches (same fields, shapes and seeded frame
shuffle) without Python in the loop:

* "memory": every frame's example (`pipeline.frame_example`) is loaded once and held as
  stacked arrays; `tf.data` slices, shuffles, batches and prefetches them.
* "tfrecord": the examples are written once to TFRecord shards (format below) and
  streamed with parallel shard reads, for training sets larger than memory.

TFRecord cache format (version 1), folder `CACHE/train_tfrecord_{module}/`::

    format.json                  {"version": 1, "fields": {name: [shape...]}, "dtype": "float32",
                                  "frames": [...ids, in shard order], "shards": [...file names],
                                  "fingerprint": "..."}   (written last: its presence marks a
                                  complete cache; a different fingerprint rebuilds it)
    shard-00000-of-00004.tfrecord  ...

Each record is one frame, a `tf.train.Example` with one `bytes_list` feature per field
of `pipeline.example_signature`: the field's float32 values, little-endian, C order, of
exactly the shape in `format.json` (anchor fields padded to `distill.max_anchors`
with `valid` = 0). Frames are assigned to shards round-robin. The fingerprint hashes
the field shapes and the frame ids with their source files' sizes and modification
times, so re-running `prepare_data` or changing `max_anchors` invalidates the cache.

Every tensor has a fully defined shape (checked: `check_fixed_shapes`), so the train
step is traced once.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import tensorflow as tf

from wspct3d_tf.config import Config
from wspct3d_tf.errors import MissingDataError

FORMAT_VERSION = 1
FORMAT_FILE = "format.json"


def tfrecord_dir(cache: str | Path, module: str) -> Path:
    return Path(cache) / f"train_tfrecord_{module}"


def check_fixed_shapes(ds: tf.data.Dataset) -> tf.data.Dataset:
    """Raise ValueError unless every component of `ds` has a fully defined shape (no retracing)."""
    bad = {k: s.shape for k, s in ds.element_spec.items() if not s.shape.is_fully_defined()}
    if bad:
        raise ValueError(f"train batches must have fixed shapes (the train step would retrace): {bad}")
    return ds


def _batch_and_prefetch(ds: tf.data.Dataset, n_frames: int, cfg: Config, repeat: bool) -> tf.data.Dataset:
    """Seeded frame shuffle, repeat, batch (drop remainder), prefetch: what "files" does too."""
    if repeat:
        ds = ds.repeat()
    ds = ds.shuffle(min(cfg.distill.shuffle_buffer, n_frames) or 1, seed=cfg.seed, reshuffle_each_iteration=True)
    ds = ds.batch(cfg.distill.batch_frames, drop_remainder=True)
    ds = ds.prefetch(cfg.performance.prefetch_batches)
    options = tf.data.Options()
    options.experimental_distribute.auto_shard_policy = tf.data.experimental.AutoShardPolicy.DATA
    return check_fixed_shapes(ds.with_options(options))


# --------------------------------------------------------------------------- memory

def stack_examples(examples, signature: dict) -> dict:
    """list of per-frame dicts -> dict of [F, ...] float32 arrays (shapes checked against the signature)."""
    out = {}
    for k, spec in signature.items():
        arrs = [np.asarray(ex[k], np.float32) for ex in examples]
        for a in arrs:
            if tuple(a.shape) != tuple(spec.shape):
                raise ValueError(f"field {k}: shape {a.shape} != {tuple(spec.shape)}")
        out[k] = np.stack(arrs) if arrs else np.zeros((0,) + tuple(spec.shape), np.float32)
    return out


def memory_dataset(arrays: dict, cfg: Config, repeat: bool = True) -> tf.data.Dataset:
    """Batches sliced from in-memory stacked examples (`stack_examples`)."""
    n = len(next(iter(arrays.values())))
    if n == 0:
        raise MissingDataError("no training frames to hold in memory")
    ds = tf.data.Dataset.from_tensor_slices(arrays)
    return _batch_and_prefetch(ds, n, cfg, repeat)


# --------------------------------------------------------------------------- tfrecord

def _serialize(ex: dict, keys) -> bytes:
    feats = {k: tf.train.Feature(bytes_list=tf.train.BytesList(
        value=[np.ascontiguousarray(ex[k], dtype="<f4").tobytes()])) for k in keys}
    return tf.train.Example(features=tf.train.Features(feature=feats)).SerializeToString()


def write_tfrecord_cache(examples, frame_ids, signature: dict, out_dir: str | Path, shards: int = 4,
                         fingerprint: str = "") -> Path:
    """Write per-frame examples (iterable, in `frame_ids` order) as TFRecord shards + format.json.

    Written into a temporary sibling folder and renamed at the end, so an interrupted
    write leaves no half cache behind (the next run writes it again).
    """
    out = Path(out_dir)
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    frame_ids = list(frame_ids)
    shards = max(1, min(int(shards), len(frame_ids) or 1))
    names = [f"shard-{i:05d}-of-{shards:05d}.tfrecord" for i in range(shards)]
    writers = [tf.io.TFRecordWriter(str(tmp / n)) for n in names]
    keys = list(signature)
    order = [[] for _ in range(shards)]
    count = 0
    try:
        for i, (fid, ex) in enumerate(zip(frame_ids, examples)):
            for k in keys:
                if tuple(np.shape(ex[k])) != tuple(signature[k].shape):
                    raise ValueError(f"frame {fid}: field {k} shape {np.shape(ex[k])} != "
                                     f"{tuple(signature[k].shape)}")
            writers[i % shards].write(_serialize(ex, keys))
            order[i % shards].append(fid)
            count += 1
    finally:
        for w in writers:
            w.close()
    if count != len(frame_ids):
        raise ValueError(f"got {count} examples for {len(frame_ids)} frame ids")
    meta = {"version": FORMAT_VERSION, "dtype": "float32", "byte_order": "little",
            "fields": {k: list(signature[k].shape) for k in keys}, "frames": [f for o in order for f in o],
            "shards": names, "fingerprint": fingerprint}
    (tmp / FORMAT_FILE).write_text(json.dumps(meta, indent=1))
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return out


def read_format(out_dir: str | Path) -> dict | None:
    """format.json of a complete cache, or None."""
    p = Path(out_dir) / FORMAT_FILE
    if not p.is_file():
        return None
    try:
        meta = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return meta if meta.get("version") == FORMAT_VERSION else None


def tfrecord_dataset(out_dir: str | Path, cfg: Config, repeat: bool = True) -> tf.data.Dataset:
    """Stream batches from a TFRecord cache: parallel shard reads, vectorised parsing."""
    out = Path(out_dir)
    meta = read_format(out)
    if meta is None:
        raise MissingDataError(f"no complete TFRecord train cache in {out} ({FORMAT_FILE} missing or old)")
    fields = {k: tuple(v) for k, v in meta["fields"].items()}
    files = [str(out / n) for n in meta["shards"]]
    par = cfg.performance.read_parallelism
    ds = tf.data.Dataset.from_tensor_slices(files)
    if repeat:
        ds = ds.repeat()
    # Shards interleaved record by record; shuffled below by frame as "files" does.
    ds = ds.interleave(tf.data.TFRecordDataset, cycle_length=min(par, len(files)),
                       num_parallel_calls=min(par, len(files)), deterministic=True)
    spec = {k: tf.io.FixedLenFeature([], tf.string) for k in fields}

    def parse(serialized):  # [F] records -> dict of [F, ...]
        raw = tf.io.parse_example(serialized, spec)
        return {k: tf.reshape(tf.io.decode_raw(raw[k], tf.float32, little_endian=True), (-1,) + fields[k])
                for k in fields}

    n = len(meta["frames"])
    ds = ds.shuffle(min(cfg.distill.shuffle_buffer, n) or 1, seed=cfg.seed, reshuffle_each_iteration=True)
    ds = ds.batch(cfg.distill.batch_frames, drop_remainder=True)
    ds = ds.map(parse, num_parallel_calls=par, deterministic=True)
    ds = ds.map(lambda b: {k: tf.ensure_shape(v, (cfg.distill.batch_frames,) + fields[k]) for k, v in b.items()})
    ds = ds.prefetch(cfg.performance.prefetch_batches)
    options = tf.data.Options()
    options.experimental_distribute.auto_shard_policy = tf.data.experimental.AutoShardPolicy.DATA
    return check_fixed_shapes(ds.with_options(options))


# --------------------------------------------------------------------------- from the prepared cache

def _fingerprint(ids: list[str], cache: Path, cfg: Config, module: str, signature: dict) -> str:
    from wspct3d_tf.training.pipeline import (proposals_path, teacher_targets_path, train_anchors_path,
                                              uses_all_anchors, xyz_map_path)

    h = hashlib.sha256()
    h.update(json.dumps({k: list(v.shape) for k, v in signature.items()}, sort_keys=True).encode())
    h.update(json.dumps([module, cfg.distill.max_anchors, cfg.upm.train_score_threshold,
                         cfg.distill.train_anchors]).encode())
    all_anchors = uses_all_anchors(cfg, module)
    for fid in ids:
        anchors = train_anchors_path(cache, fid) if all_anchors else proposals_path(cache, module, "train", fid)
        for p in (xyz_map_path(cache, fid), anchors, teacher_targets_path(cache, module, fid)):
            st = p.stat()
            h.update(f"{fid}:{p.name}:{st.st_size}:{st.st_mtime_ns};".encode())
    return h.hexdigest()[:16]


def make_cached_train_dataset(cfg: Config, dataset, cache: str | Path, module: str | None = None,
                              repeat: bool = True, shards: int = 4) -> tf.data.Dataset:
    """The train batches from the prepared cache, by `cfg.performance.train_cache`.

    "files" and the online teacher mode use `pipeline.make_train_dataset`; "memory"
    loads every frame once; "tfrecord" writes `train_tfrecord_{module}/` when missing
    or stale and streams it. Same fields, shapes and frame shuffle seed in every mode.
    """
    from wspct3d_tf.training.pipeline import (check_train_cache, example_signature, frame_example,
                                              make_train_dataset, train_frame_ids)

    cache = Path(cache)
    module = module or cfg.student.proposals
    mode = cfg.performance.train_cache
    if mode == "files" or cfg.distill.teacher_mode != "cached":
        return make_train_dataset(cfg, dataset, cache, module, repeat=repeat)
    if len(dataset) == 0:
        raise MissingDataError(f"no training frames in {dataset.root}")
    check_train_cache(dataset, cache, cfg, module, "cached")
    sig = example_signature(cfg, "cached")
    ids = train_frame_ids(dataset, cache, cfg, module)  # as the "files" pipeline: frames with anchors
    examples = (frame_example(dataset, cache, fid, cfg, module, "cached") for fid in ids)
    if mode == "memory":
        return memory_dataset(stack_examples(list(examples), sig), cfg, repeat)
    out = tfrecord_dir(cache, module)
    fp = _fingerprint(ids, cache, cfg, module, sig)
    meta = read_format(out)
    if meta is None or meta.get("fingerprint") != fp:
        write_tfrecord_cache(examples, ids, sig, out, shards=shards, fingerprint=fp)
    return tfrecord_dataset(out, cfg, repeat)

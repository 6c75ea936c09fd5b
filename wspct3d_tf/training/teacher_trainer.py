"""Train the image teacher with `model.fit` (DESIGN.md section 5).

Losses (VS3D's teacher trainer, in Keras form):
- class: categorical cross-entropy (background / car), weight 0.5 (VS3D);
- full: categorical cross-entropy (partial / whole), weight 1;
- viewpoint (`teacher.viewpoint_loss`): "categorical" (ours, the default): the categorical
  cross-entropy against the Gaussian soft bin target, averaged over the batch; background rows
  of the target are all zero, so background crops add nothing. "vs3d": VS3D's element-wise
  binary cross-entropy averaged over the bins and over the car rows (`VS3DViewpointLoss`).

Run folder OUT::

    OUT/train_args.json    resolved arguments + TeacherConfig (what this run ran)
    OUT/best.keras         best validation loss so far (atomic writes)
    OUT/last.keras         end of the latest epoch (atomic writes)
    OUT/backup/            BackupAndRestore (callbacks.ResumableBackup): a killed run resumes from its last epoch
    OUT/logs/              TensorBoard (when the tensorboard package is installed)
    OUT/history.csv        one row per epoch (appended across resumes)
    OUT/teacher.keras      the final teacher (the best-validation weights)
    OUT/metrics.json       held-out accuracy / viewpoint error, train time
"""

from __future__ import annotations

import importlib.util
import dataclasses
import time
import warnings
from pathlib import Path

import keras
import numpy as np

from wspct3d_tf.config import TeacherConfig
from wspct3d_tf.data.crops import (CropAugment, CropIndex, load_crop_index, make_crop_dataset,
                                   split_crop_index)
from wspct3d_tf.models.teacher import MaskedAngularError, atomic_save_model, build_teacher, load_teacher
from wspct3d_tf.training.callbacks import ResumableBackup
from wspct3d_tf.training.losses import VS3DViewpointLoss
from wspct3d_tf.training.strategy import make_strategy
from wspct3d_tf.utils.io import atomic_write_bytes, atomic_write_json


class AtomicModelCheckpoint(keras.callbacks.Callback):
    """Save the model as `.keras` at each epoch end (or only on improvement), atomically.

    Keras' ModelCheckpoint writes in place; a crash mid-write would leave a broken file.
    Here the model goes to a temporary `.keras` in the same folder, then `os.replace`.

    Args:
        filepath: destination `.keras`.
        monitor: log key compared when `save_best_only`.
        save_best_only: only save when `monitor` decreases.
    """

    def __init__(self, filepath: str | Path, monitor: str = "val_loss", save_best_only: bool = False):
        super().__init__()
        self.filepath = Path(filepath)
        self.monitor = monitor
        self.save_best_only = save_best_only
        self.best = np.inf

    def on_epoch_end(self, epoch, logs=None):
        logs = logs or {}
        if self.save_best_only:
            value = logs.get(self.monitor)
            if value is None or not value < self.best:
                return
            self.best = float(value)
        atomic_save_model(self.model, self.filepath)


def tensorboard_available() -> bool:
    """Keras' TensorBoard callback needs the `tensorboard` package (not a hard dependency)."""
    return importlib.util.find_spec("tensorboard") is not None


def compile_teacher(model: keras.Model, cfg: TeacherConfig) -> keras.Model:
    """Adam + the three cross-entropies (see module docstring); accuracy on class_prob."""
    cce = keras.losses.CategoricalCrossentropy
    model.compile(
        optimizer=keras.optimizers.Adam(cfg.learning_rate),
        loss={"class_prob": cce(), "full_prob": cce(),
              "viewpoint_prob": VS3DViewpointLoss() if cfg.viewpoint_loss == "vs3d" else cce()},
        loss_weights={"class_prob": cfg.class_loss_weight, "full_prob": cfg.full_loss_weight,
                      "viewpoint_prob": cfg.viewpoint_loss_weight},
        metrics={"class_prob": [keras.metrics.CategoricalAccuracy(name="acc")],
                 "viewpoint": [MaskedAngularError()]},
    )
    return model


def evaluate_teacher(model: keras.Model, index: CropIndex, batch_size: int = 64) -> dict:
    """Held-out numbers: car-vs-background accuracy and viewpoint error on car crops.

    Returns:
        {"n": crops, "class_accuracy": float, "full_accuracy": float (car crops),
         "viewpoint_median_error_deg", "viewpoint_mean_error_deg": over all car crops,
         "viewpoint_median_error_deg_whole": over whole-car crops (full = 1),
         "score_auc": ROC AUC of the teacher score, whole cars vs everything else}
    """
    crop = int(model.input_shape[1])
    ds = make_crop_dataset(index, batch_size, training=False, crop_size=crop, cache=False)
    outs = {"class_prob": [], "full_prob": [], "viewpoint": []}
    for images, _ in ds:
        o = model(images, training=False)
        for k in outs:
            outs[k].append(keras.ops.convert_to_numpy(o[k]))
    o = {k: np.concatenate(v) for k, v in outs.items()}
    pred_cls = o["class_prob"].argmax(1)
    car = index.cls == 1
    whole = car & (index.full == 1)
    err = np.abs(np.angle(np.exp(1j * (o["viewpoint"] - np.nan_to_num(index.azimuth)))))  # [N]

    def deg(fn, mask):
        return float(np.degrees(fn(err[mask]))) if mask.any() else float("nan")

    full_acc = float((o["full_prob"][car].argmax(1) == index.full[car]).mean()) if car.any() else float("nan")
    return {"n": int(len(index)), "class_accuracy": float((pred_cls == index.cls).mean()),
            "full_accuracy": full_acc,
            "viewpoint_median_error_deg": deg(np.median, car),
            "viewpoint_mean_error_deg": deg(np.mean, car),
            "viewpoint_median_error_deg_whole": deg(np.median, whole),
            "score_auc": _auc(np.minimum(o["class_prob"][:, 1], o["full_prob"][:, 1]), whole)}


def _auc(score: np.ndarray, positive: np.ndarray) -> float:
    """ROC AUC by the rank statistic (ties averaged); NaN with one class only."""
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(score, kind="mergesort")
    ranks = np.empty(len(score))
    ranks[order] = np.arange(1, len(score) + 1)
    _, inv, counts = np.unique(score, return_inverse=True, return_counts=True)
    sums = np.bincount(inv, weights=ranks)
    ranks = (sums / counts)[inv]  # average rank of tied scores
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def _as_index(crops) -> CropIndex:
    return crops if isinstance(crops, CropIndex) else load_crop_index(crops)


def check_crop_images(index: CropIndex) -> None:
    """Decode every crop image once before training: a corrupt one would otherwise stop `fit`
    mid-epoch with a TensorFlow traceback that does not name the file.

    Raises:
        ImageFormatError: naming the first undecodable file (and how many are bad).
    """
    from wspct3d_tf.data.kitti import read_image
    from wspct3d_tf.errors import ImageFormatError

    bad = []
    for path in dict.fromkeys(index.paths):
        try:
            read_image(path)
        except ImageFormatError:
            bad.append(path)
    if bad:
        more = f" ({len(bad)} bad crop images in all; first shown)" if len(bad) > 1 else ""
        raise ImageFormatError(bad[0], f"cannot decode crop image{more}")


def train_teacher(cfg: TeacherConfig, crops, out: str | Path, val_crops=None,
                  strategy: str = "default", seed: int = 0, callbacks: list | None = None,
                  verbose: int = 2) -> dict:
    """Train a teacher on a crop folder with `model.fit`; resumable from OUT/backup.

    Both crop folders are validated before anything is built (bad CSV or missing
    files fail fast with a typed error).

    Args:
        cfg: TeacherConfig (architecture, crop size, optimiser, epochs, augmentation).
        crops: training crop folder (or a CropIndex).
        out: run folder (see module docstring).
        val_crops: validation crop folder / CropIndex; None = hold out
            `cfg.val_fraction` of `crops` (seeded).
        strategy: "default" | "mirrored" | "multiworker" (`make_strategy`).
        seed: seeds weights, shuffling, augmentation and the split.
        callbacks: extra Keras callbacks (run after the built-in ones).
        verbose: `model.fit` verbosity.

    Returns:
        {"model": the final keras.Model, "history": {metric: [values]}, "epochs": [epoch
         numbers run in this call], "metrics": held-out metrics, "train_seconds": float}
    """
    out = Path(out)
    index = _as_index(crops)
    if val_crops is not None:
        train_idx, val_idx = index, _as_index(val_crops)
    else:
        train_idx, val_idx = split_crop_index(index, cfg.val_fraction, seed)
    for idx in (train_idx, val_idx):
        check_crop_images(idx)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "train_args.json", {
        "teacher": dataclasses.asdict(cfg), "crops": str(index.folder),
        "val_crops": None if val_crops is None else str(val_idx.folder), "strategy": strategy,
        "seed": seed, "num_train": len(train_idx), "num_val": len(val_idx)})

    keras.utils.set_random_seed(seed)
    aug = CropAugment(cfg.flip_prob, cfg.brightness_delta, cfg.scale_jitter)
    common = dict(crop_size=cfg.crop_size, viewpoint_bins=cfg.viewpoint_bins,
                  viewpoint_variance=cfg.viewpoint_variance)
    train_ds = make_crop_dataset(train_idx, cfg.batch_size, True, seed, augment=aug, **common)
    val_ds = make_crop_dataset(val_idx, cfg.batch_size, False, seed, **common)

    dist = make_strategy(strategy)
    with dist.scope():
        model = build_teacher(cfg.architecture, cfg.crop_size, cfg.viewpoint_bins,
                              cfg.imagenet_weights or None, cfg.dropout)
        compile_teacher(model, cfg)

    epochs_run: list[int] = []
    record = keras.callbacks.LambdaCallback(on_epoch_end=lambda epoch, logs: epochs_run.append(int(epoch)))
    cbs = [
        ResumableBackup(out / "backup", log_file=out / "history.csv"),  # falls back on a damaged backup
        AtomicModelCheckpoint(out / "best.keras", monitor="val_loss", save_best_only=True),
        AtomicModelCheckpoint(out / "last.keras"),
        keras.callbacks.CSVLogger(str(out / "history.csv"), append=True),
        keras.callbacks.EarlyStopping(monitor="val_loss", patience=cfg.early_stopping_patience),
        record,
    ]
    if tensorboard_available():
        cbs.insert(3, keras.callbacks.TensorBoard(str(out / "logs"), write_graph=False))
    else:
        warnings.warn("tensorboard is not installed: no TensorBoard logs in "
                      f"{out / 'logs'} (pip install tensorboard); history.csv has the same numbers")
    cbs += list(callbacks or [])
    t0 = time.perf_counter()
    hist = model.fit(train_ds, validation_data=val_ds, epochs=cfg.epochs, callbacks=cbs,
                     shuffle=False, verbose=verbose)  # the dataset shuffles itself (seeded)
    train_s = time.perf_counter() - t0

    # Final teacher = best validation weights (best.keras), else the current weights.
    final = out / "teacher.keras"
    if (out / "best.keras").is_file():
        atomic_write_bytes(final, (out / "best.keras").read_bytes())
        model = load_teacher(final)
    else:
        atomic_save_model(model, final)
    metrics = evaluate_teacher(model, val_idx, cfg.batch_size)
    metrics["train_seconds"] = train_s
    metrics["epochs_run"] = epochs_run
    atomic_write_json(out / "metrics.json", metrics)
    return {"model": model, "history": dict(hist.history), "epochs": epochs_run, "metrics": metrics,
            "train_seconds": train_s}


def benchmark_teacher(architecture: str = "vgg16", crop_size: int = 64, batch_size: int = 128,
                      repeats: int = 3, train_steps: int = 3, seed: int = 0) -> dict:
    """Teacher speed on random crops: inference (per frame's proposals) and training.

    Inference: `model(x, training=False)` under `tf.function` on `batch_size` crops
    (VS3D keeps at most 128 proposals per frame), 1 warm-up + `repeats` timed.
    Training: `train_steps` timed `train_on_batch` steps after one warm-up step
    (`tools/benchmark.py --stages teacher_train`).

    Returns:
        {"architecture", "crop_size", "batch_size", "params", "infer_ms_per_batch",
         "infer_crops_per_s", "train_crops_per_s", "train_step_ms": [ms of each timed step]}
    """
    import tensorflow as tf

    from wspct3d_tf.models.teacher import soft_bin_target_tf

    keras.utils.set_random_seed(seed)
    rng = np.random.default_rng(seed)
    cfg = TeacherConfig(architecture=architecture, crop_size=crop_size)
    model = compile_teacher(build_teacher(architecture, crop_size), cfg)
    x = rng.uniform(0, 255, (batch_size, crop_size, crop_size, 3)).astype(np.float32)
    az = rng.uniform(-np.pi, np.pi, batch_size).astype(np.float32)
    y = {"class_prob": np.eye(2, dtype=np.float32)[rng.integers(0, 2, batch_size)],
         "full_prob": np.eye(2, dtype=np.float32)[rng.integers(0, 2, batch_size)],
         "viewpoint_prob": soft_bin_target_tf(az, cfg.viewpoint_bins, cfg.viewpoint_variance).numpy(),
         "viewpoint": az}
    infer = tf.function(lambda t: model(t, training=False))
    infer(x)
    t0 = time.perf_counter()
    for _ in range(repeats):
        keras.ops.convert_to_numpy(infer(x)["viewpoint"])
    infer_s = (time.perf_counter() - t0) / repeats
    model.train_on_batch(x, y)
    steps_s = []
    for _ in range(train_steps):
        t0 = time.perf_counter()
        model.train_on_batch(x, y)
        steps_s.append(time.perf_counter() - t0)
    train_s = float(np.mean(steps_s))
    return {"architecture": architecture, "crop_size": crop_size, "batch_size": batch_size,
            "params": int(model.count_params()), "infer_ms_per_batch": 1000 * infer_s,
            "infer_crops_per_s": batch_size / infer_s, "train_crops_per_s": batch_size / train_s,
            "train_step_ms": [1000 * t for t in steps_s]}

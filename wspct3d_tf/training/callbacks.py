"""Keras callbacks of the student's training: atomic checkpoints, val AP, progress lines."""

from __future__ import annotations

import logging
import os
import sys
import time
from pathlib import Path

import keras

from wspct3d_tf.utils.io import atomic_link, atomic_path

log = logging.getLogger(__name__)


class AtomicModelCheckpoint(keras.callbacks.Callback):
    """Weights (student + optimizer state) after every epoch, written atomically.

    Files: `DIR/epoch_{NNNN}.weights.h5`, written to a temporary file in DIR and renamed, so a
    crash never leaves a half-written checkpoint (Keras' ModelCheckpoint writes in place, hence
    this small subclass of Callback), and `DIR/last.weights.h5`, a hard link to the newest epoch
    file (`utils.io.atomic_link`: the demo's 308 MB are written once an epoch, not twice).

    Args:
        directory: checkpoint folder.
        keep: how many epoch files to keep (oldest removed; 0 = all).
    """

    def __init__(self, directory: str | Path, keep: int = 3):
        super().__init__()
        self.directory = Path(directory)
        self.keep = int(keep)

    def _save(self, path: Path) -> None:
        with atomic_path(path) as tmp:
            self.model.save_weights(tmp, overwrite=True)

    def on_epoch_end(self, epoch, logs=None):
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.directory / f"epoch_{epoch + 1:04d}.weights.h5"
        self._save(path)
        atomic_link(path, self.directory / "last.weights.h5")
        if self.keep > 0:
            old = sorted(self.directory.glob("epoch_*.weights.h5"))[: -self.keep]
            for p in old:
                p.unlink(missing_ok=True)


class ResumableBackup(keras.callbacks.BackupAndRestore):
    """`BackupAndRestore(double_checkpoint=True)` that says what it restored.

    Keras keeps the previous backup beside the latest; a backup damaged while being
    written (Ctrl-C, full disk) falls back to that one. Keras does so silently and only
    for `OSError`; here any unreadable backup does, with a warning naming the file and the
    epoch recovered, and when nothing is usable a `CheckpointError` says what to delete.

    Args:
        backup_dir: the backup folder (RUN_DIR/backup).
        log_file: the run's CSV log; rows of epochs that will be re-run are dropped from
            it, so a resumed run does not duplicate them.

    Attributes:
        resumed_epoch: the epoch training resumed at (0 = fresh start).
        recovered: a sentence on what was recovered from a damaged backup, else None.
    """

    def __init__(self, backup_dir: str | Path, log_file: str | Path | None = None):
        super().__init__(str(backup_dir), double_checkpoint=True)
        self.log_file = Path(log_file) if log_file is not None else None
        self.resumed_epoch = 0
        self.recovered = None

    def on_train_begin(self, logs=None):
        from wspct3d_tf.errors import CheckpointError

        try:
            self._load_model()
        except Exception as e:  # h5py / json / shape errors: all mean "this backup is unusable"
            damaged = Path(self._weights_path)
            prev = Path(self._prev_weights_path)
            if not prev.is_file():
                raise CheckpointError(f"{damaged}: backup unreadable ({type(e).__name__}) and no earlier copy; "
                                      f"delete {self.backup_dir} to start the run over") from None
            os.replace(prev, damaged)
            prev_meta = Path(self._prev_training_metadata_path)
            if prev_meta.is_file():
                os.replace(prev_meta, self._training_metadata_path)
            try:
                self._load_model()
            except Exception as e2:
                raise CheckpointError(f"{damaged}: backup and its earlier copy unreadable "
                                      f"({type(e).__name__}, {type(e2).__name__}); delete {self.backup_dir} "
                                      "to start the run over") from None
            self.recovered = (f"{damaged} was damaged ({type(e).__name__}); recovered the previous backup: "
                              f"resuming after epoch {self.model._initial_epoch}")
            log.warning("%s", self.recovered)
        self.resumed_epoch = int(getattr(self.model, "_initial_epoch", 0) or 0)
        if self.resumed_epoch:
            log.info("resuming from %s after epoch %d", self.backup_dir, self.resumed_epoch)
            self._trim_log(self.resumed_epoch)

    def _trim_log(self, epoch: int) -> None:
        """Drop CSV rows of epochs >= `epoch` (0-based, Keras' CSVLogger numbering): they run again."""
        if self.log_file is None or not self.log_file.is_file():
            return
        lines = self.log_file.read_text().splitlines(keepends=True)
        keep = lines[:1] + [ln for ln in lines[1:] if not _csv_epoch(ln) >= epoch]
        if len(keep) != len(lines):
            from wspct3d_tf.utils.io import atomic_write_text

            atomic_write_text(self.log_file, "".join(keep))


def _csv_epoch(line: str) -> float:
    try:
        return float(line.split(",", 1)[0])
    except ValueError:
        return -1.0


class ProgressLogger(keras.callbacks.Callback):
    """One line per epoch (and every `every` steps): step, losses, learning rate, ETA."""

    def __init__(self, epochs: int, steps_per_epoch: int, every: int = 0, stream=None):
        super().__init__()
        self.epochs = epochs
        self.spe = steps_per_epoch
        self.every = every or max(1, steps_per_epoch // 4)
        self.stream = stream or sys.stderr
        self.start = None

    def on_train_begin(self, logs=None):
        self.start = time.perf_counter()
        self.first_step = int(self.model.optimizer.iterations.numpy())

    def _line(self, logs, prefix):
        step = int(self.model.optimizer.iterations.numpy())
        total = self.epochs * self.spe
        elapsed = time.perf_counter() - self.start
        done = max(step - self.first_step, 1)
        eta = elapsed / done * max(total - step, 0)
        vals = " ".join(f"{k}={float(v):.4g}" for k, v in (logs or {}).items()
                        if k in ("loss", "class_loss", "rotation_loss", "mask_loss", "direction_loss", "learning_rate")
                        or (k.startswith("val_ap_") and "_3d_" in k and k.endswith("moderate")))
        self.stream.write(f"{prefix} step {step}/{total} {vals} ({elapsed:.0f}s, eta {eta:.0f}s)\n")
        self.stream.flush()

    def on_train_batch_end(self, batch, logs=None):
        if (batch + 1) % self.every == 0 and batch + 1 < self.spe:
            self._line(logs, "train")

    def on_epoch_end(self, epoch, logs=None):
        self._line(logs, f"epoch {epoch + 1}/{self.epochs}")


def make_eval_callback(cfg, data_root: str | Path, cache_dir: str | Path, every_epochs: int = 1,
                       max_frames: int | None = None):
    """KITTI val AP every N epochs (evaluation.callback.KittiEvalCallback on the detector's output).

    Returns None (and logs why) when the val split is missing or has no labels. Log
    keys look like `val_ap_car_3d_r11_iou0.5_moderate`. Labels are read here only.
    """
    from wspct3d_tf.data.dataset import KittiDataset
    from wspct3d_tf.errors import MissingDataError
    from wspct3d_tf.evaluation.callback import KittiEvalCallback

    try:
        ds = KittiDataset(data_root, split=cfg.data.val_split)
    except MissingDataError as e:
        log.info("no val AP during training: %s", e)
        return None
    if not ds.has_labels:
        log.info("no val AP during training: %s has no label_2", ds.dir)
        return None
    ids = ds.frame_ids[:max_frames] if max_frames else ds.frame_ids
    holder = {}

    def annotations():
        from wspct3d_tf.inference.detector import Detector

        det = Detector(holder["callback"].model.student, cfg, cache_dir=cache_dir)
        dets = det.detect(ds, ids, show_progress=False)
        return [ds.labels(fid) for fid in ids], [dets[fid] for fid in ids]

    cb = KittiEvalCallback(annotations, every_n_epochs=max(1, int(every_epochs)), classes=cfg.eval.classes,
                           iou_thresholds=cfg.eval.iou_thresholds, metrics=cfg.eval.metrics,
                           kinds=("bbox", "bev", "3d"))
    holder["callback"] = cb
    return cb

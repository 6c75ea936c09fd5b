"""Keras callbacks of the student's training: atomic checkpoints, val AP, progress lines."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import keras

log = logging.getLogger(__name__)


class AtomicModelCheckpoint(keras.callbacks.Callback):
    """Weights (student + optimizer state) after every epoch, written atomically.

    Files: `DIR/epoch_{NNNN}.weights.h5` and `DIR/last.weights.h5`; each is written to a
    temporary file in DIR and renamed, so a crash never leaves a half-written checkpoint.
    (Keras' ModelCheckpoint writes in place, hence this small subclass of Callback.)

    Args:
        directory: checkpoint folder.
        keep: how many epoch files to keep (oldest removed; 0 = all).
    """

    def __init__(self, directory: str | Path, keep: int = 3):
        super().__init__()
        self.directory = Path(directory)
        self.keep = int(keep)

    def _save(self, path: Path) -> None:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".weights.h5", dir=path.parent)
        os.close(fd)
        try:
            self.model.save_weights(tmp, overwrite=True)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise

    def on_epoch_end(self, epoch, logs=None):
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.directory / f"epoch_{epoch + 1:04d}.weights.h5"
        self._save(path)
        self._save(self.directory / "last.weights.h5")
        if self.keep > 0:
            old = sorted(self.directory.glob("epoch_*.weights.h5"))[: -self.keep]
            for p in old:
                p.unlink(missing_ok=True)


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
                        if k in ("loss", "class_loss", "rotation_loss", "mask_loss", "learning_rate")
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

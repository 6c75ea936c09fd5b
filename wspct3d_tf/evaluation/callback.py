"""A Keras callback that evaluates KITTI AP on the validation split every N epochs."""

from __future__ import annotations

import logging
from typing import Callable, Iterable

import keras

from wspct3d_tf.evaluation.kitti_eval import evaluate_detailed
from wspct3d_tf.evaluation.report import flat_metrics

log = logging.getLogger(__name__)


class KittiEvalCallback(keras.callbacks.Callback):
    """Writes AP into `logs` (so CSVLogger / TensorBoard / checkpoint monitors see it).

    Args:
        annotations_fn: () -> (gt_annos, dt_annos), e.g. runs the detector on the val split.
        every_n_epochs: evaluate after epochs N, 2N, ... (and never otherwise).
        classes, iou_thresholds, metrics, kinds: as in `evaluate_detailed`.
        prefix: log key prefix; keys look like `val_ap_car_3d_r40_iou0.5_moderate`.
    """

    def __init__(self, annotations_fn: Callable[[], tuple[list, list]], every_n_epochs: int = 1,
                 classes: Iterable[str] = ("Car",), iou_thresholds: Iterable[float] = (0.3, 0.5),
                 metrics: Iterable[str] = ("R11", "R40"), kinds: Iterable[str] = ("bbox", "bev", "3d", "aos"),
                 prefix: str = "val_ap_"):
        super().__init__()
        if every_n_epochs < 1:
            raise ValueError(f"every_n_epochs must be >= 1, got {every_n_epochs}")
        self.annotations_fn = annotations_fn
        self.every_n_epochs = int(every_n_epochs)
        self.classes, self.iou_thresholds = list(classes), list(iou_thresholds)
        self.metrics, self.kinds = list(metrics), list(kinds)
        self.prefix = prefix
        self.last_result = None

    def on_epoch_end(self, epoch: int, logs: dict | None = None) -> None:
        if (epoch + 1) % self.every_n_epochs:
            return
        gts, dts = self.annotations_fn()
        self.last_result = evaluate_detailed(gts, dts, self.classes, self.iou_thresholds, self.metrics, self.kinds)
        values = flat_metrics(self.last_result, self.prefix)
        if logs is not None:
            logs.update(values)
        log.info("epoch %d: %s", epoch + 1, ", ".join(f"{k}={v:.2f}" for k, v in values.items()))

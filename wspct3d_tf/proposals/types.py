"""`Proposals`: the one structure both proposal modules (UPM, UVPM) return.

Teacher and student need not know which module made them: the teacher crops
`image_boxes` from the camera image, the student crops `map_boxes` from the XYZ map.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np


@dataclasses.dataclass
class Proposals:
    """Proposals of one frame (P of them).

    Attributes:
        boxes: [P, 7] float32 (x, y, z, h, w, l, ry) bottom centre, rectified camera
            frame (geometry.boxes.Box3D layout); size is the fixed car cube.
        score: [P] float32 density score of the anchor (UPM) or objectness (UVPM).
        density: [P] float32 normalised point-cloud density D_c in [0, 1].
        image_boxes: [P, 4] float32 x1, y1, x2, y2 pixels (clipped to the image).
        map_boxes: [P, 4] float32 normalised y1, x1, y2, x2 in the XYZ map
            (what `tf.image.crop_and_resize` takes).
        bottom_centers_velo: [P, 3] float32 bottom centre in the velodyne frame
            (the student subtracts it from its XYZ crop).
    """

    boxes: np.ndarray
    score: np.ndarray
    density: np.ndarray
    image_boxes: np.ndarray
    map_boxes: np.ndarray
    bottom_centers_velo: np.ndarray

    def __len__(self) -> int:
        return len(self.boxes)

    @classmethod
    def empty(cls) -> "Proposals":
        f = np.float32
        return cls(np.zeros((0, 7), f), np.zeros((0,), f), np.zeros((0,), f),
                   np.zeros((0, 4), f), np.zeros((0, 4), f), np.zeros((0, 3), f))

    def select(self, idx) -> "Proposals":
        return Proposals(**{f.name: getattr(self, f.name)[idx] for f in dataclasses.fields(self)})

    def save(self, path: str | Path) -> None:
        """Cache as `.npz` (atomic); load with `Proposals.load` (no pickle)."""
        from wspct3d_tf.utils.io import atomic_save_npz

        atomic_save_npz(path, **{f.name: getattr(self, f.name) for f in dataclasses.fields(self)})

    @classmethod
    def load(cls, path: str | Path) -> "Proposals":
        with np.load(path, allow_pickle=False) as z:
            return cls(**{f.name: z[f.name].astype(np.float32) for f in dataclasses.fields(cls)})

"""Shared fixtures. Real-data tests use `kitti_sample`, which skips (with the reason)
when ../shared/kitti_sample (or $KITTI_SAMPLE) is absent, so a fresh clone passes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

REPO = Path(__file__).resolve().parent.parent


def _find_kitti_sample() -> Path | None:
    env = os.environ.get("KITTI_SAMPLE")
    candidates = [Path(env)] if env else []
    candidates.append(REPO.parent / "shared" / "kitti_sample")
    for c in candidates:
        if (c / "training" / "velodyne").is_dir():
            return c
    return None


@pytest.fixture(scope="session")
def kitti_sample() -> Path:
    """Root of the six real KITTI frames (read-only). Skips when absent."""
    root = _find_kitti_sample()
    if root is None:
        pytest.skip("real KITTI sample not found: set $KITTI_SAMPLE or place it at ../shared/kitti_sample")
    return root


@pytest.fixture(scope="session")
def kitti_sample_ids(kitti_sample) -> list[str]:
    return sorted(p.stem for p in (kitti_sample / "training" / "velodyne").glob("*.bin"))


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory) -> Path:
    """A small synthetic KITTI-format dataset shared by the whole test session."""
    from wspct3d_tf.data.synthetic import generate_dataset

    out = tmp_path_factory.mktemp("synthetic")
    generate_dataset(out, frames=6, seed=123, val_fraction=0.5)
    return out


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)

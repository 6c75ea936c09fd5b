"""The five WSPCT3D ablation variants (DESIGN.md section 8) and VS3D's baseline (variant 0).

One table maps a variant number to its architecture; `configs/variantN.yaml`
files set the same values, and a test checks that they agree.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class VariantSpec:
    proposals: str       # "upm" or "uvpm"
    backbone: str        # "resnet50", "resnet53" or "vs3d"
    num_sa_blocks: int   # N in {0, 2, 4}
    description: str


VARIANTS: dict[int, VariantSpec] = {
    0: VariantSpec("upm", "vs3d", 0, "VS3D LiDAR student (baseline row)"),
    1: VariantSpec("upm", "resnet53", 2, "UPM + ResNet53 + 2 SA blocks"),
    2: VariantSpec("upm", "resnet50", 2, "UPM + ResNet50 + 2 SA blocks"),
    3: VariantSpec("upm", "resnet53", 0, "UPM + ResNet53, no SA block"),
    4: VariantSpec("upm", "resnet50", 4, "UPM + ResNet50 + 4 SA blocks"),
    5: VariantSpec("uvpm", "resnet50", 4, "UVPM + ResNet50 + 4 SA blocks"),
}


def variant_spec(variant: int) -> VariantSpec:
    """Look up a variant; unknown numbers raise ConfigError listing the known ones."""
    from wspct3d_tf.errors import ConfigError

    try:
        return VARIANTS[int(variant)]
    except (KeyError, ValueError, TypeError):
        raise ConfigError(f"unknown variant {variant!r}; known: {sorted(VARIANTS)}") from None

# Synthetic KITTI-format dataset used by `make demo` and the tests (no download).
_base_: base.yaml
name: synthetic
synthetic:
  frames: 40
  val_fraction: 0.5
  seed: 0

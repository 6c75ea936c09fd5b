# Base config: VS3D / WSPCT3D defaults live in wspct3d_tf/config.py; this file
# names the run and the data. Variant files start with `_base_: base.yaml`.
name: base
seed: 0
data:
  root: data/synthetic
  train_split: train
  val_split: val

"""wspct3d-tf: WSPCT3D (ITSC 2022) weakly supervised LiDAR 3D detection in TensorFlow 2 / Keras 3."""

__version__ = "0.1.0"

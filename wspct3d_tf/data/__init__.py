"""KITTI data layer: parsers, calibration, the dataset object and synthetic scenes."""

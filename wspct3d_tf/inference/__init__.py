"""Inference: proposals + student -> KITTI detections (`detector.Detector`)."""

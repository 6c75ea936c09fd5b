"""KITTI evaluation, exactly the official devkit protocol (R11 and R40)."""

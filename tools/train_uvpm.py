#!/usr/bin/env python3
"""Thin wrapper over `wspct3d_tf.cli.train_uvpm` (installed also as `wspct3d train-uvpm`)."""
import sys

from wspct3d_tf.cli.main import run_module

if __name__ == "__main__":
    sys.exit(run_module("train_uvpm", sys.argv[1:]))

#!/usr/bin/env python3
"""Thin wrapper over `wspct3d_tf.cli.learning_curve` (installed also as `wspct3d learning-curve`)."""
import sys

from wspct3d_tf.cli.main import run_module

if __name__ == "__main__":
    sys.exit(run_module("learning_curve", sys.argv[1:]))

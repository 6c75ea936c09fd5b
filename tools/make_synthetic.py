#!/usr/bin/env python3
"""Thin wrapper over `wspct3d_tf.cli.make_synthetic` (installed also as `wspct3d make-synthetic`)."""
import sys

from wspct3d_tf.cli.main import run_module

if __name__ == "__main__":
    sys.exit(run_module("make_synthetic", sys.argv[1:]))

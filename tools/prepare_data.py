#!/usr/bin/env python3
"""Thin wrapper over `wspct3d_tf.cli.prepare_data` (installed also as `wspct3d prepare-data`)."""
import sys

from wspct3d_tf.cli.main import run_module

if __name__ == "__main__":
    sys.exit(run_module("prepare_data", sys.argv[1:]))

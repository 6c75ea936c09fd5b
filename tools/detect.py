#!/usr/bin/env python3
"""Thin wrapper over `wspct3d_tf.cli.detect` (installed also as `wspct3d detect`)."""
import sys

from wspct3d_tf.cli.main import run_module

if __name__ == "__main__":
    sys.exit(run_module("detect", sys.argv[1:]))

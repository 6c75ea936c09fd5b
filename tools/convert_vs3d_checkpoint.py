#!/usr/bin/env python3
"""Thin wrapper over `wspct3d_tf.cli.convert_vs3d_checkpoint` (installed also as `wspct3d convert-vs3d`)."""
import sys

from wspct3d_tf.cli.main import run_module

if __name__ == "__main__":
    sys.exit(run_module("convert_vs3d_checkpoint", sys.argv[1:]))

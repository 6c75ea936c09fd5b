#!/usr/bin/env python3
"""Thin wrapper over `wspct3d_tf.cli.export` (installed also as `wspct3d export`)."""
import sys

from wspct3d_tf.cli.main import run_module

if __name__ == "__main__":
    sys.exit(run_module("export", sys.argv[1:]))

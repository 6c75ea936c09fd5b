#!/usr/bin/env python3
"""Thin wrapper over `wspct3d_tf.cli.benchmark` (installed also as `wspct3d benchmark`)."""
import sys

from wspct3d_tf.cli.main import run_module

if __name__ == "__main__":
    sys.exit(run_module("benchmark", sys.argv[1:]))

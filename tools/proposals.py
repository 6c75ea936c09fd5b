#!/usr/bin/env python3
"""Thin wrapper over `wspct3d_tf.cli.proposals` (installed also as `wspct3d proposals`)."""
import sys

from wspct3d_tf.cli.main import run_module

if __name__ == "__main__":
    sys.exit(run_module("proposals", sys.argv[1:]))

#!/usr/bin/env python3
"""Thin wrapper over `wspct3d_tf.cli.show_frame` (installed also as `wspct3d show-frame`)."""
import sys

from wspct3d_tf.cli.main import run_module

if __name__ == "__main__":
    sys.exit(run_module("show_frame", sys.argv[1:]))

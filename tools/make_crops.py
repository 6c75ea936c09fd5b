#!/usr/bin/env python3
"""Thin wrapper over `wspct3d_tf.cli.make_crops` (installed also as `wspct3d make-crops`)."""
import sys

from wspct3d_tf.cli.main import run_module

if __name__ == "__main__":
    sys.exit(run_module("make_crops", sys.argv[1:]))

#!/usr/bin/env python3
"""Thin wrapper over `wspct3d_tf.cli.train_student` (installed also as `wspct3d train-student`)."""
import sys

from wspct3d_tf.cli.main import run_module

if __name__ == "__main__":
    sys.exit(run_module("train_student", sys.argv[1:]))

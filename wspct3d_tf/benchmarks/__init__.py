"""Per-stage pipeline benchmarks (`tools/benchmark.py`); see `benchmarks.stages`."""

from wspct3d_tf.benchmarks.stages import STAGES, StageResult, format_table, run_benchmark

__all__ = ["STAGES", "StageResult", "format_table", "run_benchmark"]

"""Command-line entry points. `tools/*.py` and the `wspct3d` console script both call these."""

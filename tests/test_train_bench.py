"""Training / inference benchmarks: `--stages train_step input_pipeline` and `--suite gpu --quick`
(benchmarks/train_bench.py, benchmarks/gpu_suite.py). Figures are not asserted (speed lives in
benchmarks); what is checked is that every row is produced, with sane fields, and no retracing."""

from __future__ import annotations

import json

from wspct3d_tf.cli import benchmark as cli

TINY = ["student.crop_size=32", "student.sa_grid=8", "student.mask_size=8", "student.sa_channels=16",
        "student.fc_units=16", "student.map_filters=[8, 8]", "xyz_map.height=16", "xyz_map.width=128",
        "distill.max_anchors=16", "distill.num_positives=4", "distill.num_negatives=4"]


def test_train_stages_cli_json(tmp_path):
    out = tmp_path / "bench.json"
    args = ["--stages", "train_step", "input_pipeline", "--variants", "0", "--repeats", "2", "--json", str(out)]
    for o in TINY:
        args += ["--set", o]
    assert cli.main(args) == 0
    stages = {s["stage"]: s for s in json.loads(out.read_text())["stages"]}
    assert set(stages) == {"train_step v0", "input_memory", "input_tfrecord"}
    step = stages["train_step v0"]
    assert step["retraces"] == 0 and step["traces"] >= 1 and step["steps_per_s"] > 0 and step["proposals"] == 8
    for mode in ("memory", "tfrecord"):
        assert stages[f"input_{mode}"]["batches_per_s"] > 0
        assert stages[f"input_{mode}"]["max_anchors"] == 16


def test_gpu_suite_quick_runs_every_kind_of_row(tmp_path):
    from wspct3d_tf.benchmarks.gpu_suite import markdown_table, run_gpu_suite

    # Variant 0's small student in every row (the ResNet50 ones take minutes on a CPU; the rows'
    # code is the same for every variant). No train-step row: it is `train_bench.time_train_step`,
    # which test_train_stages_cli_json runs (and test_training_speed checks the mixed-precision
    # and XLA steps against float32 graph mode); here one row costs ~40 s of build and trace.
    res = run_gpu_suite(quick=True, budget_s=1e9, frames=1, log=None, forward_variants=(0,), train_variants=(),
                        detect_variant=0)
    kinds = [r["kind"] for r in res["rows"]]
    assert kinds == ["forward"] + ["input_pipeline"] * 2 + ["detect", "saved_model"]
    assert not [r for r in res["rows"] if "error" in r or "skipped" in r]
    assert res["device"] == "CPU" and all(r["gpu_peak_mb"] is None for r in res["rows"])
    table = markdown_table(res)
    assert table.count("\n| ") == len(res["rows"]) + 1  # header + one line per row

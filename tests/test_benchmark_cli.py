"""tools/benchmark.py: stage table, JSON, statistics, peak memory, synthetic fallback."""

from __future__ import annotations

import json

import pytest

from wspct3d_tf.benchmarks.stages import StageResult, format_table, run_benchmark, vm_hwm_mb
from wspct3d_tf.cli import benchmark as bench_cli
from wspct3d_tf.config import Config


def test_stage_result_statistics_and_line():
    r = StageResult("nms", "10 boxes", [1.0, 2.0, 3.0, 4.0, 10.0], 123.4)
    assert r.median_ms == 3.0
    assert r.p90_ms == pytest.approx(4.0 + 0.6 * 6.0)  # numpy linear percentile: 4 + 0.6 (10 - 4)
    d = r.as_dict()
    assert d["calls"] == 5 and d["peak_mb"] == 123.4 and d["median_ms"] == 3.0
    table = format_table([r])
    assert table.splitlines()[0].split() == ["stage", "input", "median_ms", "p90_ms", "peak_MB"]
    assert table.splitlines()[2].split()[0] == "nms" and table.splitlines()[2].split()[-1] == "123"


def test_unknown_stage_is_rejected():
    with pytest.raises(ValueError, match="unknown stages"):
        run_benchmark(None, [], Config(), stages=["warp_drive"])


def test_peak_memory_is_read():
    import os

    peak = vm_hwm_mb()
    if os.path.exists("/proc/self/status"):  # Linux: VmHWM is there to read
        assert peak is not None and peak > 10  # this Python + numpy process holds > 10 MiB
    else:
        assert peak is None


def test_benchmark_cli_real_frames_json(kitti_sample, tmp_path, capsys):
    out = tmp_path / "bench.json"
    rc = bench_cli.main(["--data-root", str(kitti_sample), "--stages", "xyz_map", "nms", "evaluation",
                         "--frames", "1", "--repeats", "2", "--eval-frames", "20", "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert [s["stage"] for s in data["stages"]] == ["xyz_map", "nms", "evaluation"]
    xyz = data["stages"][0]
    assert xyz["calls"] == 2 and 0 < xyz["median_ms"] <= xyz["p90_ms"]
    assert data["stages"][2]["calls"] == 2  # evaluation: `repeats` calls in total
    assert data["machine"]["nproc"] >= 1
    printed = capsys.readouterr().out
    assert "median_ms" in printed and "xyz_map" in printed and "evaluation" in printed


def test_benchmark_cli_synthetic(tmp_path):
    out = tmp_path / "bench.json"
    rc = bench_cli.main(["--synthetic", "--stages", "xyz_map", "plane", "--frames", "1", "--repeats", "1",
                         "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["data"].startswith("synthetic") and len(data["frames"]) == 1
    assert data["stages"][1]["stage"] == "plane" and data["stages"][1]["median_ms"] > 0


def test_benchmark_teacher_stages(tmp_path):
    """teacher_train times the config's teacher's train steps (no frames); teacher_crops the provider
    the distillation scores with, read twice with `distill.teacher_flip`."""
    out = tmp_path / "bench.json"
    rc = bench_cli.main(["--synthetic", "--stages", "teacher_train", "teacher_crops", "--frames", "1",
                         "--repeats", "2", "--set", "teacher.architecture=vs3d", "--set", "teacher.crop_size=32",
                         "--set", "teacher.batch_size=4", "--set", "distill.teacher_flip=true",
                         "--json", str(out)])
    assert rc == 0
    stages = {s["stage"]: s for s in json.loads(out.read_text())["stages"]}
    train = stages["teacher_train"]
    assert train["calls"] == 2 and train["median_ms"] > 0 and train["batch_size"] == 4
    assert train["architecture"] == "vs3d" and train["params"] > 0
    crops = stages["teacher_crops"]
    assert crops["calls"] == 2 and crops["median_ms"] > 0 and "two looks" in crops["input"]

"""Distributed training smoke tests: MirroredStrategy on 2 logical CPUs, two local workers.

Each run is a subprocess (logical devices and TF_CONFIG must be set before TF starts).
Both frames of the batch are identical, so the replicas' mean gradient equals the
single-device gradient: weights after SGD steps must match the single-device run,
which fails if gradients were summed instead of averaged over replicas.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
WORKER = HERE / "distribute_worker.py"
TIMEOUT_S = 120


def _env(**extra):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parent), str(HERE), env.get("PYTHONPATH", "")])
    env["CUDA_VISIBLE_DEVICES"] = ""
    env.update(extra)
    return env


def _run(mode, out, **env):
    return subprocess.Popen([sys.executable, str(WORKER), mode, str(out)], env=_env(**env),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _finish(proc):
    try:
        text, _ = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        text, _ = proc.communicate()
        pytest.fail(f"worker timed out:\n{text[-3000:]}")
    assert proc.returncode == 0, text[-3000:]


def _weights(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    out = tmp_path_factory.mktemp("single") / "w.npz"
    _finish(_run("single", out))
    return _weights(out)


def _assert_same_training(a, b):
    assert int(a["iterations"]) == int(b["iterations"]) == 2
    keys = sorted(k for k in a if k.startswith("w"))
    assert keys and keys == sorted(k for k in b if k.startswith("w"))
    for k in keys:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-5)
    # training moved every kernel (conv, mask conv, class and rotation dense) away from its start
    kernels = [k for k in keys if a[k].ndim >= 2]
    assert len(kernels) == 4
    for k in kernels:
        assert np.abs(a[k] - a[f"init{k[1:]}"]).max() > 1e-4, k


def test_mirrored_two_cpus_matches_single_device(single, tmp_path):
    out = tmp_path / "m.npz"
    _finish(_run("mirrored", out))
    got = _weights(out)
    assert int(got["replicas"]) == 2
    _assert_same_training(got, single)


def _free_ports(n):
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def test_multiworker_two_local_workers(single, tmp_path):
    ports = _free_ports(2)
    cluster = {"worker": [f"127.0.0.1:{p}" for p in ports]}
    procs = []
    for i in range(2):
        tf_config = json.dumps({"cluster": cluster, "task": {"type": "worker", "index": i}})
        procs.append(_run("multiworker", tmp_path / f"w{i}.npz", TF_CONFIG=tf_config))
    for p in procs:
        _finish(p)
    w0, w1 = _weights(tmp_path / "w0.npz"), _weights(tmp_path / "w1.npz")
    assert int(w0["replicas"]) == 2
    _assert_same_training(w0, w1)  # workers stay in sync
    _assert_same_training(w0, single)  # and average, not sum, their gradients

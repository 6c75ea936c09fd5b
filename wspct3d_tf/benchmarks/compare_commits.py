"""Train step of a baseline commit vs this checkout, back to back on one machine.

    python -m wspct3d_tf.benchmarks.compare_commits --baseline 2b3fabe [--rounds 2] [--steps 4]
        [--variant 5] [--json OUT]

The baseline is checked out with `git worktree add --detach` into a temporary folder
outside the project (removed at the end). Each round runs `train_step_worker` once
with the baseline on PYTHONPATH and once with this checkout, alternating (so load
changes on a shared machine hit both alike), every run a fresh process at the demo's
sizes (`inference.demo.DemoSize`). Reported: the median step time of each side over
all rounds, the ratio baseline / ours, and the load averages seen.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
WORKER = Path(__file__).resolve().with_name("train_step_worker.py")


def _run_worker(pythonpath: Path, variant: int, steps: int, warmup: int, timeout: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(pythonpath), TF_CPP_MIN_LOG_LEVEL="2")
    out = subprocess.run([sys.executable, str(WORKER), "--variant", str(variant), "--steps", str(steps),
                          "--warmup", str(warmup)], env=env, capture_output=True, text=True, timeout=timeout,
                         cwd=str(pythonpath))
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    if out.returncode != 0 or not lines:
        raise RuntimeError(f"worker failed under {pythonpath} (rc {out.returncode}): {out.stderr[-2000:]}")
    return json.loads(lines[-1])


def compare(baseline: str, rounds: int = 2, steps: int = 4, warmup: int = 1, variant: int = 5,
            timeout: int = 1800, log=print) -> dict:
    """Alternate baseline / ours `rounds` times; medians of all timed steps and their ratio."""
    tmp = Path(tempfile.mkdtemp(prefix="wspct3d-base-"))
    base = tmp / "checkout"
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(base), baseline],
                   check=True, capture_output=True)
    runs = {"baseline": [], "ours": []}
    try:
        for r in range(rounds):
            for side, path in (("baseline", base), ("ours", REPO)):
                res = _run_worker(path, variant, steps, warmup, timeout)
                runs[side].append(res)
                if log is not None:
                    log(f"round {r + 1} {side:<8} median {res['median_step_s']:.2f} s/step "
                        f"(steps {res['step_s']}, load {[round(x, 1) for x in res['load_avg']]})")
    finally:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)], capture_output=True)
        subprocess.run(["rm", "-rf", str(tmp)], capture_output=True)
    med = {k: float(np.median([t for run in v for t in run["step_s"]])) for k, v in runs.items()}
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    return {"baseline": baseline, "ours": commit, "variant": variant, "rounds": rounds,
            "steps_per_run": steps, "median_step_s": med, "speedup": round(med["baseline"] / med["ours"], 2),
            "runs": runs}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", default="2b3fabe")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--variant", type=int, default=5)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    res = compare(args.baseline, args.rounds, args.steps, args.warmup, args.variant)
    print(f"baseline {res['baseline']}: {res['median_step_s']['baseline']:.2f} s/step; ours {res['ours']}: "
          f"{res['median_step_s']['ours']:.2f} s/step; speedup x{res['speedup']}")
    if args.json:
        from wspct3d_tf.utils.io import atomic_write_text

        atomic_write_text(args.json, json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Step 11's preset sweep: which CPU-scale ULEE configuration opens the largest exploration gap over the random
policy per CPU-hour on 4Rooms-Trivial (seed 0)?

    nohup .venv/bin/python bench/cpu_sweep.py > runs/cpu-sweep/sweep.log 2>&1 &

Every configuration trains ULEE (adversarial + bounded) with `python -m ulee_core.train` in runs/cpu-sweep/<name>
(resumable), then runs the exploration protocol (Fig. 2) on its last checkpoint; the random policy is evaluated
once on the same environments. The first configuration trains for its batch budget; the others train for the
same CPU time (its batch count x its median seconds per batch, medians so that minutes when the machine was
shared do not count), then stop at the checkpoint that fills it. Results go to results/cpu_sweep/ (outside the
figures' protocol folders) with a summary.json: seconds, batches, % of goals reached at episode 20 and the gap.
Each step is skipped when its output exists, so rerunning the command continues the sweep.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ulee_core import io, report  # noqa: E402
from ulee_core import results as results  # noqa: E402

BENCH = "4rooms-trivial"
# (name, --set overrides, batches or None = the first configuration's CPU time)
CONFIGS = (
    ("A-paper-net-seed0", {}, 40),
    (
        "B-small-net-seed0",
        {"network.hidden": 128, "network.memory_len": 64, "network.head_hidden": "[128,128]"},
        None,
    ),
)


def _median_seconds(run: Path) -> tuple[float, int]:
    m = pd.read_parquet(run / "metrics.parquet")
    return float(np.median(m["host/chunk_seconds"])), int(m.batch.max())


def train(name: str, sets: dict, batches: int | None, budget_s: float | None, runs: Path, log) -> dict:
    run = runs / name
    total = batches or 400  # time-budgeted runs stop early
    cmd = [sys.executable, "-m", "ulee_core.train", "--method", "ulee", "--preset", "cpu", "--benchmark", BENCH]
    cmd += ["--seed", "0", "--out", str(run), "--keep-every", "5", "--no-progress"]
    cmd += ["--set", f"total_steps={64 * 5120 * total}"] + [a for k, v in sets.items() for a in ("--set", f"{k}={v}")]
    if (run / "stopped.json").exists() or (run / "done.json").exists():
        med, n = _median_seconds(run)
        return dict(batches=n, median_batch_s=med, cpu_s=med * n)
    log(" ".join(cmd[1:]))
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=open(runs / f"{name}.log", "a"), stderr=subprocess.STDOUT)
    while proc.poll() is None:
        time.sleep(20)
        if budget_s and (run / "metrics.parquet").exists():
            med, n = _median_seconds(run)
            # the driver writes a batch's metrics row, then its checkpoint (a directory named by the batch,
            # renamed into place when complete): stop once both exist
            if med * n >= budget_s and (run / "checkpoints" / str(n)).exists():
                proc.send_signal(signal.SIGTERM)
                proc.wait()
                io.write_json(dict(batches=n, median_batch_s=med, budget_s=budget_s), run / "stopped.json")
                break
    if proc.returncode not in (0, -signal.SIGTERM):
        raise RuntimeError(f"training {name} failed ({proc.returncode}); see {runs / (name + '.log')}")
    med, n = _median_seconds(run)
    return dict(batches=n, median_batch_s=med, cpu_s=med * n)


def evaluate(target: str, out: Path, runs_n: int, log) -> float:
    """% of goals reached by episode 20 (the exploration protocol on runs_n environments)."""
    if not out.exists():
        who = (
            ["--policy", "random", "--seed", "0", "--benchmark", BENCH]
            if target == "random"
            else ["--checkpoint", target]
        )
        cmd = [sys.executable, "-m", "ulee_core.evaluate", "exploration", *who, "--runs", str(runs_n), "--no-progress"]
        log(" ".join(cmd[1:] + ["--out", str(out)]))
        subprocess.run(cmd + ["--out", str(out)], cwd=ROOT, check=True)
    df = results.read(out)
    return float(results.reached_curve(results.episodes_matrix(df, "success"))[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs-dir", default="runs/cpu-sweep")
    ap.add_argument("--out", default="results/cpu_sweep")
    ap.add_argument("--eval-runs", type=int, default=512)
    ap.add_argument(
        "--reference-batch-s",
        type=float,
        default=None,
        help="the first configuration's seconds per batch measured alone (bench/train_speed.py), when its own "
        "run shared the machine: the others' CPU-time budget is its batches x this",
    )
    args = ap.parse_args()
    # paths relative to the repository (the commands run there): results' metadata carries no machine paths
    runs, out = Path(args.runs_dir), Path(args.out)
    os.chdir(ROOT)
    runs.mkdir(parents=True, exist_ok=True)
    log = lambda msg: print(time.strftime("%H:%M:%S"), msg, flush=True)
    summary = dict(benchmark=BENCH, seed=0, eval_runs=args.eval_runs, episodes=20, configs={})
    budget = None
    random_reached = evaluate("random", out / "random_seed0.parquet", args.eval_runs, log)
    summary["random_reached_ep20"] = random_reached
    for name, sets, batches in CONFIGS:
        t = train(name, sets, batches, None if batches else budget, runs, log)
        if budget is None:
            if args.reference_batch_s:
                t["reference_batch_s"] = args.reference_batch_s
                t["cpu_s"] = args.reference_batch_s * t["batches"]
            budget = t["cpu_s"]
        reached = evaluate(str(runs / name), out / f"{name}.parquet", args.eval_runs, log)
        pair = pd.concat([results.read(out / "random_seed0.parquet"), results.read(out / f"{name}.parquet")])
        ratio, lo, hi = report.ratio_ci(pair, BENCH, "ULEE", "Random")
        t.update(
            ratio_to_random_ep20=ratio,
            ratio_ci95=[lo, hi],
            overrides=sets,
            reached_ep20=reached,
            gap_ep20=reached - random_reached,
            gap_per_cpu_hour=(reached - random_reached) / (t["cpu_s"] / 3600),
        )
        summary["configs"][name] = t
        io.write_json(summary, out / "summary.json")
        log(f"{name}: {json.dumps(t)}")
    log("sweep done")


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    main()

"""Step 18's sweep: which Difficulty Predictor schedule generalises at the cpu preset? Chosen by the criterion
written in docs/deviations.md (#25) before the sweep ran, on the predictor's own measures only.

    nohup .venv/bin/python bench/predictor_sweep.py --parallel 2 > runs/predictor-sweep/sweep.log 2>&1 &
    .venv/bin/python bench/predictor_sweep.py --summary      # the criterion table from what has finished

Every schedule trains ULEE (adversarial + bounded) on 4Rooms-Trivial, seed 0, 32 batches, with a held-out slice
of the goal buffer (every 5th environment of each batch, `ulee.predictor_holdout=5`), in runs/predictor-sweep/
<name> (resumable: a killed run continues from its last checkpoint). Then its per-batch training metrics go to
results/cpu_predictor_sweep/<name>_training.parquet and the calibration protocol (`inspection.calibration`: 512
goals drawn uniformly from the goal search's candidates of fresh mu_unsup environments, each lived for one
lifetime) at batches 32 and 8 (32 first: C2 reads it) to <name>_calibration.parquet. `--summary` applies the
criterion and writes summary.json. Each step is skipped when its output exists, so rerunning the command
continues the sweep; a schedule whose run folder was lost (a new machine) but whose training file exists is
trained again for its checkpoints, and the log gives the rerun's largest difference from the kept file.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from ulee_core import calibration_results, io, training_results  # noqa: E402

BENCH, SEED, BATCHES, HOLDOUT = "4rooms-trivial", 0, 32, 5
CALIBRATION_BATCHES, CALIBRATION_ROUNDS = (32, 8), 8  # 8 rounds x 64 environments = 512 goals; 32 first: C2 reads it
ENVS = 64
# name -> (buffer batches, epochs, minibatch rows); every schedule also holds out every 5th environment
SCHEDULES = {
    "S1-today": (10, 4, 8),
    "S2-paper-scaled": (5, 2, 8),
    "S3-b10-e1-mb8": (10, 1, 8),
    "S4-b10-e1-mb32": (10, 1, 32),
    "S5-b10-e2-mb16": (10, 2, 16),
}
# the criterion (docs/deviations.md #25), fixed before the sweep
WINDOW = (17, 32)  # batches over which C1 and C3 average
C1_MAX, C2_MIN, C3_MAX, TIE = 0.9, 0.6, 2.0, 0.02


def overrides(name: str) -> dict:
    buf, ep, mb = SCHEDULES[name]
    return {
        "ulee.buffer_batches": buf,
        "ulee.predictor_epochs": ep,
        "ulee.predictor_minibatch": mb,
        "ulee.predictor_holdout": HOLDOUT,
    }


def adam_steps(name: str) -> int:
    buf, ep, mb = SCHEDULES[name]
    return buf * ENVS * ep // mb


def passes_per_row(name: str) -> int:
    buf, ep, _ = SCHEDULES[name]
    return buf * ep


def train(name: str, runs_dir: Path, log) -> Path:
    run = runs_dir / name
    if (run / "done.json").exists():
        return run

    cmd = [sys.executable, "-m", "ulee_core.train", "--method", "ulee", "--preset", "cpu", "--benchmark", BENCH]
    cmd += ["--seed", str(SEED), "--out", str(run), "--keep-every", "8", "--no-progress"]
    cmd += ["--set", f"total_steps={ENVS * 5120 * BATCHES}"]
    cmd += [a for k, v in overrides(name).items() for a in ("--set", f"{k}={v}")]
    log(" ".join(cmd[1:]))
    with open(runs_dir / f"{name}.log", "a") as out:
        subprocess.run(cmd, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT, check=True)
    return run


def export_training(name: str, run: Path, out: Path) -> Path:
    from ulee_core import driver
    from ulee_core import runs as run_dirs

    path = out / f"{name}_training.parquet"
    cfg = run_dirs.load_config(run)
    m = driver.read_metrics(run / "metrics.parquet")
    ident = dict(
        method="ulee",
        ablation=cfg.ulee.ablation,
        benchmark=cfg.benchmark,
        goal_mapping=cfg.goal_mapping,
        seed=cfg.seed,
        preset=cfg.preset,
    )
    df = training_results.frame(m, **ident)
    if path.exists():
        # a run folder lost with its machine was trained again for its checkpoints: keep the committed file and
        # say how far the rerun's metrics are from it (0 when the CPU run is deterministic)
        learned = lambda frame: frame[~frame.metric.str.startswith("host/")]  # wall clock and devices: not learning
        old = learned(training_results.read(path)).set_index(["metric", "batch"]).value
        new = learned(df).set_index(["metric", "batch"]).value.reindex(old.index)
        print(f"{name}: rerun vs {path.name}: max |diff| {float((new - old).abs().max()):.3g}", flush=True)
        return path
    meta = dict(code_version=io.code_version(), schedule=cfg.ulee.predictor_schedule, run_dir=str(run), sweep=name)
    return io.write_parquet(df, path, metadata=meta)


def calibrate(name: str, run: Path, out: Path, log) -> Path:
    """Calibration at CALIBRATION_BATCHES in a process of its own (JAX stays out of the orchestrator)."""
    path = out / f"{name}_calibration.parquet"
    have = set(calibration_results.read(path).batch) if path.exists() else set()
    for batch in CALIBRATION_BATCHES:
        if batch in have:
            continue
        log(f"{name}: calibration at batch {batch}")
        cmd = [sys.executable, __file__, "--calibrate-one", name, str(batch), "--runs-dir", str(run.parent)]
        with open(run.parent / f"{name}.log", "a") as o:
            subprocess.run(cmd + ["--out", str(out)], cwd=ROOT, stdout=o, stderr=subprocess.STDOUT, check=True)
    return path


def calibrate_one(name: str, batch: int, runs_dir: Path, out: Path) -> None:
    import dataclasses

    from ulee_core import inspection

    run = runs_dir / name
    ck = inspection.load_checkpoint(run, batch)
    cal = inspection.calibration(ck, rounds=CALIBRATION_ROUNDS)
    cfg = ck.config
    df = inspection.calibration_frame(ck, cal)  # the rows calibrate_run writes for the same checkpoint
    config = {k: v for k, v in dataclasses.asdict(cfg).items() if k in ("ulee", "seed", "benchmark", "preset")}
    path = out / f"{name}_calibration.parquet"
    calibration_results.write(df, out, code_version=io.code_version(), config=config, run_dir=str(run), path=path)


def criterion_row(name: str, out: Path) -> dict | None:
    tr, cal = out / f"{name}_training.parquet", out / f"{name}_calibration.parquet"
    if not tr.exists() or not cal.exists():
        return None
    t = training_results.read(tr)
    t = t[(t.batch >= WINDOW[0]) & (t.batch <= WINDOW[1])]
    mean = lambda metric: float(t[t.metric == metric].value.mean())
    held, const, train_mse = (mean(f"predictor/slice_{m}_mse") for m in ("heldout", "constant", "train"))
    c = calibration_results.summary(calibration_results.read(cal)).set_index("batch")
    if BATCHES not in c.index:
        return None
    slope = float(c.loc[BATCHES, "in_band_slope"])
    r1, r3 = held / const, held / train_mse
    misses = dict(c1=max(0.0, r1 / C1_MAX - 1), c2=max(0.0, 1 - slope / C2_MIN), c3=max(0.0, r3 / C3_MAX - 1))
    return dict(
        schedule=name,
        buffer_batches=SCHEDULES[name][0],
        epochs=SCHEDULES[name][1],
        minibatch=SCHEDULES[name][2],
        adam_steps_per_batch=adam_steps(name),
        passes_per_row=passes_per_row(name),
        slice_heldout_mse=held,
        slice_constant_mse=const,
        slice_train_mse=train_mse,
        c1_heldout_over_constant=r1,
        c2_in_band_slope_b32=slope,
        c3_heldout_over_train=r3,
        meets=all(v == 0 for v in misses.values()),
        shortfall=float(sum(misses.values())),
        misses=misses,
        calibration={
            int(b): {k: (None if isinstance(v, float) and np.isnan(v) else v) for k, v in row.items()}
            for b, row in c[
                ["mse", "constant_mse", "in_band_goals", "in_band_mse", "in_band_constant_mse", "in_band_slope", "mae"]
            ]
            .to_dict("index")
            .items()
        },  # fmt: skip
    )


def pick(rows: list[dict]) -> dict:
    """The criterion's choice among the finished schedules (docs/deviations.md #25)."""
    passing = [r for r in rows if r["meets"]]
    if passing:
        best = min(r["c1_heldout_over_constant"] for r in passing)
        tied = [r for r in passing if r["c1_heldout_over_constant"] <= best + TIE]
        chosen = min(tied, key=lambda r: (r["adam_steps_per_batch"], r["passes_per_row"]))
        return dict(chosen=chosen["schedule"], rule="meets C1-C3; lowest C1 ratio, ties to fewer Adam steps")
    chosen = min(rows, key=lambda r: (r["shortfall"], r["adam_steps_per_batch"]))
    rule = "none meets C1-C3: the smallest total shortfall"
    return dict(chosen=chosen["schedule"], rule=rule, misses=chosen["misses"])


def summary(out: Path, log) -> dict:
    rows = [r for r in (criterion_row(n, out) for n in SCHEDULES) if r]
    result = dict(
        benchmark=BENCH,
        seed=SEED,
        batches=BATCHES,
        holdout=HOLDOUT,
        calibration_goals=CALIBRATION_ROUNDS * ENVS,
        criterion=dict(window=WINDOW, c1_max=C1_MAX, c2_min=C2_MIN, c3_max=C3_MAX, tie=TIE),
        finished=[r["schedule"] for r in rows],
        schedules=rows,
    )
    if len(rows) == len(SCHEDULES):
        result["pick"] = pick(rows)
    io.write_json(result, out / "summary.json")
    log("| schedule | Adam steps/batch | passes/row | C1 held-out/constant (<= 0.9) | C2 in-band slope (>= 0.6) "
        "| C3 held-out/train (<= 2) | meets |")  # fmt: skip
    log("|---|---|---|---|---|---|---|")
    for r in rows:
        log(
            f"| {r['schedule']} | {r['adam_steps_per_batch']} | {r['passes_per_row']} | "
            f"{r['c1_heldout_over_constant']:.3f} | {r['c2_in_band_slope_b32']:.3f} | "
            f"{r['c3_heldout_over_train']:.2f} | {'yes' if r['meets'] else 'no'} |"
        )
    if "pick" in result:
        log(f"pick: {json.dumps(result['pick'])}")
    return result


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs-dir", default="runs/predictor-sweep")
    ap.add_argument("--out", default="results/cpu_predictor_sweep")
    ap.add_argument("--parallel", type=int, default=1, help="schedules trained at once (2 on a 2-core host)")
    ap.add_argument("--only", nargs="*", default=None, help=f"schedules to run (default all: {list(SCHEDULES)})")
    ap.add_argument("--summary", action="store_true", help="only the criterion table of what has finished")
    ap.add_argument("--calibrate-one", nargs=2, metavar=("NAME", "BATCH"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    os.chdir(ROOT)  # paths relative to the repository: results' metadata carries no machine paths
    runs_dir, out = Path(args.runs_dir), Path(args.out)
    log = lambda msg: print(time.strftime("%H:%M:%S"), msg, flush=True)
    if args.calibrate_one:
        name, batch = args.calibrate_one
        return calibrate_one(name, int(batch), runs_dir, out)
    out.mkdir(parents=True, exist_ok=True)
    if args.summary:
        return summary(out, log)
    runs_dir.mkdir(parents=True, exist_ok=True)
    names = args.only or list(SCHEDULES)
    unknown = sorted(set(names) - set(SCHEDULES))
    if unknown:
        sys.exit(f"error: --only: unknown schedule(s) {unknown}; allowed values: {list(SCHEDULES)}")

    def one(name):
        t0 = time.time()
        run = train(name, runs_dir, log)
        export_training(name, run, out)
        calibrate(name, run, out, log)
        log(f"{name}: done in {time.time() - t0:.0f} s")
        return name

    with ThreadPoolExecutor(max_workers=args.parallel) as pool:
        for name in pool.map(one, names):
            log(f"finished {name}")
    summary(out, log)
    log("sweep done")


if __name__ == "__main__":
    main()

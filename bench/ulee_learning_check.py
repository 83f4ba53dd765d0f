"""ULEE learning check at the `cpu` preset (CPU-scale result): bounded versus uniform goal sampling.

Trains ULEE (adversarial + bounded) and ULEE (adversarial + uniform) for `--batches` batches on 4Rooms-Trivial
(resumable run directories under --runs; by default the two run side by side, so an interrupted check has
both curves up to the same batch), then writes the per-batch metrics of the batches both runs have completed
to results/learning_check/ulee_cpu_<benchmark>_seed<seed>.parquet with a plot next to it, and prints:
- the Difficulty Predictor's held-out MSE (predictions for each batch's goals made before it trained on them)
  against the best constant predictor of that batch (var of d_tilde);
- the fraction of sampled goals whose empirical difficulty lies in [0.1, 0.9], bounded vs uniform;
- the Pre-trained Policy's intrinsic success rate on non-trivial goals (f(s_g) != f(s0)), early vs late.

`--report` only rewrites the results from whatever the run directories hold (e.g. after stopping a long check).
"""

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
import pandas as pd  # noqa: E402

from ulee_core import config as C, driver, io  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SAMPLINGS = ("bounded", "uniform")


def configs(args):
    return {s: C.preset("ulee", "cpu", benchmark=args.benchmark, seed=args.seed,
                        total_steps=64 * 5120 * args.batches, **{"ulee.sampling": s}) for s in SAMPLINGS}


def run_dir(args, sampling):
    return Path(args.runs) / f"{sampling}-seed{args.seed}-{args.batches}batches"


def train(args, cfgs):
    if args.jobs == 1:
        for s, cfg in cfgs.items():
            t0 = time.perf_counter()
            m = driver.train(cfg, run_dir(args, s), progress=True)
            print(f"{s}: {len(m)} batches, {time.perf_counter() - t0:.0f}s this session", flush=True)
        return
    # side by side: each process gets about one core, and both curves grow together
    procs = []
    for s, cfg in cfgs.items():
        cmd = [sys.executable, "-m", "ulee_core.train", "--method", "ulee", "--preset", "cpu",
               "--benchmark", args.benchmark, "--seed", str(args.seed), "--out", str(run_dir(args, s)),
               "--set", f"total_steps={cfg.total_steps}", "--set", f"ulee.sampling={s}"]
        procs.append(subprocess.Popen(cmd, cwd=ROOT))
    codes = [p.wait() for p in procs]
    if any(codes):
        raise SystemExit(f"a training run failed (exit codes {dict(zip(cfgs, codes))}); rerun to resume")


def report(args, cfgs):
    frames = {}
    for s, cfg in cfgs.items():
        path = run_dir(args, s) / "metrics.parquet"
        if not path.exists():
            raise SystemExit(f"no metrics in {path}: run without --report first")
        frames[s] = pd.read_parquet(path).assign(ablation=cfg.ulee.ablation, sampling=s, preset=cfg.preset,
                                                 benchmark=cfg.benchmark, seed=cfg.seed)
    common = min(int(f.batch.max()) for f in frames.values())
    df = pd.concat([f[f.batch <= common] for f in frames.values()], ignore_index=True)
    cfg = cfgs["bounded"]
    out = Path(args.out)
    stem = f"ulee_cpu_{args.benchmark}_seed{args.seed}"
    io.write_parquet(df, out / f"{stem}.parquet",
                     metadata=dict(preset="cpu", batches=common, budget_batches=args.batches, seed=args.seed,
                                   benchmark=args.benchmark, predictor_minibatch=cfg.ulee.predictor_minibatch,
                                   note="CPU-scale learning check (64 envs x 5120 steps per batch)",
                                   code_version=driver.code_version()))
    plot(df, out / f"{stem}.png", args, common)
    summarize(df)


def summarize(df):
    cols = ["batch", "success_rate", "frac_nontrivial_goals", "nontrivial_success", "difficulty_mean",
            "frac_goals_in_bounds", "dp_heldout_mse", "dp_batch_constant_mse", "dp_loss", "search_reward"]
    for sampling, g in df.groupby("sampling", sort=False):
        print(f"[{sampling}] per batch:")
        print(g[cols].to_string(index=False, float_format=lambda x: f"{x:.4f}"))
    n = int(df.batch.max())
    half = max(2, n // 2 + 1)
    for name, sel in (("batches 2..", df.batch > 1), (f"batches {half}..{n}", df.batch >= half)):
        summ = df[sel].groupby("sampling").agg(frac_in_bounds=("frac_goals_in_bounds", "mean"),
                                               heldout_mse=("dp_heldout_mse", "mean"),
                                               best_constant_mse=("dp_batch_constant_mse", "mean"),
                                               nontrivial_success=("nontrivial_success", "mean"))
        print(f"mean over {name}:\n" + summ.to_string(float_format=lambda x: f"{x:.4f}"))
    b = df[df.sampling == "bounded"].sort_values("batch")
    k = max(1, min(3, n // 3))
    print(f"bounded: non-trivial intrinsic success first {k} batches={b.nontrivial_success.iloc[:k].mean():.4f} "
          f"last {k}={b.nontrivial_success.iloc[-k:].mean():.4f}; held-out MSE last {k}="
          f"{b.dp_heldout_mse.iloc[-k:].mean():.4f} vs best constant {b.dp_batch_constant_mse.iloc[-k:].mean():.4f}")


def plot(df, path, args, batches):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    for sampling, g in df.groupby("sampling", sort=False):
        axes[0].plot(g.batch, g.dp_heldout_mse, marker="o", ms=3, label=f"{sampling}: held-out MSE")
        axes[0].plot(g.batch, g.dp_batch_constant_mse, ls="--", label=f"{sampling}: best constant")
        axes[1].plot(g.batch, g.frac_goals_in_bounds, marker="o", ms=3, label=sampling)
        axes[2].plot(g.batch, g.nontrivial_success, marker="o", ms=3, label=sampling)
        axes[3].plot(g.batch, g.success_rate, marker="o", ms=3, label=sampling)
    axes[0].set_title("Difficulty Predictor on held-out goals")
    axes[1].set_title("sampled goals with d~ in [0.1, 0.9]")
    axes[2].set_title("intrinsic success (last 5 eps), goals f(s_g) != f(s0)")
    axes[3].set_title("intrinsic success, all lifetime episodes")
    for ax in axes:
        ax.set_xlabel("batch (64 envs x 5120 steps)")
        ax.legend(fontsize=7)
    fig.suptitle(f"ULEE learning check, CPU-scale preset 'cpu', {args.benchmark}, seed {args.seed}, "
                 f"{batches} batches", fontsize=10)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(tmp, dpi=110, metadata={"Software": None})
    os.replace(tmp, path)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", type=int, default=40,
                    help="training budget of each run, in batches (it names the run directories)")
    ap.add_argument("--benchmark", default="4rooms-trivial")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2, choices=(1, 2),
                    help="2: both runs side by side (default); 1: one after the other in this process")
    ap.add_argument("--report", action="store_true", help="only write results from the run directories")
    ap.add_argument("--runs", default=str(ROOT / "runs" / "learning-check"))
    ap.add_argument("--out", default=str(ROOT / "results" / "learning_check"))
    args = ap.parse_args()
    cfgs = configs(args)
    if not args.report:
        train(args, cfgs)
    report(args, cfgs)


if __name__ == "__main__":
    main()

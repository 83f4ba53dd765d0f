"""ULEE learning check at the `cpu` preset (CPU-scale result): bounded versus uniform goal sampling.

Trains ULEE (adversarial + bounded) and ULEE (adversarial + uniform) for the first `--batches` batches on
4Rooms-Trivial (resumable run directories under --runs), then writes the per-batch metrics of both to
results/learning_check/ulee_cpu_<benchmark>_seed<seed>.parquet and a plot next to it, and prints:
- the Difficulty Predictor's held-out MSE (predictions for each batch's goals made before it trained on them)
  against the best constant predictor of that batch (var of d_tilde) and the buffer-mean constant;
- the fraction of sampled goals whose empirical difficulty lies in [0.1, 0.9], bounded vs uniform;
- the Pre-trained Policy's intrinsic success rate, first vs last batch.
"""

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
import pandas as pd  # noqa: E402

from ulee_core import config as C, driver, io  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", type=int, default=8)
    ap.add_argument("--benchmark", default="4rooms-trivial")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--runs", default=str(ROOT / "runs" / "learning-check"))
    ap.add_argument("--out", default=str(ROOT / "results" / "learning_check"))
    args = ap.parse_args()

    frames = []
    for sampling in ("bounded", "uniform"):
        cfg = C.preset("ulee", "cpu", benchmark=args.benchmark, seed=args.seed,
                       total_steps=64 * 5120 * args.batches, **{"ulee.sampling": sampling})
        t0 = time.perf_counter()
        m = driver.train(cfg, Path(args.runs) / f"{sampling}-seed{args.seed}", progress=True)
        print(f"{sampling}: {len(m)} batches, {time.perf_counter() - t0:.0f}s this session", flush=True)
        frames.append(m.assign(ablation=cfg.ulee.ablation, sampling=sampling, preset=cfg.preset,
                               benchmark=cfg.benchmark, seed=cfg.seed))
    df = pd.concat(frames, ignore_index=True)
    out = Path(args.out)
    stem = f"ulee_cpu_{args.benchmark}_seed{args.seed}"
    io.write_parquet(df, out / f"{stem}.parquet",
                     metadata=dict(preset="cpu", batches=args.batches, seed=args.seed, benchmark=args.benchmark,
                                   note="CPU-scale learning check (64 envs x 5120 steps per batch)",
                                   code_version=driver.code_version()))
    plot(df, out / f"{stem}.png", args)

    for sampling, g in df.groupby("sampling", sort=False):
        print(f"[{sampling}] per batch:")
        print(g[["batch", "train_steps", "success_rate", "episodes_per_env", "difficulty_mean",
                 "frac_goals_in_bounds", "dp_heldout_mse", "dp_batch_constant_mse", "dp_prior_constant_mse",
                 "dp_loss"]].to_string(index=False, float_format=lambda x: f"{x:.4f}"))
    later = df[df.batch > 1]  # batch 1 uses the untrained predictor
    summ = later.groupby("sampling").agg(frac_in_bounds=("frac_goals_in_bounds", "mean"),
                                         heldout_mse=("dp_heldout_mse", "mean"),
                                         best_constant_mse=("dp_batch_constant_mse", "mean"))
    print(summ.to_string(float_format=lambda x: f"{x:.4f}"))
    b = df[df.sampling == "bounded"]
    print(f"bounded: intrinsic success first={b.success_rate.iloc[0]:.4f} last={b.success_rate.iloc[-1]:.4f}; "
          f"frac_in_bounds bounded={summ.loc['bounded', 'frac_in_bounds']:.4f} "
          f"uniform={summ.loc['uniform', 'frac_in_bounds']:.4f}")


def plot(df, path, args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for sampling, g in df.groupby("sampling", sort=False):
        axes[0].plot(g.batch, g.dp_heldout_mse, marker="o", label=f"{sampling}: held-out MSE")
        axes[0].plot(g.batch, g.dp_batch_constant_mse, ls="--", label=f"{sampling}: best constant")
        axes[1].plot(g.batch, g.frac_goals_in_bounds, marker="o", label=sampling)
        axes[2].plot(g.batch, g.success_rate, marker="o", label=sampling)
    axes[0].set_title("Difficulty Predictor on held-out goals")
    axes[1].set_title("sampled goals with d~ in [0.1, 0.9]")
    axes[2].set_title("Pre-trained Policy intrinsic success")
    for ax in axes:
        ax.set_xlabel("batch (64 envs x 5120 steps)")
        ax.legend(fontsize=7)
    fig.suptitle(f"ULEE learning check, CPU-scale preset 'cpu', {args.benchmark}, seed {args.seed}", fontsize=10)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110, metadata={"Software": None})
    os.replace(tmp, path)
    plt.close(fig)


if __name__ == "__main__":
    main()

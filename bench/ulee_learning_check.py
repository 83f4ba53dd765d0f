"""ULEE learning check at the `cpu` preset (CPU-scale result): bounded versus uniform goal sampling.

Trains ULEE (adversarial + bounded) and ULEE (adversarial + uniform) for `--batches` batches on 4Rooms-Trivial
(resumable run directories under --runs; by default the two run side by side, so an interrupted check has
both curves up to the same batch), then writes the per-batch metrics of the batches both runs have completed
to results/learning_check/ulee_cpu_<benchmark>_seed<seed>.parquet with a plot next to it, and prints:
- the Difficulty Predictor's held-out MSE (predictions for each batch's goals made before it trained on them)
  against the best constant predictor of that batch (var of d_tilde);
- the fraction of sampled goals whose empirical difficulty lies in [0.1, 0.9], bounded vs uniform;
- the Pre-trained Policy's intrinsic success rate on non-trivial goals (f(s_g) != f(s0)), early vs late;
- the probe: the frozen Pre-trained Policy of every kept checkpoint (every --keep-every batches, and the
  initial parameters as batch 0), evaluated on one fixed set of --probe-tasks non-trivial goals
  (`probes.probe_tasks`: random-action goal search on fixed mu_unsup environments) for --probe-episodes
  episodes each, next to the random policy. The batches' own goals move with the curriculum; these do not.
  Written to results/learning_check/ulee_cpu_<benchmark>_seed<seed>_probe.parquet (and a plot panel).

`--report` only rewrites the results from whatever the run directories hold (e.g. after stopping a long check);
each checkpoint's probe result is cached in its run directory (probe.parquet).
"""

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
import jax  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import probes  # noqa: E402

from ulee_core import config as config  # noqa: E402
from ulee_core import driver, io
from ulee_core import runs as run_dirs
from ulee_core.methods import ulee  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SAMPLINGS = ("bounded", "uniform")


def configs(args):
    return {
        s: config.preset(
            "ulee",
            "cpu",
            benchmark=args.benchmark,
            seed=args.seed,
            total_steps=64 * 5120 * args.batches,
            **{"ulee.sampling": s},
        )
        for s in SAMPLINGS
    }


def run_dir(args, sampling):
    return Path(args.runs) / f"{sampling}-seed{args.seed}-{args.batches}batches"


def train(args, cfgs):
    if args.jobs == 1:
        for s, cfg in cfgs.items():
            t0 = time.perf_counter()
            m = driver.train(cfg, run_dir(args, s), progress=True, keep_every=args.keep_every)
            print(f"{s}: {len(m)} batches, {time.perf_counter() - t0:.0f}s this session", flush=True)
        return
    # side by side: each process gets about one core, and both curves grow together
    procs = []
    for s, cfg in cfgs.items():
        cmd = [
            sys.executable,
            "-m",
            "ulee_core.train",
            "--method",
            "ulee",
            "--preset",
            "cpu",
            "--benchmark",
            args.benchmark,
            "--seed",
            str(args.seed),
            "--out",
            str(run_dir(args, s)),
            "--set",
            f"total_steps={cfg.total_steps}",
            "--set",
            f"ulee.sampling={s}",
            "--keep-every",
            str(args.keep_every),
        ]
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
        frames[s] = driver.read_metrics(path).assign(
            ablation=cfg.ulee.ablation, sampling=s, preset=cfg.preset, benchmark=cfg.benchmark, seed=cfg.seed
        )
    common = min(int(f.batch.max()) for f in frames.values())
    df = pd.concat([f[f.batch <= common] for f in frames.values()], ignore_index=True)
    cfg = cfgs["bounded"]
    out = Path(args.out)
    stem = f"ulee_cpu_{args.benchmark}_seed{args.seed}"
    io.write_parquet(
        df,
        out / f"{stem}.parquet",
        metadata=dict(
            preset="cpu",
            batches=common,
            budget_batches=args.batches,
            seed=args.seed,
            benchmark=args.benchmark,
            predictor_minibatch=cfg.ulee.predictor_minibatch,
            note="CPU-scale learning check (64 envs x 5120 steps per batch)",
            code_version=io.code_version(),
            train_code_version={
                s: io.read_parquet_metadata(run_dir(args, s) / "metrics.parquet").get("code_version") for s in cfgs
            },
        ),
    )
    probe_df = probe(args, cfgs, common)
    io.write_parquet(
        probe_df,
        out / f"{stem}_probe.parquet",
        metadata=dict(
            preset="cpu",
            batches=common,
            budget_batches=args.batches,
            seed=args.seed,
            benchmark=args.benchmark,
            probe_tasks=args.probe_tasks,
            probe_episodes=args.probe_episodes,
            note="CPU-scale learning check: frozen policies on fixed non-trivial goals",
            code_version=io.code_version(),
        ),
    )
    plot(df, out / f"{stem}.png", args, common, probe_df)
    summarize(df)
    summarize_probe(probe_df)


PROBE_KEY_OFFSET = 1_000  # the probe tasks' key: seed + offset, apart from every training key


def probe(args, cfgs, batches):
    """Intrinsic success of each kept checkpoint's frozen Pre-trained Policy (and batch 0, and the random
    policy) on the fixed probe tasks, per episode of a fresh lifetime. Cached per checkpoint in the run dir."""
    cfg = cfgs["bounded"]  # the probe tasks depend on the benchmark, mapping and horizon only: shared
    train_bench, eval_bench = run_dirs.load_splits(cfg)
    tasks = jax.jit(lambda k: probes.probe_tasks(cfg, train_bench, k, args.probe_tasks))(
        jax.random.key(args.seed + PROBE_KEY_OFFSET)
    )
    valid = np.asarray(tasks.valid)
    key = jax.random.key(args.seed + PROBE_KEY_OFFSET + 1)  # the same rollout key for every policy

    def rows(success, **ident):
        s = success[valid]  # (tasks, E)
        return [
            dict(
                **ident,
                episode=e + 1,
                success=float(s[:, e].mean()),
                tasks=int(valid.sum()),
                probe_tasks=args.probe_tasks,
            )
            for e in range(s.shape[1])
        ]

    out = rows(
        probes.self_goal_success(None, None, cfg, tasks.envs, tasks.goals, key, args.probe_episodes),
        policy="random",
        sampling="",
        batch=0,
        train_steps=0,
    )
    for s, cfg_s in cfgs.items():
        rd = run_dir(args, s)
        cache_path = rd / "probe.parquet"
        cache = pd.read_parquet(cache_path) if cache_path.exists() else pd.DataFrame(columns=["batch"])
        if len(cache):  # results of other probe settings are recomputed
            same = (cache.probe_tasks == args.probe_tasks) & (
                cache.groupby("batch").episode.transform("max") == args.probe_episodes
            )
            cache = cache[same]
        steps = [0] + [
            b for b in run_dirs.checkpoint_steps(rd) if (b % args.keep_every == 0 or b == batches) and b <= batches
        ]
        new = []
        for b in steps:
            if (cache.batch == b).any():
                continue
            if b == 0:  # the run's initial parameters, as driver.train creates them
                variables = ulee.init_state(cfg_s, train_bench, eval_bench, jax.random.key(cfg_s.seed)).policy.variables
            else:
                variables = run_dirs.load_state(rd, step=b).state.policy.variables
            success = probes.self_goal_success(
                ulee.pretrained_learner(cfg_s).policy,
                variables,
                cfg_s,
                tasks.envs,
                tasks.goals,
                key,
                args.probe_episodes,
            )
            new += rows(success, policy="pretrained", sampling=s, batch=b, train_steps=b * cfg_s.steps_per_batch)
            print(
                f"probe {s} batch {b}: success per episode {np.round(success[valid].mean(0), 3).tolist()}", flush=True
            )
        if new:
            cache = pd.concat([cache, pd.DataFrame(new)], ignore_index=True) if len(cache) else pd.DataFrame(new)
            io.write_parquet(cache, cache_path)
        out += cache[cache.batch.isin(steps)].to_dict("records")
    # the run's identity in every row, as the per-batch file (the cache holds only what varies)
    return (
        pd.DataFrame(out)
        .assign(preset=cfg.preset, benchmark=cfg.benchmark, seed=cfg.seed)
        .sort_values(["policy", "sampling", "batch", "episode"], ignore_index=True)
    )


def summarize_probe(df):
    mean = df.groupby(["policy", "sampling", "batch"]).success.mean().rename("success_all_episodes")
    first = df[df.episode == 1].set_index(["policy", "sampling", "batch"]).success.rename("success_episode_1")
    table = pd.concat([first, mean], axis=1).reset_index()
    print(
        f"probe: frozen policies on {int(df.tasks.iloc[0])} fixed non-trivial goals, "
        f"{int(df.episode.max())} episodes each:"
    )
    print(table.to_string(index=False, float_format=lambda x: f"{x:.4f}"))


def summarize(df):
    cols = [
        "batch",
        "episodes/success_rate",
        "curriculum/frac_nontrivial_goals",
        "curriculum/nontrivial_success",
        "curriculum/difficulty_mean",
        "curriculum/frac_goals_in_bounds",
        "predictor/heldout_mse",
        "predictor/batch_constant_mse",
        "predictor/loss",
        "goal_search/reward",
    ]
    for sampling, g in df.groupby("sampling", sort=False):
        print(f"[{sampling}] per batch:")
        print(g[cols].to_string(index=False, float_format=lambda x: f"{x:.4f}"))
    n = int(df.batch.max())
    half = max(2, n // 2 + 1)
    for name, sel in (("batches 2..", df.batch > 1), (f"batches {half}..{n}", df.batch >= half)):
        summ = (
            df[sel]
            .groupby("sampling")
            .agg(
                frac_in_bounds=("curriculum/frac_goals_in_bounds", "mean"),
                heldout_mse=("predictor/heldout_mse", "mean"),
                best_constant_mse=("predictor/batch_constant_mse", "mean"),
                nontrivial_success=("curriculum/nontrivial_success", "mean"),
            )
        )
        print(f"mean over {name}:\n" + summ.to_string(float_format=lambda x: f"{x:.4f}"))
    b = df[df.sampling == "bounded"].sort_values("batch")
    k = max(1, min(3, n // 3))
    ok, mse, const = (
        b[c] for c in ("curriculum/nontrivial_success", "predictor/heldout_mse", "predictor/batch_constant_mse")
    )
    print(
        f"bounded: non-trivial intrinsic success first {k} batches={ok.iloc[:k].mean():.4f} "
        f"last {k}={ok.iloc[-k:].mean():.4f}; held-out MSE last {k}="
        f"{mse.iloc[-k:].mean():.4f} vs best constant {const.iloc[-k:].mean():.4f}"
    )


def plot(df, path, args, batches, probe_df):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 5, figsize=(21, 3.8))
    for sampling, g in df.groupby("sampling", sort=False):
        axes[0].plot(g.batch, g["predictor/heldout_mse"], marker="o", ms=3, label=f"{sampling}: held-out MSE")
        axes[0].plot(g.batch, g["predictor/batch_constant_mse"], ls="--", label=f"{sampling}: best constant")
        axes[1].plot(g.batch, g["curriculum/frac_goals_in_bounds"], marker="o", ms=3, label=sampling)
        axes[2].plot(g.batch, g["curriculum/nontrivial_success"], marker="o", ms=3, label=sampling)
        axes[3].plot(g.batch, g["episodes/success_rate"], marker="o", ms=3, label=sampling)
    axes[0].set_title("Difficulty Predictor on held-out goals")
    axes[1].set_title("sampled goals with d~ in [0.1, 0.9]")
    axes[2].set_title("intrinsic success (last 5 eps), goals f(s_g) != f(s0)")
    axes[3].set_title("intrinsic success, all lifetime episodes")
    ep = probe_df.groupby(["policy", "sampling", "batch"]).success.mean().reset_index()
    for sampling, g in ep[ep.policy == "pretrained"].groupby("sampling", sort=False):
        axes[4].plot(g.batch, g.success, marker="o", ms=3, label=sampling)
    rand = ep[ep.policy == "random"].success
    if len(rand):
        axes[4].axhline(float(rand.iloc[0]), color="gray", ls=":", label="random policy")
    axes[4].set_title(
        f"probe: frozen policy, {int(probe_df.tasks.iloc[0])} fixed goals, {int(probe_df.episode.max())} eps"
    )
    for ax in axes:
        ax.set_xlabel("batch (64 envs x 5120 steps)")
        ax.legend(fontsize=7)
    fig.suptitle(
        f"ULEE learning check, CPU-scale preset 'cpu', {args.benchmark}, seed {args.seed}, {batches} batches",
        fontsize=10,
    )
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(tmp, dpi=110, metadata={"Software": None})
    os.replace(tmp, path)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--batches", type=int, default=40, help="training budget of each run, in batches (it names the run directories)"
    )
    ap.add_argument("--benchmark", default="4rooms-trivial")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--jobs",
        type=int,
        default=2,
        choices=(1, 2),
        help="2: both runs side by side (default); 1: one after the other in this process",
    )
    ap.add_argument("--report", action="store_true", help="only write results from the run directories")
    ap.add_argument(
        "--keep-every",
        type=int,
        default=2,
        help="keep every N-th batch's checkpoint for the probe (43 MB each at the paper network)",
    )
    ap.add_argument("--probe-tasks", type=int, default=128, help="fixed probe goals (one per environment)")
    ap.add_argument("--probe-episodes", type=int, default=5, help="episodes of each probe lifetime")
    ap.add_argument("--runs", default=str(ROOT / "runs" / "learning-check"))
    ap.add_argument("--out", default=str(ROOT / "results" / "learning_check"))
    args = ap.parse_args()
    cfgs = configs(args)
    if not args.report:
        train(args, cfgs)
    report(args, cfgs)


if __name__ == "__main__":
    main()

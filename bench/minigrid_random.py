"""The random policy on the 14 MiniGrid environments against the paper's Random column (Table 1).

Runs the evaluate CLI once per environment (XLand-MiniGrid's default configuration: default max_steps, a
fresh s0 every episode), 2048 runs x 30 episodes as the paper, cheapest environments first; each finished
environment is its own parquet under --out, so an interrupted run resumes where it stopped. --report prints
(and with --doc writes) the table: our mean return over the last 10 episodes, its standard error over runs,
and the paper's number. A bench, not a test: ~5.6e8 environment steps at the paper's size.

    python bench/minigrid_random.py [--runs 2048] [--episodes 30] [--report] [--doc docs/minigrid-random.md]
"""

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

# Table 1, column "Random" (mean over 4 seeds; the authors' random rollouts are identical across seeds)
PAPER_RANDOM = {
    "BlockedUnlockPickUp": 0.02,
    "DoorKey-5x5": 0.05,
    "DoorKey-8x8": 0.01,
    "DoorKey-16x16": 0.00,
    "Empty-8x8": 0.11,
    "Empty-16x16": 0.05,
    "EmptyRandom-8x8": 0.24,
    "EmptyRandom-16x16": 0.15,
    "FourRooms": 0.02,
    "LockedRoom": 0.00,
    "MemoryS8": 0.18,
    "MemoryS16": 0.22,
    "Unlock": 0.03,
    "UnlockPickUp": 0.00,
}


def order_by_cost():
    """Environments by default horizon, cheapest first (a random policy mostly runs episodes out)."""
    from ulee_core import evaluate as evaluate

    return sorted(PAPER_RANDOM, key=lambda n: evaluate.minigrid_env(n, "default").max_steps)


def report(out: Path, runs: int, episodes: int, doc: str | None):
    import numpy as np

    from ulee_core import results as results

    lines = [
        f"| environment | default max_steps | ours: mean of the last 10 of {episodes} (± s.e.) | paper Random | "
        "wall s |",
        "|---|---|---|---|---|",
    ]
    from ulee_core import evaluate as evaluate

    done = 0
    for name in PAPER_RANDOM:
        path = out / f"{name}.parquet"
        horizon = evaluate.minigrid_env(name, "default").max_steps
        if not path.exists():
            lines.append(f"| {name} | {horizon} | (not run yet) | {PAPER_RANDOM[name]:.2f} | |")
            continue
        df, meta = results.read(path), results.metadata(path)
        per_env = results.last_k_mean(results.episodes_matrix(df), min(10, int(df.episode.max())))
        se = per_env.std(ddof=1) / np.sqrt(len(per_env))
        lines.append(
            f"| {name} | {horizon} | {per_env.mean():.3f} ± {se:.3f} ({len(per_env)} runs, s0 "
            f"{meta.get('s0')}) | {PAPER_RANDOM[name]:.2f} | {meta['wall_seconds']:.0f} |"
        )
        done += 1
    text = "\n".join(lines) + "\n"
    print(text)
    if doc:
        head = f"""# Random policy on the MiniGrid environments

`python bench/minigrid_random.py --runs 2048 --episodes 30`, then `--report --doc docs/minigrid-random.md`
(written by the script). XLand-MiniGrid's default configuration: each environment's default max_steps and a
fresh s0 every episode (`--minigrid-s0 per_episode`, deviation 2b), 5x5 view, uniform random actions. The number
is the per-run mean return over the last 10 of 30 episodes, averaged over runs, with its standard error over
runs. The paper's Random column is identical across its seeds (the authors' random rollouts share one key). A
random policy does not adapt, so fixed and per-episode s0 give the same expectation: the check is of horizons,
rewards and dynamics. Wall times are of a 2-core CPU machine in one window; they compare only with each other.

{done} of {len(PAPER_RANDOM)} environments measured.

"""
        from ulee_core import io

        io.write_text(doc, head + text)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=2048)
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--out", default="results/bench/minigrid_random")
    ap.add_argument("--report", action="store_true", help="only print the table of what is measured")
    ap.add_argument("--doc", default=None, help="with --report: also write the table to this markdown file")
    args = ap.parse_args()
    out = Path(args.out)
    if not args.report:
        from ulee_core import evaluate as evaluate

        out.mkdir(parents=True, exist_ok=True)
        for name in order_by_cost():
            path = out / f"{name}.parquet"
            if path.exists():
                print(f"{name}: done ({path})")
                continue
            t0 = time.perf_counter()
            evaluate.main(
                [
                    "minigrid",
                    "--policy",
                    "random",
                    "--runs",
                    str(args.runs),
                    "--episodes",
                    str(args.episodes),
                    "--seed",
                    "0",
                    "--minigrid-envs",
                    name,
                    "--out",
                    str(path),
                    "--no-progress",
                ]
            )
            print(f"{name}: {time.perf_counter() - t0:.0f}s", flush=True)
    report(out, args.runs, args.episodes, args.doc)


if __name__ == "__main__":
    main()

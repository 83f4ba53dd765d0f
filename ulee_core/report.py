"""The numbers of docs/cpu-scale.md, computed from results/ only (`python -m ulee_core.report`).

Exploration (Fig. 2): per method and seed, the % of mu_eval goals reached by episode j; and the ratio of two
methods' means (e.g. ULEE / random) with a 95 % bootstrap confidence interval over (seed, environment) pairs.
Within a seed every method is evaluated on the same environments (`evaluate.eval_key` ignores the method), so
the resampling is paired: one draw picks (seed, environment) units and both methods' outcomes on them.
"""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd
from scipy import stats

from ulee_core import figures, results


def reached_by(df: pd.DataFrame, episode: int) -> pd.DataFrame:
    """One row per (label, seed, env_index): was the goal reached in any episode <= `episode`?"""
    d = df[df.episode <= episode]
    out = d.groupby(["label", "seed", "env_index"], as_index=False).success.any()
    return out.rename(columns={"success": "reached"})


def exploration(source) -> pd.DataFrame:
    """Fig. 2's rows, labelled: from a results root, or from an already loaded frame of exploration results."""
    df = source if isinstance(source, pd.DataFrame) else results.load(source, protocol="exploration")
    return figures.select(df, "fig2_exploration")


def exploration_table(source, benchmark: str, episode: int = 20) -> pd.DataFrame:
    """% of goals reached by `episode`: rows label, columns seed, plus mean and std over seeds (ddof 1).
    source: a results root or a frame of exploration results."""
    df = exploration(source)
    df = df[df.eval_benchmark == benchmark]
    if df.empty:
        raise ValueError(f"no exploration results for benchmark {benchmark!r}")
    r = reached_by(df, episode)
    table = r.groupby(["label", "seed"]).reached.mean().mul(100).unstack("seed")
    table["mean"] = table.mean(axis=1)
    table["std"] = table.drop(columns="mean").std(axis=1, ddof=1)
    return table


def ratio_ci(source, benchmark: str, num: str, den: str, episode: int = 20, resamples: int = 10_000, seed: int = 0):
    """(ratio, low, high): mean reached(num) / mean reached(den) over paired (seed, environment) units, with a
    95 % percentile bootstrap interval (scipy.stats.bootstrap, paired). source: a results root or a frame."""
    df = exploration(source)
    r = reached_by(df[df.eval_benchmark == benchmark], episode)
    wide = r.pivot_table(index=["seed", "env_index"], columns="label", values="reached", aggfunc="first")
    for lab in (num, den):
        if lab not in wide:
            raise ValueError(f"no exploration results labelled {lab!r}; allowed values: {sorted(wide.columns)}")
    pairs = wide[[num, den]].dropna().astype(float)
    a, b = pairs[num].to_numpy(), pairs[den].to_numpy()
    ratio = a.mean() / b.mean()
    res = stats.bootstrap(
        (a, b),
        lambda x, y, axis=-1: x.mean(axis=axis) / y.mean(axis=axis),
        paired=True,
        n_resamples=resamples,
        confidence_level=0.95,
        method="percentile",
        random_state=np.random.default_rng(seed),
    )
    ci = [float(np.ravel(v)[0]) for v in (res.confidence_interval.low, res.confidence_interval.high)]
    return float(ratio), ci[0], ci[1]


def markdown(table: pd.DataFrame, digits: int = 1) -> str:
    """A frame as a markdown table (index first), without optional dependencies."""
    cols = [str(c) for c in table.columns]
    lines = ["| | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for idx, row in table.iterrows():
        cells = ["–" if pd.isna(v) else f"{v:.{digits}f}" for v in row]
        lines.append(f"| {idx} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m ulee_core.report", description=__doc__.split("\n")[0])
    ap.add_argument("--results", default="results")
    ap.add_argument("--benchmark", default="4rooms-trivial")
    ap.add_argument("--episode", type=int, default=20)
    args = ap.parse_args(argv)
    table = exploration_table(args.results, args.benchmark, args.episode)
    print(f"% of goals reached by episode {args.episode} on {args.benchmark}\n")
    print(markdown(table))
    labels = set(table.index)
    for num, den in (("ULEE", "Random"), ("ULEE", "DIAYN")):
        if {num, den} <= labels:
            r, lo, hi = ratio_ci(args.results, args.benchmark, num, den, args.episode)
            print(f"\n{num} / {den}: {r:.2f} (95% bootstrap CI {lo:.2f}-{hi:.2f})")


if __name__ == "__main__":
    main()

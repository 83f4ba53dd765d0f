"""The numbers of docs/cpu-scale.md, computed from one preset's results alone (`python -m ulee_core.report
--preset cpu` reads results/cpu/).

Exploration (Fig. 2): per method and seed, the % of mu_eval goals reached by episode j; and the ratio of two
methods' means (e.g. ULEE / random) with two 95 % bootstrap intervals: hierarchical (seeds, then environments
within each drawn seed; the one that respects seeds) and over pooled (seed, environment) pairs.
Within a seed every method is evaluated on the same environments (`evaluate.eval_key` ignores the method), so
the resampling is paired: one draw picks (seed, environment) units and both methods' outcomes on them.
Fast adaptation (Fig. 3a) and the pre-training curve (Fig. 3c): per method and seed, the statistic each figure
draws, as a table.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from ulee_core import cli, figures, plans, results
from ulee_core.registry import RANDOM


def reached_by(df: pd.DataFrame, episode: int) -> pd.DataFrame:
    """One row per (label, seed, env_index): was the goal reached in any episode <= `episode`?"""
    d = df[df.episode <= episode]
    out = d.groupby(["label", "seed", "env_index"], as_index=False).success.any()
    return out.rename(columns={"success": "reached"})


class NoResults(ValueError):
    """A section whose protocol has no results (yet) for what was asked: the report says so and goes on. Any
    other failure (an unreadable file, a file in the wrong place) ends the report with one error line."""


def at_checkpoint(df: pd.DataFrame, steps: int | None) -> pd.DataFrame:
    """The rows of every trained run's evaluation at `steps` training steps, and the random policy's (it has no
    checkpoint); None: every row (the figures' rule then draws each run's latest checkpoint). Runs of one budget
    side by side: at 32 batches a run continued to 96 is read at its 32-batch evaluation."""
    if steps is None or df.empty:
        return df
    keep = (df.method == RANDOM.name) | (df.train_steps == steps)
    if not (keep & (df.method != RANDOM.name)).any():
        have = sorted(set(df.train_steps[df.method != RANDOM.name].tolist()))
        raise NoResults(f"no trained run was evaluated at {steps:,} training steps; allowed values: {have}")
    return df[keep]


def exploration(source, steps: int | None = None) -> pd.DataFrame:
    """Fig. 2's rows, labelled: from a results root, or from an already loaded frame of exploration results;
    steps: every trained run at that checkpoint (at_checkpoint), None: each run's latest."""
    df = source if isinstance(source, pd.DataFrame) else results.load(source, protocol="exploration")
    # Fig. 2 draws every checkpoint and picks its panels' budgets itself; the report reads one per run
    return figures.data.one_budget(figures.select(at_checkpoint(df, steps), "fig2_exploration"))


def exploration_table(source, benchmark: str, episode: int = 20, steps: int | None = None) -> pd.DataFrame:
    """% of goals reached by `episode`: rows label, columns seed, plus mean and std over seeds (ddof 1).
    source: a results root or a frame of exploration results; steps: at_checkpoint's."""
    df = exploration(source, steps)
    df = df[df.eval_benchmark == benchmark]
    if df.empty:
        raise NoResults(f"no exploration results for benchmark {benchmark!r}")
    r = reached_by(df, episode)
    table = r.groupby(["label", "seed"]).reached.mean().mul(100).unstack("seed")
    table["mean"] = table.mean(axis=1)
    table["std"] = table.drop(columns="mean").std(axis=1, ddof=1)
    return table


def ratio_ci(
    source,
    benchmark: str,
    num: str,
    den: str,
    episode: int = 20,
    resamples: int = 10_000,
    seed: int = 0,
    steps: int | None = None,
):
    """(ratio, low, high): mean reached(num) / mean reached(den) over paired (seed, environment) units, with a
    95 % percentile bootstrap interval (scipy.stats.bootstrap, paired). source: a results root or a frame."""
    pairs = paired_units(source, benchmark, num, den, episode, steps)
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


def paired_units(
    source, benchmark: str, num: str, den: str, episode: int = 20, steps: int | None = None
) -> pd.DataFrame:
    """One row per (seed, env_index) evaluated by both labels: reached by `episode` under num and under den."""
    df = exploration(source, steps)
    r = reached_by(df[df.eval_benchmark == benchmark], episode)
    wide = r.pivot_table(index=["seed", "env_index"], columns="label", values="reached", aggfunc="first")
    for lab in (num, den):
        if lab not in wide:
            raise ValueError(f"no exploration results labelled {lab!r}; allowed values: {sorted(wide.columns)}")
    return wide[[num, den]].dropna().astype(float)


def adaptation_table(source, benchmark: str, steps: int | None = None) -> pd.DataFrame:
    """Fig. 3a's numbers: rows label, columns seed (+ mean, std over seeds), each cell the mean return per
    episode over a lifetime's episodes and its environments; plus the seed-mean return of the first and of the
    last episode. source: a results root or a frame of adaptation results; steps: at_checkpoint's."""
    df = source if isinstance(source, pd.DataFrame) else results.load(source, protocol="adaptation")
    df = figures.select(at_checkpoint(df, steps), "fig3a_adaptation")
    df = df[df.eval_benchmark == benchmark]
    if df.empty:
        raise NoResults(f"no adaptation results for benchmark {benchmark!r}")
    per_seed = df.groupby(["label", "seed"])["return"].mean().unstack("seed")
    table = per_seed.copy()
    table["mean"] = per_seed.mean(axis=1)
    table["std"] = per_seed.std(axis=1, ddof=1)
    by_ep = df.groupby(["label", "seed", "episode"])["return"].mean().groupby(["label", "episode"]).mean()
    first, last = int(df.episode.min()), int(df.episode.max())
    table[f"episode {first}"] = by_ep.xs(first, level="episode")
    table[f"episode {last}"] = by_ep.xs(last, level="episode")
    return table


def curve_table(source, benchmark: str, figure: str) -> pd.DataFrame:
    """A training-curve figure's numbers (Figs. 3c, 4, 5: figures.training_curves' mean): rows (label, seed),
    columns the training steps of each evaluated checkpoint, each cell the mean over tasks of the last-k return.
    source: a results root or a frame of the figure's protocol."""
    protocol = figures.FIGURES[figure].protocol
    df = source if isinstance(source, pd.DataFrame) else results.load(source, protocol=protocol)
    df = figures.select(df, figure, display_names=False)  # rows by method label ("PPO", not "PPO from scratch")
    df = df[df.eval_benchmark == benchmark]
    if df.empty:
        raise NoResults(f"no {protocol} results for benchmark {benchmark!r}")
    curves = figures.training_curves(df, protocol)
    return curves.set_index(["label", "seed", "train_steps"]).value.unstack("train_steps")


def pretraining_table(source, benchmark: str) -> pd.DataFrame:
    """Fig. 3c's numbers (curve_table): the few-shot return at every evaluated pre-training checkpoint."""
    return curve_table(source, benchmark, "fig3c_pretraining")


def minigrid_table(source, steps: int | None = None) -> pd.DataFrame:
    """The MiniGrid table's numbers (figures.minigrid_table's statistic): rows environment, columns label, each
    cell the mean over seeds of the per-seed mean last-k return, with its std and seed count in the columns
    '<label> std' and '<label> n'. source: a results root or a frame of minigrid results; steps: at_checkpoint's."""
    df = source if isinstance(source, pd.DataFrame) else results.load(source, protocol="minigrid")
    df = figures.select(at_checkpoint(df, steps), "minigrid_table")
    if df.empty:
        raise NoResults("no MiniGrid results")
    stats = figures.minigrid_stats(df).set_index(["eval_benchmark", "label"]).unstack("label")
    out = stats["mean"].copy()
    for lab in stats["mean"].columns:
        out[f"{lab} std"], out[f"{lab} n"] = stats["std"][lab], stats["count"][lab]
    return out


def above(table: pd.DataFrame, num: str, den: str) -> list[str]:
    """The environments of minigrid_table where `num`'s mean is above `den`'s."""
    return [env for env, r in table.iterrows() if r[num] > r[den]]


def markdown(table: pd.DataFrame, digits: int = 1) -> str:
    """A frame as a markdown table (index first), without optional dependencies."""
    cols = [str(c) for c in table.columns]
    lines = ["| | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for idx, row in table.iterrows():
        cells = ["–" if pd.isna(v) else f"{v:.{digits}f}" for v in row]
        name = ", seed ".join(str(i) for i in idx) if isinstance(idx, tuple) else idx  # (label, seed) rows
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def lead_table(source, benchmark: str, episode: int = 20) -> pd.DataFrame | None:
    """The lead figure's numbers (figures.lead_curves): one row per (label, checkpoint) with the pooled ratio,
    its hierarchical 95 % interval, the number of seeds and each seed's ratio; None without such results."""
    df = source if isinstance(source, pd.DataFrame) else results.load(source, protocol="exploration")
    d = figures.select(df, "fig_lead_vs_pretraining")
    d = d[d.eval_benchmark == benchmark]
    if d.empty or "Random" not in set(d.label) or set(d.label) <= {"Random"}:
        return None
    per_seed, pooled = figures.lead_curves(d, episode=episode)
    rows = []
    for _, p in pooled.sort_values(["label", "train_steps"]).iterrows():
        s = per_seed[(per_seed.label == p.label) & (per_seed.train_steps == p.train_steps)].sort_values("seed")
        rows.append(
            {
                "label": p.label,
                "train_steps": f"{int(p.train_steps):,}",
                "ratio": f"{p.ratio:.2f}",
                "95% CI": f"{p.low:.2f}-{p.high:.2f}",
                "n": int(p.seeds),
                "per seed": ", ".join(f"{int(a)}: {r:.2f}" for a, r in zip(s.seed, s.ratio)),
            }
        )
    return pd.DataFrame(rows)


RATIOS = (
    ("ULEE", "Random"),
    ("ULEE", "DIAYN"),
    ("ULEE", "ULEE (adversarial+uniform)"),
    ("ULEE", "ULEE (adversarial+learning_progress)"),
)


def later_checkpoints(frame: pd.DataFrame, shown: pd.DataFrame) -> str:
    """The seeds evaluated past the checkpoint a table shows (figures.select's: the latest every seed of a
    method reached), e.g. a run continued on one seed first; '' when none."""
    run = ["method", "ablation", "goal_mapping", "benchmark", "seed"]
    latest = frame[frame.method != RANDOM.name].groupby(run, dropna=False).train_steps.max()
    now = shown[shown.method != RANDOM.name].groupby(run, dropna=False).train_steps.max()
    later = latest[now.reindex(latest.index) < latest]
    return "; ".join(
        f"{figures.label(m, g, a)} seed {seed} at {st:,}" for (m, a, g, _, seed), st in later.sort_index().items()
    )


def markdown_text(table: pd.DataFrame) -> str:
    """A frame of ready-formatted cells as a markdown table (no index)."""
    lines = ["| " + " | ".join(map(str, table.columns)) + " |", "|" + "---|" * len(table.columns)]
    lines += ["| " + " | ".join(map(str, row)) + " |" for row in table.itertuples(index=False)]
    return "\n".join(lines)


def _arguments(argv) -> tuple[argparse.Namespace, int | None]:
    """The parsed command line, its results root narrowed to the preset's, and the checkpoint in steps."""
    ap = cli.ArgumentParser(prog="python -m ulee_core.report", description=__doc__.split("\n")[0])
    ap.add_argument("--results", default="results", help="results root (the preset's files are in <root>/<preset>)")
    ap.add_argument("--preset", default="cpu", choices=list(results.PRESETS), help="whose results to report")
    ap.add_argument("--benchmark", default="4rooms-trivial")
    ap.add_argument("--episode", type=int, default=20)
    ap.add_argument(
        "--batches",
        type=int,
        default=None,
        help="every trained run at this pre-training checkpoint (batches of the preset; default: per method, the "
        "latest checkpoint every seed reached)",
    )
    args = ap.parse_args(argv)
    if args.batches is not None and args.batches < 1:
        raise ValueError(f"--batches must be a positive number of batches, got {args.batches}")
    steps = None if args.batches is None else args.batches * plans.batch_steps(args.preset)
    root = Path(args.results)
    if not root.is_dir():
        raise cli.UserError(f"--results {root}: no such directory")
    args.results = results.preset_root(args.results, args.preset)  # one preset's results, never a mix
    if not args.results.is_dir():
        raise cli.UserError(f"--results {root}: no results of preset {args.preset!r} (no folder {args.results})")
    return args, steps


def _print_exploration(frame: pd.DataFrame, args, steps: int | None, at: str) -> None:
    """The exploration table, its ratios with both intervals and the lead over the random policy."""
    table = exploration_table(frame, args.benchmark, args.episode, steps)
    print(f"% of goals reached by episode {args.episode} on {args.benchmark}, at {at}\n")
    later = later_checkpoints(frame, exploration(frame)) if steps is None else ""
    if later:
        print(f"(each method at the latest checkpoint all its seeds reached; evaluated later: {later}; --batches N)\n")
    print(markdown(table))
    labels = set(table.index)
    for num, den in RATIOS:
        if {num, den} <= labels:
            r, lo, hi = ratio_ci(frame, args.benchmark, num, den, args.episode, steps=steps)
            units = paired_units(frame, args.benchmark, num, den, args.episode, steps)
            _, hlo, hhi = results.hierarchical_ratio_ci(units)
            per_seed = units.groupby(level="seed").mean()
            seeds = ", ".join(f"{x:.2f}" for x in per_seed[num] / per_seed[den])
            n = units.index.get_level_values("seed").nunique()
            print(
                f"\n{num} / {den}: {r:.2f}; 95% CI {hlo:.2f}-{hhi:.2f} (hierarchical bootstrap: seeds, then "
                f"environments), {lo:.2f}-{hi:.2f} (pooled (seed, environment) pairs); per seed {seeds} (n = {n})"
            )
    lead = lead_table(frame, args.benchmark, args.episode)
    if lead is not None:
        print(
            f"\nLead over the random policy at every evaluated checkpoint (goals reached by episode {args.episode}; "
            "ratio of the means, 95% hierarchical bootstrap interval, seeds, per-seed ratios)\n"
        )
        print(markdown_text(lead))


def _print_minigrid(args, steps: int | None, at: str) -> None:
    try:
        mg = minigrid_table(args.results, steps)
    except NoResults as e:
        print(f"\nMiniGrid: {e}")
        return
    labels = [c for c in mg.columns if not c.endswith((" std", " n"))]
    print(f"\nMiniGrid (the table's statistic, {at}): mean over seeds of the last-k return\n")
    print(markdown(mg[labels], digits=3))
    if {"ULEE", "Random"} <= set(labels):
        envs = above(mg, "ULEE", "Random")
        print(f"\nULEE above Random on {len(envs)} of {len(mg)}: {', '.join(envs)}")


def _print_curves(args, steps: int | None) -> None:
    """Figs. 3a, 3c, 4 and 5 as tables; a protocol with no results yet says so and the rest still print."""
    for title, fn in (
        ("Fast adaptation (Fig. 3a): mean return per episode", lambda root, b: adaptation_table(root, b, steps)),
        ("Pre-training curve (Fig. 3c): last-k few-shot return; columns: training steps", pretraining_table),
        (
            "Fine-tuning (Fig. 4): mean last-k return over the fixed tasks; columns: fine-tuning steps",
            lambda root, b: curve_table(root, b, "fig4_finetuning"),
        ),
        (
            "Meta fine-tuning (Fig. 5): mean last-k return over the fixed tasks; columns: fine-tuning steps",
            lambda root, b: curve_table(root, b, "fig5_meta_finetuning"),
        ),
    ):
        try:
            t = fn(args.results, args.benchmark)
        except NoResults as e:
            print(f"\n{title}: {e}")
            continue
        print(f"\n{title} on {args.benchmark}\n")
        print(markdown(t, digits=3))


def main(argv=None):
    args, steps = _arguments(argv)
    frame = results.load(args.results, protocol="exploration")
    at = "the latest checkpoint of all seeds" if steps is None else f"{args.batches} batches ({steps:,} steps)"
    _print_exploration(frame, args, steps, at)
    _print_minigrid(args, steps, at)
    _print_curves(args, steps)


if __name__ == "__main__":
    sys.exit(cli.run(main))

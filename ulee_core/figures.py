"""Every paper figure and the MiniGrid table of one preset, rendered from its results alone
(`python -m ulee_core.figures --preset cpu`: results/cpu/ -> figures/cpu/).

Deterministic: fixed rcParams, a fixed method -> colour map, PNG files without a timestamp (metadata
Software=None), sorted inputs; the same results give the same bytes. Each figure states the preset and budget
it shows; a figure whose data are missing is drawn as a panel that says so and names the command to run.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import seaborn as sns  # noqa: E402

from ulee_core import (  # noqa: E402
    benchmarks,
    calibration_results,
    cli,
    config,
    io,
    plans,
    registry,
    results,
    training_results,  # noqa: E402
)
from ulee_core.protocols import PROTOCOLS  # noqa: E402

MAKE_HINT = "make reproduce PRESET=cpu"
PAPER_HINT = "make reproduce PRESET=paper"
# colourblind palette, one fixed colour per method label (ulee_core.registry)
FIGURES = (
    "fig_lead_vs_pretraining",
    "fig2_exploration",
    "fig3a_adaptation",
    "fig3b_percentiles",
    "fig3c_pretraining",
    "fig4_finetuning",
    "fig5_meta_finetuning",
    "curriculum_dynamics",
    "predictor_calibration",
)


# ---- what each figure draws: the selection below is the figures' code, and the pipeline's plans are tested
# against it (tests/test_pipeline.py: the paper plan writes every series every figure needs) ------------------

BENCHMARKS = tuple(benchmarks.BENCHMARKS)  # one panel each, in the paper's order
CPU_BENCHMARKS = plans.PLANS["cpu"].benchmarks  # the others need the paper plan
MAIN = config.MAIN_ULEE  # ULEE itself
ULEE_VARIANTS = (MAIN, *config.ULEE_ABLATIONS, config.ULEE_LEARNING_PROGRESS)  # learning progress: beyond the paper


EVERY_CHECKPOINT = ("fig_lead_vs_pretraining",)  # figures of a one-evaluation protocol that draw every checkpoint
LEAD_EPISODE = 20  # the lead figure's exploration budget: goals reached by episode 20 (Fig. 2's last point)
TITLE_LINE_INCHES = 8 * 1.25 / 72  # one 8-pt caption line; lines beyond the third make the figure taller
LEAD_DODGE = 1.04  # the lead figure's horizontal shift between labels, a factor on its log axis
PAPER_LEAD = 2.0  # "more than twice as many goals at the 20-episode mark"


@dataclasses.dataclass(frozen=True)
class Series:
    """One line of a figure (or column of the table): the runs of one results key (method, ablation, goal
    mapping) on every benchmark and seed, or only in some panels."""

    key: results.RunKey
    """The runs drawn (its benchmark and seed are left open: one line over every seed)."""
    benchmarks: tuple[str, ...] = ()
    """Only in these panels (() = every benchmark)."""

    @classmethod
    def of(cls, method: str, ablation: str = "", mapping: str = "", benchmarks: tuple[str, ...] = ()) -> Series:
        return cls(results.RunKey(method, ablation, mapping), benchmarks)


PRETRAINED = (*(Series.of("ulee", v, "f_counts") for v in ULEE_VARIANTS), Series.of("diayn", "", "f_counts"))
ULEE_GRID = Series.of("ulee", MAIN, "f_grid", ("4rooms-small",))  # the paper's f_grid runs: 4Rooms-Small only
NEEDS: dict[str, tuple[str, tuple[Series, ...]]] = {
    "fig2_exploration": ("exploration", (Series.of("random"), *PRETRAINED)),
    # beyond the paper: exploration at every evaluated checkpoint of a pre-training run, over the random policy
    "fig_lead_vs_pretraining": (
        "exploration",
        (
            Series.of("random"),
            Series.of("ulee", MAIN, "f_counts"),
            Series.of("ulee", config.ULEE_LEARNING_PROGRESS, "f_counts"),
            Series.of("diayn", "", "f_counts"),
        ),
    ),
    # Fig. 3a-c also compare ULEE's f_grid pre-training on 4Rooms-Small ("across all views, using f_counts over
    # f_grid during pre-training yields better results for ULEE")
    "fig3a_adaptation": ("adaptation", (Series.of("random"), *PRETRAINED, ULEE_GRID)),
    "fig3b_percentiles": ("adaptation", (Series.of("random"), *PRETRAINED, ULEE_GRID)),
    "fig3c_pretraining": ("pretrain", (*PRETRAINED, ULEE_GRID)),
    "fig4_finetuning": (
        "finetune",
        (Series.of("ppo"), Series.of("rnd"), Series.of("ulee", MAIN, "f_counts"), Series.of("diayn", "", "f_counts")),
    ),
    "fig5_meta_finetuning": (
        "meta_finetune",
        (Series.of("rl2"), Series.of("ulee", MAIN, "f_counts"), ULEE_GRID),
    ),
    # the table's benchmark is the one its pre-training ran on (the paper: 4Rooms-Small)
    "minigrid_table": (
        "minigrid",
        (
            Series.of("random"),
            Series.of("diayn", "", "f_counts"),
            Series.of("diayn", "", "f_grid"),
            Series.of("ulee", MAIN, "f_counts"),
            Series.of("ulee", MAIN, "f_grid"),
        ),
    ),
}


def needs(benchmarks, seeds, minigrid_benchmark: str) -> set[results.Output]:
    """The results (protocol and run key) of every series the figures and the table draw for these benchmarks
    and seeds (the random policy's MiniGrid runs have benchmark "")."""
    out = set()
    for protocol, series in NEEDS.values():
        for sr in series:
            if protocol == "minigrid":
                b = [minigrid_benchmark if sr.key.method != "random" else ""]
            else:
                b = [x for x in benchmarks if not sr.benchmarks or x in sr.benchmarks]
            out |= {
                results.Output(protocol, dataclasses.replace(sr.key, benchmark=x, seed=seed))
                for x in b
                for seed in seeds
            }
    return out


def select(df: pd.DataFrame, figure: str) -> pd.DataFrame:
    """The rows of a protocol's results that a figure draws (its NEEDS series), labelled."""
    protocol, series = NEEDS[figure]
    if df.empty:
        return _labelled(df)
    keep = np.zeros(len(df), bool)
    panel = df.eval_benchmark if protocol != "minigrid" else df.benchmark
    for sr in series:
        m = (df.method == sr.key.method).to_numpy() & (df.ablation == sr.key.ablation).to_numpy()
        m &= (df.goal_mapping == sr.key.goal_mapping).to_numpy()
        if sr.benchmarks:
            m &= panel.isin(sr.benchmarks).to_numpy()
        keep |= m
    df = df[keep]
    if protocol in results.INITIALISED and len(df):
        # a fine-tuning curve starts from one pre-training checkpoint: the longest recorded one (-1: not recorded)
        run = ["method", "ablation", "goal_mapping", "benchmark", "seed"]
        df = df[df.init_steps == df.groupby(run).init_steps.transform("max")]
    if not PROTOCOLS[protocol].along_training and figure not in EVERY_CHECKPOINT and len(df):
        df = _one_budget(df)
    return _labelled(df)


def _one_budget(df: pd.DataFrame) -> pd.DataFrame:
    """A figure of one evaluation per run draws one checkpoint per method: the latest that every seed of it was
    evaluated at, so that a run continued on some seeds first is not averaged with the others' shorter budget
    (each run's latest where its seeds share no checkpoint)."""
    method = ["method", "ablation", "goal_mapping", "benchmark"]
    keep = pd.Series(False, index=df.index)
    for _, g in df.groupby(method, dropna=False):
        shared = set.intersection(*(set(s.train_steps) for _, s in g.groupby("seed")))
        if shared:
            keep[g.index[g.train_steps == max(shared)]] = True
        else:
            keep[g.index[g.train_steps == g.groupby("seed").train_steps.transform("max")]] = True
    return df[keep]


def _panels(df: pd.DataFrame) -> list[str]:
    """The panels a figure draws: at the paper preset (or with no data at all) the paper's three benchmarks,
    then any other benchmark with data; at a smaller preset only the benchmarks it has results for (a cpu
    figure is one benchmark wide; the caption names the others, `missing_benchmarks`)."""
    have = set(df.eval_benchmark) if not df.empty else set()
    extra = sorted(have - set(BENCHMARKS))
    if not have or "paper" in set(df.preset):
        return list(BENCHMARKS) + extra
    return [b for b in BENCHMARKS if b in have] + extra


def missing_benchmarks(df: pd.DataFrame) -> list[str]:
    """The paper's benchmarks a figure of a smaller preset leaves out (no results at that preset)."""
    return [b for b in BENCHMARKS if b not in _panels(df)]


def millions(x, _pos=None) -> str:
    """Training steps as the paper writes them: 10.5M, 1B, 0."""
    if x == 0:
        return "0"
    if abs(x) >= 1e9:
        return f"{x / 1e9:.3g}B"
    return f"{x / 1e6:.3g}M"


def _steps_axis(ax) -> None:
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(millions))


def _episode_axis(ax) -> None:
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))


def _note_if_flat(ax, data: pd.DataFrame, y: str) -> None:
    """A panel whose every plotted value is 0 says so (Fig. 4's percentiles at CPU scale)."""
    if len(data) and np.allclose(data[y].to_numpy(float), 0.0):
        ax.text(0.5, 0.55, "every value is 0 at this budget", ha="center", transform=ax.transAxes, fontsize=8)


def _missing_benchmark(ax, what: str, bench: str, df: pd.DataFrame):
    hint = MAKE_HINT if bench in CPU_BENCHMARKS else PAPER_HINT
    ax.text(0.5, 0.5, f"{bench}: no results for\n{what}\nrun: {hint}", ha="center", va="center", transform=ax.transAxes)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(bench)


def _style():
    plt.rcParams.update(
        {
            "figure.dpi": 100,
            "savefig.dpi": 110,
            "font.size": 9,
            "axes.titlesize": 9,
            "legend.fontsize": 7,
            "axes.spines.top": False,
            "axes.spines.right": False,
            "svg.hashsalt": "ulee",
            "path.simplify": False,
        }
    )


def label(method: str, goal_mapping: str, ablation: str = "") -> str:
    name = registry.RESULT_METHODS[method].label
    if goal_mapping == "f_grid":
        name += " (f_grid)"
    if ablation and ablation != MAIN:
        name += f" ({ablation})"
    return name


def _labelled(df: pd.DataFrame) -> pd.DataFrame:
    return df.assign(label=[label(m, g, a) for m, g, a in zip(df.method, df.goal_mapping, df.ablation)])


def _span(values) -> str:
    lo, hi = int(min(values)), int(max(values))
    return f"{lo:,}" if lo == hi else f"{lo:,}-{hi:,}"


def _provenance(df: pd.DataFrame) -> str:
    """Preset, benchmark, budget (training steps per run), evaluation size and seeds of the plotted data."""
    presets = ",".join(sorted(df.preset.unique()))
    runs = df.groupby(["label", "seed", "train_steps", "eval_benchmark"]).env_index.nunique()
    eps = int(df.episode.max())
    scale = " (CPU-scale results)" if "paper" not in presets else ""
    benches = ",".join(sorted(b for b in df.benchmark.unique() if b)) or "-"  # '' = the random policy
    seeds = sorted(df.seed.unique().tolist())
    trained = df[df.method != "random"]
    # each run's budget (curves: their last evaluation point); runs of different budgets show the span
    per_run = trained.groupby(["label", "seed"]).train_steps.max() if len(trained) else pd.Series([0])
    budget = f"budget {_span(per_run)} training steps per run"
    if len(trained) and per_run.nunique() > 1:  # methods at different budgets: say which is at which
        by_label = per_run.groupby(level="label")
        spans = by_label.agg(_span)
        order = by_label.max().sort_values(ascending=False, kind="stable").index  # the longest budget first
        groups = {}
        for label in order:
            groups.setdefault(spans[label], []).append(label)
        budget = "budget per run (training steps): " + "; ".join(f"{sp} ({', '.join(ls)})" for sp, ls in groups.items())
    # a method with fewer seeds than the others says so: the header's n is the largest
    per_label = df.groupby("label").seed.nunique() if "label" in df else pd.Series(dtype=int)
    fewer = "; ".join(f"{lab}: n = {n}" for lab, n in per_label.items() if n < len(seeds))
    inits = sorted(set(df.init_steps[df.init_steps != 0].tolist())) if "init_steps" in df else []
    if inits:  # fine-tuning curves: the pre-training checkpoint they started from
        said = ", ".join("not recorded" if x < 0 else f"{x:,}" for x in inits)
        benches += f" (fine-tuned from its checkpoints of {said} steps)"
    return (
        f"preset {presets}{scale}; pre-trained on {benches}; {budget};\n"
        f"{_span(runs)} envs x {eps} episodes per evaluation; n = {len(seeds)} seed{'s' * (len(seeds) > 1)} {seeds}"
        + (f" ({fewer})" if fewer else "")
    )


def _save(fig, path: Path):
    io.atomic(path, lambda tmp: fig.savefig(tmp, format="png", metadata={"Software": None}))
    plt.close(fig)


def last_k(protocol: str, df: pd.DataFrame) -> int:
    """How many final episodes a protocol's "last-k" statistic averages: its k, or fewer if the data has fewer."""
    return min(PROTOCOLS[protocol].last_k, int(df.episode.max()))


def palette(labels) -> dict:
    """The fixed colour of each label (its method's registry record's; variants by their base method's), for
    every figure; read from the live table, so a method registered later has its colour too."""
    colours = {**{m.label: m.colour for m in registry.RESULT_METHODS.values()}, **registry.VARIANT_COLOURS}
    return {lab: colours.get(lab, colours.get(lab.split(" (")[0], "#333333")) for lab in labels}


def _dashes(labels) -> dict:
    """A line style per label so ablations of one method stay apart in greyscale."""
    styles = ["", (4, 2), (1, 1.5), (6, 2, 1, 2), (3, 1, 1, 1, 1, 1)]
    seen: dict[str, int] = {}
    out = {}
    for lab in sorted(labels):
        base = lab.split(" (")[0]
        out[lab] = styles[seen.get(base, 0) % len(styles)]
        seen[base] = seen.get(base, 0) + 1
    return out


def _curves(ax, data: pd.DataFrame, x: str, y: str, seeds_as_lines: bool = False):
    """Mean over seeds per label; seeds_as_lines: each seed a faint thin line (Fig. 2), else +-1 std shading
    over seeds (drawn only where n >= 2)."""
    labels = sorted(data.label.unique())
    pal, dashes = palette(labels), _dashes(labels)
    data = data.sort_values(["label", "seed", x])
    common = dict(data=data, x=x, y=y, hue="label", hue_order=labels, palette=pal, ax=ax)
    if seeds_as_lines:
        sns.lineplot(**common, units="seed", estimator=None, lw=0.6, alpha=0.4, legend=False)
    n_seeds = data.groupby("label").seed.nunique()
    sd = None if seeds_as_lines or n_seeds.max() < 2 else "sd"
    sns.lineplot(**common, style="label", style_order=labels, dashes=dashes, errorbar=sd, lw=2, marker="o", ms=3)
    ax.legend(title=None)


# ---- the data each figure plots (one benchmark's labelled rows in, one row per plotted point out) ---------------


def exploration_curves(d: pd.DataFrame) -> pd.DataFrame:
    """Fig. 2: (label, seed, episode, reached), the fraction of environments whose goal was reached by episode j."""
    rows = []
    for (lab, seed), g in d.groupby(["label", "seed"]):
        curve = results.reached_curve(results.episodes_matrix(g, "success"))
        rows += [dict(label=lab, seed=seed, episode=j + 1, reached=v) for j, v in enumerate(curve)]
    return pd.DataFrame(rows)


def adaptation_curves(d: pd.DataFrame) -> pd.DataFrame:
    """Fig. 3a: (label, seed, episode, return), the mean return of episode j over the environments."""
    return d.groupby(["label", "seed", "episode"], as_index=False)["return"].mean()


def percentile_curves(d: pd.DataFrame) -> pd.DataFrame:
    """Fig. 3b: (label, seed, percentile, ret), percentiles 0, 5, ..., 100 of the per-task last-k return."""
    per_env = results.per_env_last_k(d, last_k("adaptation", d), ["label", "seed"])
    qs = np.arange(0, 101, 5)
    rows = [
        dict(label=lab, seed=seed, percentile=q, ret=np.percentile(g["return"], q))
        for (lab, seed), g in per_env.groupby(["label", "seed"])
        for q in qs
    ]
    return pd.DataFrame(rows)


def training_curves(d: pd.DataFrame, protocol: str, q: float | None = None) -> pd.DataFrame:
    """Figs. 3c, 4, 5: (label, seed, train_steps, value), the mean (q None) or q-th percentile over tasks of
    each task's last-k return at each evaluated checkpoint."""
    per_env = results.per_env_last_k(d, last_k(protocol, d), ["label", "seed", "train_steps"])
    agg = per_env.groupby(["label", "seed", "train_steps"])["return"]
    return (agg.mean() if q is None else agg.quantile(q / 100)).rename("value").reset_index()


def lead_curves(
    d: pd.DataFrame, episode: int = LEAD_EPISODE, resamples: int = 2000
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The lead figure (beyond the paper), from one benchmark's labelled exploration rows at every checkpoint:
    (per_seed: label, seed, train_steps, ratio), each checkpoint's fraction of goals reached by `episode` over
    the random policy's on the same seed's environments; (pooled: label, train_steps, ratio, low, high, seeds),
    the ratio of the means over every evaluated (seed, environment) with a 95 % hierarchical bootstrap
    interval (results.hierarchical_ratio_ci: seeds, then environments)."""
    reached = d[d.episode <= episode].groupby(["label", "seed", "train_steps", "env_index"]).success.any()
    reached = reached.astype(float)
    if "Random" not in set(d.label):
        raise ValueError("the lead over the random policy needs the random policy's exploration results")
    rand = reached.xs("Random", level="label").droplevel("train_steps")  # (seed, env_index)
    per_seed, pooled = [], []
    for (lab, steps), g in reached.drop("Random", level="label").groupby(["label", "train_steps"]):
        units = pd.DataFrame({"num": g.droplevel(["label", "train_steps"])}).join(rand.rename("den"), how="inner")
        for seed, u in units.groupby(level="seed"):
            per_seed.append(dict(label=lab, seed=seed, train_steps=steps, ratio=u.num.mean() / u.den.mean()))
        r, lo, hi = results.hierarchical_ratio_ci(units, resamples=resamples)
        seeds = int(units.index.get_level_values("seed").nunique())
        pooled.append(dict(label=lab, train_steps=steps, ratio=r, low=lo, high=hi, seeds=seeds))
    return pd.DataFrame(per_seed), pd.DataFrame(pooled)


# ---- the figures ------------------------------------------------------------------------------------------------


def fig_lead_vs_pretraining(root) -> plt.Figure:
    """Beyond the paper: ULEE's (and DIAYN's, learning progress's) lead over the random policy as pre-training
    grows; per seed as faint lines, the pooled ratio with its 95 % hierarchical interval, the paper's 2. A
    checkpoint evaluated on fewer seeds than the label's most is drawn hollow and says its seed count."""
    df = select(results.load(root, protocol="exploration"), "fig_lead_vs_pretraining")
    benches = _panels(df)
    # wide enough for the legend beside the last panel: it would hide the points inside
    fig, axes = plt.subplots(1, len(benches), figsize=(4.6 * len(benches) + 2.6, 4.0), squeeze=False)
    for ax, b in zip(axes[0], benches):
        d = df[df.eval_benchmark == b] if not df.empty else df
        if d.empty or set(d.label) <= {"Random"} or "Random" not in set(d.label):
            _missing_benchmark(ax, "the exploration protocol at pre-training checkpoints", b, df)
            continue
        per_seed, pooled = lead_curves(d)
        # a seed whose random policy reached no goal has no ratio (0/0 or x/0): said, not drawn
        per_seed, pooled = (t[np.isfinite(t.ratio)] for t in (per_seed, pooled))
        if pooled.empty:
            ax.text(0.5, 0.5, f"{b}: no lead to draw\nthe random policy reached no goal", ha="center", va="center")
            ax.set(xticks=[], yticks=[], title=b)
            continue
        labels = sorted(pooled.label.unique())
        pal, dashes = palette(labels), _dashes(labels)
        markers = dict(zip(labels, "osD^v<>"))
        for k, lab in enumerate(labels):
            style = dict(color=pal[lab], marker=markers[lab])
            # labels at one checkpoint would hide each other: each is shifted by a few % on the log axis (the
            # ticks stay at the checkpoints)
            dodge = LEAD_DODGE ** (k - (len(labels) - 1) / 2)
            for _, g in per_seed[per_seed.label == lab].groupby("seed"):
                g = g.sort_values("train_steps")
                ax.plot(g.train_steps * dodge, g.ratio, lw=0.6, ms=2.5, alpha=0.45, **style)
            p = pooled[pooled.label == lab].sort_values("train_steps")
            p = p.assign(train_steps=p.train_steps * dodge)
            err = np.vstack([p.ratio - p.low, p.high - p.ratio])
            most = int(p.seeds.max())
            line = ax.errorbar(
                p.train_steps,
                p.ratio,
                yerr=err,
                lw=2,
                ms=4,
                capsize=3,
                label=f"{lab} (n = {most} seed{'s' * (most > 1)})",
                **style,
            )
            if dashes[lab]:
                line.lines[0].set_dashes(dashes[lab])
            # a checkpoint that fewer seeds have reached yet is a different average: hollow, with its seed count
            few = p[p.seeds < most]
            ax.plot(
                few.train_steps, few.ratio, ls="none", marker=markers[lab], ms=6, mfc="white", color=pal[lab], zorder=4
            )
            for _, r in few.iterrows():
                ax.annotate(
                    f"n={r.seeds}",
                    (r.train_steps, r.ratio),
                    xytext=(4, -10),
                    textcoords="offset points",
                    fontsize=7,
                    color=pal[lab],
                )
        if (pooled.seeds < pooled.groupby("label").seeds.transform("max")).any():
            ax.plot([], [], ls="none", marker="o", mfc="white", color="#555555", label="hollow: fewer seeds so far (n)")
        ax.axhline(1.0, color="#888888", lw=0.8, ls=":")
        ax.axhline(PAPER_LEAD, color="#333333", lw=0.8, ls="--", label="paper: more than twice")
        ax.set_xscale("log")
        ticks = sorted(t for t in pooled.train_steps.unique() if t > 0)  # the evaluated checkpoints (log axis)
        if ticks:
            ax.set_xticks(ticks)
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        _steps_axis(ax)
        ax.set(
            title=f"Lead over random on {b}",
            xlabel="pre-training steps",
            ylabel=f"goals reached by episode {LEAD_EPISODE} / random's",
        )
        ax.legend(title=None, fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    return _titled(fig, "Lead over pre-training (beyond the paper)", df)


# curriculum_dynamics: the ULEE variants it compares, and its panels (training metric, title)
DYNAMICS_VARIANTS = (MAIN, "adversarial+uniform", config.ULEE_LEARNING_PROGRESS)
DYNAMICS_PANELS = (
    ("ppo/entropy", "Pre-trained Policy's entropy (nats)"),
    ("episodes/success_rate", "intrinsic success rate (all episodes)"),
    ("curriculum/nontrivial_success", "success on goals with f(s_g) != f(s0)"),
    ("curriculum/frac_goals_in_bounds", "goals with LB <= d\u0303 <= UB"),
    ("predictor/heldout_mse", "predictor's held-out error (MSE)"),
)
# the predictor panel: the fitted predictor on the rows it trains on, on B_g's held-out slice, and the training
# rows' mean on that slice (runs with ulee.predictor_holdout > 0), line style per quantity
PREDICTOR_PANEL = (
    ("predictor/slice_train_mse", "train rows", "-"),
    ("predictor/slice_heldout_mse", "held-out slice", "--"),
    ("predictor/slice_constant_mse", "constant (training rows' mean)", ":"),
)


def predictor_slice_curves(df: pd.DataFrame) -> pd.DataFrame:
    """The predictor panel's data: per variant label, quantity and training step, the mean over seeds and the
    number of seeds (training results rows of PREDICTOR_PANEL's metrics)."""
    d = df[df.metric.isin([m for m, _, _ in PREDICTOR_PANEL])]
    d = d if "label" in d else _labelled(d)
    g = d.groupby(["label", "metric", "train_steps"]).value
    return pd.concat([g.mean().rename("mean"), g.size().rename("seeds")], axis=1).reset_index()


def _predictor_panel(ax, df: pd.DataFrame, pal: dict) -> None:
    curves = predictor_slice_curves(df)
    title = "predictor (MSE):\ntrain / held-out slice / constant"
    if curves.empty:
        ax.text(
            0.5, 0.5, "no held-out slice in these runs\n(ulee.predictor_holdout = 0)", ha="center", va="center",
            transform=ax.transAxes, fontsize=8,
        )  # fmt: skip
        ax.set(title=title, xticks=[], yticks=[])
        return
    for (lab, metric), c in curves.groupby(["label", "metric"], sort=True):
        style = {m: ls for m, _, ls in PREDICTOR_PANEL}[metric]
        ax.plot(c.train_steps, c["mean"], color=pal[lab], ls=style, lw=1.5)
    for _, name, ls in PREDICTOR_PANEL:  # the legend says which style is which quantity (colours: variants)
        ax.plot([], [], color="black", ls=ls, lw=1.5, label=name)
    ax.legend(fontsize=6, loc="upper left")
    _steps_axis(ax)
    ax.set(title=title, xlabel="pre-training steps")


def curriculum_dynamics(root) -> plt.Figure:
    """Beyond the paper: why bounded sampling works (or does not), per training batch, for ULEE bounded, uniform
    and learning progress: policy entropy, intrinsic success, goals inside the bounds and the Difficulty
    Predictor's held-out error; seeds as faint lines, their mean bold (training results, training_results)."""
    root = Path(root)
    wanted = [m for m, _ in DYNAMICS_PANELS] + [m for m, _, _ in PREDICTOR_PANEL]
    df = training_results.load(root.parent, root.name, method="ulee", metric=wanted)
    df = df[df.ablation.isin(DYNAMICS_VARIANTS) & (df.goal_mapping == "f_counts")]
    df = df.assign(label=[label(m, g, a) for m, g, a in zip(df.method, df.goal_mapping, df.ablation)])
    panels = len(DYNAMICS_PANELS) + 1
    fig, axes = plt.subplots(1, panels, figsize=(3.3 * panels, 3.3), squeeze=False)
    labels = sorted(df.label.unique())
    pal, dashes = palette(labels), _dashes(labels)
    _predictor_panel(axes[0][-1], df, pal)
    for ax, (metric, title) in zip(axes[0], DYNAMICS_PANELS):
        d = df[df.metric == metric]
        if d.empty:
            ax.text(0.5, 0.5, f"no training results\nfor {metric}", ha="center", va="center", transform=ax.transAxes)
            ax.set(title=title, xticks=[], yticks=[])
            continue
        for lab in labels:
            dl = d[d.label == lab]
            for _, g in dl.groupby("seed"):
                ax.plot(g.train_steps, g.value, color=pal[lab], lw=0.6, alpha=0.35)
            mean = dl.groupby("train_steps").value.mean()
            line = ax.plot(
                mean.index, mean.to_numpy(), color=pal[lab], lw=1.8, label=f"{lab} (n = {dl.seed.nunique()})"
            )
            if dashes[lab]:
                line[0].set_dashes(dashes[lab])
        _steps_axis(ax)
        ax.set(title=title, xlabel="pre-training steps")
    if axes[0][0].get_legend_handles_labels()[0]:
        axes[0][0].legend(title=None)
    missing = [v for v in DYNAMICS_VARIANTS if v not in set(df.ablation)]
    budget = df.groupby(["label", "seed"]).train_steps.max() if len(df) else pd.Series([0])
    presets = ",".join(sorted(df.preset.unique())) or root.name
    scale = " (CPU-scale results)" if "paper" not in presets else ""
    caption = (
        f"ULEE's curriculum during pre-training (beyond the paper); preset {presets}{scale}; "
        f"{','.join(sorted(df.benchmark.unique())) or '-'}; budget {_span(budget)} training steps per run"
        + (f"; no training results yet for {', '.join(missing)}" if missing else "")
    )
    fig.suptitle("\n".join(title_lines(caption, 3.3 * panels)), fontsize=8)
    fig.tight_layout()
    return fig


# ---- the Difficulty Predictor's reliability diagram (beyond the paper) -------------------------------------------

CALIBRATION_BINS = 10


def calibration_curves(df: pd.DataFrame, bins: int = CALIBRATION_BINS) -> pd.DataFrame:
    """The reliability diagram's points: per predictor schedule and checkpoint, the goals of every seed pooled
    and binned by d_hat (calibration_results.reliability), with the number of seeds."""
    rows = []
    for (schedule, batch), g in df.groupby(["schedule", "batch"], sort=True):
        t = calibration_results.reliability(g.d_hat, g.d_tilde, bins)
        rows.append(t.assign(schedule=schedule, batch=batch, seeds=g.seed.nunique()))
    cols = ["schedule", "batch", "seeds", "lo", "hi", "goals", "mean_predicted", "realised"]
    return pd.concat(rows, ignore_index=True)[cols] if rows else pd.DataFrame(columns=cols)


def calibration_stats(df: pd.DataFrame) -> pd.DataFrame:
    """Per schedule and checkpoint, calibration_results.stats of the pooled goals, with the seeds' range of the
    in-band slope (the legend's numbers)."""
    per_seed = calibration_results.summary(df)
    rows = []
    for (schedule, batch), g in df.groupby(["schedule", "batch"], sort=True):
        lo, hi = float(g.lower_bound.iloc[0]), float(g.upper_bound.iloc[0])
        seeds = per_seed[(per_seed.schedule == schedule) & (per_seed.batch == batch)].in_band_slope
        st = calibration_results.stats(g.d_hat, g.d_tilde, lo, hi)
        rows.append(dict(schedule=schedule, batch=batch, seeds=g.seed.nunique(), lower_bound=lo, upper_bound=hi,
                         slope_min=seeds.min(), slope_max=seeds.max(), **st))  # fmt: skip
    return pd.DataFrame(rows)


def predictor_calibration(root) -> plt.Figure:
    """Beyond the paper: is d_hat a predictor? Realised against predicted difficulty of goals drawn uniformly
    from the goal search's candidates (calibration results), one line per checkpoint, one panel per predictor
    schedule; the diagonal, the sampling band [LB, UB] shaded, the goals of each bin written beside it."""
    df = calibration_results.load(Path(root).parent, Path(root).name, method="ulee")
    schedules = sorted(df.schedule.unique()) or ["-"]
    fig, axes = plt.subplots(1, len(schedules), figsize=(6.4 * len(schedules), 4.6), squeeze=False)
    curves, stats = calibration_curves(df), calibration_stats(df)
    for ax, schedule in zip(axes[0], schedules):
        ax.plot([0, 1], [0, 1], color="grey", lw=1, ls="--", label="perfectly calibrated")
        ax.set(xlim=(0, 1), ylim=(-0.02, 1.02), xlabel="predicted difficulty d\u0302 (bin mean)")
        ax.set_ylabel("realised difficulty d\u0303 (1 - success, last K episodes)")
        if df.empty:
            ax.text(0.5, 0.5, f"no calibration results yet\n({MAKE_HINT})", ha="center", va="center",
                    transform=ax.transAxes)  # fmt: skip
            continue
        st = stats[stats.schedule == schedule]
        ax.axvspan(st.lower_bound.iloc[0], st.upper_bound.iloc[0], color="tab:green", alpha=0.08, label="[LB, UB]")
        batches = sorted(st.batch.unique())
        colours = plt.cm.viridis(np.linspace(0.1, 0.85, len(batches)))
        for colour, batch in zip(colours, batches):
            c = curves[(curves.schedule == schedule) & (curves.batch == batch) & (curves.goals > 0)]
            r = st[st.batch == batch].iloc[0]
            slope = f"{r.in_band_slope:.2f}" + (f" (seeds {r.slope_min:.2f}-{r.slope_max:.2f})" if r.seeds > 1 else "")
            seeds = f"n = {r.seeds} seed{'s' if r.seeds > 1 else ''}, {int(r.goals)} goals"
            name = (f"batch {batch}: {seeds}; in-band slope {slope}, MSE {r.mse:.3f} "
                    f"(constant {r.constant_mse:.3f}), MAE {r.mae:.3f}")  # fmt: skip
            ax.plot(c.mean_predicted, c.realised, marker="o", ms=4, lw=1.3, color=colour, label=name)
            for x, y, n in zip(c.mean_predicted, c.realised, c.goals):
                ax.annotate(str(n), (x, y), textcoords="offset points", xytext=(3, 4), fontsize=6, color=colour)
        ax.set_title(f"predictor schedule {schedule}", fontsize=9)
        ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(0.0, -0.14), frameon=False)
    presets = ",".join(sorted(df.preset.unique())) or Path(root).name
    scale = " (CPU-scale results)" if "paper" not in presets else ""
    benches = ",".join(sorted(df.benchmark.unique())) or "-"
    caption = (
        f"Difficulty Predictor calibration (beyond the paper); preset {presets}{scale}; {benches}; goals drawn "
        f"uniformly from the goal search's candidates of fresh environments, each lived one lifetime; goals of "
        f"all seeds pooled in {CALIBRATION_BINS} bins of d\u0302 (the number beside a point: its goals)"
    )
    fig.suptitle("\n".join(title_lines(caption, 6.4 * len(schedules))), fontsize=8)
    fig.tight_layout()
    return fig


def fig2_exploration(root) -> plt.Figure:
    df = select(results.load(root, protocol="exploration"), "fig2_exploration")
    benches = _panels(df)
    fig, axes = plt.subplots(1, len(benches), figsize=(4.2 * len(benches), 3.4), squeeze=False)
    for ax, b in zip(axes[0], benches):
        d = df[df.eval_benchmark == b] if not df.empty else df
        if d.empty:
            _missing_benchmark(ax, "the exploration protocol (Fig. 2)", b, df)
            continue
        curves = exploration_curves(d)
        _curves(ax, curves.assign(reached=100 * curves.reached), "episode", "reached", seeds_as_lines=True)
        ax.set(title=f"Exploration on {b}", xlabel="episode", ylabel="% of goals reached")
        _episode_axis(ax)
    return _titled(fig, "Fig. 2", df)


def _per_benchmark(df: pd.DataFrame, fig_name: str, what: str, draw, width: float = 4.4) -> plt.Figure:
    """One panel per benchmark: draw(ax, rows of that benchmark), or a panel naming the missing results."""
    benches = _panels(df)
    fig, axes = plt.subplots(1, len(benches), figsize=(width * len(benches), 3.4), squeeze=False)
    for ax, b in zip(axes[0], benches):
        d = df[df.eval_benchmark == b] if not df.empty else df
        if d.empty:
            _missing_benchmark(ax, what, b, df)
        else:
            draw(ax, d)
            ax.set_title(f"{ax.get_title()} ({b})")
    return _titled(fig, fig_name, df)


def title_lines(text: str, width_inches: float, fontsize: float = 8) -> list[str]:
    """The title's lines, each wrapped to what fits the figure's width (~0.55 em per character), so that a
    one-column figure (Fig. 3c) does not clip its provenance."""
    chars = max(30, int(width_inches * 72 / (0.55 * fontsize)))
    return [w for line in text.split("\n") for w in textwrap.wrap(line, chars, break_on_hyphens=False)]


def _titled(fig, fig_name: str, df: pd.DataFrame) -> plt.Figure:
    text = f"{fig_name} — " + (_provenance(df) if not df.empty else "no data")
    left_out = missing_benchmarks(df)
    if left_out:
        text += f"\nnot run at this preset: {', '.join(left_out)} ({PAPER_HINT})"
    lines = title_lines(text, fig.get_figwidth())
    # a long caption (several budgets, a narrow figure) takes its lines from the figure, not from the panels
    fig.set_figheight(fig.get_figheight() + TITLE_LINE_INCHES * max(0, len(lines) - 3))
    fig.suptitle("\n".join(lines), fontsize=8)
    fig.tight_layout()
    return fig


def fig3a_adaptation(root) -> plt.Figure:
    df = select(results.load(root, protocol="adaptation"), "fig3a_adaptation")

    def draw(ax, d):
        _curves(ax, adaptation_curves(d), "episode", "return")
        ax.set(title="Return per episode", xlabel="episode", ylabel="mean return")
        _episode_axis(ax)

    return _per_benchmark(df, "Fig. 3a", "the fast-adaptation protocol (Fig. 3a)", draw)


def fig3b_percentiles(root) -> plt.Figure:
    df = select(results.load(root, protocol="adaptation"), "fig3b_percentiles")

    def draw(ax, d):
        k = last_k("adaptation", d)
        _curves(ax, percentile_curves(d), "percentile", "ret")
        ax.set(title=f"Last-{k} return by task percentile", xlabel="task percentile", ylabel="mean return")

    return _per_benchmark(df, "Fig. 3b", "the fast-adaptation protocol (Fig. 3b)", draw)


def _stat_curves(root, protocol, title, fig_name, stats=(("mean", None), ("40th pct.", 40), ("20th pct.", 20))):
    """Rows: benchmarks; columns: the statistics of the per-task last-k return over training steps."""
    df = select(results.load(root, protocol=protocol), fig_name)
    benches = _panels(df)
    fig, axes = plt.subplots(len(benches), len(stats), figsize=(4.0 * len(stats), 2.9 * len(benches)), squeeze=False)
    for row, b in zip(axes, benches):
        d = df[df.eval_benchmark == b] if not df.empty else df
        if d.empty:
            for ax in row:
                _missing_benchmark(ax, f"the {protocol} protocol", b, df)
            continue
        k = last_k(protocol, d)
        for ax, (name, q) in zip(row, stats):
            curves = training_curves(d, protocol, q)
            _curves(ax, curves, "train_steps", "value")
            ax.set(title=f"{title}, {b}: {name} of last-{k}", xlabel="training steps", ylabel="return")
            _steps_axis(ax)
            _note_if_flat(ax, curves, "value")
    return _titled(fig, fig_name.split("_")[0].replace("fig", "Fig. "), df)


def fig3c_pretraining(root):
    return _stat_curves(root, "pretrain", "Pre-training", "fig3c_pretraining", stats=(("mean", None),))


def fig4_finetuning(root):
    return _stat_curves(root, "finetune", "Fine-tuning", "fig4_finetuning")


def fig5_meta_finetuning(root):
    return _stat_curves(root, "meta_finetune", "Meta fine-tuning", "fig5_meta_finetuning")


TABLE_METHODS = ("Random", "DIAYN", "DIAYN (f_grid)", "ULEE", "ULEE (f_grid)")


S0_CAPTION = {"per_episode": "a fresh s0 every episode (XLand-MiniGrid's default)", "fixed": "s0 fixed per lifetime"}


def _minigrid_s0(root) -> str:
    """How the table's MiniGrid results drew s0, from the files' metadata (files written before the field
    existed kept s0 fixed)."""
    modes = sorted(
        {
            results.metadata(f).get("s0", "fixed")
            for f in sorted(Path(root).rglob("*.parquet"))
            if f.parent.name == "minigrid"
        }
    )
    return "s0: " + " / ".join(S0_CAPTION.get(m, m) for m in modes)


def minigrid_table(root) -> tuple[str, str]:
    """(markdown, latex): mean +- std over seeds (n >= 2; "(n = 1)" otherwise) of the mean last-10 return per
    MiniGrid env, best in bold."""
    df = select(results.load(root, protocol="minigrid"), "minigrid_table")
    if df.empty:
        msg = f"No MiniGrid results under {root}/minigrid; run: `{MAKE_HINT}`."
        return msg + "\n", "% " + msg + "\n"
    k = last_k("minigrid", df)
    stats = minigrid_stats(df)
    cols = [m for m in TABLE_METHODS if m in set(stats.label)]
    envs = sorted(stats.eval_benchmark.unique())
    md = [
        f"MiniGrid: mean return over the last {k} episodes; {_provenance(df).replace(chr(10), ' ')}; "
        f"{_minigrid_s0(root)}",
        "",
        "| environment | " + " | ".join(cols) + " |",
        "|---|" + "---|" * len(cols),
    ]
    tex = [
        r"\begin{tabular}{l" + "c" * len(cols) + "}",
        r"\toprule",
        "Environment & " + " & ".join(c.replace("_", r"\_") for c in cols) + r" \\",
        r"\midrule",
    ]
    for env in envs:
        row = stats[stats.eval_benchmark == env].set_index("label")
        best = row["mean"].max()
        cells_md, cells_tex = [], []
        for c in cols:
            if c not in row.index:
                cells_md.append("–")
                cells_tex.append("--")
                continue
            m, s, n = row.loc[c, "mean"], row.loc[c, "std"], int(row.loc[c, "count"])
            # a spread needs two seeds: one seed prints its n instead of a "± 0.00"
            txt = f"{m:.2f} ± {s:.2f}" if n >= 2 else f"{m:.2f} (n = 1)"
            ttx = f"{m:.2f} $\\pm$ {s:.2f}" if n >= 2 else f"{m:.2f} ($n = 1$)"
            bold = np.isclose(m, best)
            cells_md.append(f"**{txt}**" if bold else txt)
            cells_tex.append(f"\\textbf{{{ttx}}}" if bold else ttx)
        md.append(f"| {env} | " + " | ".join(cells_md) + " |")
        tex.append(env + " & " + " & ".join(cells_tex) + r" \\")
    tex += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(md) + "\n", "\n".join(tex) + "\n"


def minigrid_stats(df: pd.DataFrame) -> pd.DataFrame:
    """The table's statistic, from its selected rows: per (eval_benchmark, label) the mean, std (ddof 1) and
    count over seeds of each seed's mean over runs of the last-k return."""
    per_env = results.per_env_last_k(df, last_k("minigrid", df), ["label", "seed", "eval_benchmark"])
    per_seed = per_env.groupby(["eval_benchmark", "label", "seed"])["return"].mean()
    return per_seed.groupby(["eval_benchmark", "label"]).agg(["mean", "std", "count"]).reset_index()


class NoResultsError(FileNotFoundError):
    """The results root holds no results of the preset to draw: nothing is rendered, nothing overwritten."""


def render_all(root="results", out=None, preset: str = "cpu", log=print) -> list[Path]:
    """Render every figure and the table of one preset from <root>/<preset> alone into `out` (default
    figures/<preset>); returns the written paths. A missing results root, or one without any results file
    of the preset, raises NoResultsError before anything is written."""
    source = results.preset_root(root, preset)
    if not Path(root).is_dir():
        raise NoResultsError(f"--results {root}: no such directory; nothing was rendered")
    if not any(f.parent.name in PROTOCOLS for f in source.glob("*/*.parquet")):
        raise NoResultsError(f"--results {root}: no results of preset {preset!r} under {source}; nothing was rendered")
    _style()
    out = Path(out) if out else Path("figures") / preset
    out.mkdir(parents=True, exist_ok=True)
    # everything is drawn into a folder beside `out` first, and moved into place only when all of it was drawn:
    # a figure that fails leaves every old file as it was
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".rendering", dir=out.parent))

    def staged(name: str, write) -> None:  # a failed write names the file it was for, not the staging copy
        try:
            write(staging / name)
        except OSError as e:
            raise OSError(e.errno, e.strerror, str(out / name)) from e

    try:
        names = []
        for name in FIGURES:
            t0 = time.perf_counter()
            fig = globals()[name](source)
            staged(f"{name}.png", lambda p, fig=fig: _save(fig, p))
            names.append((f"{name}.png", f" ({time.perf_counter() - t0:.1f}s)"))
        md, tex = minigrid_table(source)
        for ext, text in (("md", md), ("tex", tex)):
            staged(f"minigrid_table.{ext}", lambda p, text=text: io.write_text(p, text))
            names.append((f"minigrid_table.{ext}", ""))
        written = []
        for name, took in names:
            os.replace(staging / name, out / name)
            written.append(out / name)
            log(f"{out / name}{took}")
        return written
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def main(argv=None):
    ap = cli.ArgumentParser(prog="python -m ulee_core.figures", description=__doc__.split("\n")[0])
    ap.add_argument("--results", default="results", help="results root (the preset's files are in <root>/<preset>)")
    ap.add_argument("--preset", default="cpu", choices=list(results.PRESETS), help="whose results to draw")
    ap.add_argument("--out", default=None, help="output folder (default: figures/<preset>)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    render_all(args.results, args.out, args.preset)  # NoResultsError: one line, exit 2 (ulee_core.cli)
    print(f"rendered in {time.perf_counter() - t0:.1f}s")


if __name__ == "__main__":
    sys.exit(cli.run(main))

"""Figures beyond the paper: ULEE's lead over the random policy as pre-training grows, its curriculum during
pre-training (training results), and the Difficulty Predictor's reliability diagram (calibration results).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np
import pandas as pd

from ulee_core import calibration_results, training_results
from ulee_core.figures import data, draw

LEAD_DODGE = 1.04  # the lead figure's horizontal shift between labels, a factor on its log axis
PAPER_LEAD = 2.0  # "more than twice as many goals at the 20-episode mark"


def lead(rec, df: pd.DataFrame) -> plt.Figure:
    """Per seed as faint lines, the pooled ratio with its 95 % hierarchical interval, the paper's 2. A
    checkpoint evaluated on fewer seeds than the label's most is drawn hollow and says its seed count."""
    benches = data.panels(df)
    fig, axes = plt.subplots(1, len(benches), figsize=(6.2 * len(benches), 4.0), squeeze=False)
    for ax, b in zip(axes[0], benches):
        d = df[df.eval_benchmark == b] if not df.empty else df
        if d.empty or set(d.label) <= {"Random"} or "Random" not in set(d.label):
            draw.missing_panel(ax, "the exploration protocol at pre-training checkpoints", b)
            continue
        per_seed, pooled = data.lead_curves(d)
        # a seed whose random policy reached no goal has no ratio (0/0 or x/0): said, not drawn
        per_seed, pooled = (t[np.isfinite(t.ratio)] for t in (per_seed, pooled))
        if pooled.empty:
            ax.text(0.5, 0.5, f"{b}: no lead to draw\nthe random policy reached no goal", ha="center", va="center")
            ax.set(xticks=[], yticks=[], title=b)
            continue
        labels = sorted(pooled.label.unique())
        pal, styles = draw.colours_of(d), draw.dashes(labels)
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
            line = ax.errorbar(p.train_steps, p.ratio, yerr=err, lw=2, ms=4, capsize=3,
                               label=f"{lab} (n = {most} seed{'s' * (most > 1)})", **style)  # fmt: skip
            if styles[lab]:
                line.lines[0].set_dashes(styles[lab])
            # a checkpoint that fewer seeds have reached yet is a different average: hollow, with its seed count
            few = p[p.seeds < most]
            ax.plot(few.train_steps, few.ratio, ls="none", marker=markers[lab], ms=6, mfc="white", color=pal[lab],
                    zorder=4)  # fmt: skip
            for _, r in few.iterrows():
                ax.annotate(f"n={r.seeds}", (r.train_steps, r.ratio), xytext=(4, -10), textcoords="offset points",
                            fontsize=7, color=pal[lab])  # fmt: skip
        if (pooled.seeds < pooled.groupby("label").seeds.transform("max")).any():
            ax.plot([], [], ls="none", marker="o", mfc="white", color="#555555", label="hollow: fewer seeds so far (n)")
        bars = "bars: 95 % hierarchical bootstrap interval"
        ax.plot([], [], ls="none", marker="|", ms=9, color="#555555", label=bars)
        ax.plot([], [], color="#555555", lw=0.6, alpha=0.45, label="thin lines: one seed each")
        ax.axhline(1.0, color="#888888", lw=0.8, ls=":", label="random policy's level (1)")
        ax.axhline(PAPER_LEAD, color="#333333", lw=0.8, ls="--", label="paper: more than twice")
        ax.set_xscale("log")
        ticks = sorted(t for t in pooled.train_steps.unique() if t > 0)  # the evaluated checkpoints (log axis)
        if ticks:
            ax.set_xticks(ticks)
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        draw.steps_axis(ax)
        ax.set(title=f"Lead over random on {b}", xlabel="pre-training steps",
               ylabel=f"goals reached by episode {data.LEAD_EPISODE} / random's")  # fmt: skip
        draw.legend_outside(ax)
    return draw.finish(fig, rec.title, rec.caption, draw_footer(df))


def draw_footer(df: pd.DataFrame) -> str:
    return data.provenance(df) if not df.empty else "no data"


def dynamics_data(rec, root) -> pd.DataFrame:
    """ULEE's training results of the compared variants (f_counts; their runs of a former predictor schedule
    too), labelled."""
    root = Path(root)
    wanted = [m for m, _, _ in data.DYNAMICS_PANELS] + [m for m, _, _ in data.PREDICTOR_PANEL]
    df = training_results.load(root.parent, root.name, method="ulee", metric=wanted)
    compared = np.logical_or.reduce([data.same_variant(df.ablation, v) for v in data.DYNAMICS_VARIANTS])
    df = df[compared & (df.goal_mapping == "f_counts").to_numpy()]  # each under every predictor schedule run
    return data.labelled(df).assign(source_root=root.name)


def _predictor_panel(ax, df: pd.DataFrame, pal: dict) -> None:
    curves = data.predictor_slice_curves(df)
    title = "predictor: train / held-out slice / constant"
    if curves.empty:
        ax.text(0.5, 0.5, "no held-out slice in these runs\n(ulee.predictor_holdout = 0)", ha="center",
                va="center", transform=ax.transAxes, fontsize=8)  # fmt: skip
        ax.set(title=title, xticks=[], yticks=[])
        return
    for (lab, metric), c in curves.groupby(["label", "metric"], sort=True):
        style = {m: ls for m, _, ls in data.PREDICTOR_PANEL}[metric]
        ax.plot(c.train_steps, c["mean"], color=pal[lab], ls=style, lw=1.5)
    for _, name, ls in data.PREDICTOR_PANEL:  # the legend says which style is which quantity (colours: variants)
        ax.plot([], [], color="black", ls=ls, lw=1.5, label=name)
    draw.legend_outside(ax, fontsize=6)
    draw.steps_axis(ax)
    ax.set(title=title, xlabel="pre-training steps", ylabel="MSE (mean over seeds)")


def dynamics(rec, df: pd.DataFrame) -> plt.Figure:
    """Two rows of three panels: per training batch, seeds as faint lines and their mean bold; the last panel
    is the predictor's (line style per quantity)."""
    fig, grid = plt.subplots(2, 3, figsize=(12.6, 6.0), squeeze=False)
    axes = [ax for row in grid for ax in row]
    labels = sorted(df.label.unique())
    pal, styles = draw.colours_of(df) if len(df) else {}, draw.dashes(labels)
    _predictor_panel(axes[-1], df, pal)
    for ax, (metric, title, ylabel) in zip(axes, data.DYNAMICS_PANELS):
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
            (line,) = ax.plot(mean.index, mean.to_numpy(), color=pal[lab], lw=1.8,
                              label=f"{lab} (n = {dl.seed.nunique()})")  # fmt: skip
            if styles[lab]:
                line.set_dashes(styles[lab])
        draw.steps_axis(ax)
        ax.set(title=title, xlabel="pre-training steps", ylabel=ylabel)
    draw.legend_outside(axes[2])
    missing = [v for v in data.DYNAMICS_VARIANTS if v not in set(df.ablation)]
    budget = df.groupby(["label", "seed"]).train_steps.max() if len(df) else pd.Series([0])
    presets = ",".join(sorted(df.preset.unique())) or (df.source_root.iloc[0] if len(df) else "-")
    scale = " (CPU-scale results)" if "paper" not in presets else ""
    seeds = df.groupby("label").seed.unique() if len(df) else pd.Series(dtype=object)
    footer = (
        f"preset {presets}{scale}; {','.join(sorted(df.benchmark.unique())) or '-'}; budget "
        f"{data.span(budget)} training steps per run; seeds per line: "
        + ("; ".join(f"{lab} {sorted(s.tolist())}" for lab, s in seeds.items()) or "-")
        + (f"; no training results yet for {', '.join(missing)}" if missing else "")
    )
    return draw.finish(fig, rec.title, rec.caption, footer)


def calibration_data(rec, root) -> pd.DataFrame:
    df = calibration_results.load(Path(root).parent, Path(root).name, method="ulee")
    return df.assign(source_root=Path(root).name)


def calibration(rec, df: pd.DataFrame) -> plt.Figure:
    """One panel per predictor schedule: realised against predicted difficulty, one line per checkpoint, the
    diagonal, the sampling band [LB, UB] shaded, the goals of each bin written beside it."""
    schedules = sorted(df.schedule.unique()) or ["-"]
    fig, axes = plt.subplots(1, len(schedules), figsize=(6.4 * len(schedules), 4.6), squeeze=False)
    curves, stats = data.calibration_curves(df), data.calibration_stats(df)
    for ax, schedule in zip(axes[0], schedules):
        ax.plot([0, 1], [0, 1], color="grey", lw=1, ls="--", label="perfectly calibrated")
        ax.set(xlim=(0, 1), ylim=(-0.02, 1.02), xlabel="predicted difficulty d\u0302 (bin mean)")
        ax.set_ylabel("realised difficulty d\u0303 (1 - success, last K episodes)")
        if df.empty:
            ax.text(0.5, 0.5, f"no calibration results yet\n({draw.MAKE_HINT})", ha="center", va="center",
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
    presets = ",".join(sorted(df.preset.unique())) or (df.source_root.iloc[0] if len(df) else "-")
    scale = " (CPU-scale results)" if "paper" not in presets else ""
    benches = ",".join(sorted(df.benchmark.unique())) or "-"
    footer = f"preset {presets}{scale}; {benches}; seeds {sorted(df.seed.unique().tolist())}"
    return draw.finish(fig, rec.title, rec.caption, footer)

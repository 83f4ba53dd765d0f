"""The paper's figures (2, 3a-c, 4, 5) and its MiniGrid table, drawn from the rows their records select
(ulee_core.figures.records). Each draw function takes its record and its data and returns the figure.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import pandas as pd

from ulee_core import results
from ulee_core.figures import data, draw
from ulee_core.registry import RANDOM


LEGEND_INCHES = 2.6  # the legend right of the last panel (outside the data)


def _panel_grid(df: pd.DataFrame, width: float = 4.0, height: float = 3.0):
    """One panel per benchmark in a row, with room for the legend right of each."""
    benches = data.panels(df)
    fig, axes = plt.subplots(1, len(benches), figsize=((width + LEGEND_INCHES) * len(benches), height), squeeze=False)
    return fig, axes, benches


def _footer(df: pd.DataFrame, extra: str = "") -> str:
    text = data.provenance(df) if not df.empty else "no data"
    left_out = data.missing_benchmarks(df)
    if left_out:
        text += f"\nnot run at this preset: {', '.join(left_out)} ({draw.PAPER_HINT})"
    return text + (f"\n{extra}" if extra else "")


def _left_out(left: dict) -> str:
    """The caption's note of seeds dropped to keep one seed set per panel."""
    if not left:
        return ""
    said = "; ".join(f"{lab} seed{'s' * (len(s) > 1)} {', '.join(map(str, s))}" for lab, s in sorted(left.items()))
    return f". Left out to draw every line over the same seeds: {said}"


def fig2(rec, df: pd.DataFrame) -> plt.Figure:
    """Fig. 2, two panels per benchmark: (a) every series at the largest budget all of them share (the paper
    compares equal budgets), (b) the series trained beyond it, each at its own budget, with the random policy."""
    benches = data.panels(df)
    fig, axes = plt.subplots(1, 2 * len(benches), figsize=(4.3 * 2 * len(benches), 3.3), squeeze=False)
    notes = []
    for k, b in enumerate(benches):
        a, longer = axes[0][2 * k], axes[0][2 * k + 1]
        d = df[df.eval_benchmark == b] if not df.empty else df
        if d.empty:
            for ax in (a, longer):
                draw.missing_panel(ax, "the exploration protocol (Fig. 2)", b)
            continue
        equal, budget = data.equal_budget(d)
        beyond = data.longer_budgets(d, budget) if budget is not None else d.iloc[:0]
        for ax, rows, what in (
            (a, equal, f"equal budget, {draw.millions(budget)} steps" if budget else "each run's own budget"),
            (longer, beyond, f"beyond {draw.millions(budget)}: own budgets" if budget else ""),
        ):
            if rows.empty or set(rows.label) <= {"Random"}:
                ax.text(0.5, 0.5, "no series trained beyond\nthe equal budget", ha="center", va="center",
                        transform=ax.transAxes, fontsize=8)  # fmt: skip
                ax.set(xticks=[], yticks=[], title=f"{b}: {what}")
                continue
            c = data.exploration_curves(rows)
            c = c.assign(reached=100 * c.reached)
            draw.curves(ax, c, "episode", "reached", seeds_as_lines=True, colours=draw.colours_of(rows))
            ax.set(title=f"{b}: {what}", xlabel="episode", ylabel="% of goals reached", ylim=(0, 100))
            draw.episode_axis(ax)
            draw.legend_outside(ax)
        if budget is not None and len(beyond):
            trained = beyond[beyond.method != RANDOM.name].groupby("label").train_steps.max()
            steps = ", ".join(f"{lab} {draw.millions(s)}" for lab, s in trained.items())
            notes.append(f"right panel: {steps}")
    return draw.finish(fig, rec.title, rec.caption, _footer(df, "; ".join(notes)))


def fig3a(rec, df: pd.DataFrame) -> plt.Figure:
    fig, axes, benches = _panel_grid(df)
    for ax, b in zip(axes[0], benches):
        d = df[df.eval_benchmark == b] if not df.empty else df
        if d.empty:
            draw.missing_panel(ax, "the fast-adaptation protocol (Fig. 3a)", b)
            continue
        draw.curves(ax, data.adaptation_curves(d), "episode", "return", colours=draw.colours_of(d))
        ax.set(title=f"{b}: return per episode", xlabel="episode", ylabel="mean return")
        draw.episode_axis(ax)
        draw.legend_outside(ax)
    return draw.finish(fig, rec.title, rec.caption, _footer(df))


def fig3b(rec, df: pd.DataFrame) -> plt.Figure:
    fig, axes, benches = _panel_grid(df)
    notes = []
    for ax, b in zip(axes[0], benches):
        d = df[df.eval_benchmark == b] if not df.empty else df
        if d.empty:
            draw.missing_panel(ax, "the fast-adaptation protocol (Fig. 3b)", b)
            continue
        k = data.last_k("adaptation", d)
        c = data.percentile_curves(d)
        draw.curves(ax, c, "percentile", "ret", colours=draw.colours_of(d))
        start = data.first_nonzero(c, "percentile", "ret")
        if start is not None and start > 0:  # below it every line is 0: the panel shows where the data live
            ax.set_xlim(max(0.0, start - 5), 100)
            notes.append(f"{b}: every percentile below {start:.0f} is 0 for every line (not shown)")
        draw.note_if_flat(ax, c, "ret")
        ax.set(title=f"{b}: last-{k} return", xlabel="task percentile", ylabel="mean return")
        draw.legend_outside(ax)
    return draw.finish(fig, rec.title, rec.caption, _footer(df, "; ".join(notes)))


STATS = (("mean", None), ("40th pct.", 40), ("20th pct.", 20))


def training_stats(rec, df: pd.DataFrame, stats=STATS, reference: dict | None = None) -> plt.Figure:
    """Figs. 3c, 4, 5. Rows: benchmarks; columns: statistics over tasks of the per-task last-k return, over
    training steps; every line of a panel over one seed set (data.common_seeds), joined along its run's
    evaluation grid (data.evaluation_grid). reference: benchmark -> a level drawn dotted (3c: random's)."""
    benches = data.panels(df)
    fig, axes = plt.subplots(len(benches), len(stats), figsize=(4.1 * len(stats) + 1.8, 2.9 * len(benches)),
                             squeeze=False)  # fmt: skip
    notes = ""
    shown = []
    for row, b in zip(axes, benches):
        d = df[df.eval_benchmark == b] if not df.empty else df
        if d.empty:
            for ax in row:
                draw.missing_panel(ax, f"the {rec.protocol} protocol", b)
            continue
        d, _, left = data.common_seeds(data.evaluation_grid(d))
        notes += _left_out(left)
        shown.append(d)
        k = data.last_k(rec.protocol, d)
        for ax, (name, q) in zip(row, stats):
            c = data.training_curves(d, rec.protocol, q)
            draw.curves(ax, c, "train_steps", "value", colours=draw.colours_of(d))
            level = (reference or {}).get(b)
            if level is not None and q is None:
                ax.axhline(level, color="#555555", lw=1, ls=":", label="random policy")
            ax.set(title=f"{b}: {name} of last-{k}", xlabel="training steps", ylabel="return")
            draw.steps_axis(ax)
            draw.note_if_flat(ax, c, "value")
        draw.legend_outside(row[-1])
    drawn = pd.concat(shown) if shown else df
    return draw.finish(fig, rec.title, rec.caption + notes, _footer(drawn))


def fig3c(rec, both) -> plt.Figure:
    df, adaptation = both
    levels = {b: data.random_level(adaptation, b) for b in data.panels(df)} if len(adaptation) else {}
    return training_stats(
        rec, df, stats=(("mean", None),), reference={b: v for b, v in levels.items() if v is not None}
    )


def fig4(rec, df):
    return training_stats(rec, df)


def fig5(rec, df):
    return training_stats(rec, df)


S0_CAPTION = {"per_episode": "a fresh s0 every episode (XLand-MiniGrid's default)", "fixed": "s0 fixed per lifetime"}


def minigrid_s0(root) -> str:
    """How the table's MiniGrid results drew s0, from the files' metadata (files written before the field
    existed kept s0 fixed)."""
    from pathlib import Path

    modes = sorted(
        {
            results.metadata(f).get("s0", "fixed")
            for f in sorted(Path(root).rglob("*.parquet"))
            if f.parent.name == "minigrid"
        }
    )
    return "s0: " + " / ".join(S0_CAPTION.get(m, m) for m in modes)


def minigrid_table(rec, both) -> tuple[str, str]:
    """(markdown, latex): mean +- std over seeds (n >= 2; "(n = 1)" otherwise) of the mean last-10 return per
    MiniGrid env; bold only where the best's seed range lies above every other's (data.minigrid_best)."""
    df, root = both
    if df.empty:
        msg = f"No MiniGrid results under {root}/minigrid; run: `{draw.MAKE_HINT}`."
        return msg + "\n", "% " + msg + "\n"
    k = data.last_k("minigrid", df)
    stats = data.minigrid_stats(df)
    bold = data.minigrid_best(stats)
    cols = [m for m in data.TABLE_METHODS if m in set(stats.label)]
    envs = sorted(stats.eval_benchmark.unique())
    runs = df.groupby(["label", "seed", "eval_benchmark"]).env_index.nunique()
    md = [
        f"MiniGrid: mean return over the last {k} episodes, mean ± std over seeds (n per cell: "
        f"{data.span(stats['count'])} seeds, each the mean of {data.span(runs)} runs of {int(df.episode.max())} "
        f"episodes); bold: the best mean where its lowest seed beats every other method's highest seed (otherwise "
        f"within the seeds' noise: no bold); {data.provenance(df).replace(chr(10), ' ')}; {minigrid_s0(root)}",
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
            is_bold = (env, c) in bold
            cells_md.append(f"**{txt}**" if is_bold else txt)
            cells_tex.append(f"\\textbf{{{ttx}}}" if is_bold else ttx)
        md.append(f"| {env} | " + " | ".join(cells_md) + " |")
        tex.append(env + " & " + " & ".join(cells_tex) + r" \\")
    tex += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(md) + "\n", "\n".join(tex) + "\n"

"""How the figures draw: fixed style and colours, curves with their seed bands, axes, the caption on top and the
provenance footer, legends outside the data, tick labels that do not collide, and deterministic PNG files.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from ulee_core import io, plans  # noqa: E402
from ulee_core.figures import data  # noqa: E402

CPU_BENCHMARKS = plans.PLANS["cpu"].benchmarks  # a missing panel of these: the cpu plan writes it
MAKE_HINT = "make reproduce PRESET=cpu"
PAPER_HINT = "make reproduce PRESET=paper"
CAPTION_PT, FOOTER_PT = 8.0, 6.5
LINE_INCHES = 1.3 / 72  # one line of text per point of font size


def style():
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


def palette(labels) -> dict:
    """The fixed colour of each label (data.colour), for every figure."""
    return {lab: data.colour(lab) for lab in labels}


def dashes(labels) -> dict:
    """A line style per label so ablations of one method, and its runs of a former predictor schedule
    ("ULEE [dp …]", drawn in the same colour), stay apart."""
    styles = ["", (4, 2), (1, 1.5), (6, 2, 1, 2), (3, 1, 1, 1, 1, 1)]
    seen: dict[str, int] = {}
    out = {}
    for lab in sorted(labels):
        base = lab.split(" (")[0].split(" [")[0]
        out[lab] = styles[seen.get(base, 0) % len(styles)]
        seen[base] = seen.get(base, 0) + 1
    return out


def millions(x, _pos=None) -> str:
    """Training steps as the paper writes them: 10.5M, 1B, 0."""
    if x == 0:
        return "0"
    if abs(x) >= 1e9:
        return f"{x / 1e9:.3g}B"
    return f"{x / 1e6:.3g}M"


def steps_axis(ax) -> None:
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(millions))


def episode_axis(ax) -> None:
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))


def note_if_flat(ax, curves: pd.DataFrame, y: str) -> None:
    """A panel whose every plotted value is 0 says so (Fig. 4's percentiles at CPU scale)."""
    if len(curves) and np.allclose(curves[y].to_numpy(float), 0.0):
        ax.text(0.5, 0.55, "every value is 0 at this budget", ha="center", transform=ax.transAxes, fontsize=8)


def missing_panel(ax, what: str, bench: str) -> None:
    hint = MAKE_HINT if bench in CPU_BENCHMARKS else PAPER_HINT
    ax.text(0.5, 0.5, f"{bench}: no results for\n{what}\nrun: {hint}", ha="center", va="center", transform=ax.transAxes)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(bench)


def seed_stats(curves: pd.DataFrame, x: str, y: str) -> pd.DataFrame:
    """Per (label, x): the mean over seeds and the seeds' range (min, max) and count: what curves() draws."""
    g = curves.groupby(["label", x])[y]
    return pd.concat(
        [g.mean().rename("mean"), g.min().rename("low"), g.max().rename("high"), g.size().rename("seeds")], axis=1
    ).reset_index()


def curves(ax, curves_df: pd.DataFrame, x: str, y: str, seeds_as_lines: bool = False, colours=None) -> None:
    """Per label the mean over seeds (bold, markers) and, where it has two seeds or more, the seeds' range
    shaded (min to max: within the quantity's own range, unlike a std band); seeds_as_lines: each seed a thin
    line in its label's colour instead. The legend names each line with its n."""
    labels = sorted(curves_df.label.unique())
    pal = colours or palette(labels)
    styles = dashes(labels)
    st = seed_stats(curves_df, x, y)
    for lab in labels:
        s = st[st.label == lab].sort_values(x)
        n = int(curves_df[curves_df.label == lab].seed.nunique())
        if seeds_as_lines:
            for _, g in curves_df[curves_df.label == lab].sort_values(x).groupby("seed"):
                ax.plot(g[x], g[y], color=pal[lab], lw=0.7, alpha=0.5)
        elif n >= 2:
            ax.fill_between(s[x], s.low, s.high, color=pal[lab], alpha=0.15, lw=0)
        (line,) = ax.plot(s[x], s["mean"], color=pal[lab], lw=2, marker="o", ms=3, label=f"{lab} (n = {n})")
        if styles[lab]:
            line.set_dashes(styles[lab])


def colours_of(df: pd.DataFrame) -> dict:
    """label -> colour of a labelled frame (data.labelled: renamed lines keep their method's colour)."""
    return dict(zip(df.label, df.colour)) if "colour" in df else palette(df.label.unique())


def legend_outside(ax, **kw) -> None:
    """The legend right of the axes, outside the data area (it hid the curves inside)."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False, borderaxespad=0.0, **kw)


def title_lines(text: str, width_inches: float, fontsize: float = CAPTION_PT) -> list[str]:
    """The text's lines, each wrapped to what fits the figure's width (~0.55 em per character), so that a
    one-column figure (Fig. 3c) does not clip its caption."""
    chars = max(30, int(width_inches * 72 / (0.55 * fontsize)))
    return [w for line in text.split("\n") for w in textwrap.wrap(line, chars, break_on_hyphens=False)]


def thin_tick_labels(fig) -> None:
    """Hide the x tick labels that would overlap the one before them (the lead figure's log axis crowds its
    later checkpoints: "15.7M" ran into "21M"); the first label of each axis stays."""
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:
        last = None
        for t in ax.get_xticklabels():
            if not t.get_visible() or not t.get_text():
                continue
            box = t.get_window_extent(renderer)
            if last is not None and box.x0 < last.x1 + 2:  # 2 px apart at least
                t.set_visible(False)
                continue
            last = box


def finish(fig, title: str, caption: str, footer: str) -> plt.Figure:
    """The caption on top ("<title>: what is plotted, over what, the bands, the n"), the provenance in a small
    footer (preset, benchmark, budget, evaluation size, seeds), each wrapped to the figure's width; the figure
    grows by the lines they take, so the panels keep their size."""
    width = fig.get_figwidth()
    top = title_lines(f"{title}: {caption}", width, CAPTION_PT)
    bottom = title_lines(footer, width, FOOTER_PT) if footer else []
    top_in, bottom_in = len(top) * CAPTION_PT * LINE_INCHES + 0.1, len(bottom) * FOOTER_PT * LINE_INCHES + 0.08
    panels_in = fig.get_figheight()
    fig.set_figheight(panels_in + top_in + bottom_in)
    h = fig.get_figheight()
    fig.suptitle("\n".join(top), fontsize=CAPTION_PT, y=1 - 0.04 / h, va="top")
    if bottom:
        fig.text(0.01, 0.02 / h, "\n".join(bottom), fontsize=FOOTER_PT, color="#555555", ha="left", va="bottom")
    fig.tight_layout(rect=(0, bottom_in / h, 1, 1))  # tight_layout makes room for the suptitle itself
    thin_tick_labels(fig)
    fig._ulee_description = f"{title}: {caption}\n{footer}"  # the PNG's Description (save())
    return fig


def save(fig, path: Path) -> None:
    """A PNG without a timestamp (the same figure gives the same bytes), its caption and provenance in the
    file's Description."""
    meta = {"Software": None, "Description": getattr(fig, "_ulee_description", None)}
    io.atomic(path, lambda tmp: fig.savefig(tmp, format="png", metadata=meta))
    plt.close(fig)

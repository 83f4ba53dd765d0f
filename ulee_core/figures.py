"""Every paper figure and the MiniGrid table, rendered from results/ only (`python -m ulee_core.figures`).

Deterministic: fixed rcParams, a fixed method -> colour map, PNG files without a timestamp (metadata
Software=None), sorted inputs; the same results give the same bytes. Each figure states the preset and budget
it shows; a figure whose data are missing is drawn as a panel that says so and names the command to run.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import seaborn as sns  # noqa: E402

from ulee_core import io, registry, results  # noqa: E402
from ulee_core.protocols import PROTOCOLS  # noqa: E402

MAKE_HINT = "make reproduce PRESET=cpu"
# colourblind palette, one fixed colour per method label (ulee_core.registry)
COLORS = {**{m.label: m.colour for m in registry.RESULT_METHODS.values()}, **registry.VARIANT_COLOURS}
FIGURES = (
    "fig2_exploration",
    "fig3a_adaptation",
    "fig3b_percentiles",
    "fig3c_pretraining",
    "fig4_finetuning",
    "fig5_meta_finetuning",
)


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
    if ablation and ablation != "adversarial+bounded":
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
    trained = df.train_steps[df.method != "random"]
    budget = int(trained.max()) if len(trained) else 0  # curves: their last evaluation point
    return (
        f"preset {presets}{scale}; pre-trained on {benches}; budget {budget:,} training steps per run;\n"
        f"{_span(runs)} envs x {eps} episodes per evaluation; n = {len(seeds)} seed{'s' * (len(seeds) > 1)} {seeds}"
    )


def _missing(ax, what: str):
    ax.text(0.5, 0.5, f"no results for {what}\nrun: {MAKE_HINT}", ha="center", va="center", transform=ax.transAxes)
    ax.set_xticks([])
    ax.set_yticks([])


def _save(fig, path: Path):
    io.atomic(path, lambda tmp: fig.savefig(tmp, format="png", metadata={"Software": None}))
    plt.close(fig)


def _last_k(protocol: str, df: pd.DataFrame) -> int:
    return min(PROTOCOLS[protocol].last_k, int(df.episode.max()))


def _palette(labels) -> dict:
    """The fixed colour of each label (its method's; variants by their base method's), for every figure."""
    return {lab: COLORS.get(lab, COLORS.get(lab.split(" (")[0], "#333333")) for lab in labels}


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
    pal, dashes = _palette(labels), _dashes(labels)
    data = data.sort_values(["label", "seed", x])
    if seeds_as_lines:
        sns.lineplot(
            data=data,
            x=x,
            y=y,
            hue="label",
            units="seed",
            estimator=None,
            palette=pal,
            lw=0.6,
            alpha=0.4,
            legend=False,
            ax=ax,
            hue_order=labels,
        )
    n_seeds = data.groupby("label").seed.nunique()
    sns.lineplot(
        data=data,
        x=x,
        y=y,
        hue="label",
        style="label",
        dashes=dashes,
        palette=pal,
        hue_order=labels,
        style_order=labels,
        errorbar=None if seeds_as_lines or n_seeds.max() < 2 else "sd",
        lw=2,
        marker="o",
        ms=3,
        ax=ax,
    )
    ax.legend(title=None)


def fig2_exploration(root) -> plt.Figure:
    df = _labelled(results.load(root, protocol="exploration"))
    benches = sorted(df.eval_benchmark.unique()) or ["(none)"]
    fig, axes = plt.subplots(1, len(benches), figsize=(4.2 * len(benches), 3.3), squeeze=False)
    for ax, b in zip(axes[0], benches):
        d = df[df.eval_benchmark == b]
        if d.empty:
            _missing(ax, "the exploration protocol (Fig. 2)")
            continue
        rows = []
        for (lab, seed), g in d.groupby(["label", "seed"]):
            curve = results.reached_curve(results.episodes_matrix(g, "success"))
            rows += [dict(label=lab, seed=seed, episode=j + 1, reached=v) for j, v in enumerate(curve)]
        _curves(ax, pd.DataFrame(rows), "episode", "reached", seeds_as_lines=True)
        ax.set(title=f"Exploration on {b}", xlabel="episode", ylabel="fraction of goals reached")
    return _titled(fig, "Fig. 2", df)


def _single_panel(df: pd.DataFrame, fig_name: str, what: str, draw) -> plt.Figure:
    """One-axis figure: draw(ax) on the data, or a panel naming the missing protocol."""
    fig, ax = plt.subplots(figsize=(4.8, 3.3))
    if df.empty:
        _missing(ax, what)
    else:
        draw(ax)
    return _titled(fig, fig_name, df)


def _titled(fig, fig_name: str, df: pd.DataFrame) -> plt.Figure:
    fig.suptitle(f"{fig_name} — " + (_provenance(df) if not df.empty else "no data"), fontsize=8)
    fig.tight_layout()
    return fig


def fig3a_adaptation(root) -> plt.Figure:
    df = _labelled(results.load(root, protocol="adaptation"))

    def draw(ax):
        per = df.groupby(["label", "seed", "episode"], as_index=False)["return"].mean()
        _curves(ax, per, "episode", "return")
        ax.set(title="Fast adaptation: return per episode", xlabel="episode", ylabel="mean return")

    return _single_panel(df, "Fig. 3a", "the fast-adaptation protocol (Fig. 3a)", draw)


def fig3b_percentiles(root) -> plt.Figure:
    df = _labelled(results.load(root, protocol="adaptation"))

    def draw(ax):
        k = _last_k("adaptation", df)
        per_env = results.per_env_last_k(df, k, ["label", "seed"])
        qs = np.arange(0, 101, 5)
        rows = [
            dict(label=lab, seed=seed, percentile=q, ret=np.percentile(g["return"], q))
            for (lab, seed), g in per_env.groupby(["label", "seed"])
            for q in qs
        ]
        _curves(ax, pd.DataFrame(rows), "percentile", "ret")
        ax.set(
            title=f"Return over the last {k} episodes by task percentile",
            xlabel="task percentile",
            ylabel="mean return",
        )

    return _single_panel(df, "Fig. 3b", "the fast-adaptation protocol (Fig. 3b)", draw)


def _stat_curves(root, protocol, title, fig_name, stats=(("mean", None), ("40th pct.", 40), ("20th pct.", 20))):
    df = _labelled(results.load(root, protocol=protocol))
    fig, axes = plt.subplots(1, len(stats), figsize=(4.0 * len(stats), 3.3), squeeze=False)
    if df.empty:
        for ax in axes[0]:
            _missing(ax, f"the {protocol} protocol ({fig_name})")
    else:
        k = _last_k(protocol, df)
        per_env = results.per_env_last_k(df, k, ["label", "seed", "train_steps"])
        for ax, (name, q) in zip(axes[0], stats):
            agg = per_env.groupby(["label", "seed", "train_steps"])["return"]
            s = (agg.mean() if q is None else agg.quantile(q / 100)).rename("value").reset_index()
            _curves(ax, s, "train_steps", "value")
            ax.set(title=f"{title}: {name} of last-{k} return", xlabel="training steps", ylabel="return")
            ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    return _titled(fig, fig_name, df)


def fig3c_pretraining(root):
    return _stat_curves(root, "pretrain", "Pre-training", "Fig. 3c", stats=(("mean", None),))


def fig4_finetuning(root):
    return _stat_curves(root, "finetune", "Fine-tuning on fixed tasks", "Fig. 4")


def fig5_meta_finetuning(root):
    return _stat_curves(root, "meta_finetune", "Meta fine-tuning", "Fig. 5")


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
    df = _labelled(results.load(root, protocol="minigrid"))
    if df.empty:
        msg = f"No MiniGrid results under {root}/minigrid; run: `{MAKE_HINT}`."
        return msg + "\n", "% " + msg + "\n"
    k = _last_k("minigrid", df)
    per_env = results.per_env_last_k(df, k, ["label", "seed", "eval_benchmark"])
    per_seed = per_env.groupby(["eval_benchmark", "label", "seed"])["return"].mean()
    stats = per_seed.groupby(["eval_benchmark", "label"]).agg(["mean", "std", "count"]).reset_index()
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


def render_all(root="results", out="figures", log=print) -> list[Path]:
    """Render every figure and the table; returns the written paths."""
    _style()
    out = Path(out)
    written = []
    for name in FIGURES:
        t0 = time.perf_counter()
        fig = globals()[name](root)
        path = out / f"{name}.png"
        _save(fig, path)
        written.append(path)
        log(f"{path} ({time.perf_counter() - t0:.1f}s)")
    md, tex = minigrid_table(root)
    for ext, text in (("md", md), ("tex", tex)):
        path = out / f"minigrid_table.{ext}"
        io.write_text(path, text)
        written.append(path)
        log(str(path))
    return written


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m ulee_core.figures", description=__doc__.split("\n")[0])
    ap.add_argument("--results", default="results")
    ap.add_argument("--out", default="figures")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    render_all(args.results, args.out)
    print(f"rendered in {time.perf_counter() - t0:.1f}s")


if __name__ == "__main__":
    main()

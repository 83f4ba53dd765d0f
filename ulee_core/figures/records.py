"""One record per figure (and the MiniGrid table): its name, its caption, the results it draws (protocol and
series: the plans are tested against them), its data function and its draw function. A new figure is one
record in FIGURES; render_all draws it and the plan's figures task lists it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ulee_core import config, results
from ulee_core.figures import beyond, data, paper
from ulee_core.figures.data import MAIN, ULEE_VARIANTS, Series
from ulee_core.registry import RANDOM


@dataclasses.dataclass(frozen=True)
class Figure:
    """A figure (or table) of one preset, drawn from its results alone."""

    name: str
    """Output stem: figures/<preset>/<name>.png (a table: <name>.md and <name>.tex)."""
    title: str
    """How the paper (or this project) names it: "Fig. 2"."""
    caption: str
    """What is plotted, over what, what the bands or bars are and the n per line (the provenance footer adds
    preset, benchmark, budget and seeds)."""
    draw: Callable[[Figure, Any], Any]
    """(record, data) -> a matplotlib figure (a table: (markdown, latex))."""
    protocol: str | None = None
    """The results protocol it reads (None: training or calibration results, via `data`)."""
    series: tuple[Series, ...] = ()
    """The lines it draws: every results key the plans must write for it."""
    data: Callable[[Figure, Path], Any] | None = None
    """(record, <results>/<preset>) -> what draw takes; None: its series' rows (selected)."""
    every_checkpoint: bool = False
    """A one-evaluation protocol's figure that draws every checkpoint, not one per run."""
    names: tuple[tuple[str, str], ...] = ()
    """Label renames: what its lines are ("PPO fine-tuned from ULEE")."""
    table: bool = False
    """A table (markdown and LaTeX), not a PNG."""

    def __post_init__(self):
        if self.protocol is None and self.data is None:
            raise ValueError(f"Figure {self.name!r}: give a protocol (and its series) or a data function")
        if self.protocol is not None and self.protocol not in results.PROTOCOLS:
            raise ValueError(f"Figure {self.name!r}: protocol={self.protocol!r}; allowed: {list(results.PROTOCOLS)}")

    def rows(self, root) -> Any:
        """What draw takes, from <results>/<preset>."""
        if self.data is not None:
            return self.data(self, Path(root))
        return selected(self, results.load(root, protocol=self.protocol))

    def render(self, root) -> Any:
        return self.draw(self, self.rows(root))


def selected(rec: Figure, df, display_names: bool = True):
    names = dict(rec.names) if display_names else None
    return data.select_rows(df, rec.protocol, rec.series, rec.every_checkpoint, names)


def _with_random_adaptation(rec: Figure, root: Path):
    """Fig. 3c's rows and the random policy's fast-adaptation rows (its level)."""
    adaptation = results.load(root, protocol="adaptation")
    return selected(rec, results.load(root, protocol=rec.protocol)), adaptation[adaptation.method == RANDOM.name]


def _with_root(rec: Figure, root: Path):
    return selected(rec, results.load(root, protocol=rec.protocol)), root


PRETRAINED = (*(Series.of("ulee", v, "f_counts") for v in ULEE_VARIANTS), Series.of("diayn", "", "f_counts"))
ULEE_GRID = Series.of("ulee", MAIN, "f_grid", ("4rooms-small",))  # the paper's f_grid runs: 4Rooms-Small only
SEED_RANGE = "shading: the range over seeds (lowest to highest seed)"

FIGURES: dict[str, Figure] = {
    f.name: f
    for f in (
        Figure(
            "fig_lead_vs_pretraining",
            "Lead over pre-training (beyond the paper)",
            f"goals reached by episode {data.LEAD_EPISODE} in fresh mu_eval environments, over the random "
            "policy's on the same environments, at each evaluated pre-training checkpoint; bold: the ratio of "
            "the means over every (seed, environment), bars: its 95 % hierarchical bootstrap interval (seeds, "
            "then environments); thin: each seed",
            beyond.lead,
            "exploration",
            (
                Series.of(RANDOM.name),
                Series.of("ulee", MAIN, "f_counts"),
                Series.of("ulee", config.ULEE_LEARNING_PROGRESS, "f_counts"),
                Series.of("diayn", "", "f_counts"),
            ),
            every_checkpoint=True,
        ),
        Figure(
            "fig2_exploration",
            "Fig. 2",
            "% of fresh mu_eval environments whose goal (unknown to the agent) was reached by episode j; thin: "
            "each seed, bold: their mean. Left: every method at the largest budget all were evaluated at (the "
            "paper compares equal budgets); right: the methods trained beyond it, at their own budget",
            paper.fig2,
            "exploration",
            (Series.of(RANDOM.name), *PRETRAINED),
            every_checkpoint=True,
        ),
        # Fig. 3a-c also compare ULEE's f_grid pre-training on 4Rooms-Small ("across all views, using f_counts
        # over f_grid during pre-training yields better results for ULEE")
        Figure(
            "fig3a_adaptation",
            "Fig. 3a",
            f"mean return of episode j over mu_eval tasks (fast adaptation, one lifetime per task); bold: the "
            f"mean over seeds, {SEED_RANGE}",
            paper.fig3a,
            "adaptation",
            (Series.of(RANDOM.name), *PRETRAINED, ULEE_GRID),
        ),
        Figure(
            "fig3b_percentiles",
            "Fig. 3b",
            f"per task, the mean return of its last k episodes; its percentiles over tasks; bold: the mean over "
            f"seeds, {SEED_RANGE}",
            paper.fig3b,
            "adaptation",
            (Series.of(RANDOM.name), *PRETRAINED, ULEE_GRID),
        ),
        Figure(
            "fig3c_pretraining",
            "Fig. 3c",
            "mean over fresh mu_eval tasks of each task's last-k return, at the checkpoints a run keeps every "
            f"few batches (and its last), one line per series; bold: the mean over seeds, {SEED_RANGE}; dotted: "
            "the random policy's mean return (its fast-adaptation runs)",
            paper.fig3c,
            "pretrain",
            (*PRETRAINED, ULEE_GRID),
            data=_with_random_adaptation,
        ),
        Figure(
            "fig4_finetuning",
            "Fig. 4",
            "PPO on the seed's fixed mu_eval tasks, from scratch or fine-tuned from a pre-trained checkpoint: "
            f"mean, 40th and 20th percentile over tasks of the last-k return; bold: the mean over seeds, "
            f"{SEED_RANGE}; every line of a panel over the same seeds",
            paper.fig4,
            "finetune",
            (
                Series.of("ppo"),
                Series.of("rnd"),
                Series.of("ulee", MAIN, "f_counts"),
                Series.of("diayn", "", "f_counts"),
            ),
            names=(
                ("PPO", "PPO from scratch"),
                ("RND", "RND from scratch"),
                ("ULEE", "PPO fine-tuned from ULEE"),
                ("DIAYN", "PPO fine-tuned from DIAYN"),
            ),
        ),
        Figure(
            "fig5_meta_finetuning",
            "Fig. 5",
            "RL² (meta-learning) on the seed's fixed mu_eval tasks, from scratch or from ULEE's pre-trained "
            f"policy: mean, 40th and 20th percentile over tasks of the last-k return; bold: the mean over seeds, "
            f"{SEED_RANGE}; every line of a panel over the same seeds",
            paper.fig5,
            "meta_finetune",
            (Series.of("rl2"), Series.of("ulee", MAIN, "f_counts"), ULEE_GRID),
            names=(("RL2", "RL² from scratch"), ("ULEE", "RL² from ULEE"), ("ULEE (f_grid)", "RL² from ULEE (f_grid)")),
        ),
        Figure(
            "curriculum_dynamics",
            "ULEE's curriculum during pre-training (beyond the paper)",
            "per training batch of ULEE bounded, uniform and learning progress: the policy's entropy, intrinsic "
            "success, success on goals that change the observation, goals inside the sampling bounds, and the "
            "Difficulty Predictor's errors; thin: each seed, bold: their mean",
            beyond.dynamics,
            data=beyond.dynamics_data,
        ),
        Figure(
            "predictor_calibration",
            "Difficulty Predictor calibration (beyond the paper)",
            "goals drawn uniformly from the goal search's candidates of fresh environments, each lived one "
            f"lifetime; realised against predicted difficulty, the goals of all seeds pooled in "
            f"{data.CALIBRATION_BINS} bins of d\u0302 (the number beside a point: its goals); one line per "
            "checkpoint, one panel per predictor schedule",
            beyond.calibration,
            data=beyond.calibration_data,
        ),
        # the table's benchmark is the one its pre-training ran on (the paper: 4Rooms-Small)
        Figure(
            "minigrid_table",
            "MiniGrid table",
            "mean return over the last k episodes",
            paper.minigrid_table,
            "minigrid",
            (
                Series.of(RANDOM.name),
                Series.of("diayn", "", "f_counts"),
                Series.of("diayn", "", "f_grid"),
                Series.of("ulee", MAIN, "f_counts"),
                Series.of("ulee", MAIN, "f_grid"),
            ),
            data=_with_root,
            table=True,
        ),
    )
}


def register(fig: Figure) -> Figure:
    """Add a figure (a test's or a user's own): render_all draws it, the plan's figures task lists it."""
    if fig.name in FIGURES:
        raise ValueError(f"figure {fig.name!r} is already registered; registered: {list(FIGURES)}")
    FIGURES[fig.name] = fig
    return fig


def unregister(name: str) -> None:
    FIGURES.pop(name, None)


def needs_table() -> dict[str, tuple[str, tuple[Series, ...]]]:
    """figure -> (protocol, series) of every record that reads results of a protocol."""
    return {f.name: (f.protocol, f.series) for f in FIGURES.values() if f.protocol is not None}


def needs(benchmarks, seeds, minigrid_benchmark: str) -> set[results.Output]:
    """The results (protocol and run key) of every series the figures and the table draw for these benchmarks
    and seeds (the random policy's MiniGrid runs have benchmark "")."""
    out = set()
    for protocol, series in needs_table().values():
        for sr in series:
            if protocol == "minigrid":
                b = [minigrid_benchmark if sr.key.method != RANDOM.name else ""]
            else:
                b = [x for x in benchmarks if not sr.benchmarks or x in sr.benchmarks]
            out |= {
                results.Output(protocol, dataclasses.replace(sr.key, benchmark=x, seed=seed))
                for x in b
                for seed in seeds
            }
    return out


def select(df, name: str, display_names: bool = True):
    """The rows of a protocol's results that figure `name` draws (its series), labelled (display_names: with
    the figure's own names for its lines, else the methods' labels)."""
    return selected(FIGURES[name], df, display_names)


def render(name: str, root) -> Any:
    """Figure `name` drawn from <results>/<preset>."""
    return FIGURES[name].render(root)

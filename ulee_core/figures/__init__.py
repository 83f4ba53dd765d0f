"""Every paper figure and the MiniGrid table of one preset, rendered from its results alone
(`python -m ulee_core.figures --preset cpu`: results/cpu/ -> figures/cpu/).

    records   one record per figure: name, caption, the results it needs, its data and draw functions
    data      what each figure plots (selection, seed sets, budgets, one function per figure's points)
    draw      how: style, colours, seed bands, captions and footers, legends, tick labels, PNG files
    paper     the paper's figures and table;  beyond   the lead, curriculum and calibration figures
    rendering render_all: every record into figures/<preset>/, all or nothing

Deterministic: fixed rcParams, a fixed method -> colour map, PNG files without a timestamp (metadata
Software=None), sorted inputs; the same results give the same bytes. Each figure's caption says what it plots
and what its bands are, its footer the preset, budget and seeds; a figure whose data are missing is drawn as a
panel that says so and names the command to run.
"""

from ulee_core.figures import beyond, data, draw, paper  # noqa: F401
from ulee_core.figures.data import (  # noqa: F401  (the package's public names)
    BENCHMARKS,
    CALIBRATION_BINS,
    DYNAMICS_PANELS,
    LEAD_EPISODE,
    PREDICTOR_PANEL,
    TABLE_METHODS,
    ULEE_VARIANTS,
    Series,
    adaptation_curves,
    calibration_curves,
    calibration_stats,
    common_seeds,
    equal_budget,
    evaluation_grid,
    exploration_curves,
    label,
    lead_curves,
    minigrid_best,
    minigrid_stats,
    missing_benchmarks,
    panels,
    percentile_curves,
    predictor_slice_curves,
    provenance,
    training_curves,
)
from ulee_core.figures.draw import millions, palette, style, title_lines  # noqa: F401
from ulee_core.figures.records import FIGURES, Figure, needs, needs_table, register, render, select, unregister  # noqa: F401
from ulee_core.figures.rendering import NoResultsError, main, outputs, render_all  # noqa: F401


def minigrid_table(root) -> tuple[str, str]:
    """(markdown, latex) of the MiniGrid table from <results>/<preset>."""
    return render("minigrid_table", root)

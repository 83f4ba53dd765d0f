"""What the figures plot, without drawing: which results rows a figure draws (its series, one budget, one seed
set), the labels, and one function per figure's data (one row per plotted point). Public and tested against
plain loops (tests/test_figure_data.py, tests/test_figure_rules.py). No matplotlib.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd

from ulee_core import benchmarks, calibration_results, config, registry, results
from ulee_core.protocols import PROTOCOLS
from ulee_core.registry import RANDOM

BENCHMARKS = tuple(benchmarks.BENCHMARKS)  # one panel each, in the paper's order
MAIN = config.MAIN_ULEE  # ULEE itself
ULEE_VARIANTS = (MAIN, *config.ULEE_ABLATIONS, config.ULEE_LEARNING_PROGRESS)  # learning progress: beyond the paper
LEAD_EPISODE = 20  # the lead figure's exploration budget: goals reached by episode 20 (Fig. 2's last point)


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


# ---- labels ------------------------------------------------------------------------------------------------------


SCHEDULE_MARK = " [dp "  # a label's Difficulty Predictor schedule, when it is not its preset's: "ULEE [dp ...]"


def label(method: str, goal_mapping: str, ablation: str = "") -> str:
    """The method's label, its goal mapping when f_grid, its variant when not the main one, and its Difficulty
    Predictor schedule when not its preset's: "ULEE (adversarial+uniform) [dp buffer10-epochs4-mb8]"."""
    variant, schedule = config.split_schedule(ablation)
    name = registry.RESULT_METHODS[method].label
    if goal_mapping == "f_grid":
        name += " (f_grid)"
    if variant and variant != MAIN:
        name += f" ({variant})"
    return name + (f"{SCHEDULE_MARK}{schedule}]" if schedule else "")


def _without_schedule(lab: str) -> tuple[str, str]:
    base, sep, rest = lab.partition(SCHEDULE_MARK)
    return base, (sep + rest if sep else "")


def colour(lab: str) -> str:
    """The fixed colour of a label: its variant's (registry.VARIANT_COLOURS), else its method's registry
    record's, read from the live table (a method registered later has its colour too). A run of another
    Difficulty Predictor schedule has its variant's colour (draw.dashes gives it its own line style)."""
    lab = _without_schedule(lab)[0]
    colours = {**{m.label: m.colour for m in registry.RESULT_METHODS.values()}, **registry.VARIANT_COLOURS}
    return colours.get(lab, colours.get(lab.split(" (")[0], "#333333"))


def labelled(df: pd.DataFrame, names: dict | None = None) -> pd.DataFrame:
    """df with a `label` column (label()), renamed through `names` where a figure says what its lines are
    (Fig. 4: "PPO fine-tuned from ULEE", also for its runs of another predictor schedule), and its `colour`
    (the label's before renaming)."""
    labels = [label(m, g, a) for m, g, a in zip(df.method, df.goal_mapping, df.ablation)]

    def renamed(x: str) -> str:
        base, schedule = _without_schedule(x)
        return (names or {}).get(base, base) + schedule

    return df.assign(label=[renamed(x) for x in labels], colour=[colour(x) for x in labels])


def same_variant(ablation: pd.Series, variant: str) -> np.ndarray:
    """Rows of `variant` (a series' results key): its own, and those of the same variant under another
    Difficulty Predictor schedule ("<variant>+dp-<schedule>": a former default kept beside the new one, so that
    every figure shows both)."""
    base = ablation.map(lambda a: config.split_schedule(a)[0])
    return ((ablation == variant) | ((base == variant) & (base != ablation))).to_numpy()


# ---- selection ---------------------------------------------------------------------------------------------------


def select_rows(
    df: pd.DataFrame, protocol: str, series: tuple[Series, ...], every_checkpoint: bool = False, names=None
) -> pd.DataFrame:
    """The rows of a protocol's results that a figure's series draw, labelled. Fine-tuning curves start from
    one pre-training checkpoint (the longest recorded one); a one-evaluation protocol draws one checkpoint per
    run (one_budget) unless the figure draws every checkpoint."""
    if df.empty:
        return labelled(df, names)
    keep = np.zeros(len(df), bool)
    panel = df.eval_benchmark if protocol != "minigrid" else df.benchmark
    for sr in series:
        m = (df.method == sr.key.method).to_numpy() & same_variant(df.ablation, sr.key.ablation)
        m &= (df.goal_mapping == sr.key.goal_mapping).to_numpy()
        if sr.benchmarks:
            m &= panel.isin(sr.benchmarks).to_numpy()
        keep |= m
    df = df[keep]
    if protocol in results.initialised() and len(df):
        # a fine-tuning curve starts from one pre-training checkpoint: the longest recorded one (-1: not recorded)
        run = ["method", "ablation", "goal_mapping", "benchmark", "seed"]
        df = df[df.init_steps == df.groupby(run).init_steps.transform("max")]
    if not PROTOCOLS[protocol].along_training and not every_checkpoint and len(df):
        df = one_budget(df)
    return labelled(df, names)


def one_budget(df: pd.DataFrame) -> pd.DataFrame:
    """One checkpoint per method: the latest that every seed of it was evaluated at, so that a run continued on
    some seeds first is not averaged with the others' shorter budget (each run's latest where its seeds share
    no checkpoint)."""
    method = ["method", "ablation", "goal_mapping", "benchmark"]
    keep = pd.Series(False, index=df.index)
    for _, g in df.groupby(method, dropna=False):
        shared = set.intersection(*(set(s.train_steps) for _, s in g.groupby("seed")))
        if shared:
            keep[g.index[g.train_steps == max(shared)]] = True
        else:
            keep[g.index[g.train_steps == g.groupby("seed").train_steps.transform("max")]] = True
    return df[keep]


def equal_budget(df: pd.DataFrame) -> tuple[pd.DataFrame, int | None]:
    """(rows, budget): every trained series at the largest budget that each of them was evaluated at on every
    seed (the random policy's rows kept), as the paper compares its methods; (rows, None) when the series share
    no budget (then each keeps its own: one_budget)."""
    trained = df[df.method != RANDOM.name]
    if trained.empty:
        return df, None
    method = ["method", "ablation", "goal_mapping", "benchmark"]
    per_series = [
        set.intersection(*(set(s.train_steps) for _, s in g.groupby("seed"))) for _, g in trained.groupby(method)
    ]
    shared = set.intersection(*per_series)
    if not shared:
        return one_budget(df), None
    budget = max(shared)
    return df[(df.method == RANDOM.name) | (df.train_steps == budget)], int(budget)


def longer_budgets(df: pd.DataFrame, budget: int) -> pd.DataFrame:
    """The series evaluated beyond `budget` on every seed, each at its own latest shared checkpoint, with the
    random policy (Fig. 2's second panel: ULEE and DIAYN at 96 batches); empty when none is."""
    latest = one_budget(df[df.method != RANDOM.name])
    longer = latest[latest.train_steps > budget]
    return pd.concat([df[df.method == RANDOM.name], longer]) if len(longer) else longer


def common_seeds(df: pd.DataFrame) -> tuple[pd.DataFrame, list[int], dict[str, list[int]]]:
    """(rows, seeds, left_out): one seed set per panel, the seeds that every label has; left_out names, per
    label, the seeds it has beyond them (dropped, and said in the caption)."""
    if df.empty:
        return df, [], {}
    by_label = {lab: set(g.seed.unique().tolist()) for lab, g in df.groupby("label")}
    shared = set.intersection(*by_label.values())
    left = {lab: sorted(s - shared) for lab, s in by_label.items() if s - shared}
    return df[df.seed.isin(shared)], sorted(shared), left


def evaluation_grid(df: pd.DataFrame) -> pd.DataFrame:
    """A curve over training steps joins only the points of its run's evaluation grid: the checkpoints kept
    every keep_every batches (the most common spacing of its evaluated steps) and each seed's last one. The
    checkpoint before the last that a run keeps to resume (max_to_keep = 2: 31 of 32 batches, 95 of 96) is left
    out: beside the next point it drew a cliff of evaluation noise (different fresh environments)."""
    if df.empty:
        return df
    keep = pd.Series(False, index=df.index)
    for _, g in df.groupby(["label", "seed"]):
        steps = np.sort(g.train_steps.unique())
        last = steps[-1]
        gaps = np.diff(steps)
        if len(gaps) < 2:
            keep[g.index] = True
            continue
        values, counts = np.unique(gaps, return_counts=True)
        spacing = values[np.argmax(counts)]  # ties: the smallest
        on_grid = (g.train_steps % spacing == 0) | (g.train_steps == last)
        keep[g.index[on_grid.to_numpy()]] = True
    return df[keep]


def panels(df: pd.DataFrame) -> list[str]:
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
    return [b for b in BENCHMARKS if b not in panels(df)]


def last_k(protocol: str, df: pd.DataFrame) -> int:
    """How many final episodes a protocol's "last-k" statistic averages: its k, or fewer if the data has fewer."""
    return min(PROTOCOLS[protocol].last_k, int(df.episode.max()))


# ---- one function per figure's data (one benchmark's labelled rows in, one row per plotted point out) -----------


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


def first_nonzero(curves: pd.DataFrame, x: str, y: str) -> float | None:
    """The smallest x at which any line's value is not 0 (None: every value is 0): Fig. 3b's lower percentiles
    are all 0 at CPU scale, and the panel shows where the data live."""
    live = curves[~np.isclose(curves[y].to_numpy(float), 0.0)]
    return None if live.empty else float(live[x].min())


def training_curves(d: pd.DataFrame, protocol: str, q: float | None = None) -> pd.DataFrame:
    """Figs. 3c, 4, 5: (label, seed, train_steps, value), the mean (q None) or q-th percentile over tasks of
    each task's last-k return at each evaluated checkpoint."""
    per_env = results.per_env_last_k(d, last_k(protocol, d), ["label", "seed", "train_steps"])
    agg = per_env.groupby(["label", "seed", "train_steps"])["return"]
    return (agg.mean() if q is None else agg.quantile(q / 100)).rename("value").reset_index()


def random_level(adaptation: pd.DataFrame, benchmark: str) -> float | None:
    """Fig. 3c's reference: the random policy's mean return per episode on a benchmark's mu_eval (its
    fast-adaptation runs; it does not learn, so every episode estimates the same level). None without them."""
    d = adaptation[(adaptation.method == RANDOM.name) & (adaptation.eval_benchmark == benchmark)]
    return None if d.empty else float(d["return"].mean())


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


# curriculum_dynamics: the ULEE variants it compares, and its panels (training metric, title, y label)
DYNAMICS_VARIANTS = (MAIN, "adversarial+uniform", config.ULEE_LEARNING_PROGRESS)
DYNAMICS_PANELS = (
    ("ppo/entropy", "Pre-trained Policy's entropy", "entropy (nats)"),
    ("episodes/success_rate", "intrinsic success (all episodes)", "success rate"),
    ("curriculum/nontrivial_success", "success on goals with f(s_g) \u2260 f(s0)", "success rate"),
    ("curriculum/frac_goals_in_bounds", "goals with LB \u2264 d\u0303 \u2264 UB", "fraction of goals"),
    ("predictor/heldout_mse", "predictor's error on new goals", "MSE"),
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
    d = d if "label" in d else labelled(d)
    g = d.groupby(["label", "metric", "train_steps"]).value
    return pd.concat([g.mean().rename("mean"), g.size().rename("seeds")], axis=1).reset_index()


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


TABLE_METHODS = ("Random", "DIAYN", "DIAYN (f_grid)", "ULEE", "ULEE (f_grid)")


def minigrid_stats(df: pd.DataFrame) -> pd.DataFrame:
    """The table's statistic, from its selected rows: per (eval_benchmark, label) the mean, std (ddof 1),
    count, min and max over seeds of each seed's mean over runs of the last-k return."""
    per_env = results.per_env_last_k(df, last_k("minigrid", df), ["label", "seed", "eval_benchmark"])
    per_seed = per_env.groupby(["eval_benchmark", "label", "seed"])["return"].mean()
    return per_seed.groupby(["eval_benchmark", "label"]).agg(["mean", "std", "count", "min", "max"]).reset_index()


def minigrid_best(stats: pd.DataFrame) -> set[tuple[str, str]]:
    """(environment, label) cells set in bold: the best mean, only where its seed-level range lies above every
    other method's (its lowest seed beats each other's highest) and it has two seeds or more. A best mean within
    the seeds' noise, or a row of zeros, gets no bold."""
    bold = set()
    for env, row in stats.groupby("eval_benchmark"):
        row = row.sort_values("mean", ascending=False, kind="stable")
        if len(row) < 2:
            continue
        best, others = row.iloc[0], row.iloc[1:]
        if best["count"] >= 2 and best["min"] > others["max"].max():
            bold.add((env, best["label"]))
    return bold


# ---- what the footer says of the plotted data ----------------------------------------------------------------------


def span(values) -> str:
    lo, hi = int(min(values)), int(max(values))
    return f"{lo:,}" if lo == hi else f"{lo:,}-{hi:,}"


def provenance(df: pd.DataFrame) -> str:
    """Preset, benchmark, budget (training steps per run), evaluation size and seeds of the plotted data."""
    presets = ",".join(sorted(df.preset.unique()))
    runs = df.groupby(["label", "seed", "train_steps", "eval_benchmark"]).env_index.nunique()
    eps = int(df.episode.max())
    scale = " (CPU-scale results)" if "paper" not in presets else ""
    benches = ",".join(sorted(b for b in df.benchmark.unique() if b)) or "-"  # '' = the random policy
    seeds = sorted(df.seed.unique().tolist())
    trained = df[df.method != RANDOM.name]
    # each run's budget (curves: their last evaluation point); runs of different budgets show the span
    per_run = trained.groupby(["label", "seed"]).train_steps.max() if len(trained) else pd.Series([0])
    budget = f"budget {span(per_run)} training steps per run"
    if len(trained) and per_run.nunique() > 1:  # methods at different budgets: say which is at which
        by_label = per_run.groupby(level="label")
        spans = by_label.agg(span)
        order = by_label.max().sort_values(ascending=False, kind="stable").index  # the longest budget first
        groups = {}
        for lab in order:
            groups.setdefault(spans[lab], []).append(lab)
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
        f"{span(runs)} envs x {eps} episodes per evaluation; n = {len(seeds)} seed{'s' * (len(seeds) > 1)} {seeds}"
        + (f" ({fewer})" if fewer else "")
    )

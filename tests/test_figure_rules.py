"""Rules every figure keeps, checked on what matplotlib drew (step 21 §2): one seed set per panel, bands within
the quantity's range, no colliding tick labels, legends outside the data; and the data rules behind them
(seed sets, evaluation grids, equal budgets, the MiniGrid table's bold) against hand-made cases."""

import itertools

import matplotlib
import matplotlib.collections
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pytest
import synthetic

from ulee_core import figures

STEP = 2_621_440  # 8 cpu batches
CHECKPOINTS = [STEP * k for k in range(1, 13)]  # 12 crowded checkpoints on the lead figure's log axis


@pytest.fixture(scope="module")
def drawn(tmp_path_factory):
    """Every record drawn from a synthetic tiny results root shaped like the cpu one: DIAYN fine-tuned on 3
    seeds where the others have 2, pre-training checkpoints with the resume leftover (31 of 32 batches)."""
    results_root = tmp_path_factory.mktemp("rules") / "results"
    root = results_root / "tiny"  # what a figure reads: <results>/<preset>
    w = lambda *a, **k: synthetic.write(results_root, synthetic.run_frame(*a, **k))
    for seed in (0, 1, 2):
        w("random", seed, "exploration")
        w("random", seed, "adaptation", E=30)
        for m in ("ulee", "diayn"):
            for st in CHECKPOINTS:
                w(m, seed, "exploration", st, p=0.2 + 0.01 * CHECKPOINTS.index(st))
            for st in (0, STEP, 2 * STEP, 3 * STEP + STEP * 7 // 8, 4 * STEP):  # 31 of 32 batches: a leftover
                w(m, seed, "pretrain", st, E=25)
            w(m, seed, "adaptation", 4 * STEP, E=30)
            names = ["Empty-8x8", "DoorKey-5x5"] * 3
            w(m, seed, "minigrid", 4 * STEP, eval_benchmark=np.asarray(names), E=30)
        w("random", seed, "minigrid", eval_benchmark=np.asarray(["Empty-8x8", "DoorKey-5x5"] * 3), E=30)
        for st in (0, 1000, 2000):
            w("diayn", seed, "finetune", st, E=30, init_steps=4 * STEP)
            if seed < 2:
                for m in ("ppo", "rnd"):
                    w(m, seed, "finetune", st, E=30)
                w("ulee", seed, "finetune", st, E=30, init_steps=4 * STEP)
                w("rl2", seed, "meta_finetune", st, E=25)
                w("ulee", seed, "meta_finetune", st, E=25, init_steps=4 * STEP)
    figures.style()
    out = {name: rec.render(root) for name, rec in figures.FIGURES.items() if not rec.table}
    yield out
    plt.close("all")


CURVE_FIGURES = ("fig2_exploration", "fig3a_adaptation", "fig3b_percentiles", "fig3c_pretraining", "fig4_finetuning",
                 "fig5_meta_finetuning")  # fmt: skip


def _legend_texts(ax):
    leg = ax.get_legend()
    return [t.get_text() for t in leg.get_texts()] if leg else []


def test_every_line_of_a_panel_is_drawn_over_one_seed_set_and_the_left_out_seeds_are_named(drawn):
    fig = drawn["fig4_finetuning"]
    texts = [t for ax in fig.axes for t in _legend_texts(ax)]
    assert texts and all(t.endswith("(n = 2)") for t in texts), texts
    assert {t.rsplit(" (n", 1)[0] for t in texts} == {
        "PPO from scratch", "RND from scratch", "PPO fine-tuned from ULEE", "PPO fine-tuned from DIAYN"
    }  # fmt: skip
    assert "PPO fine-tuned from DIAYN seed 2" in fig._suptitle.get_text().replace("\n", " ")
    for name in CURVE_FIGURES:
        for ax in drawn[name].axes:
            ns = {t.rsplit("(n = ", 1)[-1] for t in _legend_texts(ax) if "(n = " in t}
            assert len(ns) <= 1, (name, _legend_texts(ax))


def test_bands_stay_inside_the_quantitys_range_and_span_the_seeds(drawn):
    for name in CURVE_FIGURES:
        top = 100.0 if name == "fig2_exploration" else 1.0  # % of goals; returns of these tasks are in [0, 1]
        for ax in drawn[name].axes:
            for coll in ax.collections:
                if isinstance(coll, matplotlib.collections.PolyCollection):
                    for path in coll.get_paths():
                        y = path.vertices[:, 1]
                        assert y.min() >= -1e-9 and y.max() <= top + 1e-9, name


def test_a_seed_band_is_the_lowest_to_the_highest_seed():
    curves = pd.DataFrame(dict(label="A", seed=[0, 1, 2, 0, 1, 2], x=[1, 1, 1, 2, 2, 2], y=[0.1, 0.4, 0.2, 0, 0, 0.9]))
    st = figures.draw.seed_stats(curves, "x", "y").set_index("x")
    assert st.loc[1, "low"] == 0.1 and st.loc[1, "high"] == 0.4 and st.loc[1, "mean"] == pytest.approx(0.7 / 3)
    assert st.loc[2, "low"] == 0 and st.loc[2, "high"] == 0.9 and st.loc[2, "seeds"] == 3
    fig, ax = plt.subplots()
    figures.draw.curves(ax, curves, "x", "y")
    (poly,) = [c for c in ax.collections if isinstance(c, matplotlib.collections.PolyCollection)]
    y = poly.get_paths()[0].vertices[:, 1]
    assert y.min() == pytest.approx(0.0) and y.max() == pytest.approx(0.9)  # never below the lowest seed
    plt.close(fig)


def _overlaps(boxes) -> list:
    return [(a, b) for a, b in itertools.combinations(boxes, 2) if a.overlaps(b)]


def test_no_two_tick_labels_of_an_axis_overlap(drawn):
    for name, fig in drawn.items():
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        for ax in fig.axes:
            for labels in (ax.get_xticklabels(), ax.get_yticklabels()):
                boxes = [t.get_window_extent(renderer) for t in labels if t.get_visible() and t.get_text()]
                assert not _overlaps(boxes), (name, [t.get_text() for t in labels if t.get_visible()])


def test_crowded_tick_labels_are_thinned_keeping_the_first():
    fig, ax = plt.subplots(figsize=(2.5, 2))
    ax.set_xscale("log")
    ax.set_xlim(STEP * 0.9, STEP * 13)
    ax.set_xticks(CHECKPOINTS)
    figures.draw.steps_axis(ax)
    fig.canvas.draw()
    before = [t for t in ax.get_xticklabels() if t.get_text()]
    figures.draw.thin_tick_labels(fig)
    shown = [t for t in ax.get_xticklabels() if t.get_visible() and t.get_text()]
    assert len(shown) < len(before) and shown[0].get_text() == before[0].get_text() == "2.62M"
    renderer = fig.canvas.get_renderer()
    assert not _overlaps([t.get_window_extent(renderer) for t in shown])
    plt.close(fig)


def test_no_legend_covers_a_drawn_point(drawn):
    for name, fig in drawn.items():
        fig.canvas.draw()
        for ax in fig.axes:
            leg = ax.get_legend()
            if leg is None:
                continue
            box, frame = leg.get_window_extent(), ax.get_window_extent()
            for line in ax.get_lines():
                xy = line.get_xydata()
                if not len(xy):
                    continue
                pts = ax.transData.transform(xy)
                inside = pts[(pts[:, 0] >= frame.x0) & (pts[:, 0] <= frame.x1) & (pts[:, 1] >= frame.y0)
                             & (pts[:, 1] <= frame.y1)]  # fmt: skip
                under = (inside[:, 0] >= box.x0) & (inside[:, 0] <= box.x1)
                under &= (inside[:, 1] >= box.y0) & (inside[:, 1] <= box.y1)
                assert not under.any(), (name, line.get_label())


def test_pretraining_curves_join_only_their_runs_evaluation_grid(drawn):
    d = pd.DataFrame(dict(label="U", seed=0, train_steps=[0, 8, 16, 24, 31, 32, 40, 48, 95, 96]))
    d = pd.concat([d, d.assign(label="D", train_steps=d.train_steps * 2)], ignore_index=True)
    kept = figures.evaluation_grid(d)
    assert kept[kept.label == "U"].train_steps.tolist() == [0, 8, 16, 24, 32, 40, 48, 96]  # 31, 95 left out
    assert kept[kept.label == "D"].train_steps.tolist() == [0, 16, 32, 48, 64, 80, 96, 192]
    for ax in drawn["fig3c_pretraining"].axes:
        for line in ax.get_lines():
            assert 3 * STEP + STEP * 7 // 8 not in set(line.get_xdata())  # the leftover checkpoint is not drawn
    lines = [line for ax in drawn["fig3c_pretraining"].axes for line in ax.get_lines()]
    dotted = [line for line in lines if line.get_label() == "random policy"]
    assert dotted, "Fig. 3c draws the random policy's level"


def test_common_seeds_are_every_labels_and_the_rest_is_named():
    df = pd.DataFrame(dict(label=["A"] * 3 + ["B"] * 2 + ["C"] * 3, seed=[0, 1, 2, 0, 1, 0, 1, 3]))
    rows, seeds, left = figures.common_seeds(df)
    assert seeds == [0, 1] and left == {"A": [2], "C": [3]} and set(rows.seed) == {0, 1}


def test_bold_only_where_the_best_seed_range_clears_every_other():
    stats = pd.DataFrame(
        [
            # env, label, mean, count, min, max
            ("E16", "ULEE", 0.61, 3, 0.05, 1.0),  # best mean, but within the noise of DIAYN's seeds
            ("E16", "DIAYN", 0.40, 3, 0.30, 0.55),
            ("E8", "ULEE", 0.90, 3, 0.85, 0.95),  # clears every other seed: bold
            ("E8", "DIAYN", 0.50, 3, 0.40, 0.80),
            ("E8", "Random", 0.20, 3, 0.10, 0.30),
            ("Zero", "ULEE", 0.0, 3, 0.0, 0.0),  # a row of zeros: no bold
            ("Zero", "DIAYN", 0.0, 3, 0.0, 0.0),
            ("One", "ULEE", 0.9, 1, 0.9, 0.9),  # one seed is no interval
            ("One", "DIAYN", 0.1, 3, 0.0, 0.2),
        ],
        columns=["eval_benchmark", "label", "mean", "count", "min", "max"],
    )
    assert figures.minigrid_best(stats) == {("E8", "ULEE")}


def test_a_new_figure_is_one_record_that_render_all_draws(tmp_path):
    """A toy figure registered from this test module alone: its needs join the plan's checks, render_all
    writes it beside the others, and it is gone again once unregistered."""
    root = tmp_path / "results"
    for seed in (0, 1):
        synthetic.write(root, synthetic.run_frame("random", seed, "exploration"))

    def draw(rec, df):
        fig, ax = plt.subplots(figsize=(3, 2))
        per_seed = df.groupby("seed")["return"].mean()
        ax.bar(per_seed.index, per_seed.to_numpy())
        return figures.draw.finish(fig, rec.title, rec.caption, figures.provenance(df))

    toy = figures.Figure("toy_returns", "Toy", "the random policy's mean return per seed", draw, "exploration",
                         (figures.Series.of("random"),))  # fmt: skip
    figures.register(toy)
    try:
        assert figures.outputs("toy_returns") == ["toy_returns.png"]
        assert ("toy_returns", ("exploration", toy.series)) in figures.needs_table().items()
        written = figures.render_all(root, tmp_path / "figs", preset="tiny", log=lambda *_: None)
        assert tmp_path / "figs" / "toy_returns.png" in written
        with pytest.raises(ValueError, match="already registered"):
            figures.register(toy)
    finally:
        figures.unregister("toy_returns")
    assert "toy_returns" not in figures.FIGURES
    with pytest.raises(ValueError, match="give a protocol"):
        figures.Figure("bad", "Bad", "no data", draw)

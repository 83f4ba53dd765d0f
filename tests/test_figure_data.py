"""The data each figure plots, seed by seed, against plain loops (figures.data, figures.records): every seed
and checkpoint, the latest checkpoint of non-curve figures, Fig. 2's shared budget, the lead figure, captions,
the records' selection and needs, a small preset's benchmarks."""

import dataclasses

import numpy as np
import pandas as pd
import pytest
import synthetic

from ulee_core import figures, report
from ulee_core import results as results


def test_the_plotted_exploration_and_adaptation_data_hold_every_seed():
    d = figures.select(synthetic.results_table(), "fig2_exploration")
    curves = figures.exploration_curves(d)
    assert sorted(set(zip(curves.label, curves.seed))) == [(lab, s) for lab in ("Random", "ULEE") for s in (0, 1, 2)]
    for (method, seed), g in synthetic.results_table().groupby(["method", "seed"]):
        m = results.episodes_matrix(g, "success")
        lab = figures.label(method, g.goal_mapping.iloc[0], g.ablation.iloc[0])
        got = curves[(curves.label == lab) & (curves.seed == seed)].sort_values("episode").reached.to_numpy()
        expect = [np.mean([row[: j + 1].any() for row in m]) for j in range(m.shape[1])]
        np.testing.assert_allclose(got, expect)
    ad = figures.select(synthetic.results_table(protocol="adaptation", E=30), "fig3a_adaptation")
    per = figures.adaptation_curves(ad)
    for (lab, seed), g in ad.groupby(["label", "seed"]):
        m = results.episodes_matrix(g)
        got = per[(per.label == lab) & (per.seed == seed)].sort_values("episode")["return"].to_numpy()
        np.testing.assert_allclose(got, m.mean(axis=0))
    pc = figures.percentile_curves(ad)
    for (lab, seed), g in ad.groupby(["label", "seed"]):
        last = results.episodes_matrix(g)[:, -10:].mean(axis=1)
        got = pc[(pc.label == lab) & (pc.seed == seed)].sort_values("percentile").ret.to_numpy()
        np.testing.assert_allclose(got, [np.percentile(last, q) for q in range(0, 101, 5)])


def test_the_plotted_training_curves_hold_every_seed_and_checkpoint():
    df = synthetic.results_table(methods=("ulee",), protocol="pretrain", steps=(0, 256, 512), E=25)
    d = figures.select(df, "fig3c_pretraining")
    for q in (None, 40):
        tc = figures.training_curves(d, "pretrain", q)
        assert sorted(set(zip(tc.seed, tc.train_steps))) == [(s, st) for s in (0, 1, 2) for st in (0, 256, 512)]
        for (seed, st), g in df.groupby(["seed", "train_steps"]):
            last5 = results.episodes_matrix(g)[:, -5:].mean(axis=1)
            expect = last5.mean() if q is None else np.quantile(last5, q / 100)
            got = tc[(tc.seed == seed) & (tc.train_steps == st)].value.item()
            assert got == pytest.approx(expect)


def test_a_non_curve_figure_draws_each_runs_latest_checkpoint_only():
    """Fig. 3a (one evaluation per run): each method at the latest checkpoint every seed of it reached (Fig. 2
    draws every checkpoint and picks its equal budget itself: the next test)."""
    df = synthetic.results_table(steps=(256, 512))
    d = figures.select(df, "fig3a_adaptation")
    assert set(d[d.method == "ulee"].train_steps) == {512} and set(d[d.method == "random"].train_steps) == {0}
    # seed 0 continued to 512 first: the figure stays at the budget every seed reached, never a mix of two
    early = df[(df.seed == 0) | (df.train_steps < 512)]
    d = figures.select(early, "fig3a_adaptation")
    assert set(zip(d[d.method == "ulee"].seed, d[d.method == "ulee"].train_steps)) == {(0, 256), (1, 256), (2, 256)}
    apart = df[((df.seed == 0) & (df.train_steps == 512)) | ((df.seed > 0) & (df.train_steps == 256))]
    d = figures.select(apart, "fig3a_adaptation")  # no shared checkpoint: each run's latest
    assert set(zip(d[d.method == "ulee"].seed, d[d.method == "ulee"].train_steps)) == {(0, 512), (1, 256), (2, 256)}
    pt = figures.select(
        synthetic.results_table(methods=("ulee",), protocol="pretrain", steps=(256, 512), E=25), "fig3c_pretraining"
    )
    assert set(pt.train_steps) == {256, 512}  # a curve keeps every checkpoint


def test_fig2_compares_every_method_at_their_largest_shared_budget_and_the_longer_runs_apart():
    """ULEE evaluated at 256 and 512 on every seed, DIAYN at 256 only: the equal-budget panel holds both at 256
    (the largest each has on every seed) and random; the other holds ULEE at 512 and random, not DIAYN."""
    df = pd.concat(
        [synthetic.results_table(steps=(256, 512)), synthetic.results_table(methods=("diayn",), steps=(128, 256))],
        ignore_index=True,
    )
    d = figures.select(df, "fig2_exploration")
    assert sorted(set(d.train_steps)) == [0, 128, 256, 512]  # every checkpoint: the figure chooses
    equal, budget = figures.equal_budget(d)
    assert budget == 256
    assert set(zip(equal.method, equal.train_steps)) == {("random", 0), ("ulee", 256), ("diayn", 256)}
    longer = figures.data.longer_budgets(d, budget)
    assert set(zip(longer.method, longer.train_steps)) == {("random", 0), ("ulee", 512)}
    assert figures.data.longer_budgets(d, 512).empty  # nothing beyond the longest
    # seed 2 of ULEE never reached 512: 512 is not ULEE's on every seed, so its longer panel is empty
    partial = d[~((d.method == "ulee") & (d.seed == 2) & (d.train_steps == 512))]
    assert figures.data.longer_budgets(partial, 256).empty
    # no budget shared by all: each keeps its own latest (said in the panel's title)
    apart = d[~((d.method == "diayn") & (d.train_steps == 256))].assign(
        train_steps=lambda x: np.where(x.method == "diayn", 100, x.train_steps)
    )
    rows, none = figures.equal_budget(apart)
    assert none is None and set(zip(rows.method, rows.train_steps)) == {("random", 0), ("ulee", 512), ("diayn", 100)}


def test_the_lead_figure_plots_each_checkpoint_over_the_same_seeds_random_policy():
    df = synthetic.results_table(methods=("random", "ulee"), steps=(256, 512))
    d = figures.select(df, "fig_lead_vs_pretraining")
    assert set(d[d.method == "ulee"].train_steps) == {256, 512}  # every checkpoint, not the latest only
    per_seed, pooled = figures.lead_curves(d, episode=20, resamples=500)
    assert sorted(zip(per_seed.seed, per_seed.train_steps)) == [(s, st) for s in (0, 1, 2) for st in (256, 512)]
    reached = lambda g: np.mean([row[:20].any() for row in results.episodes_matrix(g, "success")])
    for (seed, st), g in df[df.method == "ulee"].groupby(["seed", "train_steps"]):
        rand = reached(df[(df.method == "random") & (df.seed == seed)])
        got = per_seed[(per_seed.seed == seed) & (per_seed.train_steps == st)].ratio.item()
        assert got == pytest.approx(reached(g) / rand)
    for st, p in pooled.groupby("train_steps"):
        num = np.mean([reached(df[(df.method == "ulee") & (df.seed == s) & (df.train_steps == st)]) for s in (0, 1, 2)])
        den = np.mean([reached(df[(df.method == "random") & (df.seed == s)]) for s in (0, 1, 2)])
        assert p.ratio.item() == pytest.approx(num / den)  # equal environments per seed: the mean of the means
        assert p.low.item() <= p.ratio.item() <= p.high.item() and p.seeds.item() == 3


def test_the_lead_figure_says_so_when_the_random_policy_reached_no_goal(tmp_path):
    """0/0 or x/0 has no lead (a tiny run's random policy can miss every goal): the panel says it, the figure
    still renders instead of failing on a log axis with nothing to draw."""
    df = synthetic.results_table(seeds=(0,), methods=("random", "ulee"), steps=(512,))
    rand = df.method == "random"
    df.loc[rand, "success"], df.loc[rand, "return"] = False, 0.0
    root = tmp_path / "results"
    for _, one in df.groupby("method"):  # one results file per run
        results.write(one, root / results.key_of(one), code_version="test", config=None, wall_seconds=0.0)
    fig = figures.render("fig_lead_vs_pretraining", root / "tiny")
    fig.savefig(tmp_path / "lead.png")  # draws (tight_layout ran inside)
    assert any("the random policy reached no goal" in t.get_text() for ax in fig.axes for t in ax.texts)


def test_the_lead_figure_marks_a_checkpoint_fewer_seeds_have_reached(tmp_path):
    """A longer run on one seed so far: its point is the mean of fewer seeds, so it is drawn hollow and says
    n=1, while the checkpoint every seed reached says nothing (the legend carries n = 3)."""
    df = synthetic.results_table(methods=("random", "ulee"), steps=(256,))
    df = pd.concat([df, synthetic.results_table(seeds=(0,), methods=("ulee",), steps=(512,))], ignore_index=True)
    root = tmp_path / "results"
    for _, one in df.groupby(["method", "seed", "train_steps"]):  # one results file per run and checkpoint
        results.write(one, root / results.key_of(one), code_version="test", config=None, wall_seconds=0.0)
    fig = figures.render("fig_lead_vs_pretraining", root / "tiny")
    fig.savefig(tmp_path / "lead.png")
    (ax,) = fig.axes
    notes = {t.get_text(): t.xy[0] for t in ax.texts}
    assert notes == {"n=1": 512}
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "ULEE (n = 3 seeds)" in legend and "hollow: fewer seeds so far (n)" in legend
    table = report.lead_table(df, "4rooms-small", episode=20)  # the figure's numbers, as the report prints them
    assert list(zip(table.train_steps, table.n)) == [("256", 3), ("512", 1)]
    frac = lambda g: np.mean([row[:20].any() for row in results.episodes_matrix(g, "success")])
    seed0 = frac(df[(df.method == "ulee") & (df.seed == 0) & (df.train_steps == 512)]) / frac(
        df[(df.method == "random") & (df.seed == 0)]
    )
    assert table["per seed"].iloc[1] == f"0: {seed0:.2f}" and table.ratio.iloc[1] == f"{seed0:.2f}"
    assert report.markdown_text(table).splitlines()[0] == "| label | train_steps | ratio | 95% CI | n | per seed |"
    other = df.assign(eval_benchmark="6rooms-small", success=False)  # another benchmark's rows stay out
    assert report.lead_table(pd.concat([df, other]), "4rooms-small").equals(table)  # and episode 20 by default
    assert report.lead_table(df[df.method != "random"], "4rooms-small") is None  # no random policy: no lead
    assert report.lead_table(df[df.method == "random"], "4rooms-small") is None  # nothing trained: no lead


def test_the_lead_figure_draws_two_labels_at_one_checkpoint_side_by_side(tmp_path):
    """ULEE and DIAYN both at 256 steps: their pooled points are shifted apart by LEAD_DODGE around 256 on the
    log axis (one would hide the other), and the tick stays at 256."""
    df = synthetic.results_table(methods=("random", "ulee", "diayn"), steps=(256,))
    root = tmp_path / "results"
    for _, one in df.groupby(["method", "seed", "train_steps"]):
        results.write(one, root / results.key_of(one), code_version="test", config=None, wall_seconds=0.0)
    fig = figures.render("fig_lead_vs_pretraining", root / "tiny")
    (ax,) = fig.axes
    pooled = {c.get_label(): c.lines[0].get_xdata()[0] for c in ax.containers}  # the errorbar lines, by label
    d = figures.beyond.LEAD_DODGE
    assert pooled == {
        "DIAYN (n = 3 seeds)": pytest.approx(256 / d**0.5),
        "ULEE (n = 3 seeds)": pytest.approx(256 * d**0.5),
    }
    assert list(ax.get_xticks()) == [256]


def test_a_figure_caption_says_which_method_is_at_which_budget():
    """ULEE continued to 512 steps on every seed, DIAYN at 256, ULEE (uniform) at 256 on seeds 0-1 and 128 on seed
    2: the caption names each budget with its methods, the longest first; one shared budget reads as before."""
    ulee = synthetic.results_table(methods=("random", "ulee"), steps=(512,))
    diayn = synthetic.results_table(methods=("diayn",), steps=(256,))
    uniform = pd.concat(
        [
            synthetic.results_table(seeds=(0, 1), methods=("ulee",), steps=(256,)),
            synthetic.results_table(seeds=(2,), methods=("ulee",), steps=(128,)),
        ]
    )
    uniform = uniform.assign(ablation="adversarial+uniform")
    text = figures.provenance(figures.select(pd.concat([ulee, diayn, uniform], ignore_index=True), "fig2_exploration"))
    assert "budget per run (training steps): 512 (ULEE); 256 (DIAYN); 128-256 (ULEE (adversarial+uniform));" in text
    two = figures.provenance(figures.select(pd.concat([ulee, diayn], ignore_index=True), "fig2_exploration"))
    assert "; budget per run (training steps): 512 (ULEE); 256 (DIAYN);\n" in two  # two budgets are named too
    same = figures.provenance(
        figures.select(pd.concat([ulee, diayn.assign(train_steps=512)], ignore_index=True), "fig2_exploration")
    )
    assert "; budget 512 training steps per run;" in same


def test_a_long_caption_makes_its_figure_taller_not_its_panels_smaller():
    """The caption on top and the footer below take their lines from the figure: a narrow figure whose text
    wraps to more lines grows by exactly those lines (8-pt caption, 6.5-pt footer), the panels keep their
    height."""
    import matplotlib.pyplot as plt

    df = figures.select(synthetic.results_table(methods=("random", "ulee"), steps=(512,)), "fig2_exploration")
    caption, footer = "what is plotted " * 12, figures.provenance(df)
    drawn = {w: figures.draw.finish(plt.figure(figsize=(w, 3.0)), "Fig. 2", caption, footer) for w in (14.0, 3.0)}
    for w, fig in drawn.items():
        top = figures.title_lines(f"Fig. 2: {caption}", w, 8.0)
        bottom = figures.title_lines(footer, w, 6.5)
        assert fig._suptitle.get_text().split("\n") == top
        grown = len(top) * 8.0 * 1.3 / 72 + 0.1 + len(bottom) * 6.5 * 1.3 / 72 + 0.08
        assert fig.get_figheight() == pytest.approx(3.0 + grown)
    assert len(figures.title_lines(f"Fig. 2: {caption}", 3.0)) > len(figures.title_lines(f"Fig. 2: {caption}", 14.0))
    plt.close("all")


def test_figure_selection_and_needs_by_hand():
    extra = synthetic.results_table(seeds=(0,), methods=("ppo",))  # PPO is no series of Fig. 2: selected out
    d = figures.select(pd.concat([synthetic.results_table(seeds=(0,)), extra], ignore_index=True), "fig2_exploration")
    assert set(d.method) == {"random", "ulee"} and set(d.label) == {"Random", "ULEE"}
    need = figures.needs(("4rooms-small", "6rooms-small"), (0,), "4rooms-small")
    need = {(o.protocol, *dataclasses.astuple(o.key)) for o in need}  # (protocol, method, ablation, ..., seed)
    assert ("exploration", "random", "", "", "6rooms-small", 0) in need  # every benchmark, the random policy too
    assert ("meta_finetune", "ulee", "adversarial+bounded", "f_grid", "4rooms-small", 0) in need
    assert ("meta_finetune", "ulee", "adversarial+bounded", "f_grid", "6rooms-small", 0) not in need  # 4R-Small only
    assert ("minigrid", "random", "", "", "", 0) in need and (
        "minigrid",
        "ulee",
        "adversarial+bounded",
        "f_grid",
        "4rooms-small",
        0,
    ) in need
    curves = figures.exploration_curves(d)
    assert sorted(set(curves.episode)) == list(range(1, 21))  # episodes are 1-based, as Fig. 2's x axis


def test_a_small_presets_figure_draws_only_its_benchmarks_and_names_the_rest(tmp_path):
    """A tiny/cpu figure is as wide as its results (4Rooms-Small here) and its caption names the paper's other
    benchmarks; the paper preset keeps all three panels; steps read as the paper writes them; an all-zero panel
    says so."""
    df = figures.select(synthetic.results_table(seeds=(0,), steps=(2_621_440,)), "fig2_exploration")
    assert figures.panels(df) == ["4rooms-small"]
    assert figures.missing_benchmarks(df) == ["4rooms-trivial", "6rooms-small"]
    assert figures.panels(df.assign(preset="paper")) == list(figures.BENCHMARKS)
    assert figures.panels(df.iloc[:0]) == list(figures.BENCHMARKS)  # nothing at all: every panel says what is missing
    root = tmp_path / "tiny" / "exploration"
    root.mkdir(parents=True)
    for _, g in synthetic.results_table(seeds=(0,), steps=(2_621_440,)).groupby(["method"]):
        results.write(g, tmp_path / results.key_of(g), code_version="test", config={}, wall_seconds=0.0)
    fig = figures.render("fig2_exploration", tmp_path / "tiny")
    footer = " ".join(t.get_text() for t in fig.texts).replace("\n", " ")
    assert len(fig.axes) == 2  # one benchmark: its equal-budget panel and its longer-budget panel
    assert "not run at this preset: 4rooms-trivial, 6rooms-small" in footer
    assert [figures.millions(x) for x in (0, 2_621_440, 10_485_760, 1e9)] == ["0", "2.62M", "10.5M", "1B"]
    ft = synthetic.results_table(seeds=(0,), methods=("ppo",), steps=(0, 256), protocol="finetune").assign(
        success=False, **{"return": 0.0}
    )
    for _, g in ft.groupby("train_steps"):
        (tmp_path / "tiny" / "finetune").mkdir(exist_ok=True)
        results.write(g, tmp_path / results.key_of(g), code_version="test", config={}, wall_seconds=0.0)
    fig4 = figures.render("fig4_finetuning", tmp_path / "tiny")
    assert all("every value is 0 at this budget" in [t.get_text() for t in ax.texts] for ax in fig4.axes)


def test_a_former_predictor_schedules_runs_are_drawn_beside_the_new_ones_under_their_own_label():
    """Step 18: the cpu results of the former Difficulty Predictor schedule ("<variant>+dp-<schedule>") are
    selected by their variant's series and labelled apart (the variant's colour, the schedule in brackets);
    another variant that merely starts alike (ULEE (SED)) stays out; Fig. 4's names keep the schedule."""
    old = "adversarial+bounded+dp-buffer10-epochs4-mb8"
    base = synthetic.results_table(seeds=(0,))
    ulee = base[base.method == "ulee"]
    df = pd.concat(
        [base, ulee.assign(ablation=old), ulee.assign(ablation="adversarial+uniform+dp-buffer10-epochs4-mb8"),
         ulee.assign(ablation="adversarial+bounded+sed")],
        ignore_index=True,
    )  # fmt: skip
    d = figures.select(df, "fig_lead_vs_pretraining")  # draws ULEE itself: the SED and uniform rows stay out
    assert sorted(set(d.label)) == ["Random", "ULEE", "ULEE [dp buffer10-epochs4-mb8]"]
    d = figures.select(df, "fig2_exploration")
    assert sorted(set(zip(d.label, d.ablation))) == [
        ("Random", ""),
        ("ULEE", "adversarial+bounded"),
        ("ULEE (adversarial+bounded+sed)", "adversarial+bounded+sed"),
        ("ULEE (adversarial+uniform) [dp buffer10-epochs4-mb8]", "adversarial+uniform+dp-buffer10-epochs4-mb8"),
        ("ULEE [dp buffer10-epochs4-mb8]", old),
    ]
    colour = dict(zip(d.label, d.colour))
    assert colour["ULEE [dp buffer10-epochs4-mb8]"] == colour["ULEE"]
    assert colour["ULEE (adversarial+uniform) [dp buffer10-epochs4-mb8]"] == figures.data.colour(
        "ULEE (adversarial+uniform)"
    )
    assert colour["ULEE (adversarial+uniform) [dp buffer10-epochs4-mb8]"] != colour["ULEE"]
    # same colour, so a line style of its own: the former schedule's line is not drawn like the new one's
    styles = figures.draw.dashes(set(d.label))
    ulee_styles = [styles[lab] for lab in sorted(set(d.label)) if lab.startswith("ULEE")]
    assert styles["ULEE"] == "" and len({str(x) for x in ulee_styles}) == len(ulee_styles)
    tuned = df[df.method == "ulee"].assign(protocol="finetune", init_steps=100)
    labels = set(figures.select(tuned, "fig4_finetuning").label)
    assert labels == {"PPO fine-tuned from ULEE", "PPO fine-tuned from ULEE [dp buffer10-epochs4-mb8]"}

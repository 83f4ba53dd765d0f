"""The report's tables by hand: mean columns over seeds, one checkpoint beside the random policy, ratios and
intervals on one benchmark of two, adaptation, pre-training and MiniGrid tables, episode 20 by default."""

import numpy as np
import pandas as pd
import pytest
import synthetic

from ulee_core import report
from ulee_core import results as results


def test_report_mean_columns_are_the_mean_of_every_seed_column():
    ex = report.exploration_table(synthetic.results_table(), "4rooms-small", episode=20)
    ad = report.adaptation_table(synthetic.results_table(protocol="adaptation", E=30), "4rooms-small")
    for table in (ex, ad):
        seeds = [c for c in table.columns if isinstance(c, (int, np.integer))]
        assert seeds == [0, 1, 2]
        np.testing.assert_allclose(table["mean"], table[seeds].to_numpy().mean(axis=1))
        np.testing.assert_allclose(table["std"], table[seeds].to_numpy().std(axis=1, ddof=1))
    df = synthetic.results_table()
    for seed in (0, 1, 2):  # each seed column by a plain loop: % of environments with any success by episode 20
        g = df[(df.method == "ulee") & (df.seed == seed)]
        m = results.episodes_matrix(g, "success")
        assert ex.loc["ULEE", seed] == pytest.approx(100 * np.mean([row[:20].any() for row in m]))


def test_the_report_reads_every_run_at_one_checkpoint_beside_the_random_policy():
    """A run continued from 256 to 512 steps on seed 0 only: the default table stays at 256 and names the later
    checkpoint; at 256 every seed is read at 256, at 512 only seed 0 is, and the random policy stays."""
    df = synthetic.results_table(methods=("random", "ulee"), steps=(256,))
    df = pd.concat([df, synthetic.results_table(seeds=(0,), methods=("ulee",), steps=(512,))], ignore_index=True)
    frac = lambda g: 100 * np.mean([row[:20].any() for row in results.episodes_matrix(g, "success")])
    for steps, seeds in ((256, (0, 1, 2)), (512, (0,))):
        t = report.exploration_table(df, "4rooms-small", episode=20, steps=steps)
        got = t.loc["ULEE"].drop(["mean", "std"]).dropna()
        assert list(got.index) == list(seeds)
        for s in seeds:
            assert got[s] == pytest.approx(frac(df[(df.method == "ulee") & (df.seed == s) & (df.train_steps == steps)]))
        assert t.loc["Random", 1] == pytest.approx(frac(df[(df.method == "random") & (df.seed == 1)]))
    shown = report.exploration(df)  # the default: the checkpoint every seed reached, and a note of the later one
    assert set(shown[shown.method == "ulee"].train_steps) == {256}
    assert report.later_checkpoints(df, shown) == "ULEE seed 0 at 512"
    assert report.later_checkpoints(df, report.exploration(df, 512)) == ""
    with pytest.raises(
        ValueError, match=r"no trained run was evaluated at 300 training steps; allowed values: \[256, 512\]"
    ):
        report.exploration_table(df, "4rooms-small", steps=300)
    with pytest.raises(ValueError, match="--batches must be a positive number of batches, got 0"):
        report.main(["--batches", "0"])


def _two_benchmarks():
    other = synthetic.results_table(seeds=(0, 1, 2)).assign(eval_benchmark="6rooms-small")
    other["success"] = ~other["success"]  # a very different benchmark: must never leak into 4rooms-small's numbers
    return pd.concat([synthetic.results_table(), other], ignore_index=True)


def test_report_ratio_and_tables_by_hand_on_one_benchmark_of_two():
    df = _two_benchmarks()
    reached = lambda g, j: np.mean([row[:j].any() for row in results.episodes_matrix(g, "success")])
    mine = df[df.eval_benchmark == "4rooms-small"]
    for episode in (3, 20):
        a = [reached(mine[(mine.method == "ulee") & (mine.seed == s)], episode) for s in (0, 1, 2)]
        b = [reached(mine[(mine.method == "random") & (mine.seed == s)], episode) for s in (0, 1, 2)]
        r, lo, hi = report.ratio_ci(df, "4rooms-small", "ULEE", "Random", episode=episode, resamples=2000)
        assert r == pytest.approx(np.mean(a) / np.mean(b)) and lo < r < hi  # equal environments per seed
        inv, _, _ = report.ratio_ci(df, "4rooms-small", "Random", "ULEE", episode=episode, resamples=200)
        assert inv == pytest.approx(1 / r)
        table = report.exploration_table(df, "4rooms-small", episode=episode)
        np.testing.assert_allclose(table.loc["ULEE", [0, 1, 2]], 100 * np.asarray(a))
        np.testing.assert_allclose(table.loc["Random", [0, 1, 2]], 100 * np.asarray(b))
    assert 1.2 < report.ratio_ci(df, "4rooms-small", "ULEE", "Random", episode=3, resamples=200)[0]
    default = report.exploration_table(df, "4rooms-small")  # the paper's budget: episode 20
    pd.testing.assert_frame_equal(default, report.exploration_table(df, "4rooms-small", episode=20))
    units = report.paired_units(df, "4rooms-small", "ULEE", "Random")
    assert list(units.columns) == ["ULEE", "Random"] and len(units) == 3 * 7


def test_report_adaptation_and_pretraining_tables_by_hand_on_one_benchmark_of_two():
    ad = synthetic.results_table(protocol="adaptation", E=30)
    both = pd.concat([ad, ad.assign(eval_benchmark="6rooms-small", **{"return": 1.0})], ignore_index=True)
    t = report.adaptation_table(both, "4rooms-small")
    for s in (0, 1, 2):
        g = ad[(ad.method == "ulee") & (ad.seed == s)]
        assert t.loc["ULEE", s] == pytest.approx(results.episodes_matrix(g).mean())
    ulee = ad[ad.method == "ulee"]
    by_ep = [np.mean([results.episodes_matrix(ulee[ulee.seed == s])[:, j].mean() for s in (0, 1, 2)]) for j in (0, 29)]
    assert t.loc["ULEE", "episode 1"] == pytest.approx(by_ep[0]) and t.loc["ULEE", "episode 30"] == pytest.approx(
        by_ep[1]
    )
    np.testing.assert_allclose(t["mean"], t[[0, 1, 2]].to_numpy().mean(axis=1))
    pt = synthetic.results_table(methods=("ulee",), protocol="pretrain", steps=(0, 256), E=25)
    both = pd.concat([pt, pt.assign(eval_benchmark="6rooms-small", **{"return": 1.0})], ignore_index=True)
    table = report.pretraining_table(both, "4rooms-small")
    for (s, st), g in pt.groupby(["seed", "train_steps"]):
        assert table.loc[("ULEE", s), st] == pytest.approx(results.episodes_matrix(g)[:, -5:].mean())
    ft = synthetic.results_table(seeds=(0, 1), methods=("ppo",), protocol="finetune", steps=(0, 512), E=30)
    table = report.curve_table(ft, "4rooms-small", "fig4_finetuning")  # Fig. 4: the last 10 of 30 episodes
    assert list(table.columns) == [0, 512] and list(table.index) == [("PPO", 0), ("PPO", 1)]
    for (s, st), g in ft.groupby(["seed", "train_steps"]):
        assert table.loc[("PPO", s), st] == pytest.approx(results.episodes_matrix(g)[:, -10:].mean())


def test_report_minigrid_table_by_hand_at_one_checkpoint():
    """The table's statistic: per seed the mean over runs of the last-10 return, then the mean over seeds; at
    one checkpoint (a later one on seed 0 only is left out at the earlier one)."""
    df = synthetic.results_table(methods=("random", "ulee"), steps=(256,), E=30)
    df = pd.concat([df, synthetic.results_table(seeds=(0,), methods=("ulee",), steps=(512,), E=30)], ignore_index=True)
    df = df.assign(protocol="minigrid", eval_benchmark=np.where(df.env_index % 2, "Empty-8x8", "DoorKey-5x5"))
    t = report.minigrid_table(df, steps=256)
    for env in ("Empty-8x8", "DoorKey-5x5"):
        for m, lab in (("ulee", "ULEE"), ("random", "Random")):
            g = df[(df.method == m) & (df.eval_benchmark == env) & (df.train_steps == (256 if m == "ulee" else 0))]
            per_seed = [results.episodes_matrix(g[g.seed == s])[:, -10:].mean() for s in (0, 1, 2)]
            assert t.loc[env, lab] == pytest.approx(np.mean(per_seed))
            assert t.loc[env, f"{lab} std"] == pytest.approx(np.std(per_seed, ddof=1)) and t.loc[env, f"{lab} n"] == 3
    # by construction: nobody scores on DoorKey (a tie is not "above"), random nothing on Empty
    rigged = df.copy()
    rigged.loc[rigged.eval_benchmark == "DoorKey-5x5", "return"] = 0.0
    rigged.loc[(rigged.method == "random") & (rigged.eval_benchmark == "Empty-8x8"), "return"] = 0.0
    assert report.above(report.minigrid_table(rigged, steps=256), "ULEE", "Random") == ["Empty-8x8"]
    assert set(report.minigrid_table(df, steps=512)["ULEE n"]) == {1}


def _exploration_frame(successes: dict) -> pd.DataFrame:
    """method -> (N, E) success matrix of seed 0 on 4rooms-small."""
    frames = []
    for m, s in successes.items():
        ep = dict(returns=s * 0.5, success=s, lengths=np.full(s.shape, 16))
        frames.append(synthetic.episodes_frame(ep, m, 0))
    return pd.concat(frames, ignore_index=True)


def test_report_defaults_to_episode_20_and_pairs_its_bootstrap():
    late = np.zeros((8, 25), bool)
    late[:4, 20] = True  # reached only in episode 21: counted by a budget of 21 or more, not of 20
    late[4:6, 1] = True
    rand = np.zeros((8, 25), bool)
    rand[4:7, 1] = True
    long = _exploration_frame({"random": rand, "ulee": late})
    t20, t25 = (report.exploration_table(long, "4rooms-small", episode=e) for e in (20, 25))
    pd.testing.assert_frame_equal(report.exploration_table(long, "4rooms-small"), t20)
    assert t20.loc["ULEE", 0] == 25.0 and t25.loc["ULEE", 0] == 75.0
    assert report.ratio_ci(long, "4rooms-small", "ULEE", "Random", resamples=300)[0] == pytest.approx(2 / 3)
    assert report.paired_units(long, "4rooms-small", "ULEE", "Random").ULEE.sum() == 2
    # paired: ULEE reaches a goal wherever the random policy does, and a few more; an unpaired bootstrap would
    # see two independent samples and a much wider interval
    rng = np.random.default_rng(0)
    rand = rng.random((400, 20)) < 0.02
    more = rand | (rng.random((400, 20)) < 0.004)
    df = _exploration_frame({"random": rand, "ulee": more})
    r, lo, hi = report.ratio_ci(df, "4rooms-small", "ULEE", "Random", resamples=2000)
    a, b = more.any(1).astype(float), rand.any(1).astype(float)
    idx = np.random.default_rng(1).integers(0, 400, (2000, 400))
    ref = a[idx].mean(1) / b[idx].mean(1)  # the plain paired bootstrap: one draw picks both outcomes
    assert hi - lo == pytest.approx(np.quantile(ref, 0.975) - np.quantile(ref, 0.025), rel=0.25)

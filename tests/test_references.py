"""Independent references for arithmetic that mutation testing (bench/mutation.py) found unguarded: GAE as the
learner calls it, over episodes longer than one step; advantage normalisation with a non-zero mean; the
report's mean columns; and the data each figure plots, seed by seed, against plain loops."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from flax import struct
from xminigrid.types import TimeStep

from ulee_core import config, envs, figures, ppo, report
from ulee_core import networks as N
from ulee_core import results as RS
from ulee_core import rollout as R

# ---- GAE through learner.run_updates ------------------------------------------------------------------------


class _CountState(struct.PyTreeNode):
    t: jax.Array


class ThreeStepEnv:
    """Episodes of 3 steps; reward 0.1 * (step + 1) + 0.5 if the action is 2: returns and dones vary."""

    def _ts(self, t, reward, last):
        obs = jnp.zeros((5, 5, 2), jnp.uint8).at[:, :, 0].set((3 + t).astype(jnp.uint8))
        return TimeStep(
            state=_CountState(t=t),
            step_type=jnp.where(last, 2, 0).astype(jnp.uint8),
            reward=reward,
            discount=jnp.asarray(1.0),
            observation=obs,
        )

    def reset(self, ruleset, key):
        ts = self._ts(jnp.asarray(0), jnp.asarray(0.0), False)
        return envs.EnvState(timestep=ts, initial=ts)

    def step(self, ruleset, state, action, goal=None):
        t = state.timestep.state.t
        reward = 0.1 * (t + 1) + 0.5 * (action == 2)
        last = t == 2
        return state.replace(timestep=self._ts(jnp.where(last, 0, t + 1), reward.astype(jnp.float32), last))


def _numpy_gae(r, v, d, last, gamma, lam):
    """The paper's GAE, one environment and step at a time (T, B)."""
    T, B = r.shape
    adv = np.zeros((T, B))
    for b in range(B):
        a_next, v_next = 0.0, last[b]
        for t in reversed(range(T)):
            nonterminal = 0.0 if d[t, b] else 1.0
            delta = r[t, b] + gamma * v_next * nonterminal - v[t, b]
            a_next = delta + gamma * lam * nonterminal * a_next
            adv[t, b] = a_next
            v_next = v[t, b]
    return adv


@pytest.mark.parametrize("method", ["ppo", "rl2"])  # episodic memory (GAE cut at episode ends) / lifetime memory
def test_run_updates_gae_matches_a_numpy_loop_over_multi_step_episodes(method, monkeypatch):
    from ulee_core import config as C
    from ulee_core import learner

    gamma, lam = 0.8, 0.5  # distinct and far from 1: an argument swap or a lost discount changes every value
    over = {"ppo.gamma": gamma, "ppo.gae_lambda": lam}
    cfg = C.preset(method, "tiny", steps_per_update=16, lifetime=32, **over)
    env, n = ThreeStepEnv(), 4
    pol = learner.policy_of(cfg)
    ts = ppo.create_train_state(pol, N.init_params(cfg.network, jax.random.key(0)), cfg.ppo)
    carry = learner.LifetimeCarry(
        rulesets=None,
        env=jax.vmap(env.reset, (None, 0))(None, jax.random.split(jax.random.key(1), n)),
        agent=R.init_agent(cfg.network, n),
        window=R.empty_window(cfg.network, n),
    )
    seen = []
    real_update, real_boot = ppo.update, R.bootstrap_value

    def boot(*a, **k):  # the values inside the compiled scan reach the test through debug callbacks
        v = real_boot(*a, **k)
        jax.debug.callback(lambda x: seen.append({"last": np.asarray(x)}), v, ordered=True)
        return v

    def update(policy, state, tr, window, advantages, targets, pcfg, key):
        record = lambda r, d, val, a, t: seen[-1].update(r=r, done=d, value=val, adv=a, tgt=t)
        jax.debug.callback(record, tr.reward, tr.done, tr.value, advantages, targets, ordered=True)
        return real_update(policy, state, tr, window, advantages, targets, pcfg, key)

    monkeypatch.setattr(ppo, "update", update)
    monkeypatch.setattr(R, "bootstrap_value", boot)
    out = learner.run_updates(learner.learner_of(cfg), ts, carry, jax.random.key(2), 2, env)
    jax.block_until_ready(out.state)
    jax.effects_barrier()
    assert len(seen) == 2
    episodic = learner.learner_of(cfg).episodic[0]
    assert episodic == (method == "ppo")
    for s in seen:
        r, v = np.asarray(s["r"]), np.asarray(s["value"])[..., 0]
        done = np.asarray(s["done"])
        d = done if episodic else np.zeros_like(done)
        assert done.any() and not done.all()  # episodes of 3 steps inside 16-step windows
        ref = _numpy_gae(r, v, d, s["last"][:, 0], gamma, lam)
        np.testing.assert_allclose(np.asarray(s["adv"]), ref, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(s["tgt"])[..., 0], ref + v, rtol=1e-5, atol=1e-5)
    # the second window continues the first (16 steps = 5 episodes + 1 step: its episodes end one step earlier)
    first, second = (np.flatnonzero(np.asarray(s["done"])[:, 0]) for s in seen)
    np.testing.assert_array_equal(first, [2, 5, 8, 11, 14])
    np.testing.assert_array_equal(second, [1, 4, 7, 10, 13])
    # what run_updates returns: the trained state, per-update losses, the summed statistics, the carried hook value
    assert int(out.state.step) == 2 * cfg.ppo.num_minibatches * cfg.ppo.update_epochs
    assert out.infos.total.shape == (2,) and out.aux is None
    assert int(out.stats.episodes) == sum(int(np.asarray(s["done"]).sum()) for s in seen) == 2 * 5 * n
    assert float(out.stats.reward) == pytest.approx(sum(float(np.asarray(s["r"]).sum()) for s in seen), rel=1e-5)
    assert int(out.carry.env.timestep.state.t[0]) == 32 % 3  # the environments after both windows


# ---- PPO's advantage normalisation ---------------------------------------------------------------------------


def test_ppo_loss_normalises_advantages_with_a_nonzero_mean():
    cfg = config.PPOConfig(ent_coef=0.0, clip_eps=0.2)
    p = np.array([[0.4, 0.6], [0.5, 0.5], [0.9, 0.1], [0.3, 0.7]])
    logits = jnp.log(jnp.asarray(np.concatenate([p, np.full((4, 4), 1e-12)], axis=1), jnp.float32))
    actions = jnp.array([1, 0, 0, 1])
    old = np.array([0.5, 0.25, 0.9, 0.7])  # ratios 1.2, 2.0, 1.0, 1.0
    adv = np.array([3.0, 1.0, 2.0, 6.0])  # mean 3, not already normalised
    values = targets = jnp.zeros((4, 1))
    info = ppo.ppo_loss(logits, values, actions, jnp.log(jnp.asarray(old)), values, jnp.asarray(adv), targets, cfg)
    ratio = np.array([0.6, 0.5, 0.9, 0.7]) / old
    a = (adv - adv.mean()) / (adv.std() + 1e-8)  # by hand: [0, -1.069, -0.535, 1.604]
    expect = -np.mean(np.minimum(ratio * a, np.clip(ratio, 0.8, 1.2) * a))
    assert float(info.actor) == pytest.approx(expect, abs=1e-5)
    assert abs(expect - (-np.mean(np.minimum(ratio * adv, np.clip(ratio, 0.8, 1.2) * adv)))) > 0.5  # it matters


# ---- the report's tables and the figures' plotted data ------------------------------------------------------


def _frame(ep, method, seed, protocol="exploration", train_steps=0):
    """A schema frame of one run (ULEE's main variant, a method without a goal mapping (ppo), or the random
    policy) on 4rooms-small."""
    return RS.frame(
        ep,
        method=method,
        ablation="adversarial+bounded" if method == "ulee" else "",
        benchmark="" if method == "random" else "4rooms-small",
        goal_mapping="f_counts" if method in ("ulee", "diayn") else "",
        seed=seed,
        preset="tiny",
        train_steps=train_steps,
        protocol=protocol,
        eval_benchmark="4rooms-small",
    )


def _results(seeds=(0, 1, 2), methods=("random", "ulee"), protocol="exploration", steps=(0,), E=20, N=7):
    frames = []
    for seed in seeds:
        for m in methods:
            for st in steps if m != "random" else (0,):
                rng = np.random.default_rng([seed, len(m), st])
                success = rng.random((N, E)) < (0.1 if m == "random" else 0.25)
                ret = np.where(success, rng.uniform(0.2, 1.0, (N, E)), 0.0)
                ep = dict(returns=ret, success=success, lengths=np.where(success, 9, 16))
                frames.append(_frame(ep, m, seed, protocol, st))
    return pd.concat(frames, ignore_index=True)


def test_report_mean_columns_are_the_mean_of_every_seed_column():
    ex = report.exploration_table(_results(), "4rooms-small", episode=20)
    ad = report.adaptation_table(_results(protocol="adaptation", E=30), "4rooms-small")
    for table in (ex, ad):
        seeds = [c for c in table.columns if isinstance(c, (int, np.integer))]
        assert seeds == [0, 1, 2]
        np.testing.assert_allclose(table["mean"], table[seeds].to_numpy().mean(axis=1))
        np.testing.assert_allclose(table["std"], table[seeds].to_numpy().std(axis=1, ddof=1))
    df = _results()
    for seed in (0, 1, 2):  # each seed column by a plain loop: % of environments with any success by episode 20
        g = df[(df.method == "ulee") & (df.seed == seed)]
        m = RS.episodes_matrix(g, "success")
        assert ex.loc["ULEE", seed] == pytest.approx(100 * np.mean([row[:20].any() for row in m]))


def test_the_report_reads_every_run_at_one_checkpoint_beside_the_random_policy():
    """A run continued from 256 to 512 steps on seed 0 only: the default table stays at 256 and names the later
    checkpoint; at 256 every seed is read at 256, at 512 only seed 0 is, and the random policy stays."""
    df = _results(methods=("random", "ulee"), steps=(256,))
    df = pd.concat([df, _results(seeds=(0,), methods=("ulee",), steps=(512,))], ignore_index=True)
    frac = lambda g: 100 * np.mean([row[:20].any() for row in RS.episodes_matrix(g, "success")])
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


def test_the_plotted_exploration_and_adaptation_data_hold_every_seed():
    d = figures.select(_results(), "fig2_exploration")
    curves = figures.exploration_curves(d)
    assert sorted(set(zip(curves.label, curves.seed))) == [(lab, s) for lab in ("Random", "ULEE") for s in (0, 1, 2)]
    for (method, seed), g in _results().groupby(["method", "seed"]):
        m = RS.episodes_matrix(g, "success")
        lab = figures.label(method, g.goal_mapping.iloc[0], g.ablation.iloc[0])
        got = curves[(curves.label == lab) & (curves.seed == seed)].sort_values("episode").reached.to_numpy()
        expect = [np.mean([row[: j + 1].any() for row in m]) for j in range(m.shape[1])]
        np.testing.assert_allclose(got, expect)
    ad = figures.select(_results(protocol="adaptation", E=30), "fig3a_adaptation")
    per = figures.adaptation_curves(ad)
    for (lab, seed), g in ad.groupby(["label", "seed"]):
        m = RS.episodes_matrix(g)
        got = per[(per.label == lab) & (per.seed == seed)].sort_values("episode")["return"].to_numpy()
        np.testing.assert_allclose(got, m.mean(axis=0))
    pc = figures.percentile_curves(ad)
    for (lab, seed), g in ad.groupby(["label", "seed"]):
        last = RS.episodes_matrix(g)[:, -10:].mean(axis=1)
        got = pc[(pc.label == lab) & (pc.seed == seed)].sort_values("percentile").ret.to_numpy()
        np.testing.assert_allclose(got, [np.percentile(last, q) for q in range(0, 101, 5)])


def test_the_plotted_training_curves_hold_every_seed_and_checkpoint():
    df = _results(methods=("ulee",), protocol="pretrain", steps=(0, 256, 512), E=25)
    d = figures.select(df, "fig3c_pretraining")
    for q in (None, 40):
        tc = figures.training_curves(d, "pretrain", q)
        assert sorted(set(zip(tc.seed, tc.train_steps))) == [(s, st) for s in (0, 1, 2) for st in (0, 256, 512)]
        for (seed, st), g in df.groupby(["seed", "train_steps"]):
            last5 = RS.episodes_matrix(g)[:, -5:].mean(axis=1)
            expect = last5.mean() if q is None else np.quantile(last5, q / 100)
            got = tc[(tc.seed == seed) & (tc.train_steps == st)].value.item()
            assert got == pytest.approx(expect)


def test_a_non_curve_figure_draws_each_runs_latest_checkpoint_only():
    """Fig. 3a (one evaluation per run): each method at the latest checkpoint every seed of it reached (Fig. 2
    draws every checkpoint and picks its equal budget itself: the next test)."""
    df = _results(steps=(256, 512))
    d = figures.select(df, "fig3a_adaptation")
    assert set(d[d.method == "ulee"].train_steps) == {512} and set(d[d.method == "random"].train_steps) == {0}
    # seed 0 continued to 512 first: the figure stays at the budget every seed reached, never a mix of two
    early = df[(df.seed == 0) | (df.train_steps < 512)]
    d = figures.select(early, "fig3a_adaptation")
    assert set(zip(d[d.method == "ulee"].seed, d[d.method == "ulee"].train_steps)) == {(0, 256), (1, 256), (2, 256)}
    apart = df[((df.seed == 0) & (df.train_steps == 512)) | ((df.seed > 0) & (df.train_steps == 256))]
    d = figures.select(apart, "fig3a_adaptation")  # no shared checkpoint: each run's latest
    assert set(zip(d[d.method == "ulee"].seed, d[d.method == "ulee"].train_steps)) == {(0, 512), (1, 256), (2, 256)}
    pt = figures.select(_results(methods=("ulee",), protocol="pretrain", steps=(256, 512), E=25), "fig3c_pretraining")
    assert set(pt.train_steps) == {256, 512}  # a curve keeps every checkpoint


def test_fig2_compares_every_method_at_their_largest_shared_budget_and_the_longer_runs_apart():
    """ULEE evaluated at 256 and 512 on every seed, DIAYN at 256 only: the equal-budget panel holds both at 256
    (the largest each has on every seed) and random; the other holds ULEE at 512 and random, not DIAYN."""
    df = pd.concat([_results(steps=(256, 512)), _results(methods=("diayn",), steps=(128, 256))], ignore_index=True)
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


def test_results_helpers_against_plain_loops():
    rng = np.random.default_rng(5)
    success = rng.random((6, 9)) < 0.3
    np.testing.assert_allclose(
        RS.reached_curve(success), [np.mean([r[: j + 1].any() for r in success]) for j in range(9)]
    )
    ret = rng.random((6, 9))
    np.testing.assert_allclose(RS.last_k_mean(ret, 4), [r[-4:].mean() for r in ret])
    with pytest.raises(ValueError, match=r"k=10 must lie in \[1, 9\]"):
        RS.last_k_mean(ret, 10)
    df = _results(seeds=(0,), methods=("ulee",), protocol="adaptation", E=30, N=3)
    per = RS.per_env_last_k(df, 10, ["seed"])
    m = RS.episodes_matrix(df)
    np.testing.assert_allclose(per.sort_values("env_index")["return"], m[:, -10:].mean(axis=1))


def _units(per_seed_rates, n=200, seed=0):
    """(seed, env_index) x [num, den] of 0/1 outcomes with the given per-seed success rates."""
    rng = np.random.default_rng(seed)
    rows = []
    for s, (pa, pb) in enumerate(per_seed_rates):
        a, b = rng.random(n) < pa, rng.random(n) < pb
        rows += [dict(seed=s, env_index=i, num=float(a[i]), den=float(b[i])) for i in range(n)]
    return pd.DataFrame(rows).set_index(["seed", "env_index"])


def test_the_hierarchical_bootstrap_matches_a_plain_two_level_resampling_loop():
    units = _units([(0.5, 0.25), (0.6, 0.2), (0.4, 0.25)], n=150)
    ratio, lo, hi = RS.hierarchical_ratio_ci(units, resamples=4000, seed=1)
    assert ratio == pytest.approx(units.num.mean() / units.den.mean())
    rng = np.random.default_rng(7)  # the reference: draw seeds, then each drawn seed's environments, one by one
    groups = [g.to_numpy() for _, g in units.groupby(level="seed")]
    ref = []
    for _ in range(2000):
        num = den = 0.0
        for s in rng.integers(0, len(groups), len(groups)):
            g = groups[s][rng.integers(0, len(groups[s]), len(groups[s]))]
            num, den = num + g[:, 0].sum(), den + g[:, 1].sum()
        ref.append(num / den)
    assert lo == pytest.approx(np.quantile(ref, 0.025), abs=0.06) and hi == pytest.approx(
        np.quantile(ref, 0.975), abs=0.06
    )


def test_the_hierarchical_interval_widens_with_the_seed_spread_and_the_pooled_one_does_not():
    alike = _units([(0.5, 0.25)] * 3, n=400)
    apart = _units([(0.3, 0.25), (0.5, 0.25), (0.7, 0.25)], n=400)
    for units, wide in ((alike, False), (apart, True)):
        r, lo, hi = RS.hierarchical_ratio_ci(units, resamples=4000)
        a, b = units.num.to_numpy(), units.den.to_numpy()
        pooled = [a[i].mean() / b[i].mean() for i in np.random.default_rng(0).integers(0, len(a), (2000, len(a)))]
        pooled_width = np.quantile(pooled, 0.975) - np.quantile(pooled, 0.025)
        assert lo < r < hi
        assert ((hi - lo) > 1.5 * pooled_width) == wide, (hi - lo, pooled_width)


def test_the_lead_figure_plots_each_checkpoint_over_the_same_seeds_random_policy():
    df = _results(methods=("random", "ulee"), steps=(256, 512))
    d = figures.select(df, "fig_lead_vs_pretraining")
    assert set(d[d.method == "ulee"].train_steps) == {256, 512}  # every checkpoint, not the latest only
    per_seed, pooled = figures.lead_curves(d, episode=20, resamples=500)
    assert sorted(zip(per_seed.seed, per_seed.train_steps)) == [(s, st) for s in (0, 1, 2) for st in (256, 512)]
    reached = lambda g: np.mean([row[:20].any() for row in RS.episodes_matrix(g, "success")])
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
    df = _results(seeds=(0,), methods=("random", "ulee"), steps=(512,))
    rand = df.method == "random"
    df.loc[rand, "success"], df.loc[rand, "return"] = False, 0.0
    root = tmp_path / "results"
    for _, one in df.groupby("method"):  # one results file per run
        RS.write(one, root / RS.key_of(one), code_version="test", config=None, wall_seconds=0.0)
    fig = figures.render("fig_lead_vs_pretraining", root / "tiny")
    fig.savefig(tmp_path / "lead.png")  # draws (tight_layout ran inside)
    assert any("the random policy reached no goal" in t.get_text() for ax in fig.axes for t in ax.texts)


def test_the_lead_figure_marks_a_checkpoint_fewer_seeds_have_reached(tmp_path):
    """A longer run on one seed so far: its point is the mean of fewer seeds, so it is drawn hollow and says
    n=1, while the checkpoint every seed reached says nothing (the legend carries n = 3)."""
    df = _results(methods=("random", "ulee"), steps=(256,))
    df = pd.concat([df, _results(seeds=(0,), methods=("ulee",), steps=(512,))], ignore_index=True)
    root = tmp_path / "results"
    for _, one in df.groupby(["method", "seed", "train_steps"]):  # one results file per run and checkpoint
        RS.write(one, root / RS.key_of(one), code_version="test", config=None, wall_seconds=0.0)
    fig = figures.render("fig_lead_vs_pretraining", root / "tiny")
    fig.savefig(tmp_path / "lead.png")
    (ax,) = fig.axes
    notes = {t.get_text(): t.xy[0] for t in ax.texts}
    assert notes == {"n=1": 512}
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "ULEE (n = 3 seeds)" in legend and "hollow: fewer seeds so far (n)" in legend
    table = report.lead_table(df, "4rooms-small", episode=20)  # the figure's numbers, as the report prints them
    assert list(zip(table.train_steps, table.n)) == [("256", 3), ("512", 1)]
    frac = lambda g: np.mean([row[:20].any() for row in RS.episodes_matrix(g, "success")])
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
    df = _results(methods=("random", "ulee", "diayn"), steps=(256,))
    root = tmp_path / "results"
    for _, one in df.groupby(["method", "seed", "train_steps"]):
        RS.write(one, root / RS.key_of(one), code_version="test", config=None, wall_seconds=0.0)
    fig = figures.render("fig_lead_vs_pretraining", root / "tiny")
    (ax,) = fig.axes
    pooled = {c.get_label(): c.lines[0].get_xdata()[0] for c in ax.containers}  # the errorbar lines, by label
    d = figures.beyond.LEAD_DODGE
    assert pooled == {
        "DIAYN (n = 3 seeds)": pytest.approx(256 / d**0.5),
        "ULEE (n = 3 seeds)": pytest.approx(256 * d**0.5),
    }
    assert list(ax.get_xticks()) == [256]


def test_the_results_key_of_a_frame_by_hand():
    df = _results(seeds=(1,), methods=("random",))
    assert RS.key_of(df) == "tiny/exploration/random_none_none_on-4rooms-small_seed1.parquet"
    ulee = _results(seeds=(2,), methods=("ulee",), steps=(512,))
    assert RS.key_of(ulee) == "tiny/exploration/ulee-adversarial-bounded_4rooms-small_f_counts_seed2_step512.parquet"
    mg = ulee.assign(protocol="minigrid", eval_benchmark=np.where(ulee.env_index % 2, "Empty-8x8", "DoorKey-5x5"))
    assert RS.key_of(mg) == "tiny/minigrid/ulee-adversarial-bounded_4rooms-small_f_counts_seed2_step512.parquet"
    with pytest.raises(RS.SchemaError, match=r"one results file holds one seed, found \['0', '1'\]"):
        RS.key_of(_results(seeds=(0, 1), methods=("random",)))


def test_a_finetuning_result_is_keyed_by_its_pretrained_checkpoint():
    """Fine-tuning from the 32- and from the 96-batch checkpoint of one ULEE run: two files, not one; files
    written before `init_steps` existed read as -1 (not recorded) where a pre-trained start was possible, else 0;
    Fig. 4 draws each run's longest recorded start."""
    ft = _results(seeds=(0,), methods=("ulee", "ppo"), steps=(0, 256)).assign(protocol="finetune")
    ulee = ft[(ft.method == "ulee") & (ft.train_steps == 256)]
    short, long = ulee.assign(init_steps=32 * 256), ulee.assign(init_steps=96 * 256)
    stem = "tiny/finetune/ulee-adversarial-bounded_4rooms-small_f_counts_seed0"
    assert (
        RS.key_of(short) == f"{stem}_from8192_step256.parquet"
        and RS.key_of(long) == f"{stem}_from24576_step256.parquet"
    )
    assert RS.key_of(ulee.assign(init_steps=-1)) == f"{stem}_step256.parquet"  # a legacy file keeps its name
    raw = ft.drop(columns=["init_steps"])
    legacy = RS.validate(raw)
    assert "init_steps" not in raw.columns  # the reader's frame is filled in, not the caller's
    assert set(legacy[legacy.method == "ulee"].init_steps) == {-1} and set(
        legacy[legacy.method == "ppo"].init_steps
    ) == {0}
    explore = RS.validate(_results(seeds=(0,), methods=("ulee",), steps=(256,)).drop(columns=["init_steps"]))
    assert set(explore.init_steps) == {0}  # a pre-training run's own evaluation never starts from another run
    both = pd.concat([ft[ft.method == "ppo"], short, long, ulee.assign(init_steps=-1)], ignore_index=True)
    drawn = figures.select(both, "fig4_finetuning")
    assert (
        set(drawn[drawn.method == "ulee"].init_steps) == {96 * 256}
        and (drawn.method == "ppo").sum() == (ft.method == "ppo").sum()
    )
    assert "fine-tuned from its checkpoints of 24,576 steps" in figures.provenance(drawn)


def test_a_figure_caption_says_which_method_is_at_which_budget():
    """ULEE continued to 512 steps on every seed, DIAYN at 256, ULEE (uniform) at 256 on seeds 0-1 and 128 on seed
    2: the caption names each budget with its methods, the longest first; one shared budget reads as before."""
    ulee = _results(methods=("random", "ulee"), steps=(512,))
    diayn = _results(methods=("diayn",), steps=(256,))
    uniform = pd.concat(
        [_results(seeds=(0, 1), methods=("ulee",), steps=(256,)), _results(seeds=(2,), methods=("ulee",), steps=(128,))]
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

    df = figures.select(_results(methods=("random", "ulee"), steps=(512,)), "fig2_exploration")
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


def test_last_k_mean_takes_nested_lists_too():
    assert RS.last_k_mean([[0.0, 1.0, 3.0], [2.0, 2.0, 4.0]], 2).tolist() == [2.0, 3.0]


def test_ppo_value_loss_clips_and_sums_its_heads_by_hand():
    """Two value heads (RND's), the clipped branch decisive, logits with a leading (2, 2) batch."""
    cfg = config.PPOConfig(ent_coef=0.0, clip_eps=0.2)
    lg = np.random.default_rng(3).normal(size=(2, 2, 6))
    logits, actions = jnp.asarray(lg, jnp.float32), jnp.array([[0, 3], [5, 1]])
    old_logp = jnp.full((2, 2), np.log(1 / 6))
    adv = jnp.array([[1.0, -1.0], [1.0, -1.0]])
    old_v = np.array([[[0.0, 1.0], [0.0, 0.0]], [[2.0, 0.0], [0.0, -1.0]]])
    new_v = np.array([[[1.0, 1.1], [0.1, 0.0]], [[1.0, 0.0], [0.0, -1.5]]])
    targets = np.array([[[1.0, 0.0], [0.0, 0.0]], [[1.0, 1.0], [0.5, 0.0]]])
    info = ppo.ppo_loss(
        logits, jnp.asarray(new_v), actions, old_logp, jnp.asarray(old_v), adv, jnp.asarray(targets), cfg
    )
    clipped = old_v + np.clip(new_v - old_v, -0.2, 0.2)  # e.g. 0 -> 1 clipped to 0.2; 2 -> 1 clipped to 1.8
    per_head = np.maximum((new_v - targets) ** 2, (clipped - targets) ** 2).mean(axis=(0, 1))
    assert float(info.value) == pytest.approx(0.5 * per_head.sum(), abs=1e-6)
    assert 0.5 * per_head.sum() != pytest.approx(0.5 * ((new_v - targets) ** 2).mean(axis=(0, 1)).sum())  # clip matters
    logp_all = lg - np.log(np.exp(lg).sum(axis=-1, keepdims=True))
    ratio = np.exp(np.take_along_axis(logp_all, np.asarray(actions)[..., None], -1)[..., 0] - np.log(1 / 6))
    a = np.asarray(adv) / np.asarray(adv).std()
    actor = -np.mean(np.minimum(ratio * a, np.clip(ratio, 0.8, 1.2) * a))
    assert float(info.actor) == pytest.approx(actor, abs=1e-5)  # the action's log-probability on the last axis
    entropy = -(np.exp(logp_all) * logp_all).sum(axis=-1).mean()
    assert float(info.entropy) == pytest.approx(entropy, abs=1e-5)  # over the last axis of a 3-D batch
    assert float(info.approx_kl) == pytest.approx(np.mean((ratio - 1) - np.log(ratio)), abs=1e-5)
    assert float(info.total) == pytest.approx(actor + 0.5 * 0.5 * per_head.sum(), abs=1e-5)


def _two_benchmarks():
    other = _results(seeds=(0, 1, 2)).assign(eval_benchmark="6rooms-small")
    other["success"] = ~other["success"]  # a very different benchmark: must never leak into 4rooms-small's numbers
    return pd.concat([_results(), other], ignore_index=True)


def test_report_ratio_and_tables_by_hand_on_one_benchmark_of_two():
    df = _two_benchmarks()
    reached = lambda g, j: np.mean([row[:j].any() for row in RS.episodes_matrix(g, "success")])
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
    ad = _results(protocol="adaptation", E=30)
    both = pd.concat([ad, ad.assign(eval_benchmark="6rooms-small", **{"return": 1.0})], ignore_index=True)
    t = report.adaptation_table(both, "4rooms-small")
    for s in (0, 1, 2):
        g = ad[(ad.method == "ulee") & (ad.seed == s)]
        assert t.loc["ULEE", s] == pytest.approx(RS.episodes_matrix(g).mean())
    ulee = ad[ad.method == "ulee"]
    by_ep = [np.mean([RS.episodes_matrix(ulee[ulee.seed == s])[:, j].mean() for s in (0, 1, 2)]) for j in (0, 29)]
    assert t.loc["ULEE", "episode 1"] == pytest.approx(by_ep[0]) and t.loc["ULEE", "episode 30"] == pytest.approx(
        by_ep[1]
    )
    np.testing.assert_allclose(t["mean"], t[[0, 1, 2]].to_numpy().mean(axis=1))
    pt = _results(methods=("ulee",), protocol="pretrain", steps=(0, 256), E=25)
    both = pd.concat([pt, pt.assign(eval_benchmark="6rooms-small", **{"return": 1.0})], ignore_index=True)
    table = report.pretraining_table(both, "4rooms-small")
    for (s, st), g in pt.groupby(["seed", "train_steps"]):
        assert table.loc[("ULEE", s), st] == pytest.approx(RS.episodes_matrix(g)[:, -5:].mean())
    ft = _results(seeds=(0, 1), methods=("ppo",), protocol="finetune", steps=(0, 512), E=30)
    table = report.curve_table(ft, "4rooms-small", "fig4_finetuning")  # Fig. 4: the last 10 of 30 episodes
    assert list(table.columns) == [0, 512] and list(table.index) == [("PPO", 0), ("PPO", 1)]
    for (s, st), g in ft.groupby(["seed", "train_steps"]):
        assert table.loc[("PPO", s), st] == pytest.approx(RS.episodes_matrix(g)[:, -10:].mean())


def test_report_minigrid_table_by_hand_at_one_checkpoint():
    """The table's statistic: per seed the mean over runs of the last-10 return, then the mean over seeds; at
    one checkpoint (a later one on seed 0 only is left out at the earlier one)."""
    df = _results(methods=("random", "ulee"), steps=(256,), E=30)
    df = pd.concat([df, _results(seeds=(0,), methods=("ulee",), steps=(512,), E=30)], ignore_index=True)
    df = df.assign(protocol="minigrid", eval_benchmark=np.where(df.env_index % 2, "Empty-8x8", "DoorKey-5x5"))
    t = report.minigrid_table(df, steps=256)
    for env in ("Empty-8x8", "DoorKey-5x5"):
        for m, lab in (("ulee", "ULEE"), ("random", "Random")):
            g = df[(df.method == m) & (df.eval_benchmark == env) & (df.train_steps == (256 if m == "ulee" else 0))]
            per_seed = [RS.episodes_matrix(g[g.seed == s])[:, -10:].mean() for s in (0, 1, 2)]
            assert t.loc[env, lab] == pytest.approx(np.mean(per_seed))
            assert t.loc[env, f"{lab} std"] == pytest.approx(np.std(per_seed, ddof=1)) and t.loc[env, f"{lab} n"] == 3
    # by construction: nobody scores on DoorKey (a tie is not "above"), random nothing on Empty
    rigged = df.copy()
    rigged.loc[rigged.eval_benchmark == "DoorKey-5x5", "return"] = 0.0
    rigged.loc[(rigged.method == "random") & (rigged.eval_benchmark == "Empty-8x8"), "return"] = 0.0
    assert report.above(report.minigrid_table(rigged, steps=256), "ULEE", "Random") == ["Empty-8x8"]
    assert set(report.minigrid_table(df, steps=512)["ULEE n"]) == {1}


def test_episodes_matrix_orders_shuffled_rows_and_last_k_refuses_zero():
    df = _results(seeds=(0,), methods=("ulee",), protocol="adaptation", E=30, N=4)
    shuffled = df.sample(frac=1.0, random_state=0)
    np.testing.assert_array_equal(RS.episodes_matrix(shuffled), RS.episodes_matrix(df))
    m = RS.episodes_matrix(df)
    assert m[2, 5] == df[(df.env_index == 2) & (df.episode == 6)]["return"].item()
    with pytest.raises(ValueError, match=r"k=0 must lie in \[1, 30\]"):
        RS.last_k_mean(m, 0)


def test_run_updates_passes_its_hooks_the_carried_value_the_window_and_the_env_state():
    from ulee_core import config as C
    from ulee_core import learner

    cfg = C.preset("ppo", "tiny", steps_per_update=16, lifetime=32)
    env, n = ThreeStepEnv(), 4
    ts = ppo.create_train_state(learner.policy_of(cfg), N.init_params(cfg.network, jax.random.key(0)), cfg.ppo)
    carry = learner.LifetimeCarry(
        rulesets=None,
        env=jax.vmap(env.reset, (None, 0))(None, jax.random.split(jax.random.key(1), n)),
        agent=R.init_agent(cfg.network, n),
        window=R.empty_window(cfg.network, n),
    )

    def reward_fn(aux, tr, es):  # a doubled reward; counts its calls; sees the env state after the window
        assert tr.reward.shape == (16, n) and es.timestep.state.t.shape == (n,)
        return aux + jnp.array([1.0, 0.0]), 2.0 * tr.reward[..., None]

    def observe(aux, tr, es):  # folds each window's completed episodes into the carried value
        return aux + jnp.array([0.0, 1.0]) * tr.done.sum()

    out = learner.run_updates(
        learner.learner_of(cfg),
        ts,
        carry,
        jax.random.key(2),
        2,
        env,
        reward_fn=reward_fn,
        observe=observe,
        aux=jnp.zeros(2),
    )
    np.testing.assert_allclose(np.asarray(out.aux), [2.0, 2 * 5 * n])  # 2 windows; 5 episodes per env each
    rewards = 2 * n * sum(0.1 * (t % 3 + 1) for t in range(32))  # twice the rewards without the action bonus
    assert float(out.stats.reward) >= rewards - 1e-4  # the stats count the hook's rewards (bonus >= 0)


def test_figure_selection_and_needs_by_hand():
    extra = _results(seeds=(0,), methods=("ppo",))  # PPO is no series of Fig. 2: selected out
    d = figures.select(pd.concat([_results(seeds=(0,)), extra], ignore_index=True), "fig2_exploration")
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


def test_fold_episodes_records_each_episodes_first_state_against_a_plain_loop():
    import types

    from ulee_core import episodes as EP

    rng = np.random.default_rng(1)
    T, B, Ep, H = 40, 3, 4, 3
    done = rng.random((T, B)) < 0.2
    reward = np.where(done, 0.5, 0.0).astype(np.float32)
    grid = rng.integers(0, 9, (T, B, H, H, 2)).astype(np.uint8)
    pos, direction = rng.integers(0, H, (T, B, 2)).astype(np.int32), rng.integers(0, 4, (T, B)).astype(np.int32)
    log = EP.empty_log(B, Ep, grid_shape=(H, H))
    for lo, hi in ((0, 17), (17, T)):  # two windows, an episode spanning both
        tr = types.SimpleNamespace(
            grid=jnp.asarray(grid[lo:hi]), agent_pos=jnp.asarray(pos[lo:hi]), agent_dir=jnp.asarray(direction[lo:hi])
        )
        log = EP.fold_episodes(log, jnp.asarray(reward[lo:hi]), jnp.asarray(done[lo:hi]), tr)
    for b in range(B):
        first = [0]  # the first step of each episode: step 0, and the step after each done
        for t in range(T):
            if done[t, b]:
                first.append(t + 1)
        for e, t in enumerate(first[:Ep]):
            if t >= T:
                break
            np.testing.assert_array_equal(np.asarray(log.starts.grid[b, e]), grid[t, b])
            np.testing.assert_array_equal(np.asarray(log.starts.pos[b, e]), pos[t, b])
            assert int(log.starts.direction[b, e]) == direction[t, b]


def test_first_episode_success_counts_each_environments_own_episodes():
    from ulee_core import curriculum

    # both environments end an episode at step 0: env 0 failed it, env 1 succeeded (its first episode)
    done = jnp.array([[True, True], [False, False]])
    success = jnp.array([[False, True], [False, False]])
    np.testing.assert_array_equal(curriculum.first_episode_success(done, success), [False, True])


def test_concat_episodes_puts_the_second_phase_after_the_first_field_by_field():
    from ulee_core import episodes as EP

    def log(returns, starts):
        r = np.asarray(returns, np.float32)
        grid = np.full((*r.shape, 2, 2, 2), starts, np.uint8)
        return EP.EpisodeLog(
            returns=r,
            success=r > 0.5,
            lengths=(10 * r).astype(np.int32),
            count=np.full(r.shape[0], r.shape[1]),
            starts=EP.EpisodeStarts(grid=grid, pos=np.full((*r.shape, 2), starts), direction=np.full(r.shape, starts)),
        )

    a, b = log([[0.2, 0.9]], 1), log([[0.7, 0.1, 0.6]], 2)
    both = EP.concat_episodes(a, b)
    np.testing.assert_allclose(both.returns, [[0.2, 0.9, 0.7, 0.1, 0.6]])
    np.testing.assert_array_equal(both.success, [[False, True, True, False, True]])
    np.testing.assert_array_equal(both.lengths, [[2, 9, 7, 1, 6]])
    assert both.count.tolist() == [5]
    assert both.starts.direction.tolist() == [[1, 1, 2, 2, 2]] and both.starts.grid.shape == (1, 5, 2, 2, 2)
    plain = EP.concat_episodes(a.replace(starts=None), b.replace(starts=None))
    assert plain.starts is None


def _exploration_frame(successes: dict) -> pd.DataFrame:
    """method -> (N, E) success matrix of seed 0 on 4rooms-small."""
    frames = []
    for m, s in successes.items():
        ep = dict(returns=s * 0.5, success=s, lengths=np.full(s.shape, 16))
        frames.append(_frame(ep, m, 0))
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


def test_best_skill_is_the_highest_mean_return_of_the_skills_tried_against_a_plain_loop():
    from ulee_core import episodes as EP

    rng = np.random.default_rng(4)
    S, N, E = 5, 40, 7  # 7 episodes over 5 skills: unequal counts, and some skills never tried
    skills = rng.integers(0, S, (N, E))
    returns = np.round(rng.random((N, E)) * 4) / 4 - 0.5  # ties and negative means (a never-tried skill is not 0)
    got = EP.best_skill(skills, returns, S)
    for n in range(N):
        means = {s: returns[n][skills[n] == s].mean() for s in range(S) if (skills[n] == s).any()}
        best = max(means.values())
        assert got[n] == min(s for s, m in means.items() if m == best), (n, means)


def test_a_small_presets_figure_draws_only_its_benchmarks_and_names_the_rest(tmp_path):
    """A tiny/cpu figure is as wide as its results (4Rooms-Small here) and its caption names the paper's other
    benchmarks; the paper preset keeps all three panels; steps read as the paper writes them; an all-zero panel
    says so."""
    df = figures.select(_results(seeds=(0,), steps=(2_621_440,)), "fig2_exploration")
    assert figures.panels(df) == ["4rooms-small"]
    assert figures.missing_benchmarks(df) == ["4rooms-trivial", "6rooms-small"]
    assert figures.panels(df.assign(preset="paper")) == list(figures.BENCHMARKS)
    assert figures.panels(df.iloc[:0]) == list(figures.BENCHMARKS)  # nothing at all: every panel says what is missing
    root = tmp_path / "tiny" / "exploration"
    root.mkdir(parents=True)
    for _, g in _results(seeds=(0,), steps=(2_621_440,)).groupby(["method"]):
        RS.write(g, tmp_path / RS.key_of(g), code_version="test", config={}, wall_seconds=0.0)
    fig = figures.render("fig2_exploration", tmp_path / "tiny")
    footer = " ".join(t.get_text() for t in fig.texts).replace("\n", " ")
    assert len(fig.axes) == 2  # one benchmark: its equal-budget panel and its longer-budget panel
    assert "not run at this preset: 4rooms-trivial, 6rooms-small" in footer
    assert [figures.millions(x) for x in (0, 2_621_440, 10_485_760, 1e9)] == ["0", "2.62M", "10.5M", "1B"]
    ft = _results(seeds=(0,), methods=("ppo",), steps=(0, 256), protocol="finetune").assign(
        success=False, **{"return": 0.0}
    )
    for _, g in ft.groupby("train_steps"):
        (tmp_path / "tiny" / "finetune").mkdir(exist_ok=True)
        RS.write(g, tmp_path / RS.key_of(g), code_version="test", config={}, wall_seconds=0.0)
    fig4 = figures.render("fig4_finetuning", tmp_path / "tiny")
    assert all("every value is 0 at this budget" in [t.get_text() for t in ax.texts] for ax in fig4.axes)

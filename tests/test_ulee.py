"""ULEE's curriculum against independent expectations: hand-built sequences, plain-Python references and the
paper's invariants; then one full batch per ablation at the tiny preset."""

import collections
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ulee_core import config as config
from ulee_core import curriculum, driver
from ulee_core import difficulty_predictor as difficulty_predictor
from ulee_core import learner as learner_lib
from ulee_core import networks as networks
from ulee_core import rollout as rollout
from ulee_core.curriculum import FullState
from ulee_core.methods import ulee

# ---- candidates -------------------------------------------------------------------------------------------


def test_candidates_35_per_env_and_include_s0(small_benchmark):
    # the paper's sizes: 2 episodes x 256 steps, every 15th state from t = 0 -> t = 0, 15, ..., 510
    cfg = config.preset(
        "ulee",
        "tiny",
        episode_steps=256,
        num_envs=2,
        **{"ulee.subsample": 15, "ulee.goal_search": "random", "ulee.predictor_minibatch": 2},
    )
    envs = ulee.sample_environments(cfg, small_benchmark, jax.random.key(0))
    cands = jax.jit(lambda e, k: ulee.search_goals(cfg, None, e, k))(envs, jax.random.key(1))
    xi = ulee.initial_states(cfg, envs)
    assert cands.grid.shape == (2, 35, 13, 13, 2) and cands.pos.shape == (2, 35, 2)
    assert 35 == len([t for t in range(512) if t % 15 == 0])  # t = 0, 15, ..., 510 of 2 x 256 search steps
    np.testing.assert_array_equal(cands.grid[:, 0], xi.grid)
    np.testing.assert_array_equal(cands.pos[:, 0], xi.pos)
    # candidate 2 is the state after 30 random actions: replay them by hand
    env = learner_lib.env_of(cfg, "no_goal")
    start = learner_lib.new_lifetimes(cfg.network, env, envs)
    extras = rollout.Extras(record_states=True, record_memory=False)
    _, _, tr = rollout.collect(
        rollout.Actor(), env, envs.rulesets, start.env, start.agent, jax.random.key(1), 512, extras
    )
    np.testing.assert_array_equal(cands.grid[:, 2], tr.grid[30])
    np.testing.assert_array_equal(cands.pos[:, 34], tr.agent_pos[510])


# ---- goal selection ------------------------------------------------------------------------------------------


def _draws(cfg, d_hat, n=4000):
    keys = jax.random.split(jax.random.key(7), n)
    return np.asarray(jax.jit(jax.vmap(lambda k: curriculum.sample_goals(cfg, d_hat, k)))(keys))  # (n, B)


def test_bounded_sampling_stays_in_bounds_and_is_uniform():
    cfg = config.ULEEConfig()
    d_hat = jnp.asarray(
        [
            [0.05, 0.1, 0.5, 0.9, 0.95, 0.99],  # valid: 1, 2, 3 (bounds inclusive)
            [0.0, 0.01, 0.95, 0.97, 0.99, 1.0],
        ],
        jnp.float32,
    )  # none valid -> uniform over all 6
    picks = _draws(cfg, d_hat)
    assert set(np.unique(picks[:, 0])) == {1, 2, 3}
    n = len(picks)
    for row, support in ((0, [1, 2, 3]), (1, range(6))):
        freq = np.bincount(picks[:, row], minlength=6)[list(support)] / n
        p = 1 / len(support)
        # 5 standard errors of a binomial proportion
        assert np.all(np.abs(freq - p) < 5 * np.sqrt(p * (1 - p) / n)), (row, freq)


def test_uniform_and_gaussian_schemes():
    d_hat = jnp.asarray([[0.0, 0.2, 0.6, 1.0]], jnp.float32)
    uni = _draws(config.ULEEConfig(sampling="uniform"), d_hat)[:, 0]
    assert np.all(np.abs(np.bincount(uni, minlength=4) / len(uni) - 0.25) < 0.04)
    w = np.exp(-((np.asarray(d_hat[0]) - 0.6) ** 2) / (2 * 0.2**2))
    gw = _draws(config.ULEEConfig(sampling="gaussian_weights"), d_hat)[:, 0]
    np.testing.assert_allclose(np.bincount(gw, minlength=4) / len(gw), w / w.sum(), atol=0.03)
    # nearest to a N(0.6, 0.2) target: the midpoints 0.1, 0.4, 0.8 split the real line between candidates
    import math

    cdf = lambda x: 0.5 * (1 + math.erf((x - 0.6) / (0.2 * math.sqrt(2))))
    expect = np.diff([0.0, cdf(0.1), cdf(0.4), cdf(0.8), 1.0])  # 0.006, 0.153, 0.683, 0.159
    ga = _draws(config.ULEEConfig(sampling="gaussian"), d_hat)[:, 0]
    np.testing.assert_allclose(np.bincount(ga, minlength=4) / len(ga), expect, atol=0.025)


def test_learning_progress_sampling_is_proportional_to_progress_plus_floor():
    cfg = config.ULEEConfig(sampling="learning_progress", lp_floor=0.01)
    lp = jnp.asarray([[0.0, 0.1, 0.3, 0.0], [0.0, 0.0, 0.0, 0.0]], jnp.float32)
    # hand-computed: (0.01, 0.11, 0.31, 0.01) / 0.44; no progress anywhere: uniform
    expect = np.array([[0.01, 0.11, 0.31, 0.01], [0.25] * 4]) / np.array([[0.44], [1.0]])
    np.testing.assert_allclose(curriculum.learning_progress_weights(cfg, lp), expect, rtol=1e-6)
    keys = jax.random.split(jax.random.key(3), 20_000)
    picks = np.asarray(jax.jit(jax.vmap(lambda k: curriculum.sample_goals(cfg, lp * 0, k, lp)))(keys))
    for row in range(2):
        np.testing.assert_allclose(np.bincount(picks[:, row], minlength=4) / len(picks), expect[row], atol=0.012)
    with pytest.raises(ValueError, match="lp_floor must be > 0"):
        config.ULEEConfig(lp_floor=0.0)
    with pytest.raises(ValueError, match="needs the candidates' learning-progress scores"):
        curriculum.sample_goals(cfg, lp, keys[0])


def test_learning_progress_compares_with_the_predictor_of_exactly_a_window_ago():
    """Walk batches 0..8 with Delta tau = 3 and a predictor that moves every batch (P_t = P_0 + 0.04 t, a
    hand-made sequence): the score at batch t is |d_hat(P_t) - d_hat(P_max(t - 3, 0))| of each candidate, per a
    plain list of the predictors by batch; it is an absolute value whichever of the two is larger."""
    from ulee_core import difficulty_predictor as difficulty_predictor
    from ulee_core.methods import ulee

    cfg = config.preset("ulee", "tiny", **{"ulee.sampling": "learning_progress", "ulee.lp_window": 3})
    state = ulee.init_state(cfg, *runs_splits(cfg), jax.random.key(0))
    p0 = state.predictor.params
    size = ulee.grid_size(cfg)
    grid = jnp.zeros((4, 2, size, size, 2), jnp.uint8).at[:, 1, 2, 3, 0].set(5).at[1:, 0, 4, 4, 0].set(7)
    cands = ulee.FullState(grid=grid, pos=jnp.tile(jnp.asarray([[1, 1], [3, 4]], jnp.int32), (4, 1, 1)))
    xi = ulee.FullState(grid=grid[:, 0], pos=cands.pos[:, 0])
    model = ulee.predictor_model(cfg)
    flat = lambda t: jax.tree.map(lambda x: x.reshape(8, *x.shape[2:]), t)
    s0 = jax.tree.map(lambda x: jnp.repeat(x, 2, axis=0), xi)
    d_of = lambda params: np.asarray(difficulty_predictor.predict(model, params, s0, flat(cands), 64)).reshape(4, 2)
    by_batch = []  # the reference: the predictor of every batch, in a plain list
    signs = set()
    for t in range(9):
        params = jax.tree.map(lambda p, t=t: p + 0.04 * t * jnp.sign(jnp.sin(p * 1e3 + 1.0)), p0)
        by_batch.append(params)
        state = state.replace(predictor=state.predictor.replace(params=params), batch=jnp.asarray(t, jnp.int32))
        d_now = ulee.predict_difficulties(cfg, state.predictor, xi, cands)
        lp, history, stats = ulee.learning_progress(cfg, state, xi, cands, d_now)
        diff = np.asarray(d_now) - d_of(by_batch[max(t - 3, 0)])
        np.testing.assert_allclose(np.asarray(lp), np.abs(diff), atol=1e-6)
        signs |= set(np.sign(diff[np.abs(diff) > 1e-4]).tolist())
        assert float(stats["lp_window_batches"]) == min(t, 3)
        assert float(stats["lp_mean"]) == pytest.approx(np.abs(diff).mean(), abs=1e-6)
        assert float(stats["lp_max"]) == pytest.approx(np.abs(diff).max(), abs=1e-6)
        if t == 0:
            assert float(jnp.abs(lp).max()) == 0.0  # no progress yet: uniform sampling
        state = ulee._with_history(state, history)
    assert signs == {-1.0, 1.0}  # the old prediction was above the new one somewhere, and below elsewhere
    # after batch 8 the window holds batches 6, 7, 8 in slots 0, 1, 2
    for slot, t in ((0, 6), (1, 7), (2, 8)):
        kept = jax.tree.map(lambda h, slot=slot: h[slot], state.lp_history)
        assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), kept, by_batch[t]))


def runs_splits(cfg):
    from ulee_core import runs as run_dirs

    return run_dirs.load_splits(cfg)


def test_take_picks_the_chosen_candidate():
    states = FullState(
        grid=jnp.arange(2 * 3 * 2 * 2 * 2, dtype=jnp.uint8).reshape(2, 3, 2, 2, 2), pos=jnp.arange(12).reshape(2, 3, 2)
    )
    got = curriculum.take(states, jnp.asarray([2, 0]))
    np.testing.assert_array_equal(got.grid, np.stack([states.grid[0, 2], states.grid[1, 0]]))
    np.testing.assert_array_equal(got.pos, [[4, 5], [6, 7]])


# ---- empirical difficulty ----------------------------------------------------------------------------------


def test_success_ring_holds_last_k_completed_episodes():
    rng = np.random.default_rng(0)
    T, B, K = 40, 4, 5
    done = rng.random((T, B)) < 0.3
    done[:, 3] = False  # an env that never finishes an episode
    done[:3, 2], done[3:, 2] = True, False  # fewer than K episodes
    success = done & (rng.random((T, B)) < 0.5)
    ring = curriculum.empty_ring(B, K)
    # two windows folded in sequence equal one
    ring = curriculum.record_episodes(ring, jnp.asarray(done[:17]), jnp.asarray(success[:17]))
    ring = curriculum.record_episodes(ring, jnp.asarray(done[17:]), jnp.asarray(success[17:]))
    d = np.asarray(curriculum.ring_difficulty(ring))
    for b in range(B):
        last = collections.deque(maxlen=K)
        for t in range(T):
            if done[t, b]:
                last.append(float(success[t, b]))
        expect = 1.0 - (np.mean(last) if last else 0.0)
        assert d[b] == pytest.approx(expect), b
        assert int(ring.count[b]) == done[:, b].sum()


def test_first_episode_success():
    #            env0: success at t=2   env1: truncation at t=3, then success   env2: nothing
    done = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], bool)
    success = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 1, 0]], bool)
    np.testing.assert_array_equal(
        curriculum.first_episode_success(jnp.asarray(done), jnp.asarray(success)), [True, False, False]
    )


def test_nontrivial_goal_stats_by_hand():
    # four envs: goals 0 and 2 differ from f(s0) in one entry; d_tilde 0.4 and 1.0 on them, 0 and 0.2 elsewhere
    start = jnp.zeros((4, 3), jnp.int32)
    goals = start.at[0, 1].set(2).at[2, 0].set(1)
    d = jnp.asarray([0.4, 0.0, 1.0, 0.2])
    in_bounds = curriculum.valid_candidates(config.ULEEConfig(), d)  # [0.1, 0.9]: 0.4 and 0.2
    np.testing.assert_array_equal(in_bounds, [True, False, False, True])
    s = curriculum.nontrivial_goal_stats(goals, start, d, in_bounds)
    assert float(s["frac_nontrivial_goals"]) == pytest.approx(0.5)
    assert float(s["nontrivial_success"]) == pytest.approx(((1 - 0.4) + (1 - 1.0)) / 2)
    assert float(s["nontrivial_frac_in_bounds"]) == pytest.approx(0.5)  # 0.4 in range, 1.0 not; 0.2 is trivial
    none = curriculum.nontrivial_goal_stats(start, start, d, in_bounds)
    assert float(none["frac_nontrivial_goals"]) == 0 and float(none["nontrivial_success"]) == 0


# ---- Difficulty Predictor --------------------------------------------------------------------------------


def test_predictor_size_and_difference_channel():
    st = difficulty_predictor.create_state(difficulty_predictor.make_predictor(), jax.random.key(0), 1e-4)
    assert networks.count_params(st.params) == 503_393  # the authors' judge
    a, b = jnp.asarray([[1, 5]], jnp.uint8), jnp.asarray([[3, 5]], jnp.uint8)
    np.testing.assert_array_equal(difficulty_predictor.difference(a, b, signed=True), [[-2.0, 0.0]])
    np.testing.assert_array_equal(
        difficulty_predictor.difference(a, b, signed=False), [[254.0, 0.0]]
    )  # the authors' wrap


def _states(n, fill):
    return FullState(grid=jnp.full((n, 13, 13, 2), fill, jnp.uint8), pos=jnp.full((n, 2), fill % 13, jnp.int32))


def test_goal_buffer_fifo_over_batches():
    buf = difficulty_predictor.empty_buffer(6)  # capacity 3 batches of 2
    for b in range(4):
        buf = difficulty_predictor.push(buf, _states(2, b), _states(2, 10 + b), jnp.full(2, b, jnp.float32))
        assert int(buf.size) == min(2 * (b + 1), 6)
    np.testing.assert_array_equal(buf.target, [3, 3, 2, 2, 1, 1])  # newest first, batch 0 dropped
    np.testing.assert_array_equal(buf.goal.grid[:, 0, 0, 0], [13, 13, 12, 12, 11, 11])
    np.testing.assert_array_equal(buf.s0.pos[:, 0], [3, 3, 2, 2, 1, 1])


def test_masked_loss_ignores_empty_rows():
    pred = jnp.asarray([0.5, 0.2, 0.9, 0.1])
    target = jnp.asarray([1.0, 0.0, 123.0, -7.0])
    mask = jnp.asarray([True, True, False, False])
    assert float(difficulty_predictor.masked_loss(pred, target, mask)) == pytest.approx((0.25 + 0.04) / 2)
    assert float(difficulty_predictor.masked_loss(pred, target, jnp.zeros(4, bool))) == 0.0
    # training on a half-empty buffer: whatever sits in the empty rows changes nothing
    model = difficulty_predictor.make_predictor(hidden=16)
    st = difficulty_predictor.create_state(model, jax.random.key(0), 1e-3)
    buf = difficulty_predictor.push(
        difficulty_predictor.empty_buffer(8), _states(4, 1), _states(4, 2), jnp.asarray([0.0, 0.2, 0.4, 1.0])
    )
    junk = buf.replace(target=buf.target.at[4:].set(99.0), goal=buf.goal.replace(grid=buf.goal.grid.at[4:].set(7)))
    train = jax.jit(lambda s, b: difficulty_predictor.train(model, s, b, jax.random.key(1), 2, 4))
    a, b = train(st, buf), train(st, junk)
    assert float(a.loss) == float(b.loss)
    for x, y in zip(jax.tree.leaves(a.state.params), jax.tree.leaves(b.state.params)):
        np.testing.assert_array_equal(x, y)


def test_held_out_rows_are_every_nth_environment_of_each_pushed_batch():
    # capacity 3 batches of 4 environments, every 2nd held out: environments 0 and 2 of each batch
    np.testing.assert_array_equal(difficulty_predictor.holdout_rows(12, 4, 2), [1, 0, 1, 0] * 3)
    np.testing.assert_array_equal(difficulty_predictor.holdout_rows(10, 5, 5), [1, 0, 0, 0, 0] * 2)
    assert not difficulty_predictor.holdout_rows(8, 4, 0).any()
    # after any number of pushes, a row holds the same environment index of its batch: the slice stays put
    buf = difficulty_predictor.empty_buffer(12)
    for b in range(5):
        env_index = jnp.arange(4, dtype=jnp.float32) + 10 * b
        buf = difficulty_predictor.push(buf, _states(4, b), _states(4, b), env_index)
    held = np.asarray(difficulty_predictor.holdout_rows(12, 4, 2))
    assert set(np.asarray(buf.target)[held] % 10) == {0.0, 2.0}
    with pytest.raises(ValueError, match="predictor_holdout"):
        config.ULEEConfig(predictor_holdout=1)


def test_held_out_rows_never_move_the_predictor():
    model = difficulty_predictor.make_predictor(hidden=16)
    st = difficulty_predictor.create_state(model, jax.random.key(0), 1e-3)
    buf = difficulty_predictor.push(
        difficulty_predictor.empty_buffer(4), _states(4, 1), _states(4, 2), jnp.asarray([0.0, 0.2, 0.4, 1.0])
    )
    held = difficulty_predictor.holdout_rows(4, 4, 2)  # rows 0 and 2
    train = jax.jit(lambda s, b, h: difficulty_predictor.train(model, s, b, jax.random.key(1), 2, 2, h))
    base = train(st, buf, held)
    moved_held = train(st, buf.replace(target=buf.target.at[0].set(0.9).at[2].set(0.1)), held)
    moved_train = train(st, buf.replace(target=buf.target.at[1].set(0.9)), held)
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    assert same(base.state.params, moved_held.state.params)  # held-out targets: no gradient at all
    assert not same(base.state.params, moved_train.state.params)  # a training target does move it


def _plain_mean(values, keep):
    picked = [v for v, k in zip(values, keep) if k]
    return sum(picked) / len(picked) if picked else float("nan")


def test_band_errors_against_a_plain_loop():
    d_hat = [0.05, 0.1, 0.5, 0.9, 0.95, 0.3]
    d_tilde = [0.0, 0.4, 1.0, 0.6, 1.0, 0.2]
    const = 0.35
    got = {
        k: float(v)
        for k, v in difficulty_predictor.band_errors(jnp.asarray(d_hat), jnp.asarray(d_tilde), const, 0.1, 0.9).items()
    }
    inside = [0.1 <= d <= 0.9 for d in d_hat]  # both bounds inclusive: 0.1 and 0.9 are in the band
    err = [(a - b) ** 2 for a, b in zip(d_hat, d_tilde)]
    cerr = [(const - b) ** 2 for b in d_tilde]
    assert got["dp_heldout_frac_in_band"] == pytest.approx(4 / 6)
    assert got["dp_heldout_mse_in_band"] == pytest.approx(_plain_mean(err, inside))
    assert got["dp_prior_constant_mse_in_band"] == pytest.approx(_plain_mean(cerr, inside))
    outside = [not k for k in inside]
    assert got["dp_heldout_mse_out_band"] == pytest.approx(_plain_mean(err, outside))
    assert got["dp_prior_constant_mse_out_band"] == pytest.approx(_plain_mean(cerr, outside))
    # batch 1: no constant yet (NaN); a part without goals reports nothing (NaN), never 0
    first = difficulty_predictor.band_errors(jnp.asarray([0.5, 0.6]), jnp.asarray([1.0, 0.0]), jnp.nan, 0.1, 0.9)
    assert np.isnan(first["dp_prior_constant_mse_in_band"]) and np.isnan(first["dp_heldout_mse_out_band"])
    assert float(first["dp_heldout_mse_in_band"]) == pytest.approx((0.25 + 0.36) / 2)


def test_slice_errors_against_a_plain_loop():
    pred = [0.2, 0.5, 0.05, 0.8, 0.6, 0.95, 0.4, 0.0]
    target = [0.0, 0.6, 0.0, 1.0, 0.2, 1.0, 0.4, 9.0]  # the last row is empty: never read
    filled = [True] * 7 + [False]
    held = [i % 2 == 0 for i in range(8)]  # rows 0, 2, 4, 6
    got = difficulty_predictor.slice_errors(*(jnp.asarray(x) for x in (pred, target, filled, held)), 0.1, 0.9)
    got = {k: float(v) for k, v in got.items()}
    train_rows = [f and not h for f, h in zip(filled, held)]
    held_rows = [f and h for f, h in zip(filled, held)]
    const = _plain_mean(target, train_rows)  # (0.6 + 1.0 + 1.0) / 3
    err = [(p - t) ** 2 for p, t in zip(pred, target)]
    cerr = [(const - t) ** 2 for t in target]
    assert got["dp_slice_train_mse"] == pytest.approx(_plain_mean(err, train_rows))
    assert got["dp_slice_heldout_mse"] == pytest.approx(_plain_mean(err, held_rows))
    assert got["dp_slice_constant_mse"] == pytest.approx(_plain_mean(cerr, held_rows))
    in_band = [h and 0.1 <= p <= 0.9 for h, p in zip(held_rows, pred)]  # rows 0, 4, 6 (row 2: 0.05)
    assert got["dp_slice_heldout_mse_in_band"] == pytest.approx(_plain_mean(err, in_band))
    assert got["dp_slice_constant_mse_in_band"] == pytest.approx(_plain_mean(cerr, in_band))
    assert got["dp_slice_rows"] == 4


def test_predictor_chunked_equals_direct():
    model = difficulty_predictor.make_predictor(hidden=16)
    st = difficulty_predictor.create_state(model, jax.random.key(0), 1e-3)
    rng = np.random.default_rng(1)
    s0 = FullState(
        grid=jnp.asarray(rng.integers(0, 12, (7, 13, 13, 2)), jnp.uint8),
        pos=jnp.asarray(rng.integers(0, 13, (7, 2)), jnp.int32),
    )
    g = FullState(
        grid=jnp.asarray(rng.integers(0, 12, (7, 13, 13, 2)), jnp.uint8),
        pos=jnp.asarray(rng.integers(0, 13, (7, 2)), jnp.int32),
    )
    direct = model.apply({"params": st.params}, s0, g)
    np.testing.assert_allclose(
        difficulty_predictor.predict(model, st.params, s0, g, chunk=3), direct, rtol=1e-5, atol=1e-6
    )


def test_goal_search_rewards_are_predictions_on_visited_states(small_benchmark):
    cfg = config.preset("ulee", "tiny", num_envs=2, **{"ulee.predictor_minibatch": 2})
    state = ulee.init_state(cfg, None, None, jax.random.key(0))
    envs = ulee.sample_environments(cfg, small_benchmark, jax.random.key(1))
    xi = ulee.initial_states(cfg, envs)
    env = learner_lib.env_of(cfg, "no_goal")
    start = learner_lib.new_lifetimes(cfg.network, env, envs)
    extras = rollout.Extras(record_states=True, record_memory=False)
    _, _, tr = rollout.collect(
        rollout.Actor(), env, envs.rulesets, start.env, start.agent, jax.random.key(2), 16, extras
    )
    r = ulee.search_rewards(cfg, state.predictor, xi, tr)
    model = ulee.predictor_model(cfg)
    assert r.shape == (16, 2)
    for t in (0, 5, 15):
        for b in range(2):
            one = lambda x: x[None]
            d = model.apply(
                {"params": state.predictor.params},
                jax.tree.map(one, FullState(xi.grid[b], xi.pos[b])),
                FullState(tr.grid[t, b][None], tr.agent_pos[t, b][None]),
            )[0]
            assert float(r[t, b]) == pytest.approx(float(d) / 256, rel=1e-5)


def test_sed_difficulty_from_fresh_single_episodes(small_benchmark):
    cfg = config.preset(
        "ulee",
        "tiny",
        num_envs=2,
        **{"ulee.difficulty": "sed", "ulee.goal_search": "random", "ulee.predictor_minibatch": 2},
    )
    state = ulee.init_state(cfg, None, None, jax.random.key(0))
    envs = ulee.sample_environments(cfg, small_benchmark, jax.random.key(1))
    xi = ulee.initial_states(cfg, envs)
    trivial = jax.vmap(curriculum_goal(cfg))(xi.grid, xi.pos)  # f(s0): met on step 1 by a count-keeping action
    impossible = jnp.zeros_like(trivial)  # no grid has zero cells
    goals = jnp.stack([trivial[0], impossible[1]])
    d = ulee.single_episode_difficulty(cfg, state.policy, envs, goals, jax.random.key(3))
    # env 0: the goal can only fail if the first action changes the counts (pick-up/toggle) and the episode then
    # never restores them; env 1 always fails -> difficulty exactly 1
    assert float(d[1]) == 1.0
    assert float(d[0]) <= 0.6


def test_probe_tasks_pick_nontrivial_candidates_and_goals_reach_the_env(small_benchmark):
    """The learning check's probe (bench/probes.py), built from the library's public goal search."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import probes

    cfg = config.preset("ulee", "tiny", num_envs=2, **{"ulee.predictor_minibatch": 2})
    key, n = jax.random.key(5), 6
    tasks = probes.probe_tasks(cfg, small_benchmark, key, n)
    envs, goals, valid = tasks.envs, tasks.goals, tasks.valid
    assert goals.shape == (n, 156) and valid.shape == (n,)
    # replay the draws by hand: the same environments and random-action candidates
    k_env, k_search, _ = jax.random.split(key, 3)
    again = ulee.sample_environments(cfg, small_benchmark, k_env, n)
    np.testing.assert_array_equal(jax.random.key_data(again.reset_keys), jax.random.key_data(envs.reset_keys))
    xi = ulee.initial_states(cfg, again)
    cands = ulee.search_goals(cfg, None, again, k_search)
    f = curriculum_goal(cfg)
    for b in range(n):
        start = np.asarray(f(xi.grid[b], xi.pos[b]))
        options = [np.asarray(f(cands.grid[b, c], cands.pos[b, c])) for c in range(cands.pos.shape[1])]
        nontrivial = [o for o in options if not np.array_equal(o, start)]
        assert bool(valid[b]) == bool(nontrivial)
        if nontrivial:
            assert any(np.array_equal(np.asarray(goals[b]), o) for o in nontrivial)
        else:
            np.testing.assert_array_equal(goals[b], start)
    # the frozen policy's success under given goals: an impossible goal never, f(s0) mostly on step 1
    never = probes.self_goal_success(None, None, cfg, envs, jnp.zeros_like(goals), jax.random.key(1), episodes=3)
    assert never.shape == (n, 3) and not never.any()
    trivial = jax.vmap(f)(xi.grid, xi.pos)
    assert probes.self_goal_success(None, None, cfg, envs, trivial, jax.random.key(1), episodes=3).mean() > 0.4


def curriculum_goal(cfg):
    from ulee_core import goal_mappings

    return goal_mappings.get(cfg.goal_mapping)


# ---- one batch per ablation, through the driver ---------------------------------------------------------------

ABLATIONS = {
    # every value of every structural switch runs through the driver at least once: the defaults (adversarial,
    # bounded, post_adaptation, f_counts) in the shared tiny ULEE run (tests/test_baselines.py::
    # test_default_ulee_batch_through_the_driver), the others here. Sampling schemes change only select_goals,
    # whose every scheme is tested above against hand-computed probabilities; learning progress also carries a
    # window of predictors in the checkpoint, so it gets a whole batch here. SED labels the predictor that both the
    # adversarial search and every sampling scheme read, so "adversarial + sed" composes two paths that each run
    # here or in the default run; a tiny program of its own would cost ~30 s of the suite. The default run holds
    # out a slice of B_g (tiny: ulee.predictor_holdout = 2); this one trains on every row, as the paper.
    "random+learning_progress+sed+f_grid+no_holdout": {
        "ulee.predictor_holdout": 0,
        "ulee.goal_search": "random",
        "ulee.sampling": "learning_progress",
        "ulee.difficulty": "sed",
        "goal_mapping": "f_grid",
    },
}


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_one_tiny_batch_per_ablation(name, tmp_path, check_tiny_ulee_run):
    cfg = config.preset("ulee", "tiny", total_steps=4 * 64 * 2, **ABLATIONS[name])
    metrics = driver.train(cfg, tmp_path / name, progress=False, log=lambda *_: None)
    check_tiny_ulee_run(cfg, tmp_path / name, metrics)
    if cfg.ulee.sampling == "learning_progress":  # snapshot taken at batch 0 (index 0), kept at batch 1
        lp = lambda name: metrics[f"learning_progress/{name}"]
    assert list(lp("window_batches")) == [0.0, 1.0] and (lp("max") >= lp("mean")).all()

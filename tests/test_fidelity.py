"""Step 7's fidelity corrections, each against an independent expectation: xminigrid's own auto-reset wrapper,
the training recomputation, the split's own partition, hand-derived parameter counts and initialiser bounds,
and the orthogonality of DIAYN's skill bias."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.test_agent_core import recompute_logp_values
from ulee_core import config as config
from ulee_core import envs as envs_lib
from ulee_core import episodes as episodes_lib
from ulee_core import evaluate as evaluate
from ulee_core import learner as learner_lib
from ulee_core import networks as networks
from ulee_core import ppo
from ulee_core import rollout as rollout
from ulee_core import runs as run_dirs
from ulee_core.config import TINY_NET
from ulee_core.methods import diayn, rnd

# ---- 1. DIAYN's best-skill phase continues the lifetime from the same s0 ---------------------------------------


def _diayn_evaluated(episode_steps=16):
    net = dataclasses.replace(
        TINY_NET, encoder="skill", num_skills=3, skill_bias_scale=8.0, output_init="fan_in_uniform"
    )
    ident = dict(
        method="diayn",
        ablation="",
        benchmark="4rooms-small",
        goal_mapping="f_counts",
        seed=0,
        preset="tiny",
        train_steps=0,
    )
    return evaluate.Evaluated(
        rollout.Policy(net, "episodic"),
        networks.init_params(net, jax.random.key(0)),
        ident,
        skills=diayn.ExploreThenBest(3),
        episode_steps=episode_steps,
        num_rulesets=4000,
    )


def test_diayn_best_skill_episodes_start_from_the_lifetimes_s0(small_benchmark):
    who = _diayn_evaluated()
    where = evaluate.protocol_environments("adaptation", who, 8)
    env, rulesets = where.env, where.rulesets
    # 3 skills x 2 episodes, then 4 episodes with the best skill
    ep = evaluate.run_episodes(who, where, jax.random.key(3), 8, 10, record_starts=True)
    s0 = jax.vmap(env.reset)(rulesets, jax.random.split(jax.random.split(jax.random.key(3))[0], 9)[:8])
    grid0 = np.asarray(s0.timestep.state.grid)
    pos0, dir0 = np.asarray(s0.timestep.state.agent.position), np.asarray(s0.timestep.state.agent.direction)
    for j in range(10):  # every episode of both phases starts from the same full state
        np.testing.assert_array_equal(ep.starts.grid[:, j], grid0)
        np.testing.assert_array_equal(ep.starts.pos[:, j], pos0)
        np.testing.assert_array_equal(ep.starts.direction[:, j], dir0)
    assert len({tuple(p) for p in pos0}) > 1  # environments differ: the check is not vacuous


def test_diayn_best_skill_phase_continues_the_minigrid_s0_sequence():
    # with a fresh s0 per episode, episodes 7-10 of the two-phase run are those of one 10-episode lifetime
    who = _diayn_evaluated()
    env = evaluate.minigrid_env("EmptyRandom-8x8", "authors")
    key = jax.random.key(5)
    ep = evaluate.run_episodes(who, evaluate.Environments(env, None), key, 6, 10, record_starts=True)
    what = episodes_lib.Lifetimes(env, None, 6, 10, record_starts=True)
    one = episodes_lib.run_lifetimes(None, None, what, jax.random.split(key)[0])
    np.testing.assert_array_equal(ep.starts.pos, one.starts.pos)
    np.testing.assert_array_equal(ep.starts.direction, one.starts.direction)


# ---- 2. MiniGrid: XLand-MiniGrid's default configuration (a fresh s0 every episode) ----------------------------


def test_minigrid_default_resamples_s0_every_episode_and_fixed_keeps_it():
    kw = dict(num_envs=16, episodes=4, record_starts=True)
    what = episodes_lib.Lifetimes(evaluate.minigrid_env("EmptyRandom-8x8", "default"), None, **kw)
    default = episodes_lib.run_lifetimes(None, None, what, jax.random.key(0))
    what = episodes_lib.Lifetimes(evaluate.minigrid_env("EmptyRandom-8x8", "default", "fixed"), None, **kw)
    fixed = episodes_lib.run_lifetimes(None, None, what, jax.random.key(0))
    same = lambda ep: np.all(ep.starts.pos[:, 1:] == ep.starts.pos[:, :1], axis=-1)  # (16, 3)
    assert same(fixed).all()
    assert same(default).mean() < 0.2  # 36 interior cells: a repeat has probability 1/36
    np.testing.assert_array_equal(default.starts.pos[:, 0], fixed.starts.pos[:, 0])  # the same first s0
    assert (
        evaluate.evaluate(
            "minigrid",
            evaluate.random_policy(0, "tiny"),
            runs=2,
            episodes=1,
            minigrid_envs=["Empty-8x8"],
            progress=False,
            log=lambda *_: None,
        ).attrs["s0"]
        == "per_episode"
    )
    with pytest.raises(ValueError, match="allowed values"):
        envs_lib.LifetimeEnv.minigrid("Empty-8x8", s0="sometimes")


def test_per_episode_s0_follows_xminigrids_own_auto_reset_wrapper():
    """Independent reference: xminigrid's GymAutoResetWrapper stepped with the same actions."""
    import xminigrid
    from xminigrid.wrappers import GymAutoResetWrapper

    base, params = xminigrid.make("MiniGrid-EmptyRandom-8x8", view_size=5, max_steps=7)
    ref = GymAutoResetWrapper(base)
    ours = envs_lib.LifetimeEnv(base, params, "extrinsic", "f_counts", "per_episode")
    B, T = 8, 40
    keys = jax.random.split(jax.random.key(1), B)
    actions = jax.random.randint(jax.random.key(2), (T, B), 0, 6)

    def run(step, state, get):
        def body(st, a):
            st = jax.vmap(step)(st, a)
            return st, get(st)

        return jax.lax.scan(body, state, actions)[1]

    ref_pos, ref_last = run(
        lambda ts, a: ref.step(params, ts, a),
        jax.vmap(ref.reset, (None, 0))(params, keys),
        lambda ts: (ts.state.agent.position, ts.last()),
    )
    our_pos = run(
        lambda st, a: ours.step(None, st, a),
        jax.vmap(ours.reset, (None, 0))(None, keys),
        lambda st: st.timestep.state.agent.position,
    )
    np.testing.assert_array_equal(our_pos, ref_pos)
    # and reset(..., episode=2) is where the reference's third episode starts (after its second episode end)
    third = np.asarray(jax.vmap(lambda k: ours.reset(None, k, 2))(keys).timestep.state.agent.position)
    ends = np.asarray(ref_last)
    for b in range(B):
        second_end = np.flatnonzero(ends[:, b])[1]
        np.testing.assert_array_equal(third[b], np.asarray(ref_pos)[second_end, b])


# ---- 3. acting after an update uses K/V projected with the new parameters --------------------------------------


def test_rollout_after_an_update_matches_the_recomputation_under_new_parameters(small_benchmark):
    cfg = config.preset("rl2", "tiny", steps_per_update=32, **{"ppo.lr": 1e-3})
    pol, env = learner_lib.policy_of(cfg), envs_lib.LifetimeEnv.xland("4rooms-small", "no_goal", max_steps=11)
    B = cfg.num_envs
    rs = envs_lib.sample_rulesets(small_benchmark, jax.random.key(0), B)
    ts = ppo.create_train_state(pol, networks.init_params(cfg.network, jax.random.key(1)), cfg.ppo)
    batch = envs_lib.EnvBatch(rulesets=rs, reset_keys=jax.random.split(jax.random.key(2), B))
    carry = learner_lib.new_lifetimes(cfg.network, env, batch)
    # a reward so that the update moves the parameters: the step's action id, scaled
    reward_fn = lambda aux, tr, es: (aux, (tr.action.astype(jnp.float32) / 5.0)[..., None])
    hooks = learner_lib.RewardHooks(reward_fn=reward_fn)
    out = learner_lib.run_updates(learner_lib.learner_of(cfg), ts, carry, jax.random.key(3), 1, env, hooks=hooks)
    ts1, carry1 = out.state, out.carry
    moved = max(float(jnp.abs(a - b).max()) for a, b in zip(jax.tree.leaves(ts.params), jax.tree.leaves(ts1.params)))
    assert moved > 1e-4
    _, _, tr = rollout.collect(
        rollout.Actor(pol, ts1.variables), env, rs, carry1.env, carry1.agent, jax.random.key(4), 32
    )
    lp, vals = recompute_logp_values(pol, ts1.variables, tr, carry1.window, cfg.ppo.chunk_len)
    np.testing.assert_allclose(np.asarray(tr.logp).T, lp, atol=1e-5)
    np.testing.assert_allclose(np.swapaxes(np.asarray(tr.value), 0, 1), vals, atol=1e-5)


def test_refreshed_cache_equals_a_rollout_that_was_always_on_the_new_parameters(small_benchmark):
    # the same lifetime prefix collected with parameters B from the start: its cache must equal parameters A's
    # cache after refresh_cache(B) (keys, values and slot times), including the not yet filled slots' times
    env = envs_lib.LifetimeEnv.xland("4rooms-small", "no_goal", max_steps=11)
    net = dataclasses.replace(TINY_NET, num_layers=2)  # the paper's depth: a cache per layer
    pol, B_ = rollout.Policy(net), 3
    rs = envs_lib.sample_rulesets(small_benchmark, jax.random.key(0), B_)
    va, vb = networks.init_params(net, jax.random.key(1)), networks.init_params(net, jax.random.key(2))
    es = jax.vmap(env.reset)(rs, jax.random.split(jax.random.key(3), B_))
    for steps in (10, 21):  # before and after the ring (16 past steps + the current one: 17 slots) wraps
        ag, window = rollout.init_agent(net, B_), rollout.empty_window(net, B_)
        _, ag_a, tr = rollout.collect(rollout.Actor(pol, va), env, rs, es, ag, jax.random.key(4), steps)
        window = rollout.next_window(window, tr.memory_out)
        refreshed = rollout.refresh_cache(pol, vb, ag_a, window).cache
        keys, values = pol.model.apply(vb, window, method=networks.ActorCritic.project_memory)
        t = steps - 16 + np.arange(16)
        slots = t % 17
        expect_time = np.full(17, -1)
        for tau in range(steps):  # every step written in turn into slot tau % 17
            expect_time[tau % 17] = tau
        np.testing.assert_array_equal(refreshed.slot_time, expect_time)
        np.testing.assert_array_equal(refreshed.slot_time, ag_a.cache.slot_time)  # the rollout's own bookkeeping
        live = slots[t >= 0]
        assert len(refreshed.keys) == 2
        for l in range(net.num_layers):
            np.testing.assert_allclose(refreshed.keys[l][:, :, live], keys[l][:, :, t >= 0], atol=1e-6)
            np.testing.assert_allclose(refreshed.values[l][:, :, live], values[l][:, :, t >= 0], atol=1e-6)


# ---- 4. curves: a fresh environment set per evaluation point --------------------------------------------------


def test_curve_points_get_fresh_environments_and_a_point_is_reproducible(small_benchmark):
    who = evaluate.random_policy(0, "tiny")
    at = lambda steps, protocol="pretrain": (
        evaluate.protocol_environments(
            protocol, dataclasses.replace(who, ident={**who.ident, "train_steps": steps}), 32, "4rooms-small"
        ).rulesets
    )
    a, b, a2 = at(1024), at(2048), at(1024)
    np.testing.assert_array_equal(a.goal, a2.goal)
    assert not np.array_equal(a.goal, b.goal)
    assert not np.array_equal(at(1024, "meta_finetune").goal, at(2048, "meta_finetune").goal)
    assert not np.array_equal(at(1024, "pretrain").goal, at(2**32 + 1024, "pretrain").goal)  # > 32 bits
    # the final-checkpoint protocols stay paired with the random policy (0 steps)
    np.testing.assert_array_equal(at(0, "adaptation").goal, at(4096, "adaptation").goal)


# ---- 5. split seeds follow the run -------------------------------------------------------------------------------


def _rows(rulesets):
    flat = np.concatenate(
        [
            np.asarray(x).reshape(len(np.asarray(rulesets.goal)), -1)
            for x in (rulesets.goal, rulesets.rules, rulesets.init_tiles)
        ],
        axis=1,
    )
    return [r.tobytes() for r in flat]


def test_evaluation_uses_the_runs_split_seed(small_benchmark):

    cfg = config.preset("rl2", "tiny", split_seed=7)
    mu_train, mu_eval = run_dirs.load_splits(cfg)
    train_rows = _rows(jax.vmap(mu_train.get_ruleset)(jnp.arange(mu_train.num_rulesets())))
    eval_rows = set(_rows(jax.vmap(mu_eval.get_ruleset)(jnp.arange(mu_eval.num_rulesets()))))
    train_only = set(train_rows) - eval_rows  # duplicates in both halves tell nothing
    for who in (evaluate.random_policy(0, "tiny", split_seed=7), dataclasses.replace(_diayn_evaluated(), split_seed=7)):
        for protocol in ("adaptation", "pretrain", "finetune"):
            rows = _rows(evaluate.protocol_environments(protocol, who, 64, "4rooms-small").rulesets)
            assert not set(rows) & train_only, protocol


# ---- 6. the authors' initialisations where the paper is silent -------------------------------------------------


def test_diayn_output_layers_use_fan_in_uniform_init():
    net = config.preset("diayn", "paper").network  # the paper network: fan-in 256, enough entries for the statistics
    assert net.output_init == "fan_in_uniform"
    p = networks.init_params(net, jax.random.key(0))["params"]
    bound = np.sqrt(3.0 / 256)  # variance_scaling(1.0, fan_in, uniform): U(-sqrt(3/fan_in), +sqrt(3/fan_in))
    for w in (np.asarray(p["actor_out"]["kernel"]), np.asarray(p["critic_out_0"]["kernel"])):
        assert np.abs(w).max() <= bound and np.abs(w).max() > 0.9 * bound
        assert abs(w.std() / (bound / np.sqrt(3)) - 1) < 0.15
    # the other policies keep orthogonal(0.01) logits (tiny)
    meta = networks.init_params(config.preset("rl2", "paper").network, jax.random.key(0))["params"]
    assert np.abs(np.asarray(meta["actor_out"]["kernel"])).max() < 0.01


def test_rnd_f_grid_networks_match_the_authors_layer_shapes():
    cfg = config.preset("rnd", "tiny", goal_mapping="f_grid", **{"rnd.output_dim": 64})
    params = rnd.network_of(cfg).init(jax.random.key(0), jnp.zeros((1, 5, 5, 2), jnp.uint8))["params"]
    conv = lambda k, cin, cout: k * k * cin * cout + cout
    dense = lambda i, o: i * o + o
    # tile + colour tables; 2x2 convs 32, 32, 64 (5 -> 2) and the 1x1 conv 64; MLP 256 -> 256 -> 256 -> 64
    expected = (
        (13 + 12) * 16
        + conv(2, 32, 32)
        + conv(2, 32, 32)
        + conv(2, 32, 64)
        + conv(1, 64, 64)
        + dense(2 * 2 * 64, 256)
        + dense(256, 256)
        + dense(256, 64)
    )
    assert networks.count_params(params) == expected == 169_104  # the authors' count (ulee-authors-code.md §3.5)


# ---- 8. DIAYN's skill bias: frozen, orthogonal x 8, added to the logits per skill -----------------------------


def test_skill_bias_is_frozen_orthogonal_times_8_and_added_per_skill():
    net = config.preset("diayn", "tiny").network
    v = networks.init_params(net, jax.random.key(0))
    assert "skill_bias" not in v["params"]  # in "constants": never in the gradient
    bias = np.asarray(v["constants"]["skill_bias"])
    assert bias.shape == (10, 6)
    # 10 skills > 6 actions: the columns are orthonormal x 8 (B^T B = 64 I)
    np.testing.assert_allclose(bias.T @ bias, 64 * np.eye(6), atol=1e-4)
    x = networks.dummy_input((10, 1)).replace(obs=jnp.ones((10, 1, 5, 5, 2), jnp.uint8), skill=jnp.arange(10)[:, None])
    model = networks.ActorCritic(net)
    with_bias, _ = model.apply(v, x)
    without, _ = model.apply({**v, "constants": {"skill_bias": jnp.zeros_like(bias)}}, x)
    np.testing.assert_allclose(np.asarray(with_bias - without)[:, 0], bias, atol=1e-5)
    # and a PPO update leaves it untouched
    ts = ppo.create_train_state(rollout.Policy(net, "episodic"), v, config.preset("diayn", "tiny").ppo)
    grads = jax.tree.map(jnp.ones_like, ts.params)
    assert np.array_equal(np.asarray(ts.apply_gradients(grads=grads).constants["skill_bias"]), bias)

"""Networks, the rollout mechanism and PPO: counts, exact recomputation, GAE, the loss, a probe task."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from xminigrid.types import TimeStep

from ulee_core import config, ppo
from ulee_core import envs as envs_lib
from ulee_core import networks as networks
from ulee_core import rollout as rollout
from ulee_core.config import TINY_NET


def test_parameter_counts_match_the_authors():
    # reference: ulee-authors-code.md §3.5 (flax init of the authors' networks); shapes only (jax.eval_shape):
    # the paper-size orthogonal initialisers would otherwise run eagerly, ~10 s of the suite for four counts
    count = lambda cfg: networks.count_params(
        jax.eval_shape(lambda k: networks.init_params(cfg, k), jax.random.key(0))["params"]
    )
    assert count(config.NetworkConfig()) == 1_704_103
    assert count(config.NetworkConfig(encoder="standard")) == 1_708_823
    assert count(config.NetworkConfig(encoder="standard", num_critics=2)) == 1_824_280
    assert count(config.NetworkConfig(gate2_order="authors")) == 1_704_103


@pytest.mark.parametrize("k,padding", [(1, "SAME"), (2, "VALID"), (3, "VALID")])
def test_patch_conv_equals_flax_conv(k, padding):
    """networks.Conv (one matmul over patches) against flax's lax.conv: same parameters, same outputs and
    gradients, also inside a scan (where XLA:CPU's conv gradient is slow and ours must still be right)."""
    import flax.linen as nn

    x = jax.random.normal(jax.random.key(0), (6, 7, 5, 3))
    ours, ref = networks.Conv(4, (k, k), padding=padding), nn.Conv(4, (k, k), padding=padding)
    p_ours, p_ref = ours.init(jax.random.key(1), x), ref.init(jax.random.key(1), x)
    assert jax.tree.structure(p_ours) == jax.tree.structure(p_ref)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(p_ours), jax.tree.leaves(p_ref)))
    p = jax.tree.map(lambda a: a + 0.1, p_ref)  # non-zero bias too
    np.testing.assert_allclose(ours.apply(p, x), ref.apply(p, x), rtol=1e-5, atol=1e-5)
    grad = lambda m: jax.grad(
        lambda q, xs: jax.lax.scan(lambda c, xi: (c + jnp.sum(jnp.sin(m.apply(q, xi))), None), 0.0, xs)[0]
    )(p, x.reshape(2, 3, 7, 5, 3))
    for a, b in zip(jax.tree.leaves(grad(ours)), jax.tree.leaves(grad(ref))):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_patch_conv_rejects_same_padding_beyond_1x1():
    with pytest.raises(ValueError, match="padding"):
        networks.Conv(4, (2, 2), padding="SAME").init(jax.random.key(0), jnp.zeros((1, 5, 5, 3)))


def test_gate_order_switch_changes_the_function():
    x = networks.dummy_input((1, 3)).replace(obs=jnp.ones((1, 3, 5, 5, 2), jnp.uint8))
    cfg_a, cfg_b = TINY_NET, config.NetworkConfig(**{**TINY_NET.__dict__, "gate2_order": "authors"})
    v = networks.init_params(cfg_a, jax.random.key(0))
    la, _ = networks.ActorCritic(cfg_a).apply(v, x)
    lb, _ = networks.ActorCritic(cfg_b).apply(v, x)
    assert not np.allclose(la, lb)
    with pytest.raises(ValueError, match="allowed values"):
        config.NetworkConfig(gate2_order="sideways")


def test_attention_mask_rule():
    # query at t=5, window 3, segment from 4: keys 4 and 5 visible, 2-3 outside the segment, 6 in the future
    key_time = jnp.arange(8)
    m = networks.attention_mask(5, 4, key_time, 3)
    assert np.flatnonzero(np.asarray(m)).tolist() == [4, 5]
    m = networks.attention_mask(5, 0, key_time, 3)
    assert np.flatnonzero(np.asarray(m)).tolist() == [2, 3, 4, 5]


def test_relative_shift_lays_out_distances_by_key():
    # a plain loop over queries i (step t0+i) and keys k (step t0-M+k): distance i + M - k, kept where 0..M
    T, M = 5, 7
    scores = np.random.default_rng(0).normal(size=(2, T, M + 1)).astype(np.float32)
    out = np.asarray(networks.relative_shift(jnp.asarray(scores)))
    assert out.shape == (2, T, M + T)
    for i in range(T):
        for k in range(M + T):
            d = i + M - k
            np.testing.assert_array_equal(out[:, i, k], scores[:, i, d] if 0 <= d <= M else 0.0)


@pytest.mark.parametrize("features,axis,shape", [(5, -1, (3, 4, 7)), ((2, 3), -1, (6, 7)), (5, (-2, -1), (6, 2, 3))])
def test_dense_equals_flax_dense_in_values_and_gradients(features, axis, shape):
    import flax.linen as nn

    ref = nn.DenseGeneral(features, axis=axis) if axis != -1 or not isinstance(features, int) else nn.Dense(features)
    x = jax.random.normal(jax.random.key(0), shape)
    v_ref, v = ref.init(jax.random.key(1), x), networks.Dense(features, axis=axis).init(jax.random.key(1), x)
    assert jax.tree.map(jnp.shape, v) == jax.tree.map(jnp.shape, v_ref)
    for a, b in zip(jax.tree.leaves(v), jax.tree.leaves(v_ref)):
        np.testing.assert_array_equal(a, b)  # same initial values
    loss = lambda mod: lambda v, x: jnp.sum(jnp.sin(mod.apply(v, x)))
    np.testing.assert_allclose(loss(networks.Dense(features, axis=axis))(v, x), loss(ref)(v, x), rtol=1e-6)
    g, g_ref = jax.grad(loss(networks.Dense(features, axis=axis)), (0, 1))(v, x), jax.grad(loss(ref), (0, 1))(v_ref, x)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def recompute_logp_values(pol, variables, tr, window, chunk):
    """The PPO loss's recomputation of a collected window: (logp (B, T), values (B, T, C))."""
    T, B = tr.action.shape
    M = window.shape[1]
    full = jnp.concatenate([window, jnp.swapaxes(tr.memory_out, 0, 1)], 1)
    lps, vals = [], []
    for c in range(T // chunk):
        sl = slice(c * chunk, (c + 1) * chunk)
        x = jax.tree.map(lambda a: jnp.swapaxes(a[sl], 0, 1), tr.inputs)
        times = jnp.broadcast_to(tr.times[sl][None], (B, chunk))
        logits, values = pol.model.apply(
            variables,
            x,
            full[:, c * chunk : c * chunk + M],
            times,
            jnp.swapaxes(tr.seg_start[sl], 0, 1),
            method=networks.ActorCritic.sequence,
        )
        lps.append(
            jnp.take_along_axis(jax.nn.log_softmax(logits), jnp.swapaxes(tr.action[sl], 0, 1)[..., None], -1)[..., 0]
        )
        vals.append(values)
    return jnp.concatenate(lps, 1), jnp.concatenate(vals, 1)


@pytest.mark.parametrize("mode", ["lifetime", "episodic"])
def test_training_recomputation_reproduces_rollout(small_benchmark, mode):
    # episodes of 11 steps, memory 16, windows of 24 steps in chunks of 8: crosses episode and window bounds
    env = envs_lib.LifetimeEnv.xland("4rooms-small", "no_goal", max_steps=11)
    B, T, ch = 4, 24, 8
    rs = envs_lib.sample_rulesets(small_benchmark, jax.random.key(0), B)
    net = dataclasses.replace(TINY_NET, num_layers=2)  # the paper's depth: layer 2 attends to layer 1's memory
    pol = rollout.Policy(net, mode)
    var = networks.init_params(net, jax.random.key(1))
    es = jax.vmap(env.reset)(rs, jax.random.split(jax.random.key(2), B))
    ag, window = rollout.init_agent(net, B), rollout.empty_window(net, B)
    collect = jax.jit(lambda es, ag, k: rollout.collect(rollout.Actor(pol, var), env, rs, es, ag, k, T))
    worst, ends = 0.0, 0
    for w in range(3):
        es, ag, tr = collect(es, ag, jax.random.key(10 + w))
        ends += int(tr.done.sum())
        lp, values = recompute_logp_values(pol, var, tr, window, ch)
        worst = max(
            worst,
            float(jnp.abs(lp - jnp.swapaxes(tr.logp, 0, 1)).max()),
            float(jnp.abs(values - jnp.swapaxes(tr.value, 0, 1)).max()),
        )
        window = rollout.next_window(window, tr.memory_out)
    assert ends > 0 and worst < 1e-5
    if mode == "episodic":  # each episode's first step has its own segment start
        starts = np.asarray(tr.seg_start)
        assert len(np.unique(starts)) > 1


def test_gae_matches_python_loop():
    rng = np.random.default_rng(0)
    T, B, g, lam = 7, 3, 0.99, 0.95
    r, v = rng.normal(size=(T, B)).astype(np.float32), rng.normal(size=(T, B)).astype(np.float32)
    d = rng.random((T, B)) < 0.3
    last = rng.normal(size=B).astype(np.float32)
    adv, tgt = ppo.gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(d), jnp.asarray(last), g, lam)
    from test_learner import _numpy_gae  # the one plain-Python GAE of the suite (tests/ is on sys.path)

    ref = _numpy_gae(r, v, d, last, g, lam)
    np.testing.assert_allclose(adv, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(tgt, ref + v, rtol=1e-5, atol=1e-5)


def test_ppo_loss_hand_computed():
    cfg = config.PPOConfig(ent_coef=0.01)
    logits = jnp.log(jnp.array([[0.5, 0.5, 1e-9, 1e-9, 1e-9, 1e-9], [0.25, 0.75, 1e-9, 1e-9, 1e-9, 1e-9]]))
    actions = jnp.array([0, 1])
    old_logp = jnp.log(jnp.array([0.25, 0.75]))  # ratios 2.0 and 1.0
    adv = jnp.array([1.0, -1.0])  # normalised: [1, -1] / std -> +-1 (std of [1,-1] is 1)
    values, old_values, targets = jnp.array([[1.0], [0.0]]), jnp.array([[0.5], [0.0]]), jnp.array([[0.0], [1.0]])
    info = ppo.ppo_loss(logits, values, actions, old_logp, old_values, adv, targets, cfg)
    # actor: -mean(min(2*1, 1.2*1), min(1*-1, 1*-1)) = -mean(1.2, -1) = -0.1
    assert float(info.actor) == pytest.approx(-0.1, abs=1e-5)
    # value: clipped v = 0.5 + clip(0.5) -> 0.7; max((1-0)^2, 0.7^2)=1; second max(1, 1)=1 -> 0.5*mean = 0.5
    assert float(info.value) == pytest.approx(0.5, abs=1e-5)
    ent = -(2 * 0.5 * np.log(0.5) + 0.25 * np.log(0.25) + 0.75 * np.log(0.75)) / 2
    assert float(info.entropy) == pytest.approx(ent, abs=1e-4)
    assert float(info.total) == pytest.approx(-0.1 + 0.5 * 0.5 - 0.01 * ent, abs=1e-4)


# ---- a probe task: one-step episodes, a cue in the observation names the rewarded action ------------------
class _ProbeState(struct.PyTreeNode):
    key: jax.Array
    cue: jax.Array


class ProbeEnv:
    """Reward 1 iff the action equals 1 + cue; every episode lasts one step."""

    def _ts(self, key, reward, last):
        key, k = jax.random.split(key)
        cue = jax.random.randint(k, (), 0, 2)
        obs = jnp.zeros((5, 5, 2), jnp.uint8).at[:, :, 0].set(jnp.where(cue == 0, 3, 4).astype(jnp.uint8))
        return TimeStep(
            state=_ProbeState(key=key, cue=cue),
            step_type=jnp.where(last, 2, 0).astype(jnp.uint8),
            reward=reward,
            discount=jnp.asarray(1.0),
            observation=obs,
        )

    def reset(self, ruleset, key):
        ts = self._ts(key, jnp.asarray(0.0), False)
        return envs_lib.EnvState(timestep=ts, initial=ts)

    def step(self, ruleset, state, action, goal=None):
        s = state.timestep.state
        reward = (action == 1 + s.cue).astype(jnp.float32)
        return state.replace(timestep=self._ts(s.key, reward, True))


def test_ppo_learns_probe_task():
    from ulee_core import config as config
    from ulee_core import learner as learner_lib

    cfg = config.preset(
        "ppo", "tiny", fixed_tasks=16, steps_per_update=16, lifetime=16, **{"ppo.lr": 1e-3, "ppo.num_minibatches": 2}
    )
    env = ProbeEnv()
    pol = learner_lib.policy_of(cfg)
    ts = ppo.create_train_state(pol, networks.init_params(cfg.network, jax.random.key(0)), cfg.ppo)
    carry = learner_lib.LifetimeCarry(
        rulesets=None,
        env=jax.vmap(env.reset, (None, 0))(None, jax.random.split(jax.random.key(1), 16)),
        agent=rollout.init_agent(cfg.network, 16),
        window=rollout.empty_window(cfg.network, 16),
    )
    run = jax.jit(lambda ts, c, k: learner_lib.run_updates(learner_lib.learner_of(cfg), ts, c, k, 12, env))
    rewards = []
    for i in range(3):  # 3 x 12 updates x 16 steps x 16 envs ~ 9k steps
        out = run(ts, carry, jax.random.key(100 + i))
        ts, carry = out.state, out.carry
        rewards.append(float(out.stats.reward) / (12 * 16 * 16))
    assert rewards[0] < 0.6 and rewards[-1] > 0.9, rewards

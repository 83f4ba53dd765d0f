"""learner.run_updates against plain references: GAE as the learner calls it, over episodes longer than one
step (a numpy loop), and what it hands its hooks (the carried value, the window, the environment state)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from xminigrid.types import TimeStep

from ulee_core import envs as envs_lib
from ulee_core import networks as networks
from ulee_core import ppo
from ulee_core import rollout as rollout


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
        return envs_lib.EnvState(timestep=ts, initial=ts)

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
    from ulee_core import config as config
    from ulee_core import learner as learner_lib

    gamma, lam = 0.8, 0.5  # distinct and far from 1: an argument swap or a lost discount changes every value
    over = {"ppo.gamma": gamma, "ppo.gae_lambda": lam}
    cfg = config.preset(method, "tiny", steps_per_update=16, lifetime=32, **over)
    env, n = ThreeStepEnv(), 4
    pol = learner_lib.policy_of(cfg)
    ts = ppo.create_train_state(pol, networks.init_params(cfg.network, jax.random.key(0)), cfg.ppo)
    carry = learner_lib.LifetimeCarry(
        rulesets=None,
        env=jax.vmap(env.reset, (None, 0))(None, jax.random.split(jax.random.key(1), n)),
        agent=rollout.init_agent(cfg.network, n),
        window=rollout.empty_window(cfg.network, n),
    )
    seen = []
    real_update, real_boot = ppo.update, rollout.bootstrap_value

    def boot(*a, **k):  # the values inside the compiled scan reach the test through debug callbacks
        v = real_boot(*a, **k)
        jax.debug.callback(lambda x: seen.append({"last": np.asarray(x)}), v, ordered=True)
        return v

    def update(policy, state, tr, window, advantages, targets, pcfg, key):
        record = lambda r, d, val, a, t: seen[-1].update(r=r, done=d, value=val, adv=a, tgt=t)
        jax.debug.callback(record, tr.reward, tr.done, tr.value, advantages, targets, ordered=True)
        return real_update(policy, state, tr, window, advantages, targets, pcfg, key)

    monkeypatch.setattr(ppo, "update", update)
    monkeypatch.setattr(rollout, "bootstrap_value", boot)
    out = learner_lib.run_updates(learner_lib.learner_of(cfg), ts, carry, jax.random.key(2), 2, env)
    jax.block_until_ready(out.state)
    jax.effects_barrier()
    assert len(seen) == 2
    episodic = learner_lib.learner_of(cfg).episodic[0]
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


def test_run_updates_passes_its_hooks_the_carried_value_the_window_and_the_env_state():
    from ulee_core import config as config
    from ulee_core import learner as learner_lib

    cfg = config.preset("ppo", "tiny", steps_per_update=16, lifetime=32)
    env, n = ThreeStepEnv(), 4
    ts = ppo.create_train_state(
        learner_lib.policy_of(cfg), networks.init_params(cfg.network, jax.random.key(0)), cfg.ppo
    )
    carry = learner_lib.LifetimeCarry(
        rulesets=None,
        env=jax.vmap(env.reset, (None, 0))(None, jax.random.split(jax.random.key(1), n)),
        agent=rollout.init_agent(cfg.network, n),
        window=rollout.empty_window(cfg.network, n),
    )

    def reward_fn(aux, tr, es):  # a doubled reward; counts its calls; sees the env state after the window
        assert tr.reward.shape == (16, n) and es.timestep.state.t.shape == (n,)
        return aux + jnp.array([1.0, 0.0]), 2.0 * tr.reward[..., None]

    def observe(aux, tr, es):  # folds each window's completed episodes into the carried value
        return aux + jnp.array([0.0, 1.0]) * tr.done.sum()

    hooks = learner_lib.RewardHooks(reward_fn=reward_fn, observe=observe, aux=jnp.zeros(2))
    out = learner_lib.run_updates(learner_lib.learner_of(cfg), ts, carry, jax.random.key(2), 2, env, hooks=hooks)
    np.testing.assert_allclose(np.asarray(out.aux), [2.0, 2 * 5 * n])  # 2 windows; 5 episodes per env each
    rewards = 2 * n * sum(0.1 * (t % 3 + 1) for t in range(32))  # twice the rewards without the action bonus
    assert float(out.stats.reward) >= rewards - 1e-4  # the stats count the hook's rewards (bonus >= 0)

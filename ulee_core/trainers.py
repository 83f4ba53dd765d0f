"""Trainers as pure functions of (config, key): `init_state` and a jittable `make_batch_fn`.

- RL² from scratch: the meta-learner lives one lifetime on each of num_envs fresh mu_train environments per
  batch, with a PPO update every steps_per_update steps; done = 0 inside the lifetime (advantages flow across
  episodes) and the last update bootstraps from the value after step `lifetime`.
- PPO from scratch: an episodic agent on one fixed set of tasks drawn from mu_eval; its environments and memory
  run on uninterrupted across batches (as in the authors' fixed-task driver); GAE stops at episode ends.
Both go through rollout.collect and ppo.update.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from ulee_core import envs as envs_lib
from ulee_core import networks, ppo, rollout
from ulee_core.networks import NetworkConfig
from ulee_core.config import TrainConfig
from ulee_core.envs import EnvState
from ulee_core.ppo import AgentTrainState, PPOConfig
from ulee_core.rollout import AgentState


class LifetimeCarry(struct.PyTreeNode):
    """Environments and memory carried between updates (and, for fixed tasks, between batches)."""

    rulesets: object  # batched xminigrid RuleSet (B, ...)
    env: EnvState  # (B, ...)
    agent: AgentState
    window: jax.Array  # (B, M, L, E) per-layer inputs preceding the next update window


class TrainerState(struct.PyTreeNode):
    """Everything a run needs to continue: checkpointed after every chunk."""

    policy: AgentTrainState
    rng: jax.Array  # (2,) uint32 raw key data (serialisable)
    batch: jax.Array  # () int32 batches completed
    carry: LifetimeCarry | None  # None for RL² (fresh lifetimes every batch)


def policy_of(cfg: TrainConfig) -> rollout.Policy:
    return rollout.Policy(cfg.network, cfg.memory_mode)


def env_of(cfg: TrainConfig, mode: str = "extrinsic") -> envs_lib.LifetimeEnv:
    """The run's benchmark environment in a reward mode (goal mapping and horizon from the config)."""
    return envs_lib.LifetimeEnv.xland(cfg.benchmark, mode, cfg.goal_mapping, max_steps=cfg.episode_steps)


def new_lifetimes(net: NetworkConfig, env: envs_lib.LifetimeEnv, rulesets, reset_keys) -> LifetimeCarry:
    """Fresh lifetimes: s0 from one key per environment (reset_keys (B,)), zero memory."""
    n = reset_keys.shape[0]
    return LifetimeCarry(
        rulesets=rulesets,
        env=jax.vmap(env.reset)(rulesets, reset_keys),
        agent=rollout.init_agent(net, n),
        window=rollout.empty_window(net, n),
    )


def start_lifetimes(cfg: TrainConfig, rulesets, key) -> LifetimeCarry:
    n = jax.tree.leaves(rulesets)[0].shape[0]
    return new_lifetimes(cfg.network, env_of(cfg), rulesets, jax.random.split(key, n))


FINETUNE_SEED_OFFSET = 200  # the paper draws a separate fine-tuning seed per training seed


def fixed_task_set(eval_bench, seed: int, num: int):
    """The fixed fine-tuning task set of a training seed: `num` rulesets drawn from mu_eval only, from the seed's
    fine-tuning key. The same set for every method of that seed (the authors' PPO/RND drew theirs from the
    whole benchmark: docs/deviations.md #8)."""
    return envs_lib.sample_rulesets(eval_bench, jax.random.key(FINETUNE_SEED_OFFSET + seed), num)


def fixed_tasks(cfg: TrainConfig, eval_bench):
    return fixed_task_set(eval_bench, cfg.seed, cfg.fixed_tasks)


def init_state(cfg: TrainConfig, train_bench, eval_bench, key: jax.Array):
    """The initial state of any method's run (a TrainerState, or ulee.ULEEState)."""
    if cfg.method == "ulee":
        from ulee_core import ulee

        return ulee.init_state(cfg, key)
    k_net, _, k_reset, k_run = jax.random.split(key, 4)  # (the second key once drew the fixed tasks)
    policy = policy_of(cfg)
    ts = ppo.create_train_state(policy, networks.init_params(cfg.network, k_net), cfg.ppo)
    if cfg.method == "ppo":
        carry = start_lifetimes(cfg, fixed_tasks(cfg, eval_bench), k_reset)
    else:  # every RL² batch starts fresh lifetimes: nothing to carry (or checkpoint) between batches
        carry = None
    return TrainerState(policy=ts, rng=jax.random.key_data(k_run), batch=jnp.asarray(0, jnp.int32), carry=carry)


@dataclasses.dataclass(frozen=True)
class Learner:
    """What a PPO loop trains: the policy (with its memory mode), its PPO hyperparameters and update window."""

    policy: rollout.Policy
    """Network and memory mode."""
    ppo: PPOConfig
    """PPO hyperparameters."""
    steps_per_update: int
    """Steps per environment collected before each update."""


def learner_of(cfg: TrainConfig) -> Learner:
    return Learner(policy_of(cfg), cfg.ppo, cfg.steps_per_update)


def run_updates(learner: Learner, ts: AgentTrainState, carry: LifetimeCarry, key, num_updates: int,
                env: envs_lib.LifetimeEnv, goals=None, reward_fn=None, observe=None, aux=None):
    """num_updates x (collect steps_per_update steps, then one PPO update). Shared by every trainer.

    goals: (B, goal_dim) for self_goal environments. reward_fn(Transition) -> (T, B) replaces the environment
    reward (goal search: predicted difficulty of the pre-action states, which are then recorded).
    observe(aux, Transition) -> aux folds each window into a carried value (ULEE's success ring buffer).
    Returns (ts, carry, per-update LossInfo, summed stats, aux)."""
    policy = learner.policy
    cfg = learner.ppo

    def body(c, k):
        ts, carry, aux = c
        k_col, k_upd = jax.random.split(k)
        es, ag, tr = rollout.collect(policy, ts.variables, env, carry.rulesets, carry.env, carry.agent, k_col,
                                     learner.steps_per_update, goals=goals, record_states=reward_fn is not None)
        if reward_fn is not None:
            tr = tr.replace(reward=reward_fn(tr))
        if observe is not None:
            aux = observe(aux, tr)
        last_v = rollout.bootstrap_value(policy, ts.variables, es, ag)
        # meta-learners optimise the lifetime return: no episode cut inside the lifetime
        dones = jnp.zeros_like(tr.done) if policy.memory_mode == "lifetime" else tr.done
        adv, tgt = ppo.gae(tr.reward, tr.value[..., 0], dones, last_v[:, 0], cfg.gamma, cfg.gae_lambda)
        ts, info = ppo.update(policy, ts, tr, carry.window, adv, tgt[..., None], cfg, k_upd)
        carry = carry.replace(env=es, agent=ag, window=rollout.next_window(carry.window, tr.memory_out))
        stats = dict(reward=tr.reward.sum(), episodes=tr.done.sum(), successes=tr.success.sum())
        return (ts, carry, aux), (info, stats)

    (ts, carry, aux), (infos, stats) = jax.lax.scan(body, (ts, carry, aux), jax.random.split(key, num_updates))
    return ts, carry, infos, jax.tree.map(jnp.sum, stats), aux


def loss_metrics(infos) -> dict:
    """Mean PPO diagnostics over the updates of a batch."""
    return dict(loss=infos.total.mean(), actor_loss=infos.actor.mean(), value_loss=infos.value.mean(),
                entropy=infos.entropy.mean(), approx_kl=infos.approx_kl.mean())


def make_batch_fn(cfg: TrainConfig):
    """(state, train_bench) -> (state, metrics of each batch), running cfg.batches_per_chunk batches."""
    if cfg.method == "ulee":
        from ulee_core import ulee  # ulee builds on this module

        return ulee.make_batch_fn(cfg)

    def one_batch(state: TrainerState, train_bench):
        key = jax.random.wrap_key_data(state.rng)
        key, k_rs, k_reset, k_upd = jax.random.split(key, 4)
        carry = state.carry
        if cfg.method == "rl2":
            carry = start_lifetimes(cfg, envs_lib.sample_rulesets(train_bench, k_rs, cfg.num_envs), k_reset)
        ts, carry, infos, stats, _ = run_updates(learner_of(cfg), state.policy, carry, k_upd,
                                                 cfg.updates_per_batch, env_of(cfg))
        episodes = jnp.maximum(stats["episodes"], 1)
        metrics = dict(
            **loss_metrics(infos),
            episode_return=stats["reward"] / episodes, success_rate=stats["successes"] / episodes,
            episodes_per_env=stats["episodes"] / cfg.batch_envs,
        )
        new = TrainerState(policy=ts, rng=jax.random.key_data(key), batch=state.batch + 1,
                           carry=None if cfg.method == "rl2" else carry)
        return new, metrics

    def chunk(state, train_bench):
        return jax.lax.scan(lambda s, _: one_batch(s, train_bench), state, None, length=cfg.batches_per_chunk)

    return chunk

"""The PPO machinery every method shares: environments of a run, lifetimes, and `run_updates`, the loop of
(collect a window through rollout.collect, one PPO update) that trains every policy of the project."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from ulee_core import envs as envs_lib
from ulee_core import ppo, rollout, sharding
from ulee_core.config import NetworkConfig, PPOConfig, TrainConfig
from ulee_core.envs import EnvBatch, EnvState
from ulee_core.ppo import AgentTrainState, LossInfo
from ulee_core.rollout import AgentState

FINETUNE_SEED_OFFSET = 200  # the paper draws a separate fine-tuning seed per training seed


class LifetimeCarry(struct.PyTreeNode):
    """Environments and memory carried between updates (and, for fixed tasks, between batches)."""

    rulesets: object  # batched xminigrid RuleSet (B, ...)
    env: EnvState  # (B, ...)
    agent: AgentState
    window: jax.Array  # (B, M, L, E) per-layer inputs preceding the next update window

    def map_env(self, on_env, on_shared=lambda x: x) -> LifetimeCarry:
        """Apply on_env to the per-environment arrays (B leading) and on_shared to the rest (sharding)."""
        return LifetimeCarry(
            rulesets=jax.tree.map(on_env, self.rulesets),
            env=jax.tree.map(on_env, self.env),
            agent=self.agent.map_env(on_env, on_shared),
            window=on_env(self.window),
        )


def policy_of(cfg: TrainConfig) -> rollout.Policy:
    return rollout.Policy(cfg.network, cfg.memory_mode)


def env_of(cfg: TrainConfig, mode: str = "extrinsic") -> envs_lib.LifetimeEnv:
    """The run's benchmark environment in a reward mode (goal mapping and horizon from the config); one
    instance per configuration (envs.LifetimeEnv.xland caches them)."""
    return envs_lib.LifetimeEnv.xland(cfg.benchmark, mode, cfg.goal_mapping, max_steps=cfg.episode_steps)


def new_lifetimes(net: NetworkConfig, env: envs_lib.LifetimeEnv, batch: EnvBatch) -> LifetimeCarry:
    """Fresh lifetimes: s0 from each environment's reset key, zero memory."""
    n = batch.reset_keys.shape[0]
    return LifetimeCarry(
        rulesets=batch.rulesets,
        env=jax.vmap(env.reset)(batch.rulesets, batch.reset_keys),
        agent=rollout.init_agent(net, n),
        window=rollout.empty_window(net, n),
    )


def fixed_task_set(eval_bench, seed: int, num: int) -> EnvBatch:
    """The fixed fine-tuning tasks of a training seed (num,), drawn from mu_eval only with the seed's fine-tuning
    key; the reset keys fix each task's s0. The same set for every method of that seed (the authors' PPO/RND
    drew theirs from the whole benchmark: docs/deviations.md #8)."""
    k_rs, k_reset = jax.random.split(jax.random.key(FINETUNE_SEED_OFFSET + seed))
    return EnvBatch(rulesets=envs_lib.sample_rulesets(eval_bench, k_rs, num), reset_keys=jax.random.split(k_reset, num))


def fixed_tasks(cfg: TrainConfig, eval_bench) -> LifetimeCarry:
    """Fresh lifetimes on the run's fixed task set."""
    return new_lifetimes(cfg.network, env_of(cfg), fixed_task_set(eval_bench, cfg.seed, cfg.fixed_tasks))


@dataclasses.dataclass(frozen=True)
class Learner:
    """What a PPO loop trains: the policy (with its memory mode), its PPO hyperparameters and update window."""

    policy: rollout.Policy
    """Network and memory mode."""
    ppo: PPOConfig
    """PPO hyperparameters."""
    steps_per_update: int
    """Steps per environment collected before each update."""
    critic_episodic: tuple[bool, ...] | None = None
    """Per value head: does GAE stop at episode ends? None: episodic policies yes, meta-learners no (they
    optimise the lifetime return). RND: (True, False), its intrinsic return is non-episodic."""
    critic_coefs: tuple[float, ...] = (1.0,)
    """Per value head weight of its advantage in the policy loss (RND: 1.0 extrinsic, 0.1 intrinsic)."""

    @property
    def episodic(self) -> tuple[bool, ...]:
        if self.critic_episodic is not None:
            return self.critic_episodic
        return (self.policy.memory_mode == "episodic",) * len(self.critic_coefs)


def learner_of(cfg: TrainConfig) -> Learner:
    return Learner(policy_of(cfg), cfg.ppo, cfg.steps_per_update)


class UpdateStats(struct.PyTreeNode):
    """Sums over the updates of a `run_updates` call (the first value head's reward)."""

    reward: jax.Array  # ()
    episodes: jax.Array  # () completed episodes
    successes: jax.Array  # ()


class Updates(struct.PyTreeNode):
    """What `run_updates` returns."""

    state: AgentTrainState
    carry: LifetimeCarry
    infos: LossInfo  # per update (num_updates,)
    stats: UpdateStats
    aux: object  # the hooks' carried value


def head_advantages(learner: Learner, rewards, tr, last_v):
    """GAE per value head (episodic heads cut at episode ends, lifetime heads at none), the advantages summed with
    the heads' critic coefficients. rewards: (T, B, C); last_v: (B, C). Returns (advantages (T, B), targets
    (T, B, C))."""
    cfg = learner.ppo
    advs, tgts = [], []
    for h, episodic in enumerate(learner.episodic):
        dones = tr.done if episodic else jnp.zeros_like(tr.done)
        adv, tgt = ppo.gae(rewards[..., h], tr.value[..., h], dones, last_v[:, h], cfg.gamma, cfg.gae_lambda)
        advs.append(learner.critic_coefs[h] * adv)
        tgts.append(tgt)
    return sum(advs), jnp.stack(tgts, -1)


@dataclasses.dataclass(frozen=True)
class RewardHooks:
    """A method's own rewards in run_updates, and the value they carry across updates (all None: PPO on the
    environment's reward). Built inside the traced batch function (aux is a pytree of arrays)."""

    reward_fn: object = None
    """reward_fn(aux, Transition, env_state_after) -> (aux, rewards (T, B, C)): one reward per value head, replacing
    the environment reward (goal search: predicted difficulty; DIAYN: discriminator; RND: extrinsic + bonus)."""
    observe: object = None
    """observe(aux, Transition, env_state_after) -> aux folds each window into the carried value after the
    rewards are computed (ULEE's success ring, DIAYN's discriminator update, RND's predictor update)."""
    aux: object = None
    """The carried value's start (a pytree); Updates.aux holds its end."""


def run_updates(
    learner: Learner,
    ts: AgentTrainState,
    carry: LifetimeCarry,
    key,
    num_updates: int,
    env: envs_lib.LifetimeEnv,
    extras: rollout.Extras | None = None,
    hooks: RewardHooks | None = None,
) -> Updates:
    """num_updates x (collect steps_per_update steps, then one PPO update). Shared by every trainer.

    extras: the rollout's goals (B, goal_dim) for self_goal environments, skill schedule (B, E) (DIAYN) and
    recorded states (None: none); hooks: the method's rewards and the value they carry (None: PPO's)."""
    extras = rollout.Extras() if extras is None else extras
    hooks = RewardHooks() if hooks is None else hooks
    reward_fn, observe, aux = hooks.reward_fn, hooks.observe, hooks.aux
    policy = learner.policy
    cfg = learner.ppo

    def body(c, k):
        ts, carry, aux = c
        carry = carry.map_env(sharding.constrain)  # devices split the environment axis
        k_col, k_upd = jax.random.split(k)
        actor = rollout.Actor(policy, ts.variables)
        es, ag, tr = rollout.collect(
            actor, env, carry.rulesets, carry.env, carry.agent, k_col, learner.steps_per_update, extras
        )
        if reward_fn is None:
            rewards = tr.reward[..., None]
        else:
            aux, rewards = reward_fn(aux, tr, es)
        if observe is not None:
            aux = observe(aux, tr, es)
        last_v = rollout.bootstrap_value(policy, ts.variables, es, ag)  # (B, C)
        adv, targets = head_advantages(learner, rewards, tr, last_v)
        ts, info = ppo.update(policy, ts, tr, carry.window, adv, targets, cfg, k_upd)
        window = rollout.next_window(carry.window, tr.memory_out)
        # the next window acts with the new parameters from its first step (the cache held the old K/V)
        carry = carry.replace(env=es, agent=rollout.refresh_cache(policy, ts.variables, ag, window), window=window)
        stats = UpdateStats(reward=rewards[..., 0].sum(), episodes=tr.done.sum(), successes=tr.success.sum())
        return (ts, carry, aux), (info, stats)

    (ts, carry, aux), (infos, stats) = jax.lax.scan(body, (ts, carry, aux), jax.random.split(key, num_updates))
    return Updates(state=ts, carry=carry, infos=infos, stats=jax.tree.map(jnp.sum, stats), aux=aux)


def loss_metrics(infos: LossInfo) -> dict:
    """Mean PPO diagnostics over the updates of a batch."""
    return dict(
        loss=infos.total.mean(),
        actor_loss=infos.actor.mean(),
        value_loss=infos.value.mean(),
        entropy=infos.entropy.mean(),
        approx_kl=infos.approx_kl.mean(),
    )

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
import numpy as np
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
    aux: object = None  # RND's networks and normaliser (rnd.RNDCarry); None otherwise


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
    """The fixed fine-tuning tasks of a training seed: (rulesets (num, ...), reset keys (num,)), drawn from
    mu_eval only with the seed's fine-tuning key; the reset keys fix each task's s0. The same set for every
    method of that seed (the authors' PPO/RND drew theirs from the whole benchmark: docs/deviations.md #8)."""
    k_rs, k_reset = jax.random.split(jax.random.key(FINETUNE_SEED_OFFSET + seed))
    return envs_lib.sample_rulesets(eval_bench, k_rs, num), jax.random.split(k_reset, num)


def fixed_tasks(cfg: TrainConfig, eval_bench) -> LifetimeCarry:
    """Fresh lifetimes on the run's fixed task set."""
    rulesets, keys = fixed_task_set(eval_bench, cfg.seed, cfg.fixed_tasks)
    return new_lifetimes(cfg.network, env_of(cfg), rulesets, keys)


def init_state(cfg: TrainConfig, train_bench, eval_bench, key: jax.Array, abstract: bool = False):
    """The initial state of any method's run (a TrainerState, ulee.ULEEState or diayn.DIAYNState).
    abstract=True skips loading init_from and DIAYN's skill selection (same shapes; for restoring under
    jax.eval_shape)."""
    if cfg.method == "ulee":
        from ulee_core import ulee  # ulee and diayn build on this module

        return ulee.init_state(cfg, key)
    if cfg.method == "diayn":
        from ulee_core import diayn

        return diayn.init_state(cfg, key)
    k_net, k_aux, k_reset, k_run = jax.random.split(key, 4)
    policy = policy_of(cfg)
    load = cfg.init_from and not abstract
    variables = pretrained_variables(cfg) if load else networks.init_params(cfg.network, k_net)
    ts = ppo.create_train_state(policy, variables, cfg.ppo)  # always a fresh optimiser
    carry, aux = None, None  # every RL² batch starts fresh lifetimes: nothing to carry between batches
    if cfg.fixed_task_run:
        carry = fixed_tasks(cfg, eval_bench)
        if cfg.method == "finetune_diayn" and not abstract:
            carry = carry.replace(agent=carry.agent.replace(skill=select_skills(cfg, ts, carry, k_aux)))
    if cfg.method == "rnd":
        from ulee_core import rnd

        aux = rnd.init_rnd(cfg, k_aux, cfg.batch_envs)
    return TrainerState(policy=ts, rng=jax.random.key_data(k_run), batch=jnp.asarray(0, jnp.int32), carry=carry,
                        aux=aux)


PRETRAINED = {"rl2": ("ulee",), "finetune_meta": ("ulee", "rl2"), "finetune_diayn": ("diayn",)}


def pretrained_variables(cfg: TrainConfig):
    """The policy variables of cfg.init_from's latest checkpoint, checked against cfg's method and network."""
    from ulee_core import driver

    src_cfg, src = driver.load_policy(cfg.init_from)
    if src_cfg.method not in PRETRAINED[cfg.method]:
        raise ValueError(f"init_from={cfg.init_from!r} holds a {src_cfg.method!r} run; method {cfg.method!r} "
                         f"starts from one of {list(PRETRAINED[cfg.method])}")
    split = lambda c: (envs_lib.benchmark_spec(c.benchmark).benchmark, c.num_rulesets, c.resolved_split_seed)
    if split(src_cfg) != split(cfg):
        # fine-tuning tasks come from mu_eval: another split could hold tasks the policy pre-trained on
        (src_rs, src_n, src_seed), (rs, n, seed) = split(src_cfg), split(cfg)
        raise ValueError(f"init_from={cfg.init_from!r} was split with split seed {src_seed} ({src_rs}, {src_n:,} "
                         f"rulesets); this run uses split seed {seed} ({rs}, {n:,} rulesets): set "
                         f"split_seed={src_seed} (and the same ruleset benchmark) so that mu_eval holds no task "
                         f"of the pre-training run's mu_train")
    if src_cfg.network != cfg.network:
        diff = [f for f in dataclasses.asdict(cfg.network)
                if getattr(src_cfg.network, f) != getattr(cfg.network, f)]
        raise ValueError(f"init_from={cfg.init_from!r}: network fields {diff} differ from this config's; use the "
                         f"pre-training run's preset")
    return src.variables


def select_skills(cfg: TrainConfig, ts: AgentTrainState, carry: LifetimeCarry, key) -> jax.Array:
    """DIAYN fine-tuning: the best skill per task from diayn.skill_episodes episodes of every skill, run on the
    tasks' own s0 with fresh memory (not training, not counted). (B,) int32."""
    from ulee_core import evaluate

    S, k = cfg.network.num_skills, cfg.diayn.skill_episodes
    B = cfg.batch_envs
    sched = np.repeat(np.arange(S), k)[None].repeat(B, 0)  # each skill k times in a row
    ep = evaluate.run_lifetimes(policy_of(cfg), ts.variables, env_of(cfg), carry.rulesets, key, B, S * k,
                                skills=sched, initial=carry.env)
    return jnp.asarray(evaluate.best_skill(sched, ep["returns"], S), jnp.int32)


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


def run_updates(learner: Learner, ts: AgentTrainState, carry: LifetimeCarry, key, num_updates: int,
                env: envs_lib.LifetimeEnv, goals=None, reward_fn=None, observe=None, aux=None,
                record_states: bool = False, skill_schedule=None):
    """num_updates x (collect steps_per_update steps, then one PPO update). Shared by every trainer.

    goals: (B, goal_dim) for self_goal environments; skill_schedule: (B, E) skill per episode (DIAYN).
    reward_fn(aux, Transition, env_state_after) -> (aux, rewards (T, B, C)): one reward per value head, replacing
    the environment reward (goal search: predicted difficulty; DIAYN: discriminator; RND: extrinsic + bonus).
    observe(aux, Transition, env_state_after) -> aux folds each window into a carried value after the rewards
    are computed (ULEE's success ring, DIAYN's discriminator update, RND's predictor update).
    Returns (ts, carry, per-update LossInfo, summed stats, aux); stats count the first head's reward."""
    policy = learner.policy
    cfg = learner.ppo

    def body(c, k):
        ts, carry, aux = c
        k_col, k_upd = jax.random.split(k)
        es, ag, tr = rollout.collect(policy, ts.variables, env, carry.rulesets, carry.env, carry.agent, k_col,
                                     learner.steps_per_update, goals=goals, record_states=record_states,
                                     skill_schedule=skill_schedule)
        if reward_fn is None:
            rewards = tr.reward[..., None]
        else:
            aux, rewards = reward_fn(aux, tr, es)
        if observe is not None:
            aux = observe(aux, tr, es)
        last_v = rollout.bootstrap_value(policy, ts.variables, es, ag)  # (B, C)
        advs, tgts = [], []
        for h, episodic in enumerate(learner.episodic):
            dones = tr.done if episodic else jnp.zeros_like(tr.done)
            adv, tgt = ppo.gae(rewards[..., h], tr.value[..., h], dones, last_v[:, h], cfg.gamma, cfg.gae_lambda)
            advs.append(learner.critic_coefs[h] * adv)
            tgts.append(tgt)
        ts, info = ppo.update(policy, ts, tr, carry.window, sum(advs), jnp.stack(tgts, -1), cfg, k_upd)
        window = rollout.next_window(carry.window, tr.memory_out)
        # the next window acts with the new parameters from its first step (the cache held the old K/V)
        carry = carry.replace(env=es, agent=rollout.refresh_cache(policy, ts.variables, ag, window), window=window)
        stats = dict(reward=rewards[..., 0].sum(), episodes=tr.done.sum(), successes=tr.success.sum())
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
        from ulee_core import ulee

        return ulee.make_batch_fn(cfg)
    if cfg.method == "diayn":
        from ulee_core import diayn

        return diayn.make_batch_fn(cfg)
    learner, reward_fn, observe = learner_of(cfg), None, None
    if cfg.method == "rnd":
        from ulee_core import rnd

        learner = rnd.learner_of(cfg)
        reward_fn, observe = rnd.make_hooks(cfg)

    def one_batch(state: TrainerState, train_bench):
        key = jax.random.wrap_key_data(state.rng)
        key, k_rs, k_reset, k_upd = jax.random.split(key, 4)
        carry = state.carry
        if not cfg.fixed_task_run:
            carry = start_lifetimes(cfg, envs_lib.sample_rulesets(train_bench, k_rs, cfg.num_envs), k_reset)
        ts, carry, infos, stats, aux = run_updates(learner, state.policy, carry, k_upd, cfg.updates_per_batch,
                                                   env_of(cfg), reward_fn=reward_fn, observe=observe, aux=state.aux)
        episodes = jnp.maximum(stats["episodes"], 1)
        metrics = dict(
            **loss_metrics(infos),
            episode_return=stats["reward"] / episodes, success_rate=stats["successes"] / episodes,
            episodes_per_env=stats["episodes"] / cfg.batch_envs,
        )
        new = TrainerState(policy=ts, rng=jax.random.key_data(key), batch=state.batch + 1,
                           carry=carry if cfg.fixed_task_run else None, aux=aux)
        return new, metrics

    def chunk(state, train_bench):
        return jax.lax.scan(lambda s, _: one_batch(s, train_bench), state, None, length=cfg.batches_per_chunk)

    return chunk

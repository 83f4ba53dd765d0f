"""PPO-trained policies on extrinsic rewards: RL² (meta-learner on fresh mu_train lifetimes, from scratch or
from a ULEE checkpoint), PPO from scratch on the seed's fixed tasks, and fine-tuning a ULEE (finetune_meta) or
DIAYN (finetune_diayn, with its best skill per task) policy on those tasks.

- RL²: the meta-learner lives one lifetime on each of num_envs fresh mu_train environments per batch, with a
  PPO update every steps_per_update steps; done = 0 inside the lifetime (advantages flow across episodes) and
  the last update bootstraps from the value after step `lifetime`.
- Fixed tasks: environments and memory run on uninterrupted across batches (as the authors' fixed-task driver);
  GAE stops at episode ends for episodic policies.
RND (methods.rnd) is this loop with an intrinsic bonus.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ulee_core import envs as envs_lib
from ulee_core import episodes, networks, ppo
from ulee_core import learner as learner_lib
from ulee_core.config import TrainConfig
from ulee_core.envs import EnvBatch
from ulee_core.learner import LifetimeCarry
from ulee_core.ppo import AgentTrainState


class TrainerState(struct.PyTreeNode):
    """Everything a run needs to continue: checkpointed after every chunk."""

    policy: AgentTrainState
    rng: jax.Array  # (2,) uint32 raw key data (serialisable)
    batch: jax.Array  # () int32 batches completed
    carry: LifetimeCarry | None  # None for RL² (fresh lifetimes every batch)
    aux: object = None  # RND's networks and normaliser (methods.rnd.RNDCarry); None otherwise


def init_state(cfg: TrainConfig, train_bench, eval_bench, key: jax.Array, pretrained=None, aux_init=None):
    """The run's initial state. pretrained: policy variables to start from (fine-tuning; a fresh optimiser
    either way); aux_init(cfg, key) -> aux builds a method's extra state (RND)."""
    del train_bench  # RL² draws its environments batch by batch
    k_net, k_aux, _, k_run = jax.random.split(key, 4)
    policy = learner_lib.policy_of(cfg)
    variables = pretrained if pretrained is not None else networks.init_params(cfg.network, k_net)
    ts = ppo.create_train_state(policy, variables, cfg.ppo)
    carry = learner_lib.fixed_tasks(cfg, eval_bench) if cfg.fixed_task_run else None
    aux = aux_init(cfg, k_aux) if aux_init is not None else None
    return TrainerState(
        policy=ts, rng=jax.random.key_data(k_run), batch=jnp.asarray(0, jnp.int32), carry=carry, aux=aux
    )


def prepare(cfg: TrainConfig, state: TrainerState, eval_bench, key: jax.Array, mesh=None) -> TrainerState:
    """finetune_diayn: fix each task's best skill before training (other methods: unchanged). mesh: split the
    selection episodes' tasks over its devices (the same skills on any count)."""
    if not cfg.network.encoder == "skill":
        return state
    k_aux = jax.random.split(key, 4)[1]  # the key init_state reserves for this step
    skills = select_skills(cfg, state.policy, state.carry, k_aux, mesh)
    return state.replace(carry=state.carry.replace(agent=state.carry.agent.replace(skill=skills)))


def select_skills(cfg: TrainConfig, ts: AgentTrainState, carry: LifetimeCarry, key, mesh=None) -> jax.Array:
    """DIAYN fine-tuning: the best skill per task from diayn.skill_episodes episodes of every skill, run on the
    tasks' own s0 with fresh memory (not training, not counted), split over `mesh`'s devices if given.
    (B,) int32."""
    S, k = cfg.network.num_skills, cfg.diayn.skill_episodes
    B = cfg.batch_envs
    sched = np.repeat(np.arange(S), k)[None].repeat(B, 0)  # each skill k times in a row
    ep = episodes.run_lifetimes(
        learner_lib.policy_of(cfg),
        ts.variables,
        learner_lib.env_of(cfg),
        carry.rulesets,
        key,
        B,
        S * k,
        skills=sched,
        initial=carry.env,
        mesh=mesh,
    )
    return jnp.asarray(episodes.best_skill(sched, ep.returns, S), jnp.int32)


def make_batch_fn(cfg: TrainConfig, learner: learner_lib.Learner | None = None, reward_fn=None, observe=None):
    """One batch: (state, train_bench) -> (state, metrics). learner/reward_fn/observe: another method's PPO
    loop over the same batches (RND)."""
    learner = learner or learner_lib.learner_of(cfg)

    def one_batch(state: TrainerState, train_bench):
        key = jax.random.wrap_key_data(state.rng)
        key, k_rs, k_reset, k_upd = jax.random.split(key, 4)
        carry = state.carry
        if not cfg.fixed_task_run:
            batch = EnvBatch(
                rulesets=envs_lib.sample_rulesets(train_bench, k_rs, cfg.num_envs),
                reset_keys=jax.random.split(k_reset, cfg.num_envs),
            )
            carry = learner_lib.new_lifetimes(cfg.network, learner_lib.env_of(cfg), batch)
        out = learner_lib.run_updates(
            learner,
            state.policy,
            carry,
            k_upd,
            cfg.updates_per_batch,
            learner_lib.env_of(cfg),
            reward_fn=reward_fn,
            observe=observe,
            aux=state.aux,
        )
        episodes_ = jnp.maximum(out.stats.episodes, 1)
        metrics = dict(
            **learner_lib.loss_metrics(out.infos),
            episode_return=out.stats.reward / episodes_,
            success_rate=out.stats.successes / episodes_,
            episodes_per_env=out.stats.episodes / cfg.batch_envs,
        )
        new = TrainerState(
            policy=out.state,
            rng=jax.random.key_data(key),
            batch=state.batch + 1,
            carry=out.carry if cfg.fixed_task_run else None,
            aux=out.aux,
        )
        return new, metrics

    return one_batch

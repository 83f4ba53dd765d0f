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

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ulee_core import envs as envs_lib
from ulee_core import episodes as episodes_lib
from ulee_core import learner as learner_lib
from ulee_core import networks, ppo, rollout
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
    what = episodes_lib.Lifetimes(learner_lib.env_of(cfg), carry.rulesets, B, S * k, skills=sched, initial=carry.env)
    ep = episodes_lib.run_lifetimes(
        learner_lib.policy_of(cfg), ts.variables, what, key, episodes_lib.Chunking(mesh=mesh)
    )
    return jnp.asarray(episodes_lib.best_skill(sched, ep.returns, S), jnp.int32)


def skill_schedule(cfg: TrainConfig, state: TrainerState) -> episodes_lib.FixedSkills | None:
    """The registry's evaluation hook: a policy fine-tuned from a skill-conditioned one (finetune_diayn) keeps
    the skill `prepare` chose for each fixed task; the other policies here have no skills."""
    if cfg.network.encoder != "skill":
        return None
    if not cfg.fixed_task_run:
        raise ValueError(f"method {cfg.method!r}: a skill-conditioned policy here fine-tunes on fixed tasks")
    return episodes_lib.FixedSkills(cfg.network.num_skills, np.asarray(state.carry.agent.skill))


class BatchKeys(struct.PyTreeNode):
    """The keys of one batch, split from the run's key (`extra`: a method's own, e.g. DIAYN's skills and
    discriminator)."""

    next: jax.Array  # the run's key for the next batch
    rulesets: jax.Array
    resets: jax.Array
    updates: jax.Array
    extra: tuple = ()


def split_keys(key: jax.Array) -> BatchKeys:
    """The PPO batch's split: (next, rulesets, resets, updates)."""
    k, k_rs, k_reset, k_upd = jax.random.split(key, 4)
    return BatchKeys(next=k, rulesets=k_rs, resets=k_reset, updates=k_upd)


@dataclasses.dataclass(frozen=True)
class Hooks:
    """How another method's batch differs from the PPO batch (RND: rewards and a side update; DIAYN: also
    its environments' reward mode, its skills, its state and its metrics). Every field defaults to the PPO
    batch's own behaviour."""

    learner: learner_lib.Learner | None = None
    """The PPO loop (None: learner.learner_of(cfg))."""
    reward_fn: object = None
    """learner.run_updates' reward_fn(aux, Transition, env_state) -> (aux, rewards)."""
    observe: object = None
    """learner.run_updates' observe(aux, Transition, env_state) -> aux."""
    env_mode: str = "extrinsic"
    """Reward mode of the batch's environments (DIAYN: "no_goal")."""
    split: object = split_keys
    """key -> BatchKeys."""
    begin: object = None
    """(state, carry, keys) -> (carry, aux, the rollout's rollout.Extras); None: (carry, state.aux, Extras())."""
    metrics: object = None
    """(Updates) -> metrics; None: the PPO batch's (losses, return, success rate, episodes per env)."""
    end: object = None
    """(state, Updates, key data for the next batch) -> the new state; None: a TrainerState."""


def make_batch_fn(cfg: TrainConfig, hooks: Hooks = Hooks()):
    """One batch: (state, train_bench) -> (state, metrics). Fresh mu_train lifetimes every batch (RL², DIAYN) or
    the carried fixed tasks (PPO, RND, fine-tuning), then learner.run_updates; `hooks`: another method's
    batch over the same steps (RND, DIAYN)."""
    learner = hooks.learner or learner_lib.learner_of(cfg)
    env = learner_lib.env_of(cfg, hooks.env_mode)

    def ppo_metrics(out):
        episodes_ = jnp.maximum(out.stats.episodes, 1)
        return dict(
            **learner_lib.loss_metrics(out.infos),
            episode_return=out.stats.reward / episodes_,
            success_rate=out.stats.successes / episodes_,
            episodes_per_env=out.stats.episodes / cfg.batch_envs,
        )

    def ppo_end(state, out, rng):
        return TrainerState(
            policy=out.state,
            rng=rng,
            batch=state.batch + 1,
            carry=out.carry if cfg.fixed_task_run else None,
            aux=out.aux,
        )

    def one_batch(state, train_bench):
        keys = hooks.split(jax.random.wrap_key_data(state.rng))
        carry = getattr(state, "carry", None)
        if not cfg.fixed_task_run:
            batch = EnvBatch(
                rulesets=envs_lib.sample_rulesets(train_bench, keys.rulesets, cfg.num_envs),
                reset_keys=jax.random.split(keys.resets, cfg.num_envs),
            )
            carry = learner_lib.new_lifetimes(cfg.network, env, batch)
        carry, aux, extras = hooks.begin(state, carry, keys) if hooks.begin else (carry, state.aux, rollout.Extras())
        rewards = learner_lib.RewardHooks(hooks.reward_fn, hooks.observe, aux)
        out = learner_lib.run_updates(
            learner, state.policy, carry, keys.updates, cfg.updates_per_batch, env, extras, rewards
        )
        metrics = (hooks.metrics or ppo_metrics)(out)
        return (hooks.end or ppo_end)(state, out, jax.random.key_data(keys.next)), metrics

    return one_batch

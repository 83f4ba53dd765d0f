"""Probe tasks of the ULEE learning check (bench/ulee_learning_check.py): a fixed set of self-imposed goals on
fixed mu_unsup environments, and a frozen policy's intrinsic success on them. Built from the library's public
goal search and episode runner; the training code itself never uses them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ulee_core import curriculum, goal_mappings, rollout
from ulee_core import envs as envs_lib
from ulee_core import learner as learner_lib
from ulee_core.config import TrainConfig
from ulee_core.envs import EnvBatch
from ulee_core.episodes import Lifetimes, run_lifetimes
from ulee_core.methods import ulee


class ProbeTasks(struct.PyTreeNode):
    """Fixed environments with one self-imposed goal each (the learning check's probe)."""

    envs: EnvBatch  # (B,)
    goals: jax.Array  # (B, goal_dim) f(s_g)
    valid: jax.Array  # (B,) bool: a non-trivial candidate existed (else the goal is f(s0))


def probe_tasks(cfg: TrainConfig, train_bench, key, num_envs: int) -> ProbeTasks:
    """A fixed set of self-imposed goals on which to follow the Pre-trained Policy's intrinsic success across
    checkpoints (the batches' own goals move with the curriculum). num_envs environments from mu_unsup; for
    each, one goal f(s_g) != f(s0) drawn uniformly among the candidates of a random-action goal search (a
    trained Goal-search Policy would itself change from checkpoint to checkpoint).
    Returns ProbeTasks with num_envs rows."""
    k_env, k_search, k_pick = jax.random.split(key, 3)
    envs = ulee.sample_environments(cfg, train_bench, k_env, num_envs)
    xi = ulee.initial_states(cfg, envs)
    candidates = ulee.search_goals(cfg, None, envs, k_search)
    f = goal_mappings.get(cfg.goal_mapping)
    cand_goals = jax.vmap(jax.vmap(f))(candidates.grid, candidates.pos)  # (B, C, goal_dim)
    start = jax.vmap(f)(xi.grid, xi.pos)  # (B, goal_dim)
    nontrivial = curriculum.nontrivial(cand_goals, start[:, None])  # (B, C)
    valid = nontrivial.any(axis=1)
    logits = jnp.where(nontrivial | ~valid[:, None], 0.0, -jnp.inf)  # none non-trivial: candidate 0 = s0 below
    idx = jnp.where(valid, jax.random.categorical(k_pick, logits, axis=1), 0)
    goals = jnp.take_along_axis(cand_goals, idx[:, None, None], axis=1)[:, 0]
    return ProbeTasks(envs=envs, goals=goals, valid=valid)


def self_goal_success(
    policy: rollout.Policy | None,
    variables,
    cfg,
    envs: envs_lib.EnvBatch,
    goals: jax.Array,
    key: jax.Array,
    episodes: int = 5,
) -> np.ndarray:
    """Intrinsic success of a frozen policy (no updates) under given goals: fresh lifetimes of `episodes`
    self_goal episodes from each environment's own s0 (the probe tasks below).
    cfg: the run's TrainConfig (episode length, goal mapping); envs: (B,); goals: (B, goal_dim).
    Returns success (B, episodes) bool."""
    n = int(goals.shape[0])
    env = learner_lib.env_of(cfg, "self_goal")
    ep = run_lifetimes(
        policy, variables, Lifetimes(env, envs.rulesets, n, episodes, reset_keys=envs.reset_keys, goals=goals), key
    )
    return ep.success

"""ULEE's goal curriculum without networks: candidate goals, goal selection and empirical difficulty.

- Candidates (paper §3.2.1): every n-th state visited by the goal search, from t = 0, so s0 is always one.
- Selection (Eq. 4 and Appendix "Goal sampling strategy"): bounded uniform, uniform, two Gaussian schemes, and
  learning progress (Appendix "Learning Progress", proposed there as future work).
- Empirical difficulty (Eq. 2): 1 - success rate over the last K completed episodes of the lifetime, kept in a
  per-environment ring buffer; or, for ULEE (SED), over K memory-reset single episodes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ulee_core.config import ULEEConfig


class FullState(struct.PyTreeNode):
    """A full environment state as the curriculum stores it: grid and agent position (orientation and pocket
    are never part of a goal)."""

    grid: jax.Array  # (..., H, W, 2) uint8 (tile, colour)
    pos: jax.Array  # (..., 2) int32 (row, col)


def subsample_candidates(grid: jax.Array, pos: jax.Array, every: int) -> FullState:
    """Candidate goal states from a goal-search trajectory.

    grid: (T, B, H, W, 2) pre-action states s_t; pos: (T, B, 2). Keeps t = 0, n, 2n, ... (35 of 512 for n = 15).
    Returns FullState with leading (B, C)."""
    return FullState(grid=jnp.swapaxes(grid[::every], 0, 1), pos=jnp.swapaxes(pos[::every], 0, 1))


def valid_candidates(cfg: ULEEConfig, d_hat: jax.Array) -> jax.Array:
    """LB <= d <= UB, both inclusive, elementwise (d_hat (B, C) of candidates, or d_tilde (B,) of goals)."""
    return (d_hat >= cfg.lower_bound) & (d_hat <= cfg.upper_bound)


def learning_progress_weights(cfg: ULEEConfig, lp: jax.Array) -> jax.Array:
    """Sampling probabilities of learning-progress sampling: (lp + floor) normalised per environment.
    lp: (B, C) scores |d_hat_tau - d_hat_snapshot| -> (B, C)."""
    w = lp + cfg.lp_floor
    return w / w.sum(axis=1, keepdims=True)


def sample_goals(cfg: ULEEConfig, d_hat: jax.Array, key: jax.Array, lp: jax.Array | None = None) -> jax.Array:
    """Index of the chosen candidate per environment. d_hat: (B, C) predicted difficulties; lp: (B, C)
    learning-progress scores (sampling "learning_progress" only) -> (B,) int32."""
    B, C = d_hat.shape
    if cfg.sampling == "learning_progress":
        if lp is None:
            raise ValueError("learning_progress sampling needs the candidates' learning-progress scores (lp)")
        logits = jnp.log(learning_progress_weights(cfg, lp))
    elif cfg.sampling == "uniform":
        logits = jnp.zeros_like(d_hat)
    elif cfg.sampling == "bounded":
        valid = valid_candidates(cfg, d_hat)
        # no valid candidate: uniform over all of them (Algorithm 1)
        valid = jnp.where(valid.any(axis=1, keepdims=True), valid, True)
        logits = jnp.where(valid, 0.0, -jnp.inf)
    elif cfg.sampling == "gaussian":
        target = cfg.gaussian_mean + cfg.gaussian_std * jax.random.normal(key, (B, 1))
        return jnp.argmin(jnp.abs(d_hat - target), axis=1).astype(jnp.int32)
    else:  # gaussian_weights: categorical with weights exp(-(d - mean)^2 / (2 std^2))
        logits = -((d_hat - cfg.gaussian_mean) ** 2) / (2 * cfg.gaussian_std**2)
    return jax.random.categorical(key, logits, axis=1).astype(jnp.int32)


def take(states: FullState, idx: jax.Array) -> FullState:
    """states with leading (B, C), idx (B,) -> FullState with leading (B,)."""
    return jax.tree.map(lambda x: jnp.take_along_axis(x, idx.reshape(-1, *([1] * (x.ndim - 1))), axis=1)[:, 0], states)


# ------------------------------------------------------------------------------------------------------------
# Empirical difficulty
# ------------------------------------------------------------------------------------------------------------


class SuccessRing(struct.PyTreeNode):
    """Outcomes of the last K completed episodes of each environment's lifetime."""

    outcomes: jax.Array  # (B, K) float32: 1.0 success, 0.0 failure
    ptr: jax.Array  # (B,) int32: next slot to write
    count: jax.Array  # (B,) int32: completed episodes so far


def empty_ring(num_envs: int, k: int) -> SuccessRing:
    return SuccessRing(
        outcomes=jnp.zeros((num_envs, k), jnp.float32),
        ptr=jnp.zeros(num_envs, jnp.int32),
        count=jnp.zeros(num_envs, jnp.int32),
    )


def record_episodes(ring: SuccessRing, done: jax.Array, success: jax.Array) -> SuccessRing:
    """Fold a window of steps into the ring. done, success: (T, B) bool; an outcome is recorded at every step
    that ends an episode (success or truncation)."""
    K = ring.outcomes.shape[1]
    rows = jnp.arange(ring.outcomes.shape[0])

    def step(r: SuccessRing, x):
        d, s = x
        written = r.outcomes.at[rows, r.ptr].set(s.astype(jnp.float32))
        return SuccessRing(
            outcomes=jnp.where(d[:, None], written, r.outcomes),
            ptr=jnp.where(d, (r.ptr + 1) % K, r.ptr),
            count=r.count + d.astype(jnp.int32),
        ), None

    return jax.lax.scan(step, ring, (done, success))[0]


def ring_difficulty(ring: SuccessRing) -> jax.Array:
    """d_tilde = 1 - success rate over the (up to K) recorded episodes; 1 when none completed. (B,)"""
    filled = jnp.minimum(ring.count, ring.outcomes.shape[1])
    slots = jnp.arange(ring.outcomes.shape[1])[None, :] < filled[:, None]
    rate = (ring.outcomes * slots).sum(1) / jnp.maximum(filled, 1)
    return 1.0 - rate


def first_episode_success(done: jax.Array, success: jax.Array) -> jax.Array:
    """Did the first episode of a rollout succeed? done, success: (T, B) bool from a fresh start -> (B,) bool."""
    before = jnp.cumsum(done, axis=0) - done  # episodes completed before each step
    return jnp.any(success & (before == 0), axis=0)


def nontrivial(goals: jax.Array, start_goals: jax.Array) -> jax.Array:
    """Goals the agent must change something to meet: f(s_g) != f(s0). (..., goal_dim) x2 -> (...) bool."""
    return jnp.any(goals != start_goals, axis=-1)


def nontrivial_goal_stats(goals: jax.Array, start_goals: jax.Array, d_tilde: jax.Array, in_bounds: jax.Array) -> dict:
    """Outcomes on goals the agent must change something to meet: f(s_g) != f(s0). The others are met by
    almost any first step, and their one-step episodes dominate the pooled lifetime success rate.

    goals, start_goals: (B, goal_dim) f(s_g) and f(s0); d_tilde: (B,); in_bounds: (B,) bool, LB <= d_tilde <= UB.
    Returns the share of non-trivial goals, the post-adaptation success 1 - d_tilde averaged over them and their
    share with d_tilde in bounds (0 where there are none)."""
    changed = nontrivial(goals, start_goals)
    n = jnp.maximum(changed.sum(), 1)
    return dict(
        frac_nontrivial_goals=changed.mean(),
        nontrivial_success=jnp.sum((1.0 - d_tilde) * changed) / n,
        nontrivial_frac_in_bounds=jnp.sum(in_bounds * changed) / n,
    )

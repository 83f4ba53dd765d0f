"""The episode runner: fresh lifetimes of E sequential episodes for any policy (or the random policy), through
the one rollout mechanism (rollout.collect), plus the skill schedules of skill-conditioned policies. Every
evaluation protocol and every host-side preparation step (DIAYN's skill choice before fine-tuning) runs
episodes through `run_lifetimes`.

Rollouts are vmapped over environments, in chunks of `env_chunk` environments and `step_chunk` steps (one
jitted function per (policy, environment, sizes), shared by every chunk and call), until every environment has
completed its episodes. Given a mesh of several devices (`sharding.env_mesh`), each chunk's environments are
split over them: the per-environment inputs are placed split along the mesh's env axis, the policy's
variables replicated, and XLA's partitioner splits the whole step chunk (environments never interact, so no
collective is needed). Random draws do not depend on the split, so N devices run the same episodes as one.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
from collections.abc import Callable
from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ulee_core import envs as envs_lib
from ulee_core import progress as progress_lib
from ulee_core import rollout, sharding
from ulee_core.config import NetworkConfig

# ---- the one evaluation rollout -------------------------------------------------------------------------------


class EpisodeStarts(struct.PyTreeNode):
    """The full state each episode started from (recorded on request: tests and inspection)."""

    grid: jax.Array  # (B, E, H, W, 2) uint8
    pos: jax.Array  # (B, E, 2) int32 agent position
    direction: jax.Array  # (B, E) int32 agent direction


class EpisodeLog(struct.PyTreeNode):
    """Per-environment outcomes of the first E episodes of a lifetime."""

    returns: jax.Array  # (B, E) float32
    success: jax.Array  # (B, E) bool
    lengths: jax.Array  # (B, E) int32
    count: jax.Array  # (B,) int32 completed episodes
    starts: EpisodeStarts | None = None


def empty_log(num_envs: int, episodes: int, grid_shape: tuple[int, int] | None = None) -> EpisodeLog:
    """grid_shape (H, W): also record each episode's initial state."""
    starts = None
    if grid_shape is not None:
        starts = EpisodeStarts(
            grid=jnp.zeros((num_envs, episodes, *grid_shape, 2), jnp.uint8),
            pos=jnp.zeros((num_envs, episodes, 2), jnp.int32),
            direction=jnp.zeros((num_envs, episodes), jnp.int32),
        )
    return EpisodeLog(
        returns=jnp.zeros((num_envs, episodes)),
        success=jnp.zeros((num_envs, episodes), bool),
        lengths=jnp.zeros((num_envs, episodes), jnp.int32),
        count=jnp.zeros(num_envs, jnp.int32),
        starts=starts,
    )


def fold_episodes(
    log: EpisodeLog, reward: jax.Array, done: jax.Array, tr: rollout.Transition | None = None
) -> EpisodeLog:
    """Add a window of steps (reward, done: (T, B)) to the log; steps after the E-th episode are ignored.
    tr: the window's transitions with recorded states, when the log records episode starts."""
    E = log.returns.shape[1]
    rows = jnp.arange(log.returns.shape[0])
    states = (tr.grid, tr.agent_pos, tr.agent_dir) if log.starts is not None else None

    def step(lg: EpisodeLog, x):
        r, d, st = x
        live = lg.count < E
        i = jnp.minimum(lg.count, E - 1)
        starts = lg.starts
        if starts is not None:  # an episode's first step: nothing logged in its slot yet
            first = live & (lg.lengths[rows, i] == 0)
            put = lambda a, v: a.at[rows, i].set(jnp.where(first.reshape((-1,) + (1,) * (v.ndim - 1)), v, a[rows, i]))
            starts = EpisodeStarts(
                grid=put(starts.grid, st[0]),
                pos=put(starts.pos, st[1]),
                direction=put(starts.direction, st[2].astype(jnp.int32)),
            )
        return EpisodeLog(
            returns=lg.returns.at[rows, i].add(jnp.where(live, r, 0.0)),
            success=lg.success.at[rows, i].max(live & (r > 0)),
            lengths=lg.lengths.at[rows, i].add(live.astype(jnp.int32)),
            count=lg.count + (live & d).astype(jnp.int32),
            starts=starts,
        ), None

    return jax.lax.scan(step, log, (reward, done, states))[0]


def compiled_programs() -> int:
    """How many evaluation step programs this process holds (one per policy, environment and sizes)."""
    return _advance_fn.cache_info().currsize


def clear_compiled() -> None:
    """Drop the compiled evaluation programs (their memory maps go with them)."""
    _advance_fn.cache_clear()
    _reset_fn.cache_clear()


@functools.cache
def _advance_fn(
    policy: rollout.Policy | None, env: envs_lib.LifetimeEnv, steps: int, with_skills: bool, record_starts: bool = False
):
    """A jitted step_chunk of evaluation, one per (policy, env, sizes): shared by all env chunks and calls."""

    def advance(variables, rulesets, env_state, agent, log, key, schedule, goals):
        extras = rollout.Extras(
            goals=goals,
            skill_schedule=schedule if with_skills else None,
            record_states=record_starts,
            record_memory=False,
        )
        env_state, agent, tr = rollout.collect(
            rollout.Actor(policy, variables), env, rulesets, env_state, agent, key, steps, extras
        )
        return env_state, agent, fold_episodes(log, tr.reward, tr.done, tr)

    return jax.jit(advance)


@functools.cache
def _reset_fn(env: envs_lib.LifetimeEnv, batched_rulesets: bool, episode: int = 0):
    return jax.jit(jax.vmap(lambda rs, k: env.reset(rs, k, episode), in_axes=(0 if batched_rulesets else None, 0)))


@dataclasses.dataclass(frozen=True)
class Lifetimes:
    """What `run_lifetimes` runs: `num_envs` lifetimes of `episodes` episodes each in `env`."""

    env: envs_lib.LifetimeEnv
    """The lifetime environment (its reward mode, horizon and s0 rule)."""
    rulesets: object
    """Batched (num_envs, ...) xminigrid RuleSet, or None for a MiniGrid environment (one layout)."""
    num_envs: int
    """Lifetimes run side by side."""
    episodes: int
    """Episodes of each lifetime."""
    skills: np.ndarray | None = None
    """(num_envs, episodes) the skill of each episode (a skill-conditioned policy); None: no skills."""
    reset_keys: jax.Array | None = None
    """(num_envs,) s0 keys (the fixed tasks' own, or shared by two phases of one lifetime); None: from the key."""
    initial: envs_lib.EnvState | None = None
    """Batched (num_envs, ...) states to start from instead of s0."""
    goals: jax.Array | None = None
    """(num_envs, goal_dim) goals of a self_goal environment (ULEE's intrinsic-success probe)."""
    first_episode: int = 0
    """The lifetime's episode the run starts at (a later phase; only per-episode s0 environments start
    elsewhere than s0)."""
    record_starts: bool = False
    """Also record each episode's initial state (`EpisodeLog.starts`)."""

    def __post_init__(self):
        for name in ("num_envs", "episodes"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"Lifetimes.{name}={getattr(self, name)!r}; allowed values: an int >= 1")
        if self.first_episode < 0:
            raise ValueError(f"Lifetimes.first_episode={self.first_episode!r}; allowed values: >= 0")
        if self.skills is not None and tuple(np.shape(self.skills)) != (self.num_envs, self.episodes):
            raise ValueError(
                f"Lifetimes.skills has shape {tuple(np.shape(self.skills))}; allowed: (num_envs, episodes) = "
                f"{(self.num_envs, self.episodes)}"
            )
        for name in ("reset_keys", "goals"):
            value = getattr(self, name)
            if value is not None and int(value.shape[0]) != self.num_envs:
                raise ValueError(f"Lifetimes.{name} has {value.shape[0]} rows; allowed: num_envs={self.num_envs}")


@dataclasses.dataclass(frozen=True)
class Chunking:
    """How `run_lifetimes` runs them: chunk sizes, devices and the progress bar (the episodes do not depend on
    any of these)."""

    env_chunk: int = 2048
    """Environments per jitted chunk (memory)."""
    step_chunk: int = 256
    """Steps per jitted call (a chunk stops early once its episodes are done)."""
    mesh: jax.sharding.Mesh | None = None
    """Split each chunk's environments over the mesh's devices."""
    progress: bool = False
    """A progress bar over episodes."""
    desc: str = "evaluating"
    """The progress bar's label."""

    def __post_init__(self):
        for name in ("env_chunk", "step_chunk"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"Chunking.{name}={getattr(self, name)!r}; allowed values: an int >= 1")


def run_lifetimes(
    policy: rollout.Policy | None, variables, what: Lifetimes, key: jax.Array, how: Chunking | None = None
) -> EpisodeLog:
    """`what.num_envs` fresh lifetimes of `what.episodes` episodes each; policy=None acts uniformly at random.
    s0 comes from `what.reset_keys` when given, else from `key`; `what.initial` starts from given states
    instead. Returns an EpisodeLog of numpy arrays (returns/success/lengths (num_envs, episodes)); with
    record_starts its `starts` hold each episode's initial state. how: default Chunking()."""
    how = how if how is not None else Chunking()
    env, rulesets, num_envs, episodes = what.env, what.rulesets, what.num_envs, what.episodes
    skills, initial, goals, record_starts = what.skills, what.initial, what.goals, what.record_starts
    env_chunk, step_chunk, mesh = how.env_chunk, how.step_chunk, how.mesh
    shards = _check_chunks(num_envs, env_chunk, mesh)
    split = (lambda tree: tree) if shards == 1 else functools.partial(_split_envs, mesh)
    if shards > 1 and variables is not None:  # a checkpoint's variables sit on one device: copy them to every one
        variables = sharding.put(variables, jax.tree.map(lambda _: sharding.replicated(mesh), variables))
    max_steps = episodes * env.max_steps  # every episode ends by max_steps
    reset = _reset_fn(env, rulesets is not None, what.first_episode)  # fresh, per-episode or later-phase s0
    grid_shape = (int(env.params.height), int(env.params.width)) if record_starts else None
    bar = _bar(num_envs * episodes, how.progress, how.desc)
    keys = jax.random.split(key, num_envs + 1)  # one s0 key per environment (or the tasks' own), one for acting
    keys = keys if what.reset_keys is None else jnp.concatenate([what.reset_keys, keys[-1:]])
    logs = []
    for start in range(0, num_envs, env_chunk):
        n = min(env_chunk, num_envs - start)
        sl = slice(start, start + n)
        rs = None if rulesets is None else jax.tree.map(lambda x: x[sl], rulesets)
        env_state = reset(rs, keys[sl]) if initial is None else jax.tree.map(lambda x: x[sl], initial)
        sched = None if skills is None else jnp.asarray(skills[sl], jnp.int32)
        agent = _start_agent(policy, n, sched, mesh if shards > 1 else None)
        log = empty_log(n, episodes, grid_shape)
        sched_in = sched if sched is not None else jnp.zeros((n, 1), jnp.int32)
        goals_in = None if goals is None else goals[sl]
        rs, env_state, log, sched_in, goals_in = split((rs, env_state, log, sched_in, goals_in))
        fn = _advance_fn(policy, env, min(step_chunk, max_steps), sched is not None, record_starts)
        k = jax.random.fold_in(keys[-1], start)
        step = lambda env_state, agent, log, sub: fn(variables, rs, env_state, agent, log, sub, sched_in, goals_in)
        log = _until_done(step, (env_state, agent, log), k, max_steps, min(step_chunk, max_steps), episodes, bar)
        logs.append(jax.device_get(log))
    if bar is not None:
        bar.close()
    return jax.tree.map(lambda *xs: np.concatenate(xs), *logs)


def _start_agent(policy: rollout.Policy | None, n: int, sched, mesh):
    """A fresh agent for n environments (random without a network), on its first episode's skill (DIAYN), its
    per-environment arrays split over the mesh when there is one."""
    agent = rollout.init_agent(policy.net, n) if policy is not None else random_agent(n)
    if sched is not None:
        agent = agent.replace(skill=sched[:, 0])
    if mesh is not None:  # the agent's K/V slot times and lifetime step are shared by all environments
        agent = sharding.put(
            agent, agent.map_env(lambda _: sharding.env_sharded(mesh), lambda _: sharding.replicated(mesh))
        )
    return agent


def _check_chunks(num_envs: int, env_chunk: int, mesh) -> int:
    """The devices each chunk of environments splits over; refuses chunk sizes they do not divide."""
    shards = 1 if mesh is None else int(mesh.devices.size)
    sizes = sorted({min(env_chunk, num_envs - s) for s in range(0, num_envs, env_chunk)})
    if any(n % shards for n in sizes):
        raise ValueError(
            f"runs={num_envs} in chunks of env_chunk={env_chunk} (sizes {sizes}) do not split evenly over "
            f"devices={shards}; use a number of runs (and env_chunk) divisible by {shards}"
        )
    return shards


def _until_done(step, carry, key, max_steps: int, chunk: int, episodes: int, bar) -> EpisodeLog:
    """Advance one chunk of environments `chunk` steps at a time until each finished `episodes` episodes (or
    max_steps passed); returns its log. step(env_state, agent, log, key) -> (env_state, agent, log)."""
    env_state, agent, log = carry
    n = log.count.shape[0]
    done_before, t = 0, 0
    while t < max_steps:
        key, sub = jax.random.split(key)
        env_state, agent, log = step(env_state, agent, log, sub)
        t += chunk
        finished = int(jnp.minimum(log.count, episodes).sum())
        if bar is not None:
            bar.update(finished - done_before)
        done_before = finished
        if finished == n * episodes:
            break
    return log


def _split_envs(mesh: jax.sharding.Mesh, tree):
    """Per-environment arrays (env axis first) placed split over the mesh's env axis."""
    return sharding.put(tree, jax.tree.map(lambda _: sharding.env_sharded(mesh), tree))


def concat_episodes(first: EpisodeLog, then: EpisodeLog) -> EpisodeLog:
    """Two phases of the same lifetimes (DIAYN's skill episodes, then its best-skill episodes): (B, E1 + E2)."""
    cat = lambda a, b: np.concatenate([a, b], axis=1)
    starts = None if first.starts is None else jax.tree.map(cat, first.starts, then.starts)
    return EpisodeLog(
        returns=cat(first.returns, then.returns),
        success=cat(first.success, then.success),
        lengths=cat(first.lengths, then.lengths),
        count=first.count + then.count,
        starts=starts,
    )


def random_agent(n: int) -> rollout.AgentState:
    # the random policy has no network: a minimal memory that collect carries untouched
    return rollout.init_agent(NetworkConfig(hidden=4, num_heads=1, memory_len=1, num_layers=1), n)


# ---- skill schedules: how a skill-conditioned policy is evaluated -------------------------------------------------

PhaseRun = Callable[..., EpisodeLog]
"""run(key, episodes, skills=None, first_episode=0) -> EpisodeLog: one phase of the lifetimes being evaluated, the
policy, environments and s0 keys fixed by the caller (evaluate.run_episodes); skills: (runs, episodes)."""


class SkillSchedule(Protocol):
    """Which skill a skill-conditioned policy uses in each evaluation episode: the method's `skill_schedule`
    hook returns one (ulee_core.registry's interface); policies without skills have none."""

    num_skills: int
    """Skills the policy is conditioned on."""

    def lifetimes(self, run: PhaseRun, key: jax.Array, skill_key: jax.Array, runs: int, episodes: int) -> EpisodeLog:
        """The protocol's `runs` lifetimes of `episodes` episodes, run in phases through `run`; key: the acting
        key of the first phase, skill_key: the schedule's own draws."""
        ...

    def one_lifetime(self, skill_key: jax.Array, env_index: int, episodes: int) -> np.ndarray:
        """(1, episodes) the skills of one inspected lifetime in the protocol's env_index-th environment."""
        ...


@dataclasses.dataclass(frozen=True)
class FixedSkills:
    """Each fixed task keeps one skill for every episode: a policy fine-tuned from a skill-conditioned one
    (its skill per task chosen before fine-tuning)."""

    num_skills: int
    """Skills the policy is conditioned on."""
    per_task: np.ndarray
    """(tasks,) int: the skill of each fixed task."""

    def lifetimes(self, run: PhaseRun, key: jax.Array, skill_key: jax.Array, runs: int, episodes: int) -> EpisodeLog:
        if len(self.per_task) != runs:
            raise ValueError(
                f"the checkpoint fine-tuned {len(self.per_task)} tasks; evaluate it with --runs {len(self.per_task)}"
            )
        return run(key, episodes, skills=np.repeat(self.per_task[:, None], episodes, 1))

    def one_lifetime(self, skill_key: jax.Array, env_index: int, episodes: int) -> np.ndarray:
        return np.full((1, episodes), int(self.per_task[env_index]), np.int32)


def exploration_skills(key: jax.Array, num_envs: int, num_skills: int, episodes_per_skill: int = 2) -> np.ndarray:
    """(num_envs, num_skills * episodes_per_skill): passes of independent random permutations, so each skill
    is used once before any skill repeats (the paper; the authors' code runs 0, 0, 1, 1, ... in order)."""
    keys = jax.random.split(key, num_envs * episodes_per_skill)
    perms = jax.vmap(lambda k: jax.random.permutation(k, num_skills))(keys)
    return np.asarray(perms).reshape(num_envs, episodes_per_skill * num_skills)


def best_skill(skills: np.ndarray, returns: np.ndarray, num_skills: int) -> np.ndarray:
    """Per environment, the skill with the highest mean return over its episodes (ties: lowest id).
    skills, returns: (N, E) -> (N,)."""
    one_hot = skills[..., None] == np.arange(num_skills)  # (N, E, S)
    total = (returns[..., None] * one_hot).sum(1)
    count = one_hot.sum(1)
    mean = np.where(count > 0, total / np.maximum(count, 1), -np.inf)
    return np.argmax(mean, axis=1)  # argmax returns the first maximum: the lowest id


def _bar(total, enabled, desc):
    if not enabled:
        return None
    return progress_lib.bar(total=total, unit="episode", desc=desc, file=sys.stderr)

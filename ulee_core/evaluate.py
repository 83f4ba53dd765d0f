"""Evaluation protocols of the paper (§4.3, Appendix "Experimental Procedures"), as functions of a policy, a
benchmark, a seed and a size, plus the command line.

Every protocol runs fresh lifetimes: n environments, each for E sequential episodes, memory starting empty;
actions are sampled. On the XLand benchmarks s0 is fixed for the whole lifetime; MiniGrid uses XLand-MiniGrid's
default configuration, a fresh s0 at every episode (`minigrid_s0`, recorded in the results metadata). Rollouts go through rollout.collect, vmapped over environments, in
chunks of `env_chunk` environments and `step_chunk` steps (a jitted function shared by all chunks), until every
environment has completed E episodes. The result is a per-(environment, episode) table in the results schema.

| protocol      | paper         | environments                         | episodes | summary              |
|---------------|---------------|--------------------------------------|----------|----------------------|
| exploration   | Fig. 2        | 16,384 fresh mu_eval                 | 20       | reached by episode j |
| adaptation    | Fig. 3a/b     | 16,384 fresh mu_eval                 | 30       | mean of last 10      |
| pretrain      | Fig. 3c       | 1,024 fresh mu_eval                  | 25       | mean of last 5       |
| finetune      | Fig. 4        | the seed's fixed set of 2,048 tasks  | 30       | mean of last 10      |
| meta_finetune | Fig. 5        | 1,024 fresh mu_eval                  | 25       | mean of last 5       |
| minigrid      | Table         | 2,048 runs of each MiniGrid env      | 30       | mean of last 10      |

DIAYN (skill-conditioned policies): exploration runs 2 episodes per skill, the skills in a random order with
each used once before any repeat; adaptation runs those 20 episodes, then 10 with the best skill (highest mean
return in its episodes, ties to the lowest id). Both phases are one lifetime: the best-skill phase starts from
the same s0 (XLand) or continues the same per-episode s0 sequence (MiniGrid).

Evaluation environments come from a key derived from the training seed and the protocol, so for one seed every
method sees the same environments (paired comparisons) and different seeds see independent ones; the curve
protocols (Fig. 3c, Fig. 5) also fold in the checkpoint's training steps: a fresh set at every evaluation point,
the same set for every method at that point. mu_eval is that of the evaluated run's own split seed.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ulee_core import benchmarks, envs as envs_lib, results, rollout

EVAL_SEED_OFFSET = 10_000  # evaluation keys: key(EVAL_SEED_OFFSET + seed), folded with the protocol


@dataclasses.dataclass(frozen=True)
class ProtocolSpec:
    """Sizes of a protocol in the paper preset."""

    episodes: int
    """Sequential episodes per lifetime."""
    runs: int
    """Environments (lifetimes)."""
    last_k: int
    """Episodes averaged for the protocol's summary number."""
    source: str
    """"mu_eval" (fresh environments), "fixed" (the seed's fine-tuning task set) or "minigrid"."""
    curve: bool = False
    """Evaluated at many checkpoints of a run, each on a fresh set of environments (paper: "at each evaluation
    point, we sample a fresh set")."""


PROTOCOLS: dict[str, ProtocolSpec] = {
    "exploration": ProtocolSpec(20, 16_384, 20, "mu_eval"),
    "adaptation": ProtocolSpec(30, 16_384, 10, "mu_eval"),
    "pretrain": ProtocolSpec(25, 1_024, 5, "mu_eval", curve=True),
    "finetune": ProtocolSpec(30, 2_048, 10, "fixed"),
    "meta_finetune": ProtocolSpec(25, 1_024, 5, "mu_eval", curve=True),
    "minigrid": ProtocolSpec(30, 2_048, 10, "minigrid"),
}
if set(PROTOCOLS) != set(results.PROTOCOLS):  # one list of protocols for runs and results
    raise RuntimeError("evaluate.PROTOCOLS and results.PROTOCOLS disagree")


def protocol_spec(name: str) -> ProtocolSpec:
    if name not in PROTOCOLS:
        raise ValueError(f"unknown protocol {name!r}; allowed values: {list(PROTOCOLS)}")
    return PROTOCOLS[name]


def eval_key(seed: int, protocol: str, train_steps: int = 0) -> jax.Array:
    """The evaluation key of a (training seed, protocol): independent of the method. Curve protocols fold in
    the evaluated checkpoint's training steps (a fresh environment set per evaluation point); the others
    ignore train_steps, so a run's final checkpoint and the random policy see the same environments."""
    key = jax.random.fold_in(jax.random.key(EVAL_SEED_OFFSET + seed), list(PROTOCOLS).index(protocol))
    if protocol_spec(protocol).curve:
        # fold_in takes 32 bits: fold the step count in two halves (paper budgets exceed 2^32)
        key = jax.random.fold_in(jax.random.fold_in(key, int(train_steps) >> 32), int(train_steps) & 0xFFFFFFFF)
    return key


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
        starts = EpisodeStarts(grid=jnp.zeros((num_envs, episodes, *grid_shape, 2), jnp.uint8),
                               pos=jnp.zeros((num_envs, episodes, 2), jnp.int32),
                               direction=jnp.zeros((num_envs, episodes), jnp.int32))
    return EpisodeLog(returns=jnp.zeros((num_envs, episodes)), success=jnp.zeros((num_envs, episodes), bool),
                      lengths=jnp.zeros((num_envs, episodes), jnp.int32), count=jnp.zeros(num_envs, jnp.int32),
                      starts=starts)


def fold_episodes(log: EpisodeLog, reward: jax.Array, done: jax.Array, tr: rollout.Transition | None = None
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
            put = lambda a, v: a.at[rows, i].set(jnp.where(first.reshape((-1,) + (1,) * (v.ndim - 1)), v,
                                                           a[rows, i]))
            starts = EpisodeStarts(grid=put(starts.grid, st[0]), pos=put(starts.pos, st[1]),
                                   direction=put(starts.direction, st[2].astype(jnp.int32)))
        return EpisodeLog(
            returns=lg.returns.at[rows, i].add(jnp.where(live, r, 0.0)),
            success=lg.success.at[rows, i].max(live & (r > 0)),
            lengths=lg.lengths.at[rows, i].add(live.astype(jnp.int32)),
            count=lg.count + (live & d).astype(jnp.int32),
            starts=starts,
        ), None

    return jax.lax.scan(step, log, (reward, done, states))[0]


@functools.lru_cache(maxsize=None)
def _advance_fn(policy: rollout.Policy | None, env: envs_lib.LifetimeEnv, steps: int, with_skills: bool,
                record_starts: bool = False):
    """A jitted step_chunk of evaluation, one per (policy, env, sizes): shared by all env chunks and calls."""

    def advance(variables, rulesets, env_state, agent, log, key, schedule, goals):
        env_state, agent, tr = rollout.collect(policy, variables, env, rulesets, env_state, agent, key, steps,
                                               goals=goals, record_memory=False, record_states=record_starts,
                                               skill_schedule=schedule if with_skills else None)
        return env_state, agent, fold_episodes(log, tr.reward, tr.done, tr)

    return jax.jit(advance)


@functools.lru_cache(maxsize=None)
def _reset_fn(env: envs_lib.LifetimeEnv, batched_rulesets: bool, episode: int = 0):
    return jax.jit(jax.vmap(lambda rs, k: env.reset(rs, k, episode), in_axes=(0 if batched_rulesets else None, 0)))


def run_lifetimes(policy: rollout.Policy | None, variables, env: envs_lib.LifetimeEnv, rulesets, key: jax.Array,
                  num_envs: int, episodes: int, skills: np.ndarray | None = None, env_chunk: int = 2048,
                  step_chunk: int = 256, progress: bool = False, desc: str = "evaluating", reset_keys=None,
                  initial: envs_lib.EnvState | None = None, goals=None, first_episode: int = 0,
                  record_starts: bool = False) -> dict[str, np.ndarray]:
    """num_envs fresh lifetimes of `episodes` episodes each.

    policy=None acts uniformly at random. rulesets: batched (num_envs, ...) xminigrid RuleSet, or None for a
    MiniGrid environment (one layout). skills: (num_envs, episodes) skill of each episode (DIAYN). s0 comes
    from `reset_keys` (num_envs,) when given (the fixed tasks' own keys), else from `key`; `initial` (batched
    EnvState) starts from given states instead. first_episode: the lifetime's episode the run starts at (a
    later phase of a lifetime; only per-episode s0 environments start elsewhere than s0). goals:
    (num_envs, goal_dim) for a self_goal environment (ULEE's intrinsic-success probe).
    Returns numpy arrays returns/success/lengths of shape (num_envs, episodes); with record_starts also each
    episode's initial state: start_grid (num_envs, episodes, H, W, 2), start_pos (.., 2), start_dir."""
    names = ("returns", "success", "lengths") + (("start_grid", "start_pos", "start_dir") if record_starts else ())
    out = {k: [] for k in names}
    net = policy.net if policy is not None else None
    max_steps = episodes * env.max_steps  # every episode ends by max_steps
    reset = _reset_fn(env, rulesets is not None, first_episode)
    grid_shape = (int(env.params.height), int(env.params.width)) if record_starts else None
    bar = _bar(num_envs * episodes, progress, desc)
    keys = jax.random.split(key, num_envs + 1)
    if reset_keys is not None:
        keys = jnp.concatenate([reset_keys, keys[-1:]])
    for start in range(0, num_envs, env_chunk):
        n = min(env_chunk, num_envs - start)
        sl = slice(start, start + n)
        rs = None if rulesets is None else jax.tree.map(lambda x: x[sl], rulesets)
        env_state = reset(rs, keys[sl]) if initial is None else jax.tree.map(lambda x: x[sl], initial)
        agent = rollout.init_agent(net, n) if net is not None else _random_agent(n)
        sched = None if skills is None else jnp.asarray(skills[sl], jnp.int32)
        if sched is not None:
            agent = agent.replace(skill=sched[:, 0])
        log = empty_log(n, episodes, grid_shape)
        fn = _advance_fn(policy, env, min(step_chunk, max_steps), sched is not None, record_starts)
        k = jax.random.fold_in(keys[-1], start)
        done_before, t = 0, 0
        while t < max_steps:
            k, sub = jax.random.split(k)
            env_state, agent, log = fn(variables, rs, env_state, agent, log, sub,
                                       sched if sched is not None else jnp.zeros((n, 1), jnp.int32),
                                       None if goals is None else goals[sl])
            t += min(step_chunk, max_steps)
            finished = int(jnp.minimum(log.count, episodes).sum())
            if bar is not None:
                bar.update(finished - done_before)
            done_before = finished
            if finished == n * episodes:
                break
        for name in ("returns", "success", "lengths"):
            out[name].append(np.asarray(getattr(log, name)))
        if record_starts:
            for name, arr in (("start_grid", log.starts.grid), ("start_pos", log.starts.pos),
                              ("start_dir", log.starts.direction)):
                out[name].append(np.asarray(arr))
    if bar is not None:
        bar.close()
    return {k: np.concatenate(v) for k, v in out.items()}


def self_goal_success(policy: rollout.Policy | None, variables, cfg, envs, goals: jax.Array, key: jax.Array,
                      episodes: int = 5) -> np.ndarray:
    """Intrinsic success of a frozen policy (no updates) under given goals: fresh lifetimes of `episodes`
    self_goal episodes from each environment's own s0 (ULEE's probe tasks, `ulee.probe_tasks`).
    cfg: the run's TrainConfig (episode length, goal mapping); envs: ulee.EnvBatch (B,); goals: (B, goal_dim).
    Returns success (B, episodes) bool."""
    from ulee_core import trainers

    n = int(goals.shape[0])
    out = run_lifetimes(policy, variables, trainers.env_of(cfg, "self_goal"), envs.rulesets, key, n, episodes,
                        reset_keys=envs.reset_keys, goals=goals)
    return out["success"]


def _random_agent(n: int) -> rollout.AgentState:
    # the random policy has no network: a minimal memory that collect carries untouched
    from ulee_core.networks import NetworkConfig

    return rollout.init_agent(NetworkConfig(hidden=4, num_heads=1, memory_len=1, num_layers=1), n)


# ---- DIAYN skill schedules --------------------------------------------------------------------------------------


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


# ---- protocols ---------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Evaluated:
    """A policy to evaluate: network + variables (None for random) and its identity in the results."""

    policy: rollout.Policy | None
    variables: object
    ident: dict
    num_skills: int = 0
    """> 0 for DIAYN: skill-conditioned evaluation."""
    fixed_skills: np.ndarray | None = None
    """(tasks,) the skill a fine-tuned DIAYN policy uses on each fixed task."""
    episode_steps: int = 256
    """XLand episode horizon of the run (256 in the paper; tiny runs use 16)."""
    num_rulesets: int = 1_000_000
    """Size of the benchmark the run's split came from."""
    split_seed: int = -1
    """Seed of the run's mu_train/mu_eval split; -1 means seed + 100 (TrainConfig.split_seed's default)."""

    @property
    def resolved_split_seed(self) -> int:
        return self.ident["seed"] + 100 if self.split_seed < 0 else self.split_seed


def random_policy(seed: int, preset: str = "cpu", split_seed: int = -1) -> Evaluated:
    """The uniform random policy, evaluated in the environments of `preset` (tiny: 16-step episodes, 4k
    rulesets; otherwise the paper's 256 and 1M) and split so that it pairs with the trained runs of that
    preset and seed."""
    from ulee_core import config

    sized = config.preset("rl2", preset, seed=seed, split_seed=split_seed)
    return Evaluated(None, None, dict(method="random", ablation="", benchmark="", goal_mapping="", seed=seed,
                                      preset=preset, train_steps=0),
                     episode_steps=sized.episode_steps, num_rulesets=sized.num_rulesets,
                     split_seed=sized.resolved_split_seed)


PRETRAINED_METHOD = {"finetune_meta": "ulee", "finetune_diayn": "diayn"}


def from_checkpoint(run_dir, step: int | None = None) -> Evaluated:
    """The policy of a training run directory (latest checkpoint, or `step`). Fine-tuning runs are labelled
    with the pre-training method (ULEE / DIAYN; RL² initialised from ULEE is "ulee")."""
    from ulee_core import driver

    cfg, state, batch = driver.load_state(run_dir, step=step)
    method = PRETRAINED_METHOD.get(cfg.method, cfg.method)
    src = cfg
    if cfg.init_from:
        src = driver.load_config(cfg.init_from)
        method = src.method
    ident = dict(method=method, ablation=src.ulee.ablation if src.method == "ulee" else "",
                 benchmark=cfg.benchmark, goal_mapping=src.goal_mapping if src.method in ("ulee", "diayn") else "",
                 seed=cfg.seed, preset=cfg.preset, train_steps=batch * cfg.steps_per_batch)
    fixed = None
    if cfg.method == "finetune_diayn":
        fixed = np.asarray(state.carry.agent.skill)
    return Evaluated(rollout.Policy(cfg.network, cfg.memory_mode), state.policy.variables, ident,
                     num_skills=cfg.network.num_skills if cfg.network.encoder == "skill" else 0, fixed_skills=fixed,
                     episode_steps=cfg.episode_steps, num_rulesets=cfg.num_rulesets,
                     split_seed=cfg.resolved_split_seed)


def evaluation_environments(protocol: str, benchmark: str, seed: int, runs: int, num_rulesets: int = 1_000_000,
                            split_seed: int | None = None, episode_steps: int = 256, train_steps: int = 0):
    """(env, rulesets (runs, ...), reset keys (runs,) or None) of an XLand protocol: fresh mu_eval draws, or the
    seed's fixed task set with its own reset keys (the s0 the fine-tuning runs train on). split_seed: the
    evaluated run's (None: seed + 100); train_steps: the checkpoint's (curve protocols draw a set per point)."""
    from ulee_core import trainers

    mu_eval = _mu_eval(benchmark, num_rulesets, seed + 100 if split_seed is None else split_seed)
    keys = None
    if protocol_spec(protocol).source == "fixed":
        rulesets, keys = trainers.fixed_task_set(mu_eval, seed, runs)
    else:
        rulesets = envs_lib.sample_rulesets(mu_eval, jax.random.fold_in(eval_key(seed, protocol, train_steps), 1),
                                            runs)
    return _xland_env(benchmark, episode_steps), rulesets, keys


def protocol_environments(protocol: str, who: Evaluated, runs: int, benchmark: str | None = None,
                          num_rulesets: int | None = None, episode_steps: int | None = None):
    """The XLand environments `evaluate` runs `who` on: evaluation_environments with the run's own seed, split
    seed, benchmark size, horizon and (curve protocols) checkpoint steps."""
    bench = benchmark or who.ident["benchmark"]
    if not bench:
        raise ValueError(f"protocol {protocol!r} needs --benchmark (allowed values: {sorted(envs_lib.BENCHMARKS)})")
    return evaluation_environments(protocol, bench, who.ident["seed"], runs, num_rulesets or who.num_rulesets,
                                   split_seed=who.resolved_split_seed, episode_steps=episode_steps or who.episode_steps,
                                   train_steps=who.ident["train_steps"])


@functools.lru_cache(maxsize=4)
def _mu_eval(benchmark: str, num_rulesets: int, split_seed: int):
    """mu_eval of a benchmark split, loaded once per process (decompressing 1M rulesets takes seconds)."""
    spec = envs_lib.benchmark_spec(benchmark)
    bench = benchmarks.load_benchmark(spec.benchmark, num=num_rulesets, verbose=num_rulesets >= 100_000)
    return benchmarks.split(bench, split_seed)[1]


@functools.lru_cache(maxsize=None)
def _xland_env(benchmark: str, episode_steps: int) -> envs_lib.LifetimeEnv:
    return envs_lib.LifetimeEnv.xland(benchmark, "extrinsic", max_steps=episode_steps)


def evaluate(protocol: str, who: Evaluated, benchmark: str | None = None, runs: int | None = None,
             episodes: int | None = None, env_chunk: int = 2048, progress: bool = True, num_rulesets: int | None = None,
             minigrid_envs=None, minigrid_horizon: str = "default", episode_steps: int | None = None, log=print,
             minigrid_s0: str = "per_episode"):
    """Run a protocol; returns the results frame (schema of ulee_core.results), its s0 mode in
    `df.attrs["s0"]` ("fixed" on XLand; minigrid_s0 on MiniGrid). num_rulesets and episode_steps default to
    the evaluated run's own; mu_eval is the run's split."""
    num_rulesets = num_rulesets or who.num_rulesets
    episode_steps = episode_steps or who.episode_steps
    spec = protocol_spec(protocol)
    if minigrid_s0 not in envs_lib.S0_MODES:
        raise ValueError(f"minigrid_s0={minigrid_s0!r}; allowed values: {list(envs_lib.S0_MODES)}")
    runs = runs or spec.runs
    episodes = episodes or spec.episodes
    seed = who.ident["seed"]
    key = eval_key(seed, protocol, who.ident["train_steps"])
    frames = []
    if spec.source == "minigrid":
        names = list(minigrid_envs or envs_lib.MINIGRID_ENVS)
        for i, name in enumerate(names):
            env = _minigrid_env(name, minigrid_horizon, minigrid_s0)
            ep = _run(who, env, None, jax.random.fold_in(key, i), runs, episodes, env_chunk, progress, name)
            frames.append(results.frame(ep, **who.ident, protocol=protocol, eval_benchmark=name))
            k = min(spec.last_k, episodes)
            log(f"{name:22s} mean return over the last {k} of {episodes} episodes: "
                f"{results.last_k_mean(ep['returns'], k).mean():.4f}")
    else:
        bench = benchmark or who.ident["benchmark"]
        env, rulesets, reset_keys = protocol_environments(protocol, who, runs, bench, num_rulesets, episode_steps)
        ep = _run(who, env, rulesets, key, runs, episodes, env_chunk, progress, protocol, reset_keys)
        frames.append(results.frame(ep, **who.ident, protocol=protocol, eval_benchmark=bench))
        log(f"{protocol} on {bench}: mean return over the last {min(spec.last_k, episodes)} of {episodes} "
            f"episodes {results.last_k_mean(ep['returns'], min(spec.last_k, episodes)).mean():.4f}")
    import pandas as pd

    df = pd.concat(frames, ignore_index=True)
    df.attrs["s0"] = minigrid_s0 if spec.source == "minigrid" else "fixed"
    return df


def _run(who: Evaluated, env, rulesets, key, runs, episodes, env_chunk, progress, desc, reset_keys=None,
         record_starts: bool = False):
    k_roll, k_skill = jax.random.split(key)
    if reset_keys is None:  # the keys run_lifetimes would draw from k_roll; named here so both DIAYN phases share them
        reset_keys = jax.random.split(k_roll, runs + 1)[:runs]
    kw = dict(env_chunk=env_chunk, progress=progress, desc=desc, reset_keys=reset_keys, record_starts=record_starts)
    if who.fixed_skills is not None:  # a fine-tuned DIAYN policy keeps each task's selected skill
        if len(who.fixed_skills) != runs:
            raise ValueError(f"the checkpoint fine-tuned {len(who.fixed_skills)} tasks; evaluate it with --runs "
                             f"{len(who.fixed_skills)}")
        return run_lifetimes(who.policy, who.variables, env, rulesets, k_roll, runs, episodes,
                             skills=np.repeat(who.fixed_skills[:, None], episodes, 1), **kw)
    if not who.num_skills:
        return run_lifetimes(who.policy, who.variables, env, rulesets, k_roll, runs, episodes, **kw)
    # DIAYN: 2 episodes per skill in a random order, then (if more episodes are asked) the best skill
    S = who.num_skills
    explore = min(episodes, 2 * S)
    sched = exploration_skills(k_skill, runs, S)[:, :explore]
    first = run_lifetimes(who.policy, who.variables, env, rulesets, k_roll, runs, explore, skills=sched, **kw)
    if episodes == explore:
        return first
    best = best_skill(sched, first["returns"], S)
    # the best-skill phase continues the same lifetime: the same reset keys, from episode `explore` on (the same
    # s0 with fixed s0; the continuing per-episode sequence otherwise); memory is per-episode for DIAYN anyway
    rest = run_lifetimes(who.policy, who.variables, env, rulesets, jax.random.fold_in(k_roll, 1), runs,
                         episodes - explore, skills=np.repeat(best[:, None], episodes - explore, 1),
                         first_episode=explore, **kw)
    return {k: np.concatenate([first[k], rest[k]], axis=1) for k in first}


def pretraining_curve(run_dir, results_dir, runs: int | None = None, episodes: int | None = None,
                      progress: bool = False, log=print) -> list[Path]:
    """Fig. 3c for a pre-training run (ULEE or DIAYN): the "pretrain" protocol at every kept checkpoint, each
    on its own fresh mu_eval set; one results file per checkpoint. Returns the written paths."""
    from ulee_core import config, driver

    cfg = driver.load_config(run_dir)
    if cfg.method not in config.PRETRAINING_METHODS:
        raise ValueError(f"{run_dir} holds a {cfg.method!r} run; the pre-training curve is for methods "
                         f"{list(config.PRETRAINING_METHODS)}")
    written = []
    for step in driver.checkpoint_steps(run_dir):
        who = from_checkpoint(run_dir, step)
        t0 = time.perf_counter()
        df = evaluate("pretrain", who, runs=runs, episodes=episodes, progress=progress, log=log)
        written.append(save(df, results_dir, who, "pretrain", time.perf_counter() - t0,
                            dict(run_dir=str(run_dir), step=step)))
    return written


@functools.lru_cache(maxsize=None)
def _minigrid_env(name: str, horizon: str, s0: str = "per_episode") -> envs_lib.LifetimeEnv:
    return envs_lib.LifetimeEnv.minigrid(name, horizon, s0)


def _bar(total, enabled, desc):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="episode", desc=desc, file=sys.stderr)


def save(df, results_dir, who: Evaluated, protocol: str, wall_seconds: float, config: dict | None = None,
         with_step: bool | None = None):
    """Write one evaluation under results_dir with the schema's file name; returns the path.
    with_step (default: protocols evaluated along training) adds the checkpoint's steps to the name."""
    from ulee_core import driver

    i = who.ident
    if with_step is None:
        with_step = protocol in ("pretrain", "finetune", "meta_finetune")
    name = results.file_name(protocol, i["method"], i["benchmark"], i["goal_mapping"], i["seed"], i["ablation"],
                             i["train_steps"] if with_step else None)
    return results.write(df[df.protocol == protocol], Path(results_dir) / name, code_version=driver.code_version(),
                         config=config or {}, wall_seconds=wall_seconds, runs=int(df.env_index.nunique()),
                         episodes=int(df.episode.max()), s0=df.attrs.get("s0", "fixed"))


# ---- command line --------------------------------------------------------------------------------------------------


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m ulee_core.evaluate", description="Run an evaluation protocol of "
                                 "the paper and write its results parquet (docs/results-schema.md).")
    ap.add_argument("protocol", choices=list(PROTOCOLS))
    who = ap.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", help="a training run directory (its latest checkpoint)")
    who.add_argument("--policy", choices=["random"], help="evaluate the uniform random policy")
    ap.add_argument("--step", type=int, default=None, help="checkpoint batch to load (default: the latest)")
    ap.add_argument("--benchmark", default=None, help=f"XLand benchmark, one of {sorted(envs_lib.BENCHMARKS)}")
    ap.add_argument("--runs", type=int, default=None, help="environments (default: the protocol's paper size)")
    ap.add_argument("--episodes", type=int, default=None, help="episodes per environment (default: the protocol's)")
    ap.add_argument("--seed", type=int, default=0, help="training seed the evaluation belongs to (random policy)")
    ap.add_argument("--preset", default="cpu", choices=list(results.PRESETS), help="preset label (random policy)")
    ap.add_argument("--split-seed", type=int, default=-1, help="(random policy) mu_eval split seed of the runs it "
                    "pairs with (default: seed + 100); a checkpoint uses its own")
    ap.add_argument("--num-rulesets", type=int, default=None, help="benchmark size (default: the run's, or 1M)")
    ap.add_argument("--env-chunk", type=int, default=2048, help="environments per compiled chunk (memory bound)")
    ap.add_argument("--minigrid-envs", nargs="*", default=None, help="subset of MiniGrid environments")
    ap.add_argument("--minigrid-horizon", choices=list(envs_lib.MINIGRID_HORIZONS), default="default")
    ap.add_argument("--minigrid-s0", choices=list(envs_lib.S0_MODES), default="per_episode",
                    help="MiniGrid: a fresh s0 every episode (xminigrid's default, the paper) or one per lifetime")
    ap.add_argument("--out", required=True, help="output parquet file")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    for name in ("runs", "episodes", "env_chunk"):
        v = getattr(args, name)
        if v is not None and v < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    who = random_policy(args.seed, args.preset, args.split_seed) if args.policy else from_checkpoint(args.checkpoint, args.step)
    t0 = time.perf_counter()
    df = evaluate(args.protocol, who, args.benchmark, args.runs, args.episodes, args.env_chunk,
                  not args.no_progress, args.num_rulesets, args.minigrid_envs, args.minigrid_horizon,
                  minigrid_s0=args.minigrid_s0)
    wall = time.perf_counter() - t0
    from ulee_core import driver

    results.write(df, args.out, code_version=driver.code_version(), config=dict(vars(args)), wall_seconds=wall,
                  runs=int(df.env_index.nunique()), episodes=int(df.episode.max()), s0=df.attrs["s0"])
    print(f"wrote {len(df):,} rows to {args.out} in {wall:.1f}s ({len(df) / wall:,.0f} episodes/s)")


if __name__ == "__main__":
    main()

"""Environments of the paper: XLand-MiniGrid benchmarks with lifetime-fixed s0, three reward modes over one
auto-reset mechanism, and the 14 MiniGrid transfer environments.

One `LifetimeEnv` serves every method:
- `extrinsic`: the benchmark's own goal (RL², PPO/RND from scratch, evaluation, fine-tuning, MiniGrid);
- `no_goal`: never terminates; every episode lasts exactly max_steps (goal search, DIAYN);
- `self_goal`: success iff f(s_{t+1}) equals a given goal vector (ULEE's Pre-trained Policy).
Success gives 1 - 0.9 * t / max_steps and ends the episode (early termination).

s0 is sampled once per lifetime (`s0="fixed"`, the paper's benchmarks): `reset` keeps the initial timestep and
every auto-reset restores it exactly (the authors regenerate it from the stored reset key each time; keeping it
is the same state and cheaper under vmap, where a regenerating reset would run on every step).
`s0="per_episode"` is XLand-MiniGrid's default configuration, used for the MiniGrid table (paper Appendix
"Environments"): every episode end draws a fresh s0 from the key chain of xminigrid's own auto-reset wrapper
(reset with split(state.key)[0]), so episode j of a lifetime always starts from the same j-th state.
"""

from __future__ import annotations

import functools
import importlib
import warnings

import jax
import jax.numpy as jnp

with warnings.catch_warnings():
    # xminigrid imports tqdm.auto (for its dataset downloads, which this project never makes): in a notebook
    # kernel without ipywidgets that warns "IProgress not found" in every record
    warnings.filterwarnings("ignore", message="IProgress not found")
    import xminigrid
from flax import struct
from xminigrid.benchmarks import Benchmark
from xminigrid.core.actions import take_action
from xminigrid.core.observation import transparent_field_of_view
from xminigrid.core.rules import check_rule
from xminigrid.types import StepType, TimeStep

from ulee_core import goal_mappings, rulesets
from ulee_core.benchmarks import EPISODE_MAX_STEPS, MINIGRID_ENVS, benchmark_spec

# xminigrid imports environment modules lazily inside `make`. Their module-level jnp constants would become
# leaked tracers if that first import happened while tracing a jitted function, so import them all now.
for _mod in (
    "xland",
    "minigrid.blockedunlockpickup",
    "minigrid.doorkey",
    "minigrid.empty",
    "minigrid.fourrooms",
    "minigrid.lockedroom",
    "minigrid.memory",
    "minigrid.unlock",
    "minigrid.unlockpickup",
):
    importlib.import_module(f"xminigrid.envs.{_mod}")

REWARD_MODES = ("extrinsic", "no_goal", "self_goal")
VIEW_SIZE = 5


MINIGRID_HORIZONS = ("default", "authors")
S0_MODES = ("fixed", "per_episode")


def load_benchmark(
    name: str, num: int = rulesets.DEFAULT_NUM, seed: int = rulesets.DEFAULT_SEED, dedup: bool = False, verbose=True
):
    """An `xminigrid.benchmarks.Benchmark` for `name` (jax arrays), generated offline by ulee_core.rulesets."""
    a = rulesets.load_arrays(name, num=num, seed=seed, dedup=dedup, verbose=verbose)
    return Benchmark(**{k: jnp.asarray(v) for k, v in a.items()})


def split(benchmark, split_seed: int, train_fraction: float = 0.9):
    """The paper's split: shuffle with key(split_seed), then the first 90% are mu_train/mu_unsup and the rest
    mu_eval. Returns (train, eval)."""
    if not 0.0 < train_fraction < 1.0:
        raise ValueError(f"train_fraction must lie in (0, 1), got {train_fraction!r}")
    return benchmark.shuffle(jax.random.key(split_seed)).split(train_fraction)


class EnvState(struct.PyTreeNode):
    """One environment inside a lifetime."""

    timestep: TimeStep
    """Current timestep: state s_t and observation o_t; reward/step_type/discount of the step that led here
    (after an episode end, state and observation are already those of s0 again, gym-style)."""
    initial: TimeStep
    """The lifetime's initial timestep (s0), restored at every episode start."""


class EnvBatch(struct.PyTreeNode):
    """A batch of environments: rulesets and the reset key that fixes each one's s0."""

    rulesets: object  # batched xminigrid RuleSet (B, ...)
    reset_keys: jax.Array  # (B,) typed keys


class LifetimeEnv:
    """Fixed-s0 auto-resetting wrapper around an xminigrid environment, with a static reward mode.

    All methods act on one environment; vmap them over environments (rulesets, keys, goals batched). The
    factories `xland` and `minigrid` return one instance per configuration, so functions compiled for an
    environment (keyed by the instance) are reused by every caller with the same configuration.
    """

    def __init__(self, env, params, mode: str = "extrinsic", goal_mapping: str = "f_counts", s0: str = "fixed"):
        if mode not in REWARD_MODES:
            raise ValueError(f"unknown reward mode {mode!r}; allowed values: {list(REWARD_MODES)}")
        if s0 not in S0_MODES:
            raise ValueError(f"unknown s0 mode {s0!r}; allowed values: {list(S0_MODES)}")
        goal_mappings.get(goal_mapping)
        self.env, self.params, self.mode, self.goal_mapping, self.s0 = env, params, mode, goal_mapping, s0
        self._f = goal_mappings.get(goal_mapping)

    # ---- construction --------------------------------------------------------------------------------
    @classmethod
    def xland(
        cls, benchmark: str, mode: str = "extrinsic", goal_mapping: str = "f_counts", max_steps: int = EPISODE_MAX_STEPS
    ) -> LifetimeEnv:
        """One of the paper benchmarks (BENCHMARKS key), 5x5 see-through view, horizon 256."""
        return _xland(cls, benchmark, mode, goal_mapping, int(max_steps))

    @classmethod
    def _make_xland(cls, benchmark, mode, goal_mapping, max_steps):
        spec = benchmark_spec(benchmark)
        env, params = xminigrid.make(spec.env_id, max_steps=max_steps, view_size=VIEW_SIZE)
        return cls(env, params, mode, goal_mapping)

    @classmethod
    def minigrid(cls, name: str, horizon: str = "default", s0: str = "per_episode") -> LifetimeEnv:
        """A MiniGrid transfer environment with a 5x5 view; horizon "default" (its own max_steps, as the paper
        says) or "authors" (256, what the released evaluation code forces); s0 "per_episode" (xminigrid's
        default, as the paper says) or "fixed" (one s0 per lifetime, what the released evaluation code does)."""
        return _minigrid(cls, name, horizon, s0)

    @classmethod
    def _make_minigrid(cls, name, horizon, s0):
        if name not in MINIGRID_ENVS:
            raise ValueError(f"unknown MiniGrid environment {name!r}; allowed values: {list(MINIGRID_ENVS)}")
        if horizon not in MINIGRID_HORIZONS:
            raise ValueError(f"unknown MiniGrid horizon {horizon!r}; allowed values: {list(MINIGRID_HORIZONS)}")
        kwargs = {"view_size": VIEW_SIZE}
        if horizon == "authors":
            kwargs["max_steps"] = EPISODE_MAX_STEPS
        env, params = xminigrid.make(MINIGRID_ENVS[name], **kwargs)
        return cls(env, params, "extrinsic", "f_counts", s0)

    @property
    def max_steps(self) -> int:
        return int(self.params.max_steps)

    def _p(self, ruleset):
        return self.params if ruleset is None else self.params.replace(ruleset=ruleset)

    # ---- dynamics ------------------------------------------------------------------------------------
    def reset(self, ruleset, key: jax.Array, episode: int = 0) -> EnvState:
        """Start a lifetime: sample s0 from `key` (ruleset: an xminigrid RuleSet, or None for MiniGrid).
        episode > 0 starts at that episode of the lifetime instead: the same state in "fixed" mode, the
        episode-th state of the auto-reset key chain in "per_episode" mode (a lifetime resumed in phases)."""
        params = self._p(ruleset)
        ts = strongly_typed(self.env.reset(params, key))
        if self.s0 == "per_episode" and episode:
            ts = jax.lax.fori_loop(0, episode, lambda _, t: self._next_s0(params, t), ts)
        return EnvState(timestep=ts, initial=ts)

    def _next_s0(self, params, ts: TimeStep) -> TimeStep:
        # xminigrid's GymAutoResetWrapper: the next episode resets with the first half of the state's key
        return strongly_typed(self.env.reset(params, jax.random.split(ts.state.key)[0]))

    def goal_of(self, state: EnvState) -> jax.Array:
        """f(s) of the current state: (goal_dim,) int32."""
        s = state.timestep.state
        return self._f(s.grid, s.agent.position)

    def step(self, ruleset, state: EnvState, action: jax.Array, goal: jax.Array | None = None) -> EnvState:
        """Apply one action. goal: (goal_dim,) int32, required in `self_goal` mode."""
        params = self._p(ruleset)
        ts = state.timestep
        if self.mode == "extrinsic":
            new = self.env.step(params, ts, action)  # the env's own step (MiniGrid Memory has a custom one)
        else:
            new = self._intrinsic_step(params, ts, action, goal)
        done = new.last()
        # Episode end: keep this step's reward/step_type/discount, swap in s0 (state and observation): the
        # lifetime's own (fixed) or the next one of the key chain (per_episode; computed every step under vmap).
        start = state.initial if self.s0 == "fixed" else self._next_s0(params, ts)
        restored = jax.tree.map(
            lambda init, cur: jnp.where(done, init, cur),
            (start.state, start.observation),
            (new.state, new.observation),
        )
        new = new.replace(state=restored[0], observation=restored[1])
        return state.replace(timestep=strongly_typed(new))

    def _intrinsic_step(self, params, ts: TimeStep, action, goal) -> TimeStep:
        grid, agent, changed = take_action(ts.state.grid, ts.state.agent, action)
        grid, agent = check_rule(ts.state.rule_encoding, grid, agent, action, changed)
        new_state = ts.state.replace(grid=grid, agent=agent, step_num=ts.state.step_num + 1)
        obs = transparent_field_of_view(grid, agent, params.view_size, params.view_size)
        if self.mode == "self_goal":
            if goal is None:
                raise ValueError("LifetimeEnv.step: mode 'self_goal' needs a goal vector")
            terminated = jnp.all(self._f(grid, agent.position) == goal)  # checked on s_{t+1}
        else:
            terminated = jnp.asarray(False)
        truncated = new_state.step_num == params.max_steps
        reward = jnp.where(terminated, 1.0 - 0.9 * (new_state.step_num / params.max_steps), 0.0)
        return TimeStep(
            state=new_state,
            step_type=jnp.where(terminated | truncated, StepType.LAST, StepType.MID),
            reward=reward.astype(jnp.float32),
            discount=jnp.where(terminated, 0.0, 1.0).astype(jnp.float32),
            observation=obs,
        )


def strongly_typed(tree):
    """The tree with its weak-typed leaves as ordinary arrays of the same dtype (values unchanged).
    xminigrid's reset and step return a few weakly typed scalars per environment (step_num, reward, discount),
    a checkpoint restores them strongly typed, and jit keys on weak_type: without this a resumed fixed-task run
    compiled its chunk a second time (measured: the tiny PPO resume), and a scan carrying them traced twice."""
    strong = lambda x: jax.lax.convert_element_type(x, x.dtype) if getattr(x, "weak_type", False) else x
    return jax.tree.map(strong, tree)


@functools.cache
def _xland(cls, benchmark, mode, goal_mapping, max_steps) -> LifetimeEnv:
    return cls._make_xland(benchmark, mode, goal_mapping, max_steps)


@functools.cache
def _minigrid(cls, name, horizon, s0) -> LifetimeEnv:
    return cls._make_minigrid(name, horizon, s0)


def sample_rulesets(benchmark, key: jax.Array, num: int):
    """`num` rulesets drawn uniformly with replacement (vmapped Benchmark.sample_ruleset)."""
    return jax.vmap(benchmark.sample_ruleset)(jax.random.split(key, num))

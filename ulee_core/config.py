"""Training configurations and the named presets.

Presets:
- `tiny`: seconds on a CPU; a toy network and 4 environments. For tests and notebook defaults.
- `cpu`: the paper network and lifetimes on a 2-core machine: 64 environments per batch, small budgets.
- `paper`: the paper's values unchanged (2048 environments x 5120-step lifetimes, 5e9 steps); one GPU.
"""

from __future__ import annotations

import dataclasses
import typing

from ulee_core.envs import BENCHMARKS
from ulee_core.networks import NetworkConfig
from ulee_core.ppo import PPOConfig

METHODS = ("rl2", "ppo")
PRESETS = ("tiny", "cpu", "paper")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run: method, data, budget and hyperparameters."""

    method: str = "rl2"
    """"rl2" (meta-learner from scratch on fresh mu_train lifetimes) or "ppo" (episodic PPO from scratch on a
    fixed set of tasks)."""
    preset: str = "paper"
    """Name of the preset these values came from (recorded in results)."""
    benchmark: str = "4rooms-small"
    """Paper benchmark (ulee_core.envs.BENCHMARKS)."""
    seed: int = 0
    """Training seed."""
    split_seed: int = -1
    """Seed of the 90/10 mu_train/mu_eval split; -1 means seed + 100 (the authors' notebooks)."""
    num_rulesets: int = 1_000_000
    """Rulesets generated for the benchmark (the paper uses 1M; tiny uses fewer to generate instantly)."""
    num_envs: int = 2048
    """Environments per batch."""
    lifetime: int = 5120
    """Steps per environment per batch (a lifetime for meta-learners)."""
    steps_per_update: int = 256
    """Steps per environment between PPO updates."""
    total_steps: int = 5_000_000_000
    """Training budget in environment steps (the number of batches is rounded to the nearest integer)."""
    batches_per_chunk: int = 1
    """Batches per jitted chunk (the driver checkpoints and writes metrics after each chunk)."""
    fixed_tasks: int = 2048
    """Method "ppo": number of fixed tasks, drawn from mu_eval."""
    network: NetworkConfig = NetworkConfig()
    """Policy architecture."""
    ppo: PPOConfig = PPOConfig()
    """PPO hyperparameters."""

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"TrainConfig.method={self.method!r}; allowed values: {list(METHODS)}")
        if self.preset not in PRESETS:
            raise ValueError(f"TrainConfig.preset={self.preset!r}; allowed values: {list(PRESETS)}")
        if self.benchmark not in BENCHMARKS:
            raise ValueError(f"TrainConfig.benchmark={self.benchmark!r}; allowed values: {sorted(BENCHMARKS)}")
        for name in ("num_envs", "lifetime", "steps_per_update", "total_steps", "batches_per_chunk",
                     "num_rulesets", "fixed_tasks"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.lifetime % self.steps_per_update:
            raise ValueError(f"TrainConfig.lifetime={self.lifetime} must be a multiple of "
                             f"steps_per_update={self.steps_per_update}")
        if self.steps_per_update % min(self.ppo.chunk_len, self.steps_per_update):
            raise ValueError(f"TrainConfig.steps_per_update={self.steps_per_update} must be a multiple of "
                             f"ppo.chunk_len={self.ppo.chunk_len}")
        envs = self.fixed_tasks if self.method == "ppo" else self.num_envs
        if envs % self.ppo.num_minibatches:
            raise ValueError(f"{'fixed_tasks' if self.method == 'ppo' else 'num_envs'}={envs} must be a multiple "
                             f"of ppo.num_minibatches={self.ppo.num_minibatches}")

    @property
    def memory_mode(self) -> str:
        return "lifetime" if self.method == "rl2" else "episodic"

    @property
    def resolved_split_seed(self) -> int:
        return self.seed + 100 if self.split_seed < 0 else self.split_seed

    @property
    def batch_envs(self) -> int:
        return self.fixed_tasks if self.method == "ppo" else self.num_envs

    @property
    def steps_per_batch(self) -> int:
        return self.batch_envs * self.lifetime

    @property
    def num_batches(self) -> int:
        return max(1, round(self.total_steps / self.steps_per_batch))

    @property
    def updates_per_batch(self) -> int:
        return self.lifetime // self.steps_per_update

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


TINY_NET = NetworkConfig(hidden=32, num_heads=2, memory_len=16, head_hidden=(32, 32))


def preset(method: str = "rl2", name: str = "paper", **overrides) -> TrainConfig:
    """A TrainConfig for a method at a named preset, with field overrides (nested: "ppo.lr", "network.hidden")."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; allowed values: {list(PRESETS)}")
    ent = {"rl2": 0.005, "ppo": 0.005}
    if method not in ent:
        raise ValueError(f"unknown method {method!r}; allowed values: {list(METHODS)}")
    base: dict = dict(method=method, preset=name)
    if name == "tiny":
        base.update(num_rulesets=4000, num_envs=4, lifetime=64, steps_per_update=32, total_steps=4 * 64 * 3,
                    fixed_tasks=4, network=TINY_NET,
                    ppo=PPOConfig(ent_coef=ent[method], num_minibatches=2, chunk_len=16))
    elif name == "cpu":
        base.update(num_rulesets=1_000_000, num_envs=64, lifetime=5120, steps_per_update=256,
                    total_steps=64 * 5120 * 10, fixed_tasks=64,
                    ppo=PPOConfig(ent_coef=ent[method], num_minibatches=4))
    else:
        base.update(ppo=PPOConfig(ent_coef=ent[method]))
    return apply_overrides(TrainConfig(**base), overrides)


def apply_overrides(cfg, overrides: dict):
    """Replace (possibly nested, dotted) fields; unknown names fail with the allowed ones."""
    nested: dict[str, dict] = {}
    flat: dict = {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[key] = value
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    for key in list(flat) + list(nested):
        if key not in fields:
            raise ValueError(f"unknown field {key!r} of {type(cfg).__name__}; allowed values: {sorted(fields)}")
    for key, sub in nested.items():
        flat[key] = apply_overrides(getattr(cfg, key), sub)
    hints = typing.get_type_hints(type(cfg))
    for key, value in list(flat.items()):
        if isinstance(value, str) and hints.get(key) in (int, float, bool):
            flat[key] = _parse(value, hints[key], key)
    return dataclasses.replace(cfg, **flat)


def _parse(text: str, typ, key):
    try:
        if typ is bool:
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return text.lower() in ("true", "1")
        return typ(float(text)) if typ is int else typ(text)
    except ValueError:
        raise ValueError(f"field {key!r} expects {typ.__name__}, got {text!r}") from None


def from_dict(d: dict) -> TrainConfig:
    d = dict(d)
    d["network"] = NetworkConfig(**d["network"])
    d["ppo"] = PPOConfig(**d["ppo"])
    return TrainConfig(**d)

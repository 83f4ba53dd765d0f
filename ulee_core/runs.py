"""Run directories: a run's data split, its checkpoints (orbax) and what they hold, and the checks that let one
run start from another (`init_from`). Read by the driver (resume, initialise) and by evaluation.

Run directory layout:
    config.json       the resolved TrainConfig
    metrics.parquet   one row per batch
    checkpoints/      orbax checkpoints of the method's state: the last two batches, plus every keep_every-th
    done.json         written when the budget is spent
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import jax
import orbax.checkpoint as ocp

from ulee_core import benchmarks, registry
from ulee_core import config as config_lib
from ulee_core import envs as envs_lib
from ulee_core.config import TrainConfig


def load_splits(cfg: TrainConfig):
    """(mu_train, mu_eval) for the run's benchmark and split seed."""
    spec = envs_lib.benchmark_spec(cfg.benchmark)
    bench = benchmarks.load_benchmark(spec.benchmark, num=cfg.num_rulesets, verbose=cfg.num_rulesets >= 100_000)
    return benchmarks.split(bench, cfg.resolved_split_seed)


def manager(out: Path, keep_every: int = 0) -> ocp.CheckpointManager:
    """The last two checkpoints, plus every `keep_every`-th batch for evaluation points (Fig. 3c, 4, 5)."""
    return ocp.CheckpointManager(
        (Path(out) / "checkpoints").absolute(),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=2, keep_period=keep_every or None, create=True, enable_async_checkpointing=False
        ),
    )


def checkpoint_steps(out) -> list[int]:
    """Batches with a kept checkpoint in a run directory, ascending."""
    return sorted(manager(Path(out)).all_steps())


def load_config(out: str | os.PathLike) -> TrainConfig:
    out = Path(out)
    if not (out / "config.json").exists():
        raise FileNotFoundError(f"{out} is not a training run directory (no config.json)")
    return config_lib.from_dict(json.loads((out / "config.json").read_text()))


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """One checkpoint of a run."""

    config: TrainConfig
    state: object
    """The method's state (rl2.TrainerState, ulee.ULEEState, diayn.DIAYNState); `.policy` is the policy."""
    step: int
    """Batches completed."""


def abstract_state(cfg: TrainConfig, train_bench, eval_bench):
    """The shapes of a method's state (its pure init under jax.eval_shape): the restore target of checkpoints."""
    init = lambda: registry.implementation(cfg.method).init_state(
        cfg, train_bench, eval_bench, jax.random.key(cfg.seed)
    )
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, jax.eval_shape(init))


def on_one_device(abstract, device=None):
    """A restore target on one device (default: the first): checkpoints written on any number of devices or
    processes restore onto it."""
    one = jax.sharding.SingleDeviceSharding(device or jax.devices()[0])
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=one), abstract)


def load_state(out: str | os.PathLike, step: int | None = None) -> Checkpoint:
    """The latest checkpoint (or batch `step`) of a run directory."""
    out = Path(out)
    cfg = load_config(out)
    train_bench, eval_bench = load_splits(cfg)
    mngr = manager(out)
    steps = sorted(mngr.all_steps())
    if not steps:
        raise FileNotFoundError(f"no checkpoint in {out / 'checkpoints'}")
    step = steps[-1] if step is None else step
    if step not in steps:
        raise ValueError(f"no checkpoint for batch {step} in {out}; allowed values: {steps}")
    target = on_one_device(abstract_state(cfg, train_bench, eval_bench))
    state = mngr.restore(step, args=ocp.args.StandardRestore(target))
    return Checkpoint(config=cfg, state=state, step=step)


def pretrained_variables(cfg: TrainConfig):
    """The policy variables of cfg.init_from's latest checkpoint, checked against cfg's method, network and
    data split."""
    src = load_state(cfg.init_from)
    src_cfg = src.config
    allowed = registry.method(cfg.method).init_from
    if src_cfg.method not in allowed:
        raise ValueError(
            f"init_from={cfg.init_from!r} holds a {src_cfg.method!r} run; method {cfg.method!r} "
            f"starts from one of {list(allowed)}"
        )
    split = lambda c: (envs_lib.benchmark_spec(c.benchmark).benchmark, c.num_rulesets, c.resolved_split_seed)
    if split(src_cfg) != split(cfg):
        # fine-tuning tasks come from mu_eval: another split could hold tasks the policy pre-trained on
        (src_rs, src_n, src_seed), (rs, n, seed) = split(src_cfg), split(cfg)
        raise ValueError(
            f"init_from={cfg.init_from!r} was split with split seed {src_seed} ({src_rs}, {src_n:,} "
            f"rulesets); this run uses split seed {seed} ({rs}, {n:,} rulesets): set "
            f"split_seed={src_seed} (and the same ruleset benchmark) so that mu_eval holds no task "
            f"of the pre-training run's mu_train"
        )
    if src_cfg.network != cfg.network:
        diff = [f for f in dataclasses.asdict(cfg.network) if getattr(src_cfg.network, f) != getattr(cfg.network, f)]
        raise ValueError(
            f"init_from={cfg.init_from!r}: network fields {diff} differ from this config's; use the "
            f"pre-training run's preset"
        )
    return src.state.policy.variables

"""Synthetic results for tests: one run's schema frame of random episodes (seeded), and writing it where its key
says, with its digest. The one builder the figure, report and pipeline tests share."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ulee_core import results as results


def run_frame(
    method: str,
    seed: int,
    protocol: str = "exploration",
    train_steps: int = 0,
    *,
    ablation: str | None = None,
    mapping: str | None = None,
    eval_benchmark="4rooms-small",
    preset: str = "tiny",
    N: int = 6,
    E: int = 20,
    p: float = 0.3,
    lengths: tuple[int, int] = (50, 256),
    rng: np.random.Generator | None = None,
    **extra,
):
    """N environments x E episodes: success with probability p, its return uniform in [0.2, 1], else 0.
    Defaults: ULEE's main variant, f_counts for the pre-training methods, no mapping for ppo/rnd/rl2."""
    rng = rng or np.random.default_rng(seed)
    success = rng.random((N, E)) < p
    ret = np.where(success, rng.uniform(0.2, 1.0, (N, E)), 0.0)
    ep = dict(returns=ret, success=success, lengths=np.where(success, *lengths))
    ident = dict(
        method=method,
        ablation=("adversarial+bounded" if method == "ulee" else "") if ablation is None else ablation,
        benchmark="" if method == "random" else "4rooms-small",
        goal_mapping=("" if method in ("random", "ppo", "rnd", "rl2") else "f_counts") if mapping is None else mapping,
        seed=seed,
        preset=preset,
        train_steps=train_steps,
        protocol=protocol,
        **extra,
    )
    return results.frame(ep, **ident, eval_benchmark=eval_benchmark)


def write(root, df) -> Path:
    """A frame written at its key (<preset>/<protocol>/<file>) under the results root `root`, digest recorded."""
    return results.write(df, Path(root) / results.key_of(df), code_version="test", config={}, wall_seconds=0.0)


def episodes_frame(ep, method, seed, protocol="exploration", train_steps=0):
    """A schema frame of one run (ULEE's main variant, a method without a goal mapping (ppo), or the random
    policy) on 4rooms-small."""
    return results.frame(
        ep,
        method=method,
        ablation="adversarial+bounded" if method == "ulee" else "",
        benchmark="" if method == "random" else "4rooms-small",
        goal_mapping="f_counts" if method in ("ulee", "diayn") else "",
        seed=seed,
        preset="tiny",
        train_steps=train_steps,
        protocol=protocol,
        eval_benchmark="4rooms-small",
    )


def results_table(seeds=(0, 1, 2), methods=("random", "ulee"), protocol="exploration", steps=(0,), E=20, N=7):
    frames = []
    for seed in seeds:
        for m in methods:
            for st in steps if m != "random" else (0,):
                rng = np.random.default_rng([seed, len(m), st])
                success = rng.random((N, E)) < (0.1 if m == "random" else 0.25)
                ret = np.where(success, rng.uniform(0.2, 1.0, (N, E)), 0.0)
                ep = dict(returns=ret, success=success, lengths=np.where(success, 9, 16))
                frames.append(episodes_frame(ep, m, seed, protocol, st))
    return pd.concat(frames, ignore_index=True)

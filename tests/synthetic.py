"""Synthetic results for tests: one run's schema frame of random episodes (seeded), and writing it where its key
says, with its digest. The one builder the figure, report and pipeline tests share."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ulee_core import results as RS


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
    return RS.frame(ep, **ident, eval_benchmark=eval_benchmark)


def write(root, df) -> Path:
    """A frame written at its key (<preset>/<protocol>/<file>) under the results root `root`, digest recorded."""
    return RS.write(df, Path(root) / RS.key_of(df), code_version="test", config={}, wall_seconds=0.0)

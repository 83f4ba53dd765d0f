"""The thin Python driver around the pure methods: it resolves `init_from`, runs a method's preparation step,
then jitted chunks, orbax checkpoints, parquet metrics, a progress bar, resume after a crash or SIGKILL, and a
clean stop on non-finite losses.

Run directory layout (`out`, see ulee_core.runs):
    config.json       the resolved TrainConfig (a different config in the same directory is refused)
    metrics.parquet   one row per batch, rewritten atomically after each chunk
    checkpoints/      orbax checkpoints of the method's state (the last two batches, plus every keep_every-th)
    done.json         written when the budget is spent
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pandas as pd

from ulee_core import io, registry, runs
from ulee_core.config import TrainConfig


class NonFiniteLossError(FloatingPointError):
    pass


_CHUNK_FNS: dict = {}


def _chunk_fn(cfg: TrainConfig):
    """The jitted chunk of a config, shared by every run of that config in this process (one compile)."""
    if cfg not in _CHUNK_FNS:
        _CHUNK_FNS[cfg] = jax.jit(registry.implementation(cfg.method).make_batch_fn(cfg))
    return _CHUNK_FNS[cfg]


def initial_state(cfg: TrainConfig, train_bench, eval_bench):
    """A fresh run's state: the method's pure init from key(seed) (with init_from's policy variables), then
    its host-side preparation step, if it has one (DIAYN fine-tuning picks each task's skill)."""
    impl = registry.implementation(cfg.method)
    key = jax.random.key(cfg.seed)
    pretrained = runs.pretrained_variables(cfg) if cfg.init_from else None
    state = impl.init_state(cfg, train_bench, eval_bench, key, pretrained=pretrained)
    if hasattr(impl, "prepare"):
        state = impl.prepare(cfg, state, eval_bench, key)
    return state


def train(
    cfg: TrainConfig, out: str | os.PathLike, progress: bool = True, log=print, keep_every: int = 0
) -> pd.DataFrame:
    """Train to the end of the budget, resuming from `out` if it holds a checkpoint. Returns the metrics.
    keep_every > 0 also keeps the checkpoint of every keep_every-th batch (evaluation points)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.json"
    cfg_dict = cfg.to_dict()
    if cfg_path.exists():
        saved = json.loads(cfg_path.read_text())
        if saved != json.loads(json.dumps(cfg_dict, default=str)):
            diff = sorted(k for k in set(saved) | set(cfg_dict) if saved.get(k) != cfg_dict.get(k))
            raise ValueError(f"{out} holds a run with a different config (fields {diff}); use another --out")
    else:
        io.write_json(cfg_dict, cfg_path)
    metrics_path = out / "metrics.parquet"
    if (out / "done.json").exists():
        log(f"run in {out} already finished ({cfg.num_batches} batches); nothing to do")
        return pd.read_parquet(metrics_path)

    train_bench, eval_bench = runs.load_splits(cfg)
    mngr = runs.manager(out, keep_every)
    rows: list[dict] = []
    if mngr.latest_step() is not None:
        step = mngr.latest_step()
        state = mngr.restore(step, args=ocp.args.StandardRestore(runs.abstract_state(cfg, train_bench, eval_bench)))
        if metrics_path.exists():
            rows = pd.read_parquet(metrics_path).query("batch <= @step").to_dict("records")
        log(f"resuming {out} from batch {step}/{cfg.num_batches}")
    else:
        # committed to the device like a restored checkpoint, so fresh and resumed runs share one compile
        state = jax.device_put(initial_state(cfg, train_bench, eval_bench), jax.devices()[0])
        if keep_every:  # the starting point of evaluation curves (e.g. a fine-tuning run before any update)
            mngr.save(0, args=ocp.args.StandardSave(state))
            mngr.wait_until_finished()

    chunk_fn = _chunk_fn(cfg)
    done = int(state.batch)
    total = cfg.num_batches
    bar = _bar(total, done, progress)
    meta = dict(
        config=cfg_dict, code_version=io.code_version(), jax=jax.__version__, device=jax.devices()[0].device_kind
    )
    wall0, steps0 = time.perf_counter(), done
    kill_after = int(os.environ.get("ULEE_TEST_SIGKILL_AFTER_CHUNKS", "0"))  # test hook: simulate a crash
    chunks_run = 0
    while done < total:
        t0 = time.perf_counter()
        new_state, m = chunk_fn(state, train_bench)
        m = jax.device_get(m)
        dt = time.perf_counter() - t0
        if not all(np.all(np.isfinite(v)) for v in m.values()):
            raise NonFiniteLossError(
                f"non-finite loss or metric in batches {done + 1}-{done + cfg.batches_per_chunk} "
                f"({ {k: float(np.asarray(v).ravel()[0]) for k, v in m.items()} }); the last good checkpoint "
                f"(batch {done}) is kept in {out / 'checkpoints'}"
            )
        state = new_state
        for i in range(cfg.batches_per_chunk):
            done += 1
            rows.append(
                dict(
                    batch=done,
                    train_steps=done * cfg.steps_per_batch,
                    env_steps=done * cfg.env_steps_per_batch,
                    chunk_seconds=dt,
                    **{k: float(v[i]) for k, v in m.items()},
                )
            )
        io.write_parquet(pd.DataFrame(rows), metrics_path, metadata=meta)
        mngr.save(done, args=ocp.args.StandardSave(state))
        mngr.wait_until_finished()
        chunks_run += 1
        if bar is not None:
            bar.update(cfg.batches_per_chunk)
            bar.set_postfix(
                sps=f"{cfg.batches_per_chunk * cfg.steps_per_batch / dt:,.0f}", ret=f"{rows[-1]['episode_return']:.3f}"
            )
        if kill_after and chunks_run >= kill_after:
            os.kill(os.getpid(), signal.SIGKILL)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - wall0
    io.write_json(
        dict(
            batches=done, train_steps=done * cfg.steps_per_batch, wall_seconds=wall, batches_this_session=done - steps0
        ),
        out / "done.json",
    )
    return pd.DataFrame(rows)


def _bar(total, initial, enabled):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit="batch", desc="training", file=sys.stderr)

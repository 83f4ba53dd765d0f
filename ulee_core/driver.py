"""The thin Python driver around the pure methods: it resolves `init_from`, runs a method's preparation step,
then jitted chunks, orbax checkpoints, parquet metrics, a progress bar, resume after a crash or SIGKILL, and a
clean stop on non-finite losses.

Run directory layout (`out`, see ulee_core.runs):
    config.json       the resolved TrainConfig (a different config in the same directory is refused; the same
                      one with a larger total_steps continues the run)
    init.json         (runs with init_from) the batch and training steps of the checkpoint it started from
    metrics.parquet   one row per batch, rewritten atomically after each chunk (a resume refuses a shortened one);
                      metrics are namespaced (training_results.METRICS: ppo/..., predictor/..., host/...), and
                      files with the flat names of older runs are read under the namespaced ones
    checkpoints/      orbax checkpoints of the method's state (the last two batches, plus every keep_every-th),
                      each with its digest in checkpoint-digests/; a corrupt or unverified one is set aside and skipped
    tensorboard/      TensorBoard event files of the same metrics, for watching (ulee_core.event_files)
    done.json         written when the budget is spent
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import os
import resource
import shutil
import sys
import time
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
import pandas as pd

from ulee_core import config as config
from ulee_core import event_files, io, registry, sharding, training_results
from ulee_core import learner as learner_lib
from ulee_core import progress as progress_lib
from ulee_core import runs as run_dirs
from ulee_core.config import TrainConfig


class NonFiniteLossError(FloatingPointError):
    pass


_CHUNK_FNS: dict = {}


def clear_compiled() -> None:
    """Drop the compiled chunks (a long process that trains many configs frees their memory maps)."""
    _CHUNK_FNS.clear()


def compiled_chunk(cfg: TrainConfig, layout: Layout | None = None):
    """The jitted chunk of a config (and device layout), shared by every run of it in this process (one
    compile). On several devices the state keeps its checkpointed shardings in and out."""
    key = (cfg, None if layout is None else layout.mesh)
    if key not in _CHUNK_FNS:
        jitted = jit_chunk(cfg, layout)
        if layout is None:
            _CHUNK_FNS[key] = jitted
        else:

            def run(state, bench, _jitted=jitted, _mesh=layout.mesh):
                with jax.set_mesh(_mesh):  # the pure code's sharding.constrain reads the mesh
                    return _jitted(state, bench)

            _CHUNK_FNS[key] = run
    return _CHUNK_FNS[key]


def chunk_of(cfg: TrainConfig):
    """cfg.batches_per_chunk batches of the method as one program: (state, train_bench) -> (state, metrics with
    a leading batch axis). The methods write one batch; the loop over a chunk is the driver's."""
    one_batch = registry.implementation(cfg.method).make_batch_fn(cfg)

    def chunk(state, train_bench):
        return jax.lax.scan(lambda s, _: one_batch(s, train_bench), state, None, length=cfg.batches_per_chunk)

    return chunk


def jit_chunk(cfg: TrainConfig, layout: Layout | None = None):
    """jax.jit of the method's chunk; with a layout, its state and benchmark shardings in and out (trace and
    call it inside `jax.set_mesh(layout.mesh)`)."""
    fn = chunk_of(cfg)
    if layout is None:
        return jax.jit(fn)
    return jax.jit(fn, in_shardings=(layout.state, layout.replicated), out_shardings=(layout.state, layout.replicated))


class Layout:
    """Where a run's arrays live on a device mesh: every leaf replicated except the per-environment arrays
    of a carried `LifetimeCarry` (fixed-task runs), which are split over the mesh's env axis."""

    def __init__(self, mesh, state_like):
        self.mesh = mesh
        self.replicated = sharding.replicated(mesh)
        env = sharding.env_sharded(mesh)
        is_carry = lambda x: isinstance(x, learner_lib.LifetimeCarry)

        def one(x):
            if is_carry(x):
                return x.map_env(lambda _: env, lambda _: self.replicated)
            return self.replicated

        self.state = jax.tree.map(one, state_like, is_leaf=is_carry)

    def abstract(self, abstract_state):
        """The restore target: shapes and dtypes with this layout's shardings (a checkpoint written on N
        devices restores onto this mesh's M)."""
        return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract_state, self.state)


def _saved_config(saved: dict):
    """A run directory's config.json as a TrainConfig (None if it is not one)."""
    try:
        return config.from_dict(saved)
    except (KeyError, TypeError, ValueError):
        return None


def _continues(prev: TrainConfig, cfg: TrainConfig) -> bool:
    """cfg is prev with a larger total_steps only: training on continues prev's run batch for batch (no
    schedule reads the budget), so a finished run can be extended instead of retrained."""
    return cfg.total_steps > prev.total_steps and dataclasses.replace(prev, total_steps=cfg.total_steps) == cfg


def check_divisible(cfg: TrainConfig, num_devices: int) -> None:
    """Each PPO minibatch's environments split evenly over the devices."""
    n, mb = cfg.batch_envs, cfg.ppo.num_minibatches
    if n % (num_devices * mb):
        raise ValueError(
            f"num_envs={n} (environments per batch) must be divisible by devices x ppo.num_minibatches = "
            f"{num_devices} x {mb} = {num_devices * mb}; choose --devices from "
            f"{[d for d in range(1, jax.device_count() + 1) if n % (d * mb) == 0]} or another num_envs"
        )


def initial_state(cfg: TrainConfig, train_bench, eval_bench, source: run_dirs.Checkpoint | None = None, mesh=None):
    """A fresh run's state: the method's pure init from key(seed) (with the policy variables of init_from's
    checkpoint, `source` if already loaded), then its host-side preparation step, if it has one (DIAYN
    fine-tuning picks each task's skill, its episodes split over `mesh` when given)."""
    impl = registry.implementation(cfg.method)
    key = jax.random.key(cfg.seed)
    if cfg.init_from and source is None:
        source = run_dirs.pretrained_checkpoint(cfg)
    pretrained = source.state.policy.variables if source is not None else None
    state = impl.init_state(cfg, train_bench, eval_bench, key, pretrained=pretrained)
    if hasattr(impl, "prepare"):
        state = impl.prepare(cfg, state, eval_bench, key, mesh=mesh)
    return state


def train(
    cfg: TrainConfig,
    out: str | os.PathLike,
    progress: bool = True,
    log=print,
    keep_every: int = 0,
    devices: int | None = None,
    after_chunk=None,
    tensorboard: bool = True,
) -> pd.DataFrame:
    """Train to the end of the budget, resuming from `out` if it holds a checkpoint. Returns the metrics.
    keep_every > 0 also keeps the checkpoint of every keep_every-th batch (evaluation points).
    devices: how many devices (of every process, after jax.distributed.initialize) split the environment axis;
    None: all. A checkpoint written on N devices resumes on any M that divides the batch.
    after_chunk(batches_done): called after each chunk's metrics and checkpoint are on disk (an observer: the
    fault tests kill the process there). tensorboard: also write the metrics as TensorBoard event files in
    <out>/tensorboard (ulee_core.event_files)."""
    n_dev = jax.device_count() if devices is None else int(devices)
    check_divisible(cfg, n_dev)
    primary = jax.process_index() == 0  # the only process that writes files other than checkpoint shards
    if not primary:
        progress, log = False, lambda *a, **k: None
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file, not a run directory")
    # one run per directory: a second process on it refuses at once, naming the holder (the primary holds it)
    with run_dirs.hold_run_dir(out) if primary else contextlib.nullcontext():
        events = event_files.EventLog(out) if primary and tensorboard else None
        try:
            return _train(cfg, out, _Session(progress, log, keep_every, after_chunk, events, n_dev, primary))
        finally:
            if events is not None:
                events.close()


@dataclasses.dataclass(frozen=True)
class _Session:
    """How this process trains a run: what it shows and keeps, and who observes each chunk."""

    progress: bool
    log: object
    keep_every: int
    after_chunk: object  # after_chunk(batches_done) or None
    events: event_files.EventLog | None
    n_dev: int
    primary: bool


def _train(cfg, out: Path, s: _Session):
    metrics_path = out / "metrics.parquet"
    if _open_run_dir(cfg, out, s.primary, s.log):
        s.log(f"run in {out} already finished ({cfg.num_batches} batches); nothing to do")
        return read_metrics(metrics_path)

    train_bench, eval_bench = run_dirs.load_splits(cfg)
    abstract = run_dirs.abstract_state(cfg, train_bench, eval_bench)
    # one device in one process: the plain program (no mesh, no sharding constraints)
    layout = Layout(sharding.env_mesh(s.n_dev), abstract) if s.n_dev > 1 or jax.process_count() > 1 else None
    if layout is not None:
        train_bench = sharding.put(train_bench, jax.tree.map(lambda _: layout.replicated, train_bench))
    mngr, state, rows = _start(cfg, out, layout, abstract, train_bench, eval_bench, s)

    chunk_fn = compiled_chunk(cfg, layout)
    done = int(sharding.fetch(state.batch))
    bar = _bar(cfg.num_batches, done, s.progress)
    meta = _metrics_metadata(cfg, s.n_dev)
    wall0, steps0 = time.perf_counter(), done
    timed = [0, 0.0]  # batches and seconds of this process's chunks after its first (which compiles)
    while done < cfg.num_batches:
        t0 = time.perf_counter()
        new_state, m = chunk_fn(state, train_bench)
        m = sharding.fetch(m)
        dt = time.perf_counter() - t0
        m, dists = _split_distributions(cfg, m)  # a non-finite distribution shows in its mean's metric
        _check_finite(m, done, cfg, out)
        state = new_state
        rows += _chunk_rows(cfg, done, m, host={"host/chunk_seconds": dt, "host/devices": s.n_dev})
        done += cfg.batches_per_chunk
        if s.primary:
            io.write_parquet(pd.DataFrame(rows), metrics_path, metadata=meta)
        save_checkpoint(mngr, out, done, state, s.primary)
        if s.events is not None:  # after the checkpoint: a resumed run never writes a chunk's points twice
            s.events.add(rows[-cfg.batches_per_chunk :], _chunk_distributions(cfg, done - cfg.batches_per_chunk, dists))
        if s.after_chunk is not None:
            s.after_chunk(done)
        # the first chunk of a process includes compiling: its steps/s would read as the run's speed
        first = done - steps0 == cfg.batches_per_chunk
        sps = None if first else cfg.batches_per_chunk * cfg.steps_per_batch / dt
        if not first:
            timed[0], timed[1] = timed[0] + cfg.batches_per_chunk, timed[1] + dt
        if bar is not None:
            bar.update(cfg.batches_per_chunk)
            bar.set_postfix(sps="compiling" if sps is None else f"{sps:,.0f}", ret=f"{rows[-1]['episodes/return']:.3f}")
        if s.primary:
            _progress_line(cfg, done, sps, progress_lib.eta_seconds(done, cfg.num_batches, *timed), rows[-1])
    if bar is not None:
        bar.close()
    if s.primary:
        _write_done(cfg, out, done, time.perf_counter() - wall0, done - steps0, s.n_dev)
    return pd.DataFrame(rows)


def _metrics_metadata(cfg: TrainConfig, n_dev: int) -> dict:
    """What metrics.parquet records of the run besides its rows: config, code, JAX, devices."""
    return dict(
        config=cfg.to_dict(),
        code_version=io.code_version(),
        jax=jax.__version__,
        device=jax.devices()[0].device_kind,
        devices=n_dev,
        processes=jax.process_count(),
    )


def _write_done(cfg: TrainConfig, out: Path, done: int, wall: float, this_session: int, n_dev: int) -> None:
    """done.json: the run finished its budget (a later `train` on this folder does nothing)."""
    record = dict(
        batches=done,
        train_steps=done * cfg.steps_per_batch,
        wall_seconds=wall,
        batches_this_session=this_session,
        devices=n_dev,
        processes=jax.process_count(),
    )
    io.write_json(record, out / "done.json")


def _open_run_dir(cfg: TrainConfig, out: Path, primary: bool, log) -> bool:
    """Create or check `out` for cfg: a fresh directory gets its config.json; the same run continues; the same
    run with a larger budget is extended (its done.json removed); another run's directory is refused. Returns
    whether the run is already finished."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: is a file, not a run directory")
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.json"
    cfg_dict = cfg.to_dict()
    if cfg_path.exists():
        saved = run_dirs.read_json(cfg_path)
        prev = _saved_config(saved)
        # compared as configs: a run saved before a field existed resumes while that field keeps its default
        if prev is not None and prev != cfg and _continues(prev, cfg):
            # the same run with a larger budget (nothing in a batch depends on the budget): continue it
            log(f"{out}: continuing its {prev.num_batches}-batch run to {cfg.num_batches} batches")
            if primary:
                io.write_json(cfg_dict, cfg_path)
                (out / "done.json").unlink(missing_ok=True)
        elif prev != cfg:
            now = json.loads(json.dumps(cfg_dict, default=str))
            diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
            raise ValueError(f"{out} holds a run with a different config (fields {diff}); use another --out")
    elif primary:
        io.write_json(cfg_dict, cfg_path)
    return (out / "done.json").exists()


def _start(cfg, out: Path, layout, abstract, train_bench, eval_bench, s: _Session):
    """(checkpoint manager, state on the devices, metrics rows so far): the newest checkpoint that passes its
    digest check and restores (a corrupt one is named and set aside), or a fresh state (initial_state, placed
    like a restored one so that fresh and resumed runs share one compile). s: the session's checkpoint spacing,
    whether this process writes files, its log."""
    keep_every, primary, log = s.keep_every, s.primary, s.log
    if layout is None:
        target = run_dirs.on_one_device(abstract)
        place = lambda tree: jax.device_put(tree, jax.local_devices()[0])
    else:
        target = layout.abstract(abstract)
        place = lambda tree: sharding.put(tree, layout.state)
    mngr, step, state = run_dirs.restore_newest_good(out, target, keep_every, log=log, set_aside=primary)
    if step is not None:
        rows = history_until(out / "metrics.parquet", step)
        n_dev = int(layout.mesh.devices.size) if layout is not None else 1
        log(f"resuming {out} from batch {step}/{cfg.num_batches}" + (f" on {n_dev} devices" if layout else ""))
        return mngr, state, rows
    source = run_dirs.pretrained_checkpoint(cfg) if cfg.init_from else None
    # the preparation's episodes over this process's devices (their log is read back on the host, which a
    # multi-process mesh cannot do)
    prep_mesh = layout.mesh if layout is not None and jax.process_count() == 1 else None
    state = place(initial_state(cfg, train_bench, eval_bench, source, mesh=prep_mesh))
    if source is not None and primary:  # which checkpoint it was: its results are keyed by it
        io.write_json(run_dirs.init_record(cfg, source), out / run_dirs.INIT_FILE)
    if keep_every:  # the starting point of evaluation curves (e.g. a fine-tuning run before any update)
        save_checkpoint(mngr, out, 0, state, primary)
    return mngr, state, []


def _check_finite(m: dict, done: int, cfg: TrainConfig, out: Path) -> None:
    def finite(k, v):  # a metric undefined for a batch (no goal in a part, an empty buffer) is NaN there
        v = np.asarray(v)
        if training_results.namespaced(k) in training_results.UNDEFINED_SOMETIMES:
            return not np.isinf(v).any()
        return bool(np.all(np.isfinite(v)))

    if not all(finite(k, v) for k, v in m.items()):
        raise NonFiniteLossError(
            f"non-finite loss or metric in batches {done + 1}-{done + cfg.batches_per_chunk} "
            f"({ {k: float(np.asarray(v).ravel()[0]) for k, v in m.items()} }); the last checkpoint "
            f"(batch {done}, checked against its digest when it is restored) is kept in {out / 'checkpoints'}"
        )


def _split_distributions(cfg: TrainConfig, m: dict) -> tuple[dict, dict]:
    """(scalar metrics, distributions): the method's per-environment values (registry.Method.distributions)
    apart from its per-batch scalars."""
    names = {name for name, _ in registry.method(cfg.method).distributions}
    return {k: v for k, v in m.items() if k not in names}, {k: v for k, v in m.items() if k in names}


def _chunk_distributions(cfg: TrainConfig, done: int, dists: dict) -> list[dict]:
    """Per batch of a chunk that started after batch `done`: its train_steps and each distribution's values
    (leading batch axis, flattened)."""
    steps = lambda i: (done + i + 1) * cfg.steps_per_batch
    return [
        {"train_steps": steps(i), **{k: np.asarray(v[i]).ravel() for k, v in dists.items()}}
        for i in range(cfg.batches_per_chunk)
    ]


def _chunk_rows(cfg: TrainConfig, done: int, m: dict, host: dict) -> list[dict]:
    """One metrics row per batch of a chunk that started after batch `done`: the step counts, the host's
    columns and the method's metrics (leading batch axis) under their namespaced names."""
    rows = []
    for i in range(cfg.batches_per_chunk):
        b = done + i + 1
        rows.append(
            dict(
                batch=b,
                train_steps=b * cfg.steps_per_batch,
                env_steps=b * cfg.env_steps_per_batch,
                **host,
                **{training_results.namespaced(k): float(v[i]) for k, v in m.items()},
            )
        )
    return rows


def save_checkpoint(mngr, out: Path, step: int, state, primary: bool) -> None:
    """Every process writes its shards; the primary then records the checkpoint's digest. A failed write (full
    disk, file-size limit) is an OSError naming the checkpoint: checked before orbax starts (a write that fails
    inside orbax's threads leaves their event loops printing tracebacks), and whatever orbax raised after."""
    where = str(out / "checkpoints")
    need = sum(int(getattr(x, "nbytes", 0)) for x in jax.tree.leaves(state))
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY and limit < need:
        why = f"File too large (the file-size limit, {limit // 1024:,} KiB, is below its {need // 1024:,} KiB)"
        raise OSError(errno.EFBIG, f"cannot write checkpoint {step}: {why}", where)
    free = shutil.disk_usage(out).free
    if free < need:
        why = f"No space left on device ({free // 2**20:,} MiB free, it needs {need // 2**20:,} MiB)"
        raise OSError(errno.ENOSPC, f"cannot write checkpoint {step}: {why}", where)
    try:
        mngr.save(step, args=ocp.args.StandardSave(state))
        mngr.wait_until_finished()
    except Exception as e:  # noqa: BLE001 - orbax / tensorstore report write failures as ValueError and others
        why = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        cause = next((c for c in ("No space left on device", "File too large", "Permission denied") if c in why), why)
        raise OSError(errno.EIO, f"cannot write checkpoint {step}: {cause}", where) from e
    if primary:
        run_dirs.record_digest(out, step)


# metrics columns that describe the host a batch ran on, not what it learned: a run on N devices (or resumed on
# another count) equals the one-device run in every other column
HOST_COLUMNS = ("host/chunk_seconds", "host/devices")


def learning_metrics(metrics: pd.DataFrame) -> pd.DataFrame:
    """A run's metrics without HOST_COLUMNS (files from before a column existed lack it)."""
    return metrics.drop(columns=[c for c in HOST_COLUMNS if c in metrics.columns])


def read_metrics(path: Path) -> pd.DataFrame:
    """A run's metrics.parquet; a truncated or corrupt one is an error naming it."""
    try:
        df = pd.read_parquet(path)
    except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a damaged file
        raise ValueError(f"{path}: not a readable parquet file ({type(e).__name__}); it is truncated or corrupt") from e
    return training_results.with_namespaced_names(df)


def history_until(path: Path, step: int) -> list[dict]:
    """The per-batch metrics of batches 1..step, which a run resumed from batch `step` continues. A missing or
    shortened history is refused: resuming would write only the remaining batches and mark the run done with
    its history silently lost (the metrics cannot be rebuilt from a checkpoint)."""
    if step == 0:
        return read_metrics(path).query("batch <= 0").to_dict("records") if path.exists() else []
    if not path.exists():
        raise ValueError(
            f"{path}: missing, but the run has a checkpoint at batch {step}; its per-batch history cannot be "
            f"rebuilt: restore the file, or train again in a new --out"
        )
    rows = read_metrics(path).query("batch <= @step")
    have = sorted(int(b) for b in rows.batch)
    if have != list(range(1, step + 1)):
        missing = sorted(set(range(1, step + 1)) - set(have))
        raise ValueError(
            f"{path}: holds {len(have)} of the {step} batches the checkpoint has trained (missing "
            f"{missing[:5]}{' ...' if len(missing) > 5 else ''}); restore the file, or train again in a new --out"
        )
    return rows.to_dict("records")


def _progress_line(cfg: TrainConfig, done: int, sps, eta, row: dict) -> None:
    """Under the pipeline, one line per chunk in its progress log (the pipeline streams it to the terminal)."""
    if progress_lib.log_path() is None:
        return
    task = os.environ.get(progress_lib.TASK_ENV) or f"{cfg.method} {cfg.preset} seed={cfg.seed}"
    shown = {k: float(row[k]) for k in registry.method(cfg.method).headline if k in row}
    progress_lib.append(progress_lib.batch_line(task, done, cfg.num_batches, sps, eta, shown))


def _bar(total, initial, enabled):
    # under the pipeline its progress log is the display: a bar would only add lines to the notebook record
    if not enabled or progress_lib.log_path() is not None:
        return None
    return progress_lib.bar(total=total, initial=initial, unit="batch", desc="training", file=sys.stderr)

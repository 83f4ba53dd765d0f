"""Run directories: a run's data split, its checkpoints (orbax) and what they hold, and the checks that let one
run start from another (`init_from`). Read by the driver (resume, initialise) and by evaluation.

Run directory layout:
    config.json       the resolved TrainConfig
    metrics.parquet   one row per batch
    checkpoints/      orbax checkpoints of the method's state: the last two batches, plus every keep_every-th
    checkpoint-digests/<batch>.sha256   each checkpoint's digest of its files, written after it is saved and
                      checked before it is restored (a checkpoint without one is unverified: never restored)
    checkpoints.sha256.json   the digests of run directories written before step 19 (read when a batch has no
                      file of its own)
    corrupt-checkpoints/      checkpoints that failed that check or their restore, set aside
    run.lock          held by the process that trains the run (one at a time)
    done.json         written when the budget is spent
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
import socket
import time
from pathlib import Path

import jax
import orbax.checkpoint as ocp

from ulee_core import benchmarks, config, io, registry, results
from ulee_core import envs as envs_lib
from ulee_core.config import TrainConfig


def load_splits(cfg: TrainConfig):
    """(mu_train, mu_eval) for the run's benchmark and split seed."""
    spec = benchmarks.benchmark_spec(cfg.benchmark)
    bench = envs_lib.load_benchmark(spec.benchmark, num=cfg.num_rulesets, verbose=cfg.num_rulesets >= 100_000)
    return envs_lib.split(bench, cfg.resolved_split_seed)


def manager(out: Path, keep_every: int = 0) -> ocp.CheckpointManager:
    """The last two checkpoints, plus every `keep_every`-th batch for evaluation points (Fig. 3c, 4, 5)."""
    return ocp.CheckpointManager(
        (Path(out) / "checkpoints").absolute(),
        options=ocp.CheckpointManagerOptions(
            max_to_keep=2, keep_period=keep_every or None, create=True, enable_async_checkpointing=False
        ),
    )


DIGESTS = "checkpoints.sha256.json"  # before step 19: {batch: sha256} of every checkpoint in one file
DIGEST_DIR = "checkpoint-digests"  # one <batch>.sha256 per checkpoint: losing a file loses one proof
SET_ASIDE = "corrupt-checkpoints"  # where a checkpoint that failed its check is moved (kept for inspection)


class CorruptCheckpointError(ValueError):
    """A checkpoint that fails its integrity check or its restore, or has no digest to check."""


def checkpoint_digest(out, step: int) -> str:
    """sha256 over the relative paths and bytes of every file of checkpoint `step` (sorted)."""
    root = Path(out) / "checkpoints" / str(step)
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(root)).encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def digest_path(out, step: int) -> Path:
    return Path(out) / DIGEST_DIR / f"{step}.sha256"


def recorded_digest(out, step: int) -> str | None:
    """The digest written with checkpoint `step`: its own file, else the older shared file's entry (ignored when
    that file is damaged: its batches are then unverified). None when there is none."""
    own = digest_path(out, step)
    if own.exists():
        text = own.read_text().strip()
        return text if len(text) == 64 else None  # a truncated digest proves nothing
    legacy = Path(out) / DIGESTS
    if legacy.exists():
        try:
            return json.loads(legacy.read_text()).get(str(step))
        except (ValueError, AttributeError):
            return None
    return None


def record_digest(out, step: int) -> None:
    """Write checkpoint `step`'s digest file (after the checkpoint is saved), and drop the files of checkpoints
    orbax has since removed."""
    out = Path(out)
    io.write_text(digest_path(out, step), checkpoint_digest(out, step) + "\n")
    kept = {d.name for d in (out / "checkpoints").iterdir() if d.is_dir()}
    for f in (out / DIGEST_DIR).glob("*.sha256"):
        if f.stem not in kept:
            f.unlink(missing_ok=True)


def restore(mngr: ocp.CheckpointManager, out, step: int, target):
    """Checkpoint `step` onto `target`, after its digest check. Raises CorruptCheckpointError naming it if the
    check or the restore fails, or if it has no digest (unverified: a crash between save and digest, or a lost
    digest file)."""
    where = Path(out) / "checkpoints" / str(step)
    want = recorded_digest(out, step)
    if want is None:
        raise CorruptCheckpointError(
            f"checkpoint {where}: unverified, no digest in {digest_path(out, step)} (lost, or the run stopped "
            "between saving it and its digest)"
        )
    if checkpoint_digest(out, step) != want:
        raise CorruptCheckpointError(f"checkpoint {where}: its files differ from the digest written with it")
    try:
        return mngr.restore(step, args=ocp.args.StandardRestore(target))
    except Exception as e:  # noqa: BLE001 - orbax raises many types for missing or truncated files
        raise CorruptCheckpointError(f"checkpoint {where} does not restore ({type(e).__name__})") from e


def restore_newest_good(out, target, keep_every: int = 0, log=print, set_aside: bool = True):
    """(manager, batch, state) of the newest checkpoint that passes restore(); each one that fails is named,
    moved to <out>/corrupt-checkpoints/ (set_aside: so that training can write that batch again) and skipped.
    (manager, None, None) when the run has no checkpoint; an error when it has some but none is intact."""
    out = Path(out)
    mngr = manager(out, keep_every)
    failed = []
    for step in sorted(mngr.all_steps(), reverse=True):
        try:
            return mngr, step, restore(mngr, out, step, target)
        except CorruptCheckpointError as e:
            failed.append(step)
            log(f"{e}: skipped" + (f", moved to {out / SET_ASIDE}" if set_aside else ""))
            if set_aside:
                (out / SET_ASIDE).mkdir(exist_ok=True)
                os.replace(out / "checkpoints" / str(step), out / SET_ASIDE / f"{step}-{time.time_ns()}")
                mngr = manager(out, keep_every)  # it lists the steps it found when created
    if failed:
        raise CorruptCheckpointError(f"no intact checkpoint in {out / 'checkpoints'} (failed: {failed})")
    return mngr, None, None


LOCK = "run.lock"  # held (fcntl) by the process training the run; the kernel releases it when that process dies


class RunDirInUse(ValueError):
    """Another live process trains in this run directory."""


@contextlib.contextmanager
def hold_run_dir(out):
    """Hold <out>/run.lock for the life of a run. A second process refuses at once, in one line naming the
    holder's host and pid; a lock left by a dead process is free again (the kernel dropped it), so it is taken
    over without a word."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    f = open(out / LOCK, "a+")
    try:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            raise RunDirInUse(f"{out}: in use by {holder}; wait for it to finish or stop it") from None
        f.seek(0)
        f.truncate()
        f.write(f"host {socket.gethostname()} pid {os.getpid()} (since {time.strftime('%Y-%m-%d %H:%M:%S')})\n")
        f.flush()
        yield
    finally:
        f.close()  # releases the lock


def checkpoint_steps(out) -> list[int]:
    """Batches with a kept checkpoint in a run directory (a shipped checkpoint: its one batch), ascending."""
    if is_shipped(out):
        return [int(read_json(Path(out) / SHIPPED)["batch"])]
    return sorted(manager(Path(out)).all_steps())


# ---- shipped checkpoints: a run's parameters without its optimiser state, small enough for git -----------------
# <dir>/config.json (the run's), <dir>/params.msgpack (every leaf of the state under a `params` field: the
# policy's and, for ULEE, the goal search's and the Difficulty Predictor's networks), <dir>/shipped.json (batch,
# training steps, the file's sha256, what is left out). It is evaluated, fine-tuned from and inspected like a
# run directory; pre-training cannot resume from it (no optimiser state, no environment carry).

SHIPPED = results.SHIPPED_RECORD
PARAMS = "params.msgpack"


def is_shipped(path) -> bool:
    return (Path(path) / SHIPPED).exists()


def _param_path(path) -> bool:
    """A leaf of the state that is a network's parameter (not an optimiser's moment, not a carry)."""
    names = [str(getattr(k, "name", getattr(k, "key", k))) for k in path]
    return "params" in names and not any(n.startswith("opt_state") for n in names)


def _key(path) -> str:
    return jax.tree_util.keystr(path)


def ship(run_dir, out, step: int | None = None, log=print) -> Path:
    """Write run_dir's checkpoint (`step`, default the newest intact one) as a shipped checkpoint in `out`:
    parameters only, with the run's config, its batch and training steps, and the file's sha256."""
    import flax.serialization
    import numpy as np

    src = load_state(run_dir, step=step, log=log)
    leaves = jax.tree_util.tree_flatten_with_path(src.state)[0]
    params = {_key(p): np.asarray(jax.device_get(v)) for p, v in leaves if _param_path(p)}
    if not params:
        raise ValueError(f"{run_dir}: its state has no parameters to ship")
    out = Path(out)
    io.write_text(out / "config.json", (Path(run_dir) / "config.json").read_text())
    io.atomic(out / PARAMS, lambda tmp: Path(tmp).write_bytes(flax.serialization.msgpack_serialize(params)))
    record = dict(
        batch=int(src.step),
        train_steps=int(src.step) * src.config.steps_per_batch,
        method=src.config.method,
        sha256={PARAMS: io.sha256_file(out / PARAMS), "config.json": io.sha256_file(out / "config.json")},
        leaves=len(params),
        bytes=int(sum(v.nbytes for v in params.values())),
        left_out="optimiser state and environment carry: evaluate and fine-tune from it; pre-training cannot resume",
        source=Path(run_dir).name,
    )
    io.write_json(record, out / SHIPPED)
    return out


def _load_shipped(out: Path, step: int | None, log=print) -> Checkpoint:
    """A shipped checkpoint as a Checkpoint: the method's freshly initialised state (its pure init from the
    run's seed) with every parameter replaced by the shipped one; the files checked against their sha256."""
    import flax.serialization
    import numpy as np

    record = read_json(out / SHIPPED)
    for name, want in record["sha256"].items():
        if io.sha256_file(out / name) != want:
            raise CorruptCheckpointError(f"shipped checkpoint {out / name}: its bytes differ from {out / SHIPPED}")
    if step is not None and step != record["batch"]:
        raise ValueError(f"{out}: a shipped checkpoint of batch {record['batch']}; allowed values: [{record['batch']}]")
    cfg = load_config(out)
    train_bench, eval_bench = load_splits(cfg)
    state = registry.implementation(cfg.method).init_state(cfg, train_bench, eval_bench, jax.random.key(cfg.seed))
    params = flax.serialization.msgpack_restore((out / PARAMS).read_bytes())
    leaves, tree = jax.tree_util.tree_flatten_with_path(state)
    filled, used = [], 0
    for p, v in leaves:
        if _param_path(p):
            shipped = params[_key(p)]
            if shipped.shape != v.shape or shipped.dtype != v.dtype:
                raise ValueError(f"{out / PARAMS}: {_key(p)} is {shipped.dtype}{list(shipped.shape)}, the run's "
                                 f"network needs {v.dtype}{list(v.shape)}")  # fmt: skip
            filled.append(jax.numpy.asarray(np.asarray(shipped)))
            used += 1
        else:
            filled.append(v)
    if used != len(params):
        raise ValueError(f"{out / PARAMS}: {len(params) - used} parameters the run's network does not have")
    return Checkpoint(config=cfg, state=jax.tree_util.tree_unflatten(tree, filled), step=int(record["batch"]))


def load_config(out: str | os.PathLike) -> TrainConfig:
    out = Path(out)
    if not (out / "config.json").exists():
        raise FileNotFoundError(f"{out} is not a training run directory (no config.json)")
    return config.from_dict(read_json(out / "config.json"))


def read_json(path: Path) -> dict:
    """A run directory's JSON file; a truncated or corrupt one is a ValueError naming it."""
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(
            f"{path}: not valid JSON ({e.msg} at line {e.lineno}); the file is truncated or corrupt"
        ) from e


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """One checkpoint of a run."""

    config: TrainConfig
    state: object
    """The method's state (extrinsic_ppo.TrainerState, ulee.ULEEState, diayn.DIAYNState); `.policy` is the policy."""
    step: int
    """Batches completed."""


def abstract_state(cfg: TrainConfig, train_bench, eval_bench):
    """The shapes of a method's state (its pure init under jax.eval_shape): the restore target of checkpoints."""
    init = lambda: registry.implementation(cfg.method).init_state(
        cfg, train_bench, eval_bench, jax.random.key(cfg.seed)
    )
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, jax.eval_shape(init))


def on_one_device(abstract, device=None):
    """A restore target on one device (default: this process's first; in a multi-process run jax.devices()[0]
    is process 0's, which no other process can address): checkpoints written on any number of devices or
    processes restore onto it."""
    one = jax.sharding.SingleDeviceSharding(device or jax.local_devices()[0])
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=one), abstract)


def load_state(out: str | os.PathLike, step: int | None = None, log=print) -> Checkpoint:
    """The latest intact checkpoint (or batch `step`, which must be intact) of a run directory."""
    out = Path(out)
    if is_shipped(out):
        return _load_shipped(out, step, log)
    cfg = load_config(out)
    train_bench, eval_bench = load_splits(cfg)
    mngr = manager(out)
    steps = sorted(mngr.all_steps())
    if not steps:
        raise FileNotFoundError(f"no checkpoint in {out / 'checkpoints'}")
    if step is not None and step not in steps:
        raise ValueError(f"no checkpoint for batch {step} in {out}; allowed values: {steps}")
    target = on_one_device(abstract_state(cfg, train_bench, eval_bench))
    if step is None:  # the newest intact one (read-only: a corrupt one is named and left where it is)
        _, step, state = restore_newest_good(out, target, set_aside=False, log=log)
    else:
        state = restore(mngr, out, step, target)
    return Checkpoint(config=cfg, state=state, step=step)


INIT_FILE = "init.json"  # the checkpoint of init_from a run started from (batch and training steps)


def init_record(cfg: TrainConfig, src: Checkpoint) -> dict:
    """What a run initialised from `src` (its pretrained_checkpoint) writes in its INIT_FILE."""
    return dict(init_from=cfg.init_from, step=int(src.step), train_steps=int(src.step) * src.config.steps_per_batch)


def init_steps(run_dir) -> int:
    """Training steps of the checkpoint a run started from: 0 for a run trained from scratch, -1 for an
    initialised run that predates its INIT_FILE (not recorded)."""
    cfg = load_config(run_dir)
    if not cfg.init_from:
        return 0
    path = Path(run_dir) / INIT_FILE
    return int(read_json(path)["train_steps"]) if path.exists() else -1


def pretrained_variables(cfg: TrainConfig):
    """The policy variables of cfg.init_from's checkpoint (pretrained_checkpoint)."""
    return pretrained_checkpoint(cfg).state.policy.variables


def pretrained_checkpoint(cfg: TrainConfig) -> Checkpoint:
    """cfg.init_from's checkpoint of batch cfg.init_step (-1: the latest intact one), checked against cfg's
    method, network and data split."""
    src = load_state(cfg.init_from, step=None if cfg.init_step < 0 else cfg.init_step)
    src_cfg = src.config
    allowed = registry.method(cfg.method).init_from
    if src_cfg.method not in allowed:
        raise ValueError(
            f"init_from={cfg.init_from!r} holds a {src_cfg.method!r} run; method {cfg.method!r} "
            f"starts from one of {list(allowed)}"
        )
    split = lambda c: (benchmarks.benchmark_spec(c.benchmark).benchmark, c.num_rulesets, c.resolved_split_seed)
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
    return src

"""Command line: python -m ulee_core.train --method rl2 --preset tiny --seed 0 --out DIR [--set FIELD=VALUE ...]

Run again with the same DIR to resume after an interruption; a finished run says so and exits.

Several devices: `--devices N` splits the environment axis over N devices (default: all of them). On a CPU-only
machine N > 1 makes N virtual CPU devices (XLA's host platform), which is how the tests exercise this path.
Several hosts: start one process per host with `--coordinator HOST:PORT --num-processes P --process-id I`
(or the environment variables JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID), or `--distributed`
alone where JAX detects the cluster itself (SLURM, Open MPI); every process runs the same command with the same
--out on a shared file system. Process 0 writes the metrics and the progress bar; every process writes its
checkpoint shards.
"""

from __future__ import annotations

import os
import sys

# JAX-free at import: the distributed runtime and the CPU device count must be set before any module that
# starts JAX's backends (xminigrid does at import) is loaded
from ulee_core import cli, registry


def parse(argv=None):
    ap = cli.ArgumentParser(prog="python -m ulee_core.train", description=__doc__.split("\n")[0])
    ap.add_argument("--method", required=True, help=f"one of {list(registry.METHODS)}")
    ap.add_argument("--preset", default="cpu", help="tiny, cpu or paper (ulee_core.config.PRESETS)")
    ap.add_argument("--benchmark", default=None, help="an XLand benchmark of ulee_core.benchmarks.BENCHMARKS")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="run directory (checkpoints, metrics.parquet)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a config field, e.g. --set total_steps=1e6 --set ppo.lr=1e-4",
    )
    ap.add_argument(
        "--keep-every",
        type=int,
        default=0,
        help="also keep the checkpoint of every N-th batch (evaluation points); 0 keeps the last two",
    )
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--devices", type=int, default=None, help="devices over all processes (default: all)")
    dist = ap.add_argument_group("several processes (jax.distributed)")
    dist.add_argument("--coordinator", default=os.environ.get("JAX_COORDINATOR_ADDRESS"), help="HOST:PORT of process 0")
    dist.add_argument("--num-processes", type=int, default=_env_int("JAX_NUM_PROCESSES"))
    dist.add_argument("--process-id", type=int, default=_env_int("JAX_PROCESS_ID"))
    dist.add_argument("--distributed", action="store_true", help="jax.distributed.initialize() with cluster detection")
    return ap.parse_args(argv)


def _env_int(name):
    value = os.environ.get(name)
    return None if value in (None, "") else int(value)


def start_runtime(devices: int | None, coordinator=None, num_processes=None, process_id=None, auto=False) -> None:
    """Before JAX's backends start: join the distributed runtime if asked, and on CPU provide the virtual
    devices --devices needs (harmless where an accelerator is the default backend)."""
    import jax

    from ulee_core import sharding

    procs = 1
    if coordinator or auto:
        if coordinator and (num_processes is None or process_id is None):
            raise ValueError(
                "--coordinator needs --num-processes and --process-id (or JAX_NUM_PROCESSES/JAX_PROCESS_ID)"
            )
        procs = num_processes or 1
        if devices and devices > procs:
            sharding.start_cpu_devices(-(-devices // procs))  # this process's share
        jax.distributed.initialize(coordinator, num_processes, process_id)
    else:
        sharding.start_cpu_devices(devices)


def main(argv=None) -> int:
    args = parse(argv)
    try:
        start_runtime(args.devices, args.coordinator, args.num_processes, args.process_id, args.distributed)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    import jax

    from ulee_core import config as config
    from ulee_core import driver

    overrides = {}
    for item in args.set:
        if "=" not in item:
            print(f"error: --set expects FIELD=VALUE, got {item!r}", file=sys.stderr)
            return 2
        k, v = item.split("=", 1)
        overrides[k] = v
    overrides["seed"] = args.seed
    if args.benchmark:
        overrides["benchmark"] = args.benchmark
    try:
        cfg = config.preset(args.method, args.preset, **overrides)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        metrics = driver.train(
            cfg, args.out, progress=not args.no_progress, keep_every=args.keep_every, devices=args.devices
        )
    except ValueError as e:
        if "devices" not in str(e) and "--coordinator" not in str(e):
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    if len(metrics) and jax.process_index() == 0:
        last = metrics.iloc[-1]
        print(
            f"{cfg.method} {cfg.preset} seed={cfg.seed}: batch {int(last.batch)}/{cfg.num_batches}, "
            f"train_steps={int(last.train_steps):,}, episodes/return={last['episodes/return']:.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))

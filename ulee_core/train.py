"""Command line: python -m ulee_core.train --method rl2 --preset tiny --seed 0 --out DIR [--set FIELD=VALUE ...]

Run again with the same DIR to resume after an interruption; a finished run says so and exits.
"""

from __future__ import annotations

import argparse
import sys

from ulee_core import config as config_lib
from ulee_core import driver


def parse(argv=None):
    ap = argparse.ArgumentParser(prog="python -m ulee_core.train", description=__doc__.split("\n")[0])
    ap.add_argument("--method", required=True, help=f"one of {list(config_lib.METHODS)}")
    ap.add_argument("--preset", default="cpu", help=f"one of {list(config_lib.PRESETS)}")
    ap.add_argument("--benchmark", default=None, help="one of " + ", ".join(sorted(config_lib.BENCHMARKS)))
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
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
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
        cfg = config_lib.preset(args.method, args.preset, **overrides)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    metrics = driver.train(cfg, args.out, progress=not args.no_progress, keep_every=args.keep_every)
    if len(metrics):
        last = metrics.iloc[-1]
        print(
            f"{cfg.method} {cfg.preset} seed={cfg.seed}: batch {int(last.batch)}/{cfg.num_batches}, "
            f"train_steps={int(last.train_steps):,}, episode_return={last.episode_return:.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

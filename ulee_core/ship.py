"""Ship a run's checkpoint with the results: parameters only (runs.ship), into
results/<preset>/checkpoints/<run>/ (or --out), its sha256 recorded; evaluate, finetune's init_from,
inspect_run and the pipeline read it wherever they read a run directory.

    python -m ulee_core.ship runs/cpu/ulee-adversarial-bounded-f_counts-4rooms-trivial-seed0 --step 96
"""

from __future__ import annotations

import sys
from pathlib import Path

from ulee_core import cli, results
from ulee_core import runs as run_dirs


def main(argv=None):
    ap = cli.ArgumentParser(prog="python -m ulee_core.ship", description=__doc__.split("\n")[0])
    ap.add_argument("run", help="a training run directory")
    ap.add_argument("--step", type=int, default=-1, help="the batch to ship (-1: the newest intact checkpoint)")
    ap.add_argument("--results", default="results", help="results root (the checkpoint goes under <preset>/)")
    ap.add_argument("--out", default=None, help="output folder (default: <results>/<preset>/checkpoints/<run>)")
    args = ap.parse_args(argv)
    run = Path(args.run)
    if not (run / "config.json").exists():
        ap.error(f"run: {run} is not a run directory (no config.json)")
    cfg = run_dirs.load_config(run)
    out = Path(args.out) if args.out else Path(args.results) / cfg.preset / results.SHIPPED_DIR / run.name
    run_dirs.ship(run, out, step=None if args.step < 0 else args.step)
    size = sum(f.stat().st_size for f in out.iterdir())
    print(f"shipped {run} to {out} ({size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    sys.exit(cli.run(main))

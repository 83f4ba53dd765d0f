"""Behaviour snapshot for refactors: the tiny-preset metrics of every method and the results of the tiny
pipeline, written from one commit and compared bit for bit with another's.

    python bench/behaviour_snapshot.py --out snapshots/before             # run at the old commit
    python bench/behaviour_snapshot.py --out snapshots/after              # run at the new commit
    python bench/behaviour_snapshot.py --compare snapshots/before snapshots/after

`--out` trains rl2, ppo, rnd, diayn, ulee, finetune_meta and finetune_diayn at the tiny preset (the finetune
methods from the tiny ulee / diayn runs) under OUT/runs and runs `pipeline --preset tiny` with OUT as its working
directory (OUT/results). `--compare` checks every metrics.parquet and every results parquet: the same files, the
same columns, bit-identical values (wall-clock columns and rows and metadata excepted; metrics written under
the flat names of older commits are compared under their namespaced names). Exit status 1 on a difference.
"""

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

METHODS = ("rl2", "ppo", "rnd", "diayn", "ulee", "finetune_meta", "finetune_diayn")
INIT_FROM = {"finetune_meta": "ulee", "finetune_diayn": "diayn"}


def snapshot(out: Path):
    from ulee_core import config, driver, pipeline

    runs = out / "runs"
    for m in METHODS:
        extra = {"init_from": str(runs / INIT_FROM[m])} if m in INIT_FROM else {}
        driver.train(config.preset(m, "tiny", **extra), runs / m, progress=False)
        print(f"{m}: trained", flush=True)
    pipeline.run("tiny", cwd=out, log=print)


def _files(root: Path):
    return {
        str(p.relative_to(root)): p
        for p in sorted(root.rglob("*.parquet"))
        if "checkpoints" not in p.parts and ".notebooks" not in p.parts
    }


def compare(a: Path, b: Path) -> int:
    import numpy as np
    import pandas as pd

    from ulee_core.driver import HOST_COLUMNS
    from ulee_core.training_results import with_namespaced_names

    def read(path: Path):
        df = pd.read_parquet(path)
        if path.name == "metrics.parquet":  # a run directory's: flat names of older commits read as namespaced
            df = with_namespaced_names(df)
        if "metric" in df.columns:  # training results: the host's wall clock is not behaviour
            df = df[~df.metric.str.startswith("host/")].reset_index(drop=True)
        return df

    fa, fb = _files(a), _files(b)
    problems = [f"only in {a}: {n}" for n in sorted(set(fa) - set(fb))]
    problems += [f"only in {b}: {n}" for n in sorted(set(fb) - set(fa))]
    for name in sorted(set(fa) & set(fb)):
        x, y = read(fa[name]), read(fb[name])
        if list(x.columns) != list(y.columns) or len(x) != len(y):
            problems.append(
                f"{name}: columns or rows differ ({list(x.columns)} x {len(x)} vs {list(y.columns)} x {len(y)})"
            )
            continue
        for col in x.columns:
            if col in HOST_COLUMNS:  # how long and on how many devices, not what was learned
                continue
            u, v = x[col].to_numpy(), y[col].to_numpy()
            same = np.array_equal(u, v, equal_nan=True) if u.dtype.kind == "f" else np.array_equal(u, v)
            if not same:
                problems.append(f"{name}: column {col!r} differs")
    for p in problems:
        print("DIFF", p)
    print(
        f"compared {len(set(fa) & set(fb))} parquet files: "
        + ("bit-identical" if not problems else f"{len(problems)} differences")
    )
    return 1 if problems else 0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="write a snapshot here")
    ap.add_argument("--compare", nargs=2, default=None, metavar=("BEFORE", "AFTER"))
    args = ap.parse_args()
    if bool(args.out) == bool(args.compare):
        ap.error("give exactly one of --out or --compare")
    if args.out:
        snapshot(Path(args.out).resolve())
        return 0
    return compare(Path(args.compare[0]), Path(args.compare[1]))


if __name__ == "__main__":
    sys.exit(main())

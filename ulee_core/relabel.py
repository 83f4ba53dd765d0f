"""Renaming a variant in committed results: when a preset's default changes (step 18: the cpu preset's Difficulty
Predictor schedule), the results of the old default become a named variant (e.g. ULEE's
"adversarial+bounded" -> "adversarial+bounded+dp-buffer10-epochs4-mb8"), so that the new default's runs never
share their keys. Only the `ablation` column and the file's place change; every value stays as written, the
metadata keeps its provenance and says what the file was called, and the folder's digests follow the move.
No JAX.

    python -m ulee_core.relabel --preset cpu --method ulee --schedule buffer10-epochs4-mb8 [--dry-run]

renames every variant of a method's results that was trained with a former schedule of its preset, and retires
the pipeline's records of the tasks that trained or read those runs (their markers and executed notebooks
move to <results>/records/<preset>/retired/<schedule>/), so that the pipeline runs them again with the preset's
new schedule while the old results stay, under their new names, for every figure and the report.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from ulee_core import calibration_results, cli, config, io, results, training_results


def _places(root, preset: str):
    """(file, reader, its key under root) for every keyed results file of a preset."""
    base = results.preset_root(root, preset)
    for f in sorted(base.glob("*/*.parquet")):
        folder = f.parent.name
        if folder in results.PROTOCOLS:
            yield f, results.read, lambda df: results.key_of(df)
        elif folder == "training":
            yield f, training_results.read, training_results.key_of
        elif folder == "calibration":
            yield (
                f,
                calibration_results.read,
                lambda df: calibration_results.file_name(**calibration_results.key_of(df)),
            )


def relabel_ablation(root, preset: str, method: str, old: str, new: str, log=print) -> list[tuple[Path, Path]]:
    """Every keyed results file of `preset` whose rows are `method`'s variant `old` (fine-tuning from it
    included: results name a fine-tuned policy by its source) rewritten as variant `new` at its new key.
    Values, dtypes and metadata are kept (plus `relabelled_from`: the old file name). Returns (old, new) paths.
    A target that exists already with other rows is an error, and then nothing is moved."""
    if not new or new == old:
        raise ValueError(f"new={new!r}: give another variant name than {old!r}")
    root = Path(root)
    planned = []
    for f, read, key in _places(root, preset):
        df = read(f)
        if df.empty or set(df.method.unique()) != {method} or set(df.ablation.unique()) != {old}:
            continue
        moved = df.assign(ablation=new)
        target = root / key(moved)
        if target.exists() and not read(target).equals(moved):
            raise FileExistsError(f"{target}: exists with other rows than the relabelled {f}; nothing was moved")
        planned.append((f, target, moved))
    for f, target, moved in planned:
        meta = {**io.read_parquet_metadata(f), "relabelled_from": str(f.relative_to(root))}
        io.write_parquet(moved.reset_index(drop=True), target, metadata=meta)
        io.record_digest(target)
        f.unlink()
        io.forget_digest(f)
        log(f"{f} -> {target}")
    return [(f, t) for f, t, _ in planned]


def variants_of(root, preset: str, method: str) -> list[str]:
    """The variants of `method` in a preset's results that carry no schedule suffix ("+dp-..."): those named
    by the preset's own schedule, and so the ones a change of that schedule renames."""
    found = set()
    for f, read, _ in _places(Path(root), preset):
        df = read(f)
        if not df.empty and set(df.method.unique()) == {method}:
            found |= {a for a in df.ablation.unique() if not config.split_schedule(a)[1]}
    return sorted(found)


def _reads_method(marker: dict, preset: str, method: str) -> bool:
    """Did this pipeline task train a run of `method` or read one? (Its parameters say: the method it trains,
    or a run directory of the method's, runs/<preset>/<method>-..., as checkpoint, run_dir or init_from.)"""
    params = marker.get("params", {})
    if marker.get("notebook") == "pretrain" and params.get("method") == method:
        return True
    return any(
        isinstance(v, str) and Path(v).parent.name == preset and Path(v).name.startswith(f"{method}-")
        for v in params.values()
    )


def retire_records(records: Path, preset: str, method: str, schedule: str, log=print) -> list[str]:
    """Move the markers (and executed notebooks) of every finished task that trained or read a run of `method`
    into records/retired/<schedule>/: the pipeline then runs those tasks again. Returns the tasks retired."""
    records = Path(records)
    into = records / "retired" / schedule
    retired = []
    for marker in sorted(records.glob("*.done.json")):
        m = json.loads(marker.read_text())
        if not _reads_method(m, preset, method):
            continue
        into.mkdir(parents=True, exist_ok=True)
        task = marker.name.removesuffix(".done.json")
        for f in (records / f"{task}.ipynb", marker):  # the marker last: a crash leaves it, and it is redone
            if f.exists():
                os.replace(f, into / f.name)
        retired.append(task)
        log(f"retired {task} -> {into}")
    return retired


def relabel_schedule(root, preset: str, method: str, schedule: str, log=print) -> dict:
    """The change of a preset's Difficulty Predictor schedule, for results trained with the former one,
    `schedule`: every variant v of `method` without a schedule suffix becomes v+dp-<schedule> (relabel_ablation)
    and the records of the tasks behind them retire (retire_records). Refused while the preset still trains
    with `schedule`: the plain names would then be right. Returns {"moved": [(old, new) paths], "retired": [...]}."""
    config.parse_schedule(schedule)  # a malformed name fails here, naming the form
    if config.preset_schedule(preset) == schedule:
        raise ValueError(
            f"schedule={schedule!r} is the {preset} preset's own schedule: its results are named without it; "
            "give the schedule the preset trained with before its change"
        )
    moved = []
    for old in variants_of(root, preset, method):
        moved += relabel_ablation(root, preset, method, old, f"{old}+dp-{schedule}", log)
    retired = retire_records(Path(root) / "records" / preset, preset, method, schedule, log)
    return {"moved": moved, "retired": retired}


def main(argv=None):
    ap = cli.ArgumentParser(prog="python -m ulee_core.relabel", description=__doc__.split("\n")[0])
    ap.add_argument("--preset", required=True, choices=list(config.PRESETS))
    ap.add_argument("--method", required=True, help="the method whose results were trained with --schedule")
    ap.add_argument("--schedule", required=True, help="the former schedule, e.g. buffer10-epochs4-mb8")
    ap.add_argument("--results", default="results", help="results root")
    ap.add_argument("--dry-run", action="store_true", help="list the variants that would be renamed")
    args = ap.parse_args(argv)
    if args.dry_run:
        for v in variants_of(args.results, args.preset, args.method):
            print(f"would rename {args.method} {v} -> {v}+dp-{args.schedule}")
        return 0
    done = relabel_schedule(args.results, args.preset, args.method, args.schedule)
    print(f"renamed {len(done['moved'])} results files, retired {len(done['retired'])} tasks' records")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))

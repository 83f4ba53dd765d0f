"""Renaming a variant in committed results: when a preset's default changes (step 18: the cpu preset's Difficulty
Predictor schedule), the results of the old default become a named variant (e.g. ULEE's
"adversarial+bounded" -> "adversarial+bounded+dp-buffer10-epochs4-mb8"), so that the new default's runs never
share their keys. Only the `ablation` column and the file's place change; every value stays as written, the
metadata keeps its provenance and says what the file was called, and the folder's digests follow the move.
No JAX.
"""

from __future__ import annotations

from pathlib import Path

from ulee_core import calibration_results, io, results, training_results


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

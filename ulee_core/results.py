"""The results schema: tidy parquet files, one per (preset, protocol, method, ablation, benchmark, goal mapping,
evaluation benchmark, seed, checkpoint), validated on write and on read, and a loader for any selection
(docs/results-schema.md). Each preset's files live under their own root, <results>/<preset>/.

One row = one episode of one evaluation lifetime.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from ulee_core import cli, io, protocols, registry
from ulee_core.config import PRESETS
from ulee_core.registry import RANDOM

PROTOCOLS = protocols.PROTOCOLS  # the table itself: a protocol added as a row is allowed at once

# column -> (pandas dtype, meaning)
COLUMNS: dict[str, tuple[str, str]] = {
    "method": ("object", "training method: the random policy or a method of registry.RESULT_METHODS"),
    "ablation": ("object", "variant within the method, e.g. 'adversarial+bounded' for ULEE; '' when none"),
    "benchmark": ("object", "training benchmark (ulee_core.benchmarks.BENCHMARKS key); '' for the random policy"),
    "goal_mapping": ("object", "goal mapping of the method ('f_counts' / 'f_grid'); '' when unused"),
    "seed": ("int64", "training seed (the evaluation seed is derived from it, identical across methods)"),
    "preset": ("object", f"preset of the evaluated run, one of {PRESETS}"),
    "train_steps": ("int64", "training steps of the evaluated checkpoint (0 for random)"),
    "init_steps": (
        "int64",
        "training steps of the pre-trained checkpoint a fine-tuning run started from (0: trained from scratch; "
        "-1: not recorded, files written before the column existed)",
    ),
    "protocol": ("object", f"evaluation protocol, one of {tuple(PROTOCOLS)}"),
    "eval_benchmark": ("object", "benchmark or MiniGrid environment the evaluation ran on"),
    "env_index": ("int64", "index of the evaluation environment (lifetime) within the file"),
    "episode": ("int64", "episode number within the lifetime, 1-based"),
    "return": ("float64", "episode return (1 - 0.9 t/max_steps on success, else 0)"),
    "success": ("bool", "the episode reached its goal"),
    "length": ("int64", "steps in the episode"),
}
CATEGORICAL = {"method": registry.RESULT_METHODS, "protocol": PROTOCOLS, "preset": PRESETS}  # the table itself:
# a method registered later (registry.register) is allowed as soon as it is
REQUIRED_METADATA = ("code_version", "config", "wall_seconds", "created")


@dataclasses.dataclass(frozen=True)
class RunKey:
    """Which run a result belongs to: the identifying columns of a results file (the method as results name it:
    a fine-tuned policy carries its source's). One type for the three places that name runs: evaluations stamp
    their rows with it (`evaluate.run_ident`), plans declare what each task writes (`Output`), figures draw
    series of it (`figures.Series`)."""

    method: str
    """Results method id (the random policy or a method of registry.RESULT_METHODS)."""
    ablation: str = ""
    """The method's variant (ULEE's ablation); "" for one without variants."""
    goal_mapping: str = ""
    """Goal mapping of a pre-training method; "" when unused."""
    benchmark: str = ""
    """Training benchmark (the random policy: where it was evaluated)."""
    seed: int = 0
    """Training seed."""

    def columns(self) -> dict:
        """The results columns it fills: method, ablation, goal_mapping, benchmark, seed."""
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class Output:
    """One results series a task writes: a protocol's results of one run."""

    protocol: str
    key: RunKey


class SchemaError(ValueError):
    """A results frame or file does not follow docs/results-schema.md."""


def initialised() -> list[str]:
    """The protocols of runs that may start from a pre-trained checkpoint (ProtocolSpec.initialised)."""
    return [name for name, spec in PROTOCOLS.items() if spec.initialised]


def _legacy_init_steps(df: pd.DataFrame) -> pd.DataFrame:
    """A frame written before `init_steps` existed: 0 where the run cannot have been initialised (every
    protocol but fine-tuning, and the methods fine-tuned from scratch), -1 (not recorded) elsewhere."""
    df = df.copy()
    from_pretrained = df.protocol.isin(initialised()) & df.method.isin(registry.pretraining_methods())
    df["init_steps"] = np.where(from_pretrained, -1, 0).astype(np.int64)
    return df


def validate(df: pd.DataFrame, where: str = "results") -> pd.DataFrame:
    """Check columns, dtypes and categorical values; returns the frame with the schema's column order. A frame
    without `init_steps` (written before it existed) gets it by the legacy rule (_legacy_init_steps)."""
    if "init_steps" not in df.columns and {"protocol", "method"} <= set(df.columns):
        df = _legacy_init_steps(df)
    missing = [c for c in COLUMNS if c not in df.columns]
    if missing:
        raise SchemaError(f"{where}: missing column(s) {missing}; the schema's columns are {list(COLUMNS)}")
    extra = [c for c in df.columns if c not in COLUMNS]
    if extra:
        raise SchemaError(f"{where}: unknown column(s) {extra}; the schema's columns are {list(COLUMNS)}")
    for col, (dtype, _) in COLUMNS.items():
        got = df[col].dtype
        ok = (pd.api.types.is_string_dtype(got) or got == object) if dtype == "object" else str(got) == dtype  # noqa: E721
        if not ok:
            raise SchemaError(f"{where}: column {col!r} has dtype {got}, expected {dtype}")
    for col, allowed in CATEGORICAL.items():
        bad = sorted(set(df[col].unique()) - set(allowed))
        if bad:
            raise SchemaError(f"{where}: unknown {col} value(s) {bad}; allowed values: {list(allowed)}")
    if len(df) and (df["episode"] < 1).any():
        raise SchemaError(f"{where}: column 'episode' is 1-based; found values < 1")
    df = df[list(COLUMNS)].copy()
    for col, (dtype, _) in COLUMNS.items():  # one string dtype in memory, whatever parquet gave back
        if dtype == "object":
            df[col] = df[col].astype("str")
    return df


def frame(episodes, **ident) -> pd.DataFrame:
    """Build a schema frame from per-(env, episode) arrays returns/success/lengths (N, E) (an
    episodes.EpisodeLog, or a mapping with those keys) and identifying values (scalars: method, ablation,
    benchmark, goal_mapping, seed, preset, train_steps, protocol; eval_benchmark a name or (N,) names)."""
    get = episodes.__getitem__ if isinstance(episodes, dict) else lambda k: getattr(episodes, k)
    ret = np.asarray(get("returns"), np.float64)
    N, E = ret.shape
    eb = ident["eval_benchmark"]  # one name, or one per environment (MiniGrid)
    eb = np.repeat(np.asarray(eb, object), E) if np.ndim(eb) else np.full(N * E, eb, object)
    df = pd.DataFrame(
        {
            "method": ident["method"],
            "ablation": ident.get("ablation", ""),
            "benchmark": ident.get("benchmark", ""),
            "goal_mapping": ident.get("goal_mapping", ""),
            "seed": np.int64(ident["seed"]),
            "preset": ident["preset"],
            "train_steps": np.int64(ident.get("train_steps", 0)),
            "init_steps": np.int64(ident.get("init_steps", 0)),
            "protocol": ident["protocol"],
            "eval_benchmark": eb,
            "env_index": np.repeat(np.arange(N, dtype=np.int64), E),
            "episode": np.tile(np.arange(1, E + 1, dtype=np.int64), N),
            "return": ret.reshape(-1),
            "success": np.asarray(get("success"), bool).reshape(-1),
            "length": np.asarray(get("lengths"), np.int64).reshape(-1),
        }
    )
    return validate(df, "new results")


def file_name(
    protocol: str, run: RunKey, *, preset: str, train_steps: int, eval_benchmark: str = "", init_steps: int = 0
) -> str:
    """A results file's path under the results root: the whole key of the evaluation (the protocol, the run, the
    preset, the checkpoint's steps, the evaluation benchmark and the starting checkpoint's steps), so that no two
    evaluations (of different presets, checkpoints, initialisations or evaluation benchmarks) ever share a file.

        <preset>/<protocol>/<method>[-<ablation>]_<benchmark>_<mapping>[_on-<eval_benchmark>]_seed<seed>[_from<init_steps>][_step<steps>].parquet

    `_on-<eval_benchmark>` is written when an XLand evaluation ran on another benchmark than the training one
    (always for the random policy, which trained nowhere); `_from<init_steps>` for a fine-tuning run whose
    starting checkpoint is recorded (init_steps > 0); `_step<steps>` for every trained policy (the random
    policy has no checkpoint)."""
    for field, value, allowed in (("preset", preset, PRESETS), ("protocol", protocol, PROTOCOLS)):
        if value not in allowed:
            raise ValueError(f"results key: {field}={value!r}; allowed values: {list(allowed)}")
    method, benchmark = run.method, run.benchmark
    parts = [method + (f"-{run.ablation}" if run.ablation else ""), benchmark or "none", run.goal_mapping or "none"]
    if eval_benchmark and eval_benchmark != benchmark and protocols.PROTOCOLS[protocol].source != "minigrid":
        parts.append(f"on-{eval_benchmark}")
    parts.append(f"seed{run.seed}")
    if init_steps > 0:
        parts.append(f"from{init_steps}")
    if method != RANDOM.name:
        parts.append(f"step{train_steps}")
    return f"{preset}/{protocol}/{'_'.join(parts)}.parquet".replace("+", "-")


def key_of(df: pd.DataFrame, where: str = "results") -> str:
    """file_name of the evaluation a schema frame holds (one value per key column; MiniGrid files hold many
    environments)."""
    one = {}
    for col in (
        "preset",
        "protocol",
        "method",
        "seed",
        "benchmark",
        "goal_mapping",
        "ablation",
        "train_steps",
        "init_steps",
    ):
        values = df[col].unique()
        if len(values) != 1:
            raise SchemaError(f"{where}: one results file holds one {col}, found {sorted(map(str, values))}")
        one[col] = values[0].item() if hasattr(values[0], "item") else values[0]
    evals = df.eval_benchmark.unique()
    run = RunKey(**{f.name: one.pop(f.name) for f in dataclasses.fields(RunKey)})
    return file_name(one.pop("protocol"), run, **one, eval_benchmark=str(evals[0]) if len(evals) == 1 else "")


SHIPPED_DIR = "checkpoints"  # results/<preset>/checkpoints/<run>: shipped checkpoints (runs.ship), one per run
SHIPPED_RECORD = "shipped.json"  # in each: its batch, training steps, sha256 (runs.SHIPPED)


def shipped_checkpoint(root, preset: str, run_name: str, steps=()) -> Path | None:
    """The shipped checkpoint of run `run_name` under <root>/<preset>/checkpoints/, if there is one and it holds
    every batch in `steps` (a shipped checkpoint holds one batch; () or [-1]: any)."""
    where = Path(root) / preset / SHIPPED_DIR / run_name
    if not (where / SHIPPED_RECORD).exists():
        return None
    batch = int(json.loads((where / SHIPPED_RECORD).read_text())["batch"])
    wanted = {int(s) for s in steps} - {-1}
    return where if wanted <= {batch} else None


def preset_root(root, preset: str) -> Path:
    """Where one preset's results live: <root>/<preset> (a preset writes and reads only its own)."""
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r}; allowed values: {list(PRESETS)}")
    return Path(root) / preset


def keyed_folders() -> tuple[str, ...]:
    """The folders of <root>/<preset>/ whose files keep digests: one per protocol, training and calibration."""
    return (*PROTOCOLS, "training", "calibration")


def record_digests(root, preset: str, log=print) -> list[Path]:
    """Record the digest of every results file of a preset that has none yet, after reading it once: results
    written before digests existed (the committed ones of 2026-12-18 and earlier). A file that has a digest keeps
    it; a file that does not read is left without one (and so stays an error)."""
    readers = {"training": pd.read_parquet, "calibration": pd.read_parquet}  # their own schemas check later
    done = []
    for f in sorted(preset_root(root, preset).glob("*/*.parquet")):
        if f.parent.name not in keyed_folders() or f.name in io._digests(f.parent):
            continue
        io.record_digest(f)  # provisionally, so that the reader's own check passes on these bytes
        try:
            readers.get(f.parent.name, read)(f)
        except Exception:  # noqa: BLE001 - whatever made it unreadable, it gets no digest
            io.forget_digest(f)
            raise
        done.append(f)
        log(f"{f}: digest recorded")
    return done


def migrate_flat_layout(root="results", log=print) -> list[tuple[Path, Path]]:
    """Move results files of the old layout (<root>/<protocol>/<name>.parquet, keyed without preset, checkpoint
    or evaluation benchmark) to their key_of path. Files are moved, not rewritten: their bytes are unchanged.
    A target that exists already with other bytes is an error (nothing is moved then)."""
    root = Path(root)
    moves = []
    for f in sorted(root.glob("*/*.parquet")):
        if f.parent.name not in PROTOCOLS:
            continue
        target = root / key_of(read(f), str(f))
        if target.exists() and target.read_bytes() != f.read_bytes():
            raise FileExistsError(f"{target}: exists with other contents than {f}; nothing was moved")
        moves.append((f, target))
    for src, dst in moves:
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(src, dst)
        io.record_digest(dst)  # the flat layout kept no digests: these bytes are the ones read above
        log(f"{src} -> {dst}")
    for d in {src.parent for src, _ in moves}:
        if not any(d.iterdir()):
            d.rmdir()
    return moves


def write(df: pd.DataFrame, path, *, code_version: str, config: dict | None, wall_seconds: float, **extra) -> Path:
    """Validate and write atomically, with provenance metadata (code version, config, wall time, budget)."""
    validate(df, str(path))
    meta = dict(
        code_version=code_version,
        config=config or {},
        wall_seconds=float(wall_seconds),
        created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **extra,
    )
    path = io.write_parquet(df.reset_index(drop=True), path, metadata=meta)
    if in_keyed_layout(Path(path), PROTOCOLS):
        io.record_digest(path)
    return path


_NAME_FIELDS = {  # a results file name's parts (file_name) -> the key field each one says
    "who": "method/ablation",
    "schedule": "schedule",
    "benchmark": "benchmark",
    "mapping": "goal_mapping",
    "on": "eval_benchmark",
    "seed": "seed",
    "from": "init_steps",
    "step": "train_steps (the budget)",
}


def _name_parts(name: str, positional: tuple[str, ...]) -> dict:
    """A file name's stem as {part: text}: its first parts by position, the others by their prefix."""
    tokens = name.removesuffix(".parquet").split("_")
    parts = dict(zip(positional, tokens[: len(positional)]))
    for tok in tokens[len(positional) :]:
        prefix = next((p for p in ("on-", "seed", "from", "step") if tok.startswith(p)), tok)
        parts[prefix.rstrip("-")] = tok
    return parts


def key_mismatch(
    path: Path, rel: str, levels: tuple[str, ...], positional: tuple[str, ...] = ("who", "benchmark", "mapping")
) -> str | None:
    """Where a file's place disagrees with its rows' key `rel` (a file_name-like '<preset>/<folder>/<name>'): the
    field and both values, or None when they agree (levels: the folder names of a keyed layout)."""
    want_preset, want_folder, want_name = rel.split("/")
    got_preset, got_folder, got_name = path.parent.parent.name, path.parent.name, path.name
    if got_preset != want_preset:
        return f"preset: it lies under {got_preset}/ but its rows are of preset {want_preset!r}"
    if got_folder != want_folder:
        return f"{levels[0]}: it lies under {got_folder}/ but its rows are of {levels[0]} {want_folder!r}"
    if got_name == want_name:
        return None
    got, want = _name_parts(got_name, positional), _name_parts(want_name, positional)
    for part, field in _NAME_FIELDS.items():
        if got.get(part) != want.get(part):
            return f"{field}: its name says {got.get(part) or '(none)'!r}, its rows say {want.get(part) or '(none)'!r}"
    return f"its name should be {want_name!r}"


def check_digest(path: Path) -> None:
    """The file's bytes as written (io.check_digest), as a SchemaError naming it."""
    try:
        io.check_digest(path)
    except io.DigestError as e:
        raise SchemaError(str(e)) from None


def in_keyed_layout(path: Path, folders) -> bool:
    """A file at <root>/<preset>/<folder>/<name>.parquet, where its place is its key (not an --out elsewhere)."""
    return path.parent.name in folders and path.parent.parent.name in PRESETS


def read(path) -> pd.DataFrame:
    """Read one results file, validating columns, dtypes, values and metadata; a file in the keyed layout
    (<preset>/<protocol>/) must hold the evaluation its place names (a file copied elsewhere is an error
    naming the field that disagrees)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no results file {path}")
    keyed = in_keyed_layout(path, PROTOCOLS)
    if keyed:
        check_digest(path)
    try:
        raw, meta = pd.read_parquet(path), io.read_parquet_metadata(path)
    except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a truncated or corrupt file
        raise SchemaError(
            f"{path}: not a readable parquet file ({type(e).__name__}: {e}); it is truncated or "
            "corrupt: run its evaluation again"
        ) from e
    df = validate(raw, str(path))
    missing = [k for k in REQUIRED_METADATA if k not in meta]
    if missing:
        raise SchemaError(f"{path}: missing metadata {missing}")
    if len(df) and keyed:
        wrong = key_mismatch(path, key_of(df, str(path)), ("protocol",))
        if wrong:
            raise SchemaError(f"{path}: the file does not hold the results its place names: {wrong}")
    return df


def metadata(path) -> dict:
    return io.read_parquet_metadata(path)


def load(root="results", **select) -> pd.DataFrame:
    """All results under `root` (recursively) as one tidy frame, filtered by column values, e.g.
    load(protocol="exploration", method=["ulee", "random"], seed=0). Unknown selection keys are errors."""
    bad = [k for k in select if k not in COLUMNS]
    if bad:
        raise ValueError(f"unknown selection {bad}; allowed values: {list(COLUMNS)}")
    files = sorted(Path(root).rglob("*.parquet"))
    frames = []
    for f in files:
        if "protocol" in select and f.parent.name not in np.atleast_1d(select["protocol"]):
            continue  # files are grouped by protocol: skip whole folders cheaply
        if f.parent.name not in PROTOCOLS:
            continue  # not a results file (e.g. training metrics or learning checks)
        if "preset" in select and f.parent.parent.name in PRESETS:
            if f.parent.parent.name not in np.atleast_1d(select["preset"]):
                continue  # another preset's root
        frames.append(read(f))
    return selected(frames, select, COLUMNS)


def selected(frames, select: dict, columns: dict) -> pd.DataFrame:
    """The rows of `frames` whose columns take the selected values (column -> a value or a list), as one frame;
    an empty frame with the schema's `columns` (name -> (dtype, meaning)) when nothing is left."""
    kept = []
    for df in frames:
        for k, v in select.items():
            df = df[df[k].isin(np.atleast_1d(v))]
        kept.append(df)
    if not kept:
        return pd.DataFrame({c: pd.Series(dtype=d) for c, (d, _) in columns.items()})
    return pd.concat(kept, ignore_index=True)


# ---- aggregations (figures, notebooks, benches) ----------------------------------------------------------------


def reached_curve(success: np.ndarray) -> np.ndarray:
    """Exploration (Fig. 2): goal reached by episode j = success in any episode <= j. success: (N, E) ->
    fraction of environments per episode (E,)."""
    return np.maximum.accumulate(np.asarray(success, bool), axis=1).mean(axis=0)


def last_k_mean(returns: np.ndarray, k: int) -> np.ndarray:
    """Mean over the last k episodes per environment: (N, E) -> (N,)."""
    returns = np.asarray(returns, np.float64)
    if not 1 <= k <= returns.shape[1]:
        raise ValueError(f"k={k} must lie in [1, {returns.shape[1]}]")
    return returns[:, -k:].mean(axis=1)


def per_env_last_k(df: pd.DataFrame, k: int, keys) -> pd.DataFrame:
    """Mean return over each lifetime's last k episodes: one row per (keys..., env_index)."""
    E = df.groupby(list(keys) + ["env_index"]).episode.transform("max")
    tail = df[df.episode > E - k]
    return tail.groupby(list(keys) + ["env_index"], as_index=False)["return"].mean()


def hierarchical_ratio_ci(units: pd.DataFrame, resamples: int = 10_000, seed: int = 0, level: float = 0.95):
    """(ratio, low, high) of mean(column 0) / mean(column 1) with a two-level percentile bootstrap: seeds drawn
    with replacement, then each drawn seed's environments with replacement (paired: both columns of a drawn
    environment). Unlike a bootstrap over pooled (seed, environment) pairs, it counts the seed-to-seed spread:
    with 3 seeds its interval spans roughly the per-seed ratios and cannot exclude any value between them.
    units: rows (seed, env_index), two columns. Drawn exactly as counts: a seed's environments fall in a few
    distinct (num, den) outcomes (4 for reached / not), and n draws with replacement are multinomial over them."""
    rng = np.random.default_rng(seed)
    num, den = units.columns[:2]
    per_seed = []
    for _, g in units.groupby(level="seed"):
        outcomes, counts = np.unique(g[[num, den]].to_numpy(), axis=0, return_counts=True)
        per_seed.append((outcomes, counts / counts.sum(), len(g)))
    S = len(per_seed)
    drawn = rng.integers(0, S, size=(resamples, S))  # the seeds of each resample
    sums = np.zeros((resamples, 2))
    for s, (outcomes, p, n) in enumerate(per_seed):
        times = (drawn == s).sum(axis=1)  # how often resample r drew seed s
        for k in range(1, S + 1):
            rows = np.flatnonzero(times == k)
            if len(rows):
                c = rng.multinomial(n * k, p, size=len(rows))  # k independent draws of n environments, summed
                sums[rows] += c @ outcomes
    ratios = sums[:, 0] / np.maximum(sums[:, 1], 1e-12)
    a, b = units[num].to_numpy(), units[den].to_numpy()
    q = (1 - level) / 2
    return float(a.mean() / b.mean()), float(np.quantile(ratios, q)), float(np.quantile(ratios, 1 - q))


def episodes_matrix(df: pd.DataFrame, column: str = "return") -> np.ndarray:
    """Rows of one evaluation -> (N, E) array ordered by env_index and episode."""
    p = df.pivot(index="env_index", columns="episode", values=column).sort_index(axis=0).sort_index(axis=1)
    return p.to_numpy()


def main(argv=None):

    ap = cli.ArgumentParser(prog="python -m ulee_core.results", description="Results files (schema tools).")
    sub = ap.add_subparsers(dest="command", required=True)
    mg = sub.add_parser("migrate", help="move results of the flat layout (<root>/<protocol>/) to their keys")
    mg.add_argument("--results", default="results")
    args = ap.parse_args(argv)
    moved = migrate_flat_layout(args.results)
    print(f"moved {len(moved)} results files")


if __name__ == "__main__":
    sys.exit(cli.run(main))

"""The Difficulty Predictor's calibration as results: goals of fresh mu_unsup environments, each with the d_hat a
ULEE checkpoint predicted for it and the d_tilde its Pre-trained Policy then realised under the predictor's own
protocol (`inspection.calibration`), one tidy parquet file per run under <results>/<preset>/calibration/.
One row = one goal at one checkpoint. `summary` turns them into the numbers that say whether d_hat predicts:
its error overall and inside the sampling band against the best constant, the in-band slope of d_tilde on
d_hat (1 for a calibrated predictor, 0 for one that does not grade the band) and the mean |d_hat - d_tilde|.
No JAX: figures and the report read these files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ulee_core import io, registry, results

# column -> (pandas dtype, meaning)
COLUMNS: dict[str, tuple[str, str]] = {
    **{c: results.COLUMNS[c] for c in ("method", "ablation", "benchmark", "goal_mapping", "seed", "preset")},
    "schedule": ("object", "the Difficulty Predictor's training schedule (config.ULEEConfig.predictor_schedule)"),
    "batch": ("int64", "batches the checkpoint had trained"),
    "train_steps": ("int64", "training steps of the checkpoint"),
    "goal": ("int64", "index of the goal within the checkpoint's calibration set (one goal per environment)"),
    "d_hat": ("float64", "predicted difficulty of the goal, before it was attempted"),
    "d_tilde": ("float64", "realised difficulty: 1 - success over the last K episodes of one lifetime"),
    "lower_bound": ("float64", "LB of the run's sampling band"),
    "upper_bound": ("float64", "UB of the run's sampling band"),
}
KEY = ("preset", "method", "ablation", "schedule", "benchmark", "goal_mapping", "seed")


def validate(df: pd.DataFrame, where: str = "calibration results") -> pd.DataFrame:
    """Columns, dtypes, known presets and methods, difficulties in [0, 1]; the frame in schema column order."""
    missing = [c for c in COLUMNS if c not in df.columns]
    extra = [c for c in df.columns if c not in COLUMNS]
    if missing or extra:
        raise results.SchemaError(
            f"{where}: missing column(s) {missing}, unknown column(s) {extra}; the columns are {list(COLUMNS)}"
        )
    for col, allowed in (("preset", results.PRESETS), ("method", registry.RESULT_METHODS)):
        bad = sorted(set(df[col].astype(str).unique()) - set(allowed))
        if bad:
            raise results.SchemaError(f"{where}: unknown {col} value(s) {bad}; allowed values: {list(allowed)}")
    for col in ("d_hat", "d_tilde"):
        v = df[col].to_numpy(np.float64)
        if not np.all((v >= 0) & (v <= 1)):
            raise results.SchemaError(f"{where}: column {col!r} must lie in [0, 1]")
    df = df[list(COLUMNS)].copy()
    for col, (dtype, _) in COLUMNS.items():
        df[col] = df[col].astype("str" if dtype == "object" else dtype)
    return df.reset_index(drop=True)


def frame(d_hat, d_tilde, *, batch: int, train_steps: int, lower_bound: float, upper_bound: float, **ident):
    """One checkpoint's calibration goals as schema rows; ident: the KEY columns."""
    d_hat, d_tilde = np.asarray(d_hat, np.float64), np.asarray(d_tilde, np.float64)
    if d_hat.shape != d_tilde.shape or d_hat.ndim != 1:
        raise ValueError(f"d_hat {d_hat.shape} and d_tilde {d_tilde.shape} must be equal 1-d arrays")
    missing = [k for k in KEY if k not in ident]
    if missing:
        raise ValueError(f"calibration frame: missing key column(s) {missing}")
    df = pd.DataFrame(dict(goal=np.arange(len(d_hat)), d_hat=d_hat, d_tilde=d_tilde))
    for col, value in dict(ident, batch=batch, train_steps=train_steps).items():
        df[col] = value
    df["lower_bound"], df["upper_bound"] = float(lower_bound), float(upper_bound)
    return validate(df, "new calibration results")


def file_name(*, preset, method, ablation, schedule, benchmark, goal_mapping, seed) -> str:
    """<preset>/calibration/<method>[-<ablation>]_<schedule>_<benchmark>_<mapping>_seed<seed>.parquet: one file per
    run, its checkpoints as rows."""
    results.preset_root(".", preset)  # validates the preset
    who = method + (f"-{ablation}" if ablation else "")
    return f"{preset}/calibration/{who}_{schedule}_{benchmark}_{goal_mapping}_seed{seed}.parquet".replace("+", "-")


def key_of(df: pd.DataFrame) -> dict:
    one = {}
    for col in KEY:
        values = df[col].unique()
        if len(values) != 1:
            raise results.SchemaError(f"one calibration file holds one {col}, found {sorted(map(str, values))}")
        one[col] = values[0].item() if hasattr(values[0], "item") else values[0]
    return one


def write(df: pd.DataFrame, root, *, code_version: str, config: dict, run_dir: str, path=None) -> Path:
    """Add a run's checkpoint rows to its file (rows of the same batch are replaced), atomically."""
    df = validate(df, "new calibration results")
    path = Path(path) if path is not None else Path(root) / file_name(**key_of(df))
    if path.exists():
        old = read(path)
        if key_of(old) != key_of(df):
            raise results.SchemaError(f"{path}: holds run {key_of(old)}, not {key_of(df)}")
        df = pd.concat([old[~old.batch.isin(df.batch.unique())], df]).sort_values(["batch", "goal"], kind="stable")
    meta = dict(code_version=code_version, config=config, run_dir=run_dir, batches=sorted(map(int, df.batch.unique())))
    path = io.write_parquet(validate(df), path, metadata=meta)
    if results.in_keyed_layout(path, ("calibration",)):
        io.record_digest(path)
    return path


def read(path) -> pd.DataFrame:
    path = Path(path)
    keyed = results.in_keyed_layout(path, ("calibration",))
    if keyed:
        results.check_digest(path)
    try:
        raw = pd.read_parquet(path)
    except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a damaged file
        raise results.SchemaError(f"{path}: not a readable parquet file ({type(e).__name__}); write it again") from e
    df = validate(raw, str(path))
    if len(df) and keyed:  # its place must be its run's key
        parts = ("who", "schedule", "benchmark", "mapping")
        wrong = results.key_mismatch(path, file_name(**key_of(df)), ("folder",), parts)
        if wrong:
            raise results.SchemaError(f"{path}: the file does not hold the run its place names: {wrong}")
    return df


def load(root, preset: str, **select) -> pd.DataFrame:
    """Every calibration file of one preset's root, filtered by column values."""
    bad = [k for k in select if k not in COLUMNS]
    if bad:
        raise ValueError(f"unknown selection {bad}; allowed values: {list(COLUMNS)}")
    files = sorted((results.preset_root(root, preset) / "calibration").glob("*.parquet"))
    return results.selected((read(f) for f in files), select, COLUMNS)


def stats(d_hat, d_tilde, lower: float, upper: float) -> dict:
    """What one checkpoint's goals say of the predictor. The constant is the best one in hindsight (the goals'
    own mean d_tilde: its error is their variance), overall and in band; "in band" selects by d_hat in
    [lower, upper], both inclusive. in_band_slope: least squares of d_tilde on d_hat over the in-band goals (NaN
    with fewer than 2 distinct d_hat there)."""
    d_hat, d_tilde = np.asarray(d_hat, np.float64), np.asarray(d_tilde, np.float64)
    inside = (d_hat >= lower) & (d_hat <= upper)
    out = dict(
        goals=len(d_hat),
        mse=float(np.mean((d_hat - d_tilde) ** 2)),
        constant_mse=float(np.var(d_tilde)),
        mae=float(np.mean(np.abs(d_hat - d_tilde))),
        in_band_goals=int(inside.sum()),
        in_band_mse=np.nan,
        in_band_constant_mse=np.nan,
        in_band_slope=np.nan,
    )
    if inside.any():
        x, y = d_hat[inside], d_tilde[inside]
        out.update(in_band_mse=float(np.mean((x - y) ** 2)), in_band_constant_mse=float(np.var(y)))
        if np.unique(x).size >= 2:
            out["in_band_slope"] = float(np.sum((x - x.mean()) * (y - y.mean())) / np.sum((x - x.mean()) ** 2))
    return out


def summary(df: pd.DataFrame) -> pd.DataFrame:
    """stats per run and checkpoint: one row per (KEY..., batch)."""
    rows = []
    for key, g in df.groupby([*KEY, "batch"], sort=True):
        lo, hi = float(g.lower_bound.iloc[0]), float(g.upper_bound.iloc[0])
        rows.append(dict(zip([*KEY, "batch"], key), **stats(g.d_hat, g.d_tilde, lo, hi)))
    return pd.DataFrame(rows)


def reliability(d_hat, d_tilde, bins: int = 10) -> pd.DataFrame:
    """Goals binned by d_hat on [0, 1] (equal widths, the last bin closed): edges, goals, mean d_hat and mean
    d_tilde per bin (NaN where empty): the points of a reliability diagram."""
    if bins < 1:
        raise ValueError(f"bins={bins}; allowed values: >= 1")
    d_hat, d_tilde = np.asarray(d_hat, np.float64), np.asarray(d_tilde, np.float64)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.searchsorted(edges, d_hat, side="right") - 1, 0, bins - 1)
    count = np.bincount(which, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        pred = np.bincount(which, weights=d_hat, minlength=bins) / count
        real = np.bincount(which, weights=d_tilde, minlength=bins) / count
    return pd.DataFrame(dict(lo=edges[:-1], hi=edges[1:], goals=count, mean_predicted=pred, realised=real))

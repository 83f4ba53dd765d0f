"""Training dynamics as results: a run's per-batch metrics as one tidy, validated parquet file under
<results>/<preset>/training/, so that reports and figures (`curriculum_dynamics.png`) cite them from git
(run directories are not committed). One row = one metric of one batch of one run.

Metric names are namespaced by the part of the method that produced them (`ppo/entropy`,
`predictor/heldout_mse`, `goal_search/reward`, ...); `METRICS` is the one table of every name, its meaning
and the flat name the methods report it under (the driver writes the namespaced names into metrics.parquet;
run directories written before kept the flat ones, which `namespaced` and `with_namespaced_names` map, so
run directories of any age are read the same way).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ulee_core import io, registry, results

# namespaced name -> (the flat name a method reports, and older metrics.parquet files hold; meaning)
METRICS: dict[str, tuple[str, str]] = {
    "ppo/loss": ("loss", "total PPO loss of the batch's updates"),
    "ppo/actor_loss": ("actor_loss", "clipped policy-gradient loss"),
    "ppo/value_loss": ("value_loss", "value loss"),
    "ppo/entropy": ("entropy", "mean policy entropy (nats; log 6 = 1.79 is uniform over the actions)"),
    "ppo/approx_kl": ("approx_kl", "approximate KL between behaviour and updated policy"),
    "episodes/return": ("episode_return", "mean return of the batch's completed episodes"),
    "episodes/success_rate": ("success_rate", "share of completed episodes that reached their goal"),
    "episodes/per_env": ("episodes_per_env", "completed episodes per environment in the batch"),
    "curriculum/difficulty_mean": ("difficulty_mean", "mean empirical difficulty d_tilde of the batch's goals"),
    "curriculum/frac_goals_in_bounds": ("frac_goals_in_bounds", "share of the batch's goals with LB <= d_tilde <= UB"),
    "curriculum/frac_nontrivial_goals": ("frac_nontrivial_goals", "share of goals with f(s_g) != f(s0)"),
    "curriculum/nontrivial_success": ("nontrivial_success", "post-adaptation success on the non-trivial goals"),
    "curriculum/nontrivial_frac_in_bounds": (
        "nontrivial_frac_in_bounds",
        "share of the non-trivial goals with d_tilde in bounds",
    ),
    "curriculum/frac_envs_with_valid_candidate": (
        "frac_envs_with_valid_candidate",
        "share of environments with a candidate whose d_hat lies in [LB, UB]",
    ),
    "curriculum/candidate_difficulty_mean": ("candidate_difficulty_mean", "mean d_hat over all candidates"),
    "predictor/loss": ("dp_loss", "Difficulty Predictor's mean minibatch loss (Eq. 5) in its fit"),
    "predictor/heldout_mse": ("dp_heldout_mse", "(d_hat - d_tilde)^2 of the batch's goals, predicted before the fit"),
    "predictor/batch_constant_mse": ("dp_batch_constant_mse", "variance of d_tilde: the best constant's error"),
    "predictor/prior_constant_mse": (
        "dp_prior_constant_mse",
        "error of the buffer's mean d_tilde as a prediction (batch 1: the buffer is empty and the mean reads 0)",
    ),
    # the batch's new goals split by d_hat inside / outside [LB, UB]; the constant is the buffer's mean before
    # the push, absent at batch 1 (empty buffer); a part without goals is absent for that batch
    "predictor/heldout_frac_in_band": ("dp_heldout_frac_in_band", "share of the batch's goals with LB <= d_hat <= UB"),
    "predictor/heldout_mse_in_band": ("dp_heldout_mse_in_band", "heldout_mse of the goals with d_hat in [LB, UB]"),
    "predictor/prior_constant_mse_in_band": (
        "dp_prior_constant_mse_in_band",
        "the buffer mean's error on the goals with d_hat in [LB, UB]",
    ),
    "predictor/heldout_mse_out_band": ("dp_heldout_mse_out_band", "heldout_mse of the goals with d_hat outside"),
    "predictor/prior_constant_mse_out_band": (
        "dp_prior_constant_mse_out_band",
        "the buffer mean's error on the goals with d_hat outside [LB, UB]",
    ),
    # the held-out slice of B_g (ulee.predictor_holdout > 0): after the fit, rows of one kind read three ways
    "predictor/slice_train_mse": ("dp_slice_train_mse", "fitted d_hat's error on the buffer rows it trains on"),
    "predictor/slice_heldout_mse": ("dp_slice_heldout_mse", "fitted d_hat's error on the held-out slice"),
    "predictor/slice_constant_mse": (
        "dp_slice_constant_mse",
        "error on the held-out slice of the training rows' mean d_tilde (the best constant)",
    ),
    "predictor/slice_heldout_mse_in_band": (
        "dp_slice_heldout_mse_in_band",
        "slice_heldout_mse over the slice rows with fitted d_hat in [LB, UB]",
    ),
    "predictor/slice_constant_mse_in_band": (
        "dp_slice_constant_mse_in_band",
        "slice_constant_mse over the same in-band slice rows",
    ),
    "predictor/slice_rows": ("dp_slice_rows", "filled held-out rows in the buffer"),
    "goal_search/reward": ("search_reward", "Goal-search Policy's mean reward per step (scaled d_hat)"),
    "goal_search/loss": ("search_loss", "Goal-search Policy's PPO loss"),
    "goal_search/entropy": ("search_entropy", "Goal-search Policy's entropy"),
    "learning_progress/mean": ("lp_mean", "mean learning-progress score of the candidates"),
    "learning_progress/max": ("lp_max", "largest learning-progress score"),
    "learning_progress/chosen_mean": ("lp_chosen_mean", "mean score of the sampled goals"),
    "learning_progress/window_batches": ("lp_window_batches", "batches between the two predictors compared"),
    "skills/reward": ("skill_reward", "DIAYN's skill reward per step"),
    "discriminator/loss": ("discriminator_loss", "DIAYN's discriminator loss"),
    "host/chunk_seconds": ("chunk_seconds", "wall seconds of the jitted chunk (the host, not the learning)"),
    "host/devices": ("devices", "devices the batch ran on"),
}
_FLAT = {flat: name for name, (flat, _) in METRICS.items()}
INDEX = ("batch", "train_steps", "env_steps")  # per-batch columns that are not metrics
# metrics a batch may not report (NaN in metrics.parquet, no row in the training results): undefined there
UNDEFINED_SOMETIMES = frozenset(
    name for name in METRICS if name.endswith(("_in_band", "_out_band")) or name.startswith("predictor/slice_")
)

# column -> (pandas dtype, meaning)
COLUMNS: dict[str, tuple[str, str]] = {
    **{c: results.COLUMNS[c] for c in ("method", "ablation", "benchmark", "goal_mapping", "seed", "preset")},
    "init_steps": results.COLUMNS["init_steps"],
    "trainer": ("object", "the method that trained the run (registry.METHODS; finetune_meta trains a ULEE policy)"),
    "batch": ("int64", "batches completed after this one (1-based)"),
    "train_steps": ("int64", "training steps after this batch"),
    "env_steps": ("int64", "environment steps after this batch (ULEE adds its goal search)"),
    "metric": ("object", "namespaced metric name, a key of training_results.METRICS"),
    "value": ("float64", "the metric's value for the batch"),
}


def known_metrics() -> dict[str, str]:
    """Every namespaced metric name and its meaning: the table's, and each registered method's own
    (registry.Method.metrics: a method added from its own module brings its metrics with it)."""
    own = {name: meaning for m in registry.METHODS.values() for name, meaning in m.metrics}
    return {**{name: meaning for name, (_, meaning) in METRICS.items()}, **own}


def namespaced(name: str) -> str:
    """The namespaced name of a metric given either form; an unknown name is an error naming the table."""
    if name in METRICS or name in known_metrics():
        return name
    if name in _FLAT:
        return _FLAT[name]
    raise results.SchemaError(
        f"unknown training metric {name!r}: add it to ulee_core.training_results.METRICS, or to the method's record "
        f"(registry.Method.metrics) (known: {sorted(known_metrics())})"
    )


def with_namespaced_names(metrics: pd.DataFrame) -> pd.DataFrame:
    """A metrics.parquet frame with every metric under its namespaced name (a run written with the flat names
    reads like a new one; INDEX columns and names outside the table keep theirs)."""
    return metrics.rename(columns=lambda c: _FLAT.get(c, c))


def frame(metrics: pd.DataFrame, **ident) -> pd.DataFrame:
    """A run's per-batch metrics (a metrics.parquet frame: INDEX columns plus one column per metric, flat or
    namespaced names) as schema rows, identified by ident (method, ablation, benchmark, goal_mapping, seed,
    preset, init_steps, trainer: default the method). Missing values (a metric a batch did not report) are dropped."""
    missing = [c for c in INDEX if c not in metrics.columns]
    if missing:
        raise results.SchemaError(f"training metrics: missing column(s) {missing}")
    long = metrics.melt(id_vars=list(INDEX), var_name="metric", value_name="value").dropna(subset=["value"])
    long["metric"] = long.metric.map(namespaced)
    for col in ("method", "ablation", "benchmark", "goal_mapping", "seed", "preset", "init_steps", "trainer"):
        long[col] = ident.get(col, "" if COLUMNS[col][0] == "object" else 0)
    long["trainer"] = long.trainer.where(long.trainer != "", long.method)
    for col in ("seed", "init_steps", *INDEX):
        long[col] = long[col].astype(np.int64)
    long["value"] = long["value"].astype(np.float64)
    return validate(long.sort_values(["metric", "batch"], kind="stable").reset_index(drop=True), "training metrics")


def validate(df: pd.DataFrame, where: str = "training results") -> pd.DataFrame:
    """Columns, dtypes, known presets, methods and metric names; returns the frame in schema column order."""
    missing = [c for c in COLUMNS if c not in df.columns]
    extra = [c for c in df.columns if c not in COLUMNS]
    if missing or extra:
        raise results.SchemaError(
            f"{where}: missing column(s) {missing}, unknown column(s) {extra}; the columns are {list(COLUMNS)}"
        )
    for col, (dtype, _) in COLUMNS.items():
        got = df[col].dtype
        ok = (pd.api.types.is_string_dtype(got) or got == object) if dtype == "object" else str(got) == dtype  # noqa: E721
        if not ok:
            raise results.SchemaError(f"{where}: column {col!r} has dtype {got}, expected {dtype}")
    known = (
        ("preset", results.PRESETS),
        ("method", registry.RESULT_METHODS),
        ("trainer", registry.METHODS),
        ("metric", known_metrics()),
    )
    for col, allowed in known:
        bad = sorted(set(df[col].unique()) - set(allowed))
        if bad:
            raise results.SchemaError(f"{where}: unknown {col} value(s) {bad}; allowed values: {list(allowed)}")
    df = df[list(COLUMNS)].copy()
    for col, (dtype, _) in COLUMNS.items():
        if dtype == "object":
            df[col] = df[col].astype("str")
    return df


def file_name(*, preset: str, method: str, seed: int, benchmark: str, goal_mapping: str = "", ablation: str = "",
              init_steps: int = 0, trainer: str = "") -> str:  # fmt: skip
    """<preset>/training/[<trainer>-from-]<method>[-<ablation>]_<benchmark>_<mapping>_seed<seed>[_from<init_steps>]
    .parquet: one file per run (a run continued to a larger budget rewrites its file with every batch); the
    trainer is named when it is not the method (fine-tuning a pre-trained policy)."""
    results.preset_root(".", preset)  # validates the preset
    who = method + (f"-{ablation}" if ablation else "")
    if trainer and trainer != method:
        who = f"{trainer}-from-{who}"
    parts = [who, benchmark or "none", goal_mapping or "none", f"seed{seed}"]
    if init_steps > 0:
        parts.append(f"from{init_steps}")
    return f"{preset}/training/{'_'.join(parts)}.parquet".replace("+", "-")


def key_of(df: pd.DataFrame) -> str:
    cols = ("preset", "method", "seed", "benchmark", "goal_mapping", "ablation", "init_steps", "trainer")
    one = {}
    for col in cols:
        values = df[col].unique()
        if len(values) != 1:
            raise results.SchemaError(f"one training results file holds one {col}, found {sorted(map(str, values))}")
        one[col] = values[0].item() if hasattr(values[0], "item") else values[0]
    return file_name(**one)


def write(df: pd.DataFrame, root, *, code_version: str, config: dict, run_dir: str) -> Path:
    """Validate and write a run's training rows at their key under the results root (atomically)."""
    df = validate(df, "new training results")
    meta = dict(code_version=code_version, config=config, run_dir=run_dir, batches=int(df.batch.max()))
    path = io.write_parquet(df, Path(root) / key_of(df), metadata=meta)
    io.record_digest(path)
    return path


def read(path) -> pd.DataFrame:
    path = Path(path)
    keyed = results.in_keyed_layout(path, ("training",))
    if keyed:
        results.check_digest(path)
    try:
        raw = pd.read_parquet(path)
    except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a damaged file
        raise results.SchemaError(f"{path}: not a readable parquet file ({type(e).__name__}); export it again") from e
    df = validate(raw, str(path))
    if len(df) and keyed:  # its place must be its run's key
        wrong = results.key_mismatch(path, key_of(df), ("folder",))
        if wrong:
            raise results.SchemaError(f"{path}: the file does not hold the run its place names: {wrong}")
    return df


def load(root, preset: str, **select) -> pd.DataFrame:
    """Every training results file of one preset's root (<root>/<preset>/training/), filtered by column
    values, e.g. load("results", "cpu", method="ulee", metric="ppo/entropy")."""
    bad = [k for k in select if k not in COLUMNS]
    if bad:
        raise ValueError(f"unknown selection {bad}; allowed values: {list(COLUMNS)}")
    files = sorted((results.preset_root(root, preset) / "training").glob("*.parquet"))
    return results.selected((read(f) for f in files), select, COLUMNS)

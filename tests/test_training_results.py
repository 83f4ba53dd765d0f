"""Training dynamics as results (ulee_core.training_results, evaluate.export_training, the
curriculum_dynamics figure)."""

import numpy as np
import pandas as pd
import pytest
from conftest import VARIANTS

from ulee_core import evaluate, figures, registry
from ulee_core import training_results as training_results
from ulee_core.results import SchemaError

EVERY_RUN = tuple(registry.METHODS) + tuple(VARIANTS)


@pytest.mark.parametrize("name", EVERY_RUN)
def test_every_methods_metrics_export_as_training_results(pretrained, name, tmp_path):
    run = pretrained.run(name)
    wide = pd.read_parquet(run / "metrics.parquet")
    path = evaluate.export_training(run, tmp_path)
    assert path.parent == tmp_path / "tiny" / "training"
    long = training_results.read(path)
    assert set(long.preset) == {"tiny"} and set(long.seed) == {0}
    # every cell of the run's table is one row, under its namespaced name, with its value (a plain loop)
    got = {(m, b): v for m, b, v in zip(long.metric, long.batch, long.value)}
    for _, row in wide.iterrows():
        for col in wide.columns:
            if col in training_results.INDEX or pd.isna(row[col]):
                continue
            assert got[(training_results.namespaced(col), int(row.batch))] == pytest.approx(
                float(row[col]), rel=0, abs=0
            )
    cells = int(wide.drop(columns=list(training_results.INDEX)).notna().sum().sum())
    assert len(long) == cells
    ident = evaluate.run_ident(run)
    assert long.method.iloc[0] == ident["method"] and long.ablation.iloc[0] == ident["ablation"]
    assert set(long.trainer) == {VARIANTS.get(name, (name,))[0]}


def test_metric_names_are_one_table_read_in_either_form():
    assert (
        training_results.namespaced("dp_heldout_mse")
        == training_results.namespaced("predictor/heldout_mse")
        == "predictor/heldout_mse"
    )
    assert (
        training_results.namespaced("entropy") == "ppo/entropy"
        and training_results.namespaced("search_reward") == "goal_search/reward"
    )
    flats = [flat for flat, _ in training_results.METRICS.values()]
    assert len(set(flats)) == len(flats)  # no two names read from one flat column
    with pytest.raises(SchemaError, match="unknown training metric 'mystery'.*training_results.METRICS"):
        training_results.namespaced("mystery")


def test_frame_fills_what_the_caller_leaves_out_and_keeps_a_trainer_of_its_own():
    wide = pd.DataFrame(
        dict(batch=[1, 2], train_steps=[10, 20], env_steps=[12, 24], loss=[0.5, 0.4], entropy=[1.7, np.nan])
    )
    long = training_results.frame(wide, method="ulee", preset="tiny")
    assert len(long) == 3  # the missing entropy of batch 2 is no row
    assert set(long.trainer) == {"ulee"}  # trained by the method itself unless said
    assert set(long.ablation) == {""} and set(long.goal_mapping) == {""}
    assert set(long.seed) == {0} and set(long.init_steps) == {0}
    tuned = training_results.frame(wide, method="ulee", preset="tiny", trainer="finetune_meta", seed=2, init_steps=96)
    assert set(tuned.trainer) == {"finetune_meta"} and set(tuned.seed) == {2} and set(tuned.init_steps) == {96}
    assert sorted(set(tuned.metric)) == ["ppo/entropy", "ppo/loss"]


def test_the_driver_writes_namespaced_metrics_and_reads_and_resumes_flat_ones(pretrained, tmp_path):
    import shutil

    from ulee_core import driver
    from ulee_core import runs as run_dirs

    run = pretrained.run("rl2")
    wide = pd.read_parquet(run / "metrics.parquet")
    assert (
        all(c in training_results.INDEX or c in training_results.METRICS for c in wide.columns) and "ppo/loss" in wide
    )
    # a run directory from before the names were namespaced: the same table under the flat names
    old = tmp_path / "old"
    shutil.copytree(run, old)
    wide.rename(columns={n: flat for n, (flat, _) in training_results.METRICS.items()}).to_parquet(
        old / "metrics.parquet"
    )
    assert "loss" in pd.read_parquet(old / "metrics.parquet")
    pd.testing.assert_frame_equal(driver.read_metrics(old / "metrics.parquet"), wide)
    # resumed from its first batch, it continues under the namespaced names, the old history included
    last = max(int(p.name) for p in (old / "checkpoints").iterdir() if p.name.isdigit())
    shutil.rmtree(old / "checkpoints" / str(last))
    (old / "done.json").unlink()
    resumed = driver.train(run_dirs.load_config(old), old, progress=False, log=lambda *_: None)
    cols = list(driver.learning_metrics(wide).columns)
    pd.testing.assert_frame_equal(resumed[cols], wide[cols])


def _rows(ablation, seed, metric, values, method="ulee", preset="cpu"):
    n = len(values)
    return pd.DataFrame(
        dict(
            method=method,
            ablation=ablation,
            benchmark="4rooms-trivial",
            goal_mapping="f_counts",
            seed=np.int64(seed),
            preset=preset,
            init_steps=np.int64(0),
            trainer=method,
            batch=np.arange(1, n + 1, dtype=np.int64),
            train_steps=np.arange(1, n + 1, dtype=np.int64) * 1000,
            env_steps=np.arange(1, n + 1, dtype=np.int64) * 1200,
            metric=metric,
            value=np.asarray(values, float),
        )
    )


def test_training_results_refuse_unknown_values():
    good = _rows("adversarial+bounded", 0, "ppo/entropy", [1.0, 0.5])
    training_results.validate(good)
    with pytest.raises(SchemaError, match="unknown metric value"):
        training_results.validate(good.assign(metric="loss"))  # files hold namespaced names only
    with pytest.raises(SchemaError, match="unknown preset value.*allowed values"):
        training_results.validate(good.assign(preset="laptop"))
    with pytest.raises(SchemaError, match="unknown column"):
        training_results.validate(good.assign(extra=1))
    with pytest.raises(SchemaError, match="unknown trainer value"):
        training_results.validate(good.assign(trainer="sgd"))
    # a policy fine-tuned from ULEE and ULEE's own pre-training are two files
    tuned = good.assign(trainer="finetune_meta")
    assert training_results.key_of(tuned) != training_results.key_of(
        good
    ) and "finetune_meta-from-ulee" in training_results.key_of(tuned)
    with pytest.raises(SchemaError, match="one seed"):
        training_results.key_of(pd.concat([good, good.assign(seed=np.int64(1))]))


def test_curriculum_dynamics_draws_seeds_faint_and_their_mean(tmp_path):
    root = tmp_path / "results"
    per_seed = {0: [1.6, 1.0, 0.6], 1: [1.7, 1.2, 1.0]}
    for seed, values in per_seed.items():
        df = _rows("adversarial+bounded", seed, "ppo/entropy", values)
        training_results.write(df, root, code_version="test", config={}, run_dir=f"r{seed}")
    training_results.write(
        _rows("adversarial+uniform", 0, "ppo/entropy", [1.7, 0.2, 0.1]), root, code_version="t", config={}, run_dir="u"
    )
    figures.style()
    fig = figures.render("curriculum_dynamics", root / "cpu")
    ax = fig.axes[0]
    bold = {line.get_label(): line.get_ydata() for line in ax.lines if line.get_linewidth() > 1}
    np.testing.assert_allclose(bold["ULEE (n = 2)"], np.mean([per_seed[0], per_seed[1]], axis=0))
    np.testing.assert_allclose(bold["ULEE (adversarial+uniform) (n = 1)"], [1.7, 0.2, 0.1])
    assert sum(line.get_linewidth() < 1 for line in ax.lines) == 3  # one faint line per (variant, seed)
    title = " ".join(t.get_text() for t in fig.texts) + fig._suptitle.get_text()  # the footer and the caption
    assert "CPU-scale" in title and "adversarial+learning_progress" in title  # the variant without results is named
    assert "no training results" in " ".join(t.get_text() for t in fig.axes[1].texts)  # a metric with no rows


def test_the_predictor_panel_draws_train_slice_and_constant_as_the_seed_means(tmp_path):
    root = tmp_path / "results"
    values = {  # seed -> metric -> per batch
        0: {"predictor/slice_train_mse": [0.2, 0.1, 0.05], "predictor/slice_heldout_mse": [0.3, 0.25, 0.28],
            "predictor/slice_constant_mse": [0.2, 0.2, 0.21]},
        1: {"predictor/slice_train_mse": [0.4, 0.1, 0.01], "predictor/slice_heldout_mse": [0.1, 0.15, 0.2],
            "predictor/slice_constant_mse": [0.2, 0.22, 0.19]},
    }  # fmt: skip
    for seed, metrics in values.items():
        df = pd.concat([_rows("adversarial+bounded", seed, m, v) for m, v in metrics.items()])
        training_results.write(df, root, code_version="test", config={}, run_dir=f"r{seed}")
    figures.style()
    fig = figures.render("curriculum_dynamics", root / "cpu")
    ax = fig.axes[-1]
    style = {m: ls for m, _, ls in figures.PREDICTOR_PANEL}
    drawn = {line.get_linestyle(): line.get_ydata() for line in ax.lines if len(line.get_xdata())}
    for metric in style:  # each quantity's drawn line is the plain mean over the two seeds, batch by batch
        want = np.mean([values[0][metric], values[1][metric]], axis=0)
        np.testing.assert_allclose(drawn[style[metric]], want)
    curves = figures.predictor_slice_curves(training_results.load(root, "cpu"))
    assert set(curves.seeds) == {2}
    # runs without a held-out slice say so instead of an empty panel
    fig = figures.render("curriculum_dynamics", tmp_path / "none" / "cpu")
    assert "predictor_holdout = 0" in " ".join(t.get_text() for t in fig.axes[-1].texts)


def test_relabelling_a_variant_moves_its_files_with_every_value_kept(tmp_path):
    """Step 18: the committed results of the old cpu predictor schedule become a named variant."""
    from ulee_core import calibration_results as calibration_results
    from ulee_core import io, relabel
    from ulee_core import results as results

    root, old, new = tmp_path / "results", "adversarial+bounded", "adversarial+bounded+dp-buffer10-epochs4-mb8"
    ep = dict(returns=np.full((2, 3), 0.5), success=np.ones((2, 3), bool), lengths=np.full((2, 3), 16))
    key = dict(benchmark="4rooms-trivial", goal_mapping="f_counts", seed=0, preset="cpu", train_steps=100)
    ulee = results.frame(
        ep, method="ulee", ablation=old, protocol="exploration", eval_benchmark="4rooms-trivial", **key
    )
    tuned = results.frame(
        ep, method="ulee", ablation=old, protocol="finetune", eval_benchmark="4rooms-trivial", init_steps=900, **key
    )  # fmt: skip  (fine-tuned from that ULEE: named by its source)
    diayn = results.frame(ep, method="diayn", protocol="exploration", eval_benchmark="4rooms-trivial", **key)
    uniform = ulee.assign(ablation="adversarial+uniform")
    paths = {}
    for name, df in (("ulee", ulee), ("tuned", tuned), ("diayn", diayn), ("uniform", uniform)):
        paths[name] = results.write(
            df, root / results.key_of(df), code_version="abc", config={"x": 1}, wall_seconds=2.0
        )
    training_results.write(_rows(old, 0, "ppo/entropy", [1.5, 1.2]), root, code_version="abc", config={}, run_dir="r")
    cal = calibration_results.frame(
        [0.4], [0.6], batch=8, train_steps=80, lower_bound=0.1, upper_bound=0.9, preset="cpu", method="ulee",
        ablation=old, schedule="buffer10-epochs4-mb8", benchmark="4rooms-trivial", goal_mapping="f_counts", seed=0,
    )  # fmt: skip
    calibration_results.write(cal, root, code_version="abc", config={}, run_dir="r")
    before = {p: results.read(p) for p in (paths["ulee"], paths["tuned"])}
    moves = relabel.relabel_ablation(root, "cpu", "ulee", old, new, log=lambda *_: None)
    assert len(moves) == 4  # exploration, fine-tuning from it, training, calibration; not DIAYN, not uniform
    for src, dst in moves:
        assert not src.exists() and dst.exists() and "dp-buffer10-epochs4-mb8" in dst.name
        assert io.read_parquet_metadata(dst)["relabelled_from"] == str(src.relative_to(root))
    checked = [(s, d) for s, d in moves if s in before]
    assert len(checked) == 2
    for src, dst in checked:
        got = results.read(dst)  # its digest and its key check pass at the new place
        assert set(got.ablation) == {new}
        pd.testing.assert_frame_equal(got.drop(columns="ablation"), before[src].drop(columns="ablation"))
        assert results.metadata(dst)["code_version"] == "abc" and results.metadata(dst)["wall_seconds"] == 2.0
    assert results.read(paths["diayn"]).ablation.eq("").all() and results.read(paths["uniform"]).ablation.eq(
        "adversarial+uniform").all()  # fmt: skip
    assert set(training_results.load(root, "cpu").ablation) == {new} and set(
        calibration_results.load(root, "cpu").ablation
    ) == {new}
    assert relabel.relabel_ablation(root, "cpu", "ulee", old, new, log=lambda *_: None) == []  # done: a no-op
    with pytest.raises(ValueError, match="another variant name"):
        relabel.relabel_ablation(root, "cpu", "ulee", new, new)


def test_a_schedule_change_renames_every_variant_trained_with_it_and_retires_the_tasks_behind_them(tmp_path):
    """Step 18's flip: every plain-named ULEE variant of the cpu results (trained with the former schedule)
    becomes <variant>+dp-<schedule>; the pipeline's markers of the tasks that trained or read a ULEE run
    retire (so they run again), every other task's stay; the preset's own schedule is refused."""
    import json

    from ulee_core import config, relabel
    from ulee_core import results as results

    root, former = tmp_path / "results", "buffer10-epochs4-mb8"
    ep = dict(returns=np.full((2, 3), 0.5), success=np.ones((2, 3), bool), lengths=np.full((2, 3), 16))
    key = dict(benchmark="4rooms-trivial", goal_mapping="f_counts", seed=0, preset="cpu", train_steps=100)
    frames = [
        results.frame(ep, method=m, ablation=a, protocol="exploration", eval_benchmark="4rooms-trivial", **key)
        for m, a in (
            ("ulee", "adversarial+bounded"),
            ("ulee", "adversarial+uniform"),
            ("diayn", ""),
            ("ulee", "adversarial+bounded+dp-buffer5-epochs2-mb8"),
        )  # fmt: skip (another, named: kept)
    ]
    for df in frames:
        results.write(df, root / results.key_of(df), code_version="abc", config={}, wall_seconds=1.0)
    records = root / "records" / "cpu"
    records.mkdir(parents=True)
    run = lambda m, v: f"runs/cpu/{m}-{v}-f_counts-4rooms-trivial-seed0"
    tasks = {  # task -> (notebook, params)
        "pretrain-ulee-f_counts-seed0": ("pretrain", dict(method="ulee", overrides={})),
        "pretrain-diayn-f_counts-seed0": ("pretrain", dict(method="diayn", overrides={})),
        "evaluate-ulee-f_counts-seed0": ("evaluate", dict(checkpoint=run("ulee", "adversarial-bounded"))),
        "evaluate-diayn-f_counts-seed0": ("evaluate", dict(checkpoint=run("diayn", "base"))),
        "calibrate-ulee-f_counts-seed0": ("calibration", dict(run_dir=run("ulee", "adversarial-bounded"))),
        "finetune-finetune_meta-b96-ft8-seed0": ("finetune", dict(init_from=run("ulee", "adversarial-bounded"))),
        "finetune-finetune_diayn-b96-ft8-seed0": ("finetune", dict(init_from=run("diayn", "base"))),
        "finetune-ppo-ft8-seed0": ("finetune", dict(init_from="", method="ppo")),
        "evaluate-random-seed0": ("evaluate", dict(checkpoint="random")),
    }
    for name, (nb, params) in tasks.items():
        (records / f"{name}.done.json").write_text(json.dumps(dict(task=name, notebook=nb, params=params)))
        (records / f"{name}.ipynb").write_text("{}")
    with pytest.raises(ValueError, match="own schedule"):  # the preset trains with it: plain names are right
        relabel.relabel_schedule(root, "cpu", "ulee", config.preset_schedule("cpu"), log=lambda *_: None)
    assert relabel.variants_of(root, "cpu", "ulee") == ["adversarial+bounded", "adversarial+uniform"]
    done = relabel.relabel_schedule(root, "cpu", "ulee", former, log=lambda *_: None)
    assert sorted(set(results.load(root / "cpu").ablation)) == [
        "",
        "adversarial+bounded+dp-buffer10-epochs4-mb8",
        "adversarial+bounded+dp-buffer5-epochs2-mb8",
        "adversarial+uniform+dp-buffer10-epochs4-mb8",
    ]
    ulee_tasks = {n for n in tasks if "ulee" in n or "finetune_meta" in n}
    assert set(done["retired"]) == ulee_tasks == {
        "pretrain-ulee-f_counts-seed0", "evaluate-ulee-f_counts-seed0", "calibrate-ulee-f_counts-seed0",
        "finetune-finetune_meta-b96-ft8-seed0",
    }  # fmt: skip
    assert {f.name.removesuffix(".done.json") for f in records.glob("*.done.json")} == set(tasks) - ulee_tasks
    kept = records / "retired" / former
    assert {f.name for f in kept.iterdir()} == {f"{n}{x}" for n in ulee_tasks for x in (".done.json", ".ipynb")}
    again = relabel.relabel_schedule(root, "cpu", "ulee", former, log=lambda *_: None)
    assert again == {"moved": [], "retired": []}  # done: a no-op

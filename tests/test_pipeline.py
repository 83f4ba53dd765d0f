"""Notebooks under papermill, the batch driver's skip/resume, and deterministic figures from fixture results."""

import contextlib
import dataclasses
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from io import StringIO
from pathlib import Path

import matplotlib
import matplotlib.collections
import matplotlib.colors
import numpy as np
import pytest

from ulee_core import calibration_results as calibration_results
from ulee_core import cli, config, estimates, figures, pipeline, plans, registry
from ulee_core import results as results
from ulee_core import training_results as training_results

# ---- figures from a fixture results set ----------------------------------------------------------------------


def _write(root, protocol, method, seed, mapping="f_counts", steps=0, env_names=None, N=6, E=20, rng=None):
    rng = rng or np.random.default_rng(seed)
    success = rng.random((N, E)) < 0.3
    ret = np.where(success, rng.uniform(0.2, 1.0, (N, E)), 0.0)
    ep = dict(returns=ret, success=success, lengths=np.where(success, 50, 256))
    ident = dict(
        method=method,
        ablation="adversarial+bounded" if method == "ulee" else "",
        benchmark="" if method == "random" else "4rooms-small",
        goal_mapping="" if method in ("random", "ppo") else mapping,
        seed=seed,
        preset="tiny",
        train_steps=steps,
        protocol=protocol,
    )
    df = results.frame(ep, **ident, eval_benchmark="4rooms-small" if env_names is None else np.asarray(env_names))
    results.write(df, Path(root) / results.key_of(df), code_version="test", config={}, wall_seconds=0.0)


@pytest.fixture(scope="module")
def fixture_results(tmp_path_factory):
    root = tmp_path_factory.mktemp("results")
    for seed in (0, 1):
        for m in ("random", "ulee", "diayn"):
            _write(root, "exploration", m, seed)
            _write(root, "adaptation", m, seed, E=30)
            names = ["Empty-8x8", "DoorKey-5x5"] * 3
            _write(root, "minigrid", m, seed, env_names=names, E=30)
        _write(root, "minigrid", "ulee", seed, mapping="f_grid", env_names=["Empty-8x8", "DoorKey-5x5"] * 3, E=30)
        for steps in (0, 1000, 2000):
            _write(root, "pretrain", "ulee", seed, steps=steps, E=25)
            for m in ("ppo", "ulee", "diayn"):
                _write(root, "finetune", m, seed, steps=steps, E=30)
            for m in ("rl2", "ulee"):
                _write(root, "meta_finetune", m, seed, steps=steps, E=25)
    return root


def _digest(paths):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}


def test_figures_render_every_figure_deterministically(fixture_results, tmp_path):
    a = figures.render_all(fixture_results, tmp_path / "a", preset="tiny", log=lambda *_: None)
    b = figures.render_all(fixture_results, tmp_path / "b", preset="tiny", log=lambda *_: None)
    assert sorted(p.name for p in a) == sorted(f for n in figures.FIGURES for f in figures.outputs(n))
    assert {"minigrid_table.md", "minigrid_table.tex", "fig2_exploration.png"} <= {p.name for p in a}
    assert _digest(a) == _digest(b)  # same data, same bytes
    md = (tmp_path / "a" / "minigrid_table.md").read_text()
    assert "preset tiny" in md and "ULEE (f_grid)" in md and "Empty-8x8" in md
    assert "**" not in md  # every column drew the same episodes: no best is outside the seeds' noise
    # the table's numbers are the per-seed means of the last-10 returns, averaged over seeds
    df = results.load(fixture_results, protocol="minigrid", method="random")
    df = df[df.eval_benchmark == "DoorKey-5x5"]
    per_seed = [
        results.last_k_mean(
            results.episodes_matrix(g.assign(env_index=g.env_index.rank(method="dense").astype("int64"))), 10
        ).mean()
        for _, g in df.groupby("seed")
    ]
    assert f"{np.mean(per_seed):.2f} ± {np.std(per_seed, ddof=1):.2f}" in md


def test_one_seed_prints_its_n_not_a_zero_spread(tmp_path, fixture_results):
    for m in ("random", "ulee"):
        _write(tmp_path, "minigrid", m, 0, env_names=["Empty-8x8", "DoorKey-5x5"] * 3, E=30)
    md, tex = figures.minigrid_table(tmp_path)
    cells = md.split("\n", 1)[1]  # below the caption (which says what ± means)
    assert "(n = 1)" in cells and "±" not in cells and "$n = 1$" in tex and "\\pm" not in tex
    assert "n = 1 seed [0]" in md and "; 3 envs x 30 episodes" in md  # one size, not "3-3"
    md2, _ = figures.minigrid_table(fixture_results)
    assert "n = 2 seeds [0, 1]" in md2 and "(n = 1)" not in md2 and ": n = " not in md2
    _write(tmp_path, "minigrid", "random", 1, env_names=["Empty-8x8", "DoorKey-5x5"] * 3, E=30)
    md3, _ = figures.minigrid_table(tmp_path)  # random has seeds 0-1, ULEE only seed 0: the header says both
    assert "n = 2 seeds [0, 1] (ULEE: n = 1)" in md3


def test_a_narrow_figure_wraps_its_provenance_without_losing_or_splitting_a_word():
    text = "Fig. 3c — preset cpu; pre-trained on 4rooms-trivial; budget 10,485,760 training steps per run;\nline two"
    lines = figures.title_lines(text, width_inches=4.0)  # 4 in at 8 pt: 65 characters
    assert len(lines) >= 3 and all(len(line) <= 65 for line in lines)
    assert " ".join(lines).split() == text.split()  # nothing dropped, "4rooms-trivial" not broken at its hyphen
    assert figures.title_lines(text, width_inches=13.2) == text.split("\n")  # a wide figure keeps its two lines


def test_missing_data_is_said_not_dropped(tmp_path):
    _write(tmp_path / "results", "exploration", "random", 0)  # one protocol only: the others say what is missing
    paths = figures.render_all(tmp_path / "results", tmp_path / "figs", preset="tiny", log=lambda *_: None)
    assert len(paths) == len(figures.FIGURES) + 1  # the table is two files
    assert "make reproduce" in (tmp_path / "figs" / "minigrid_table.md").read_text()


def test_figures_of_a_missing_or_empty_results_root_overwrite_nothing(tmp_path, capsys):
    out = tmp_path / "figs"
    out.mkdir()
    (out / "fig2_exploration.png").write_bytes(b"committed")
    _write(tmp_path / "results", "exploration", "random", 0)  # a tiny result: the cpu preset has none
    for root, preset in ((tmp_path / "reslts", "tiny"), (tmp_path / "results", "cpu")):
        assert cli.run(figures.main, ["--results", str(root), "--preset", preset, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --results ") and "nothing was rendered" in err and err.count("\n") == 1
    assert [p.name for p in out.iterdir()] == ["fig2_exploration.png"]
    assert (out / "fig2_exploration.png").read_bytes() == b"committed"


def test_figures_that_fail_half_way_leave_every_old_file_untouched(fixture_results, tmp_path):
    """Once, a truncated results file left 2 of the 9 outputs rewritten before the error."""
    out = tmp_path / "figs"
    first = figures.render_all(fixture_results, out, preset="tiny", log=lambda *_: None)
    for p in first:  # stand-ins for the committed figures, so that any rewrite shows
        p.write_bytes(b"old " + p.name.encode())
    (out / "fig1_environments.png").write_bytes(b"drawn by another notebook")
    root = tmp_path / "results"
    shutil.copytree(fixture_results, root)
    late = sorted((root / "tiny" / "finetune").glob("*.parquet"))[0]  # read by Fig. 4, after Figs. 2-3c
    late.write_bytes(late.read_bytes()[:200])
    with pytest.raises(results.SchemaError, match=re.escape(str(late))):
        figures.render_all(root, out, preset="tiny", log=lambda *_: None)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == {
        **{p.name: b"old " + p.name.encode() for p in first},
        "fig1_environments.png": b"drawn by another notebook",
    }
    assert [p.name for p in tmp_path.iterdir() if "rendering" in p.name] == []  # nothing half-written left


def test_a_results_key_holds_preset_checkpoint_and_evaluation_benchmark():
    rand = results.RunKey("random", seed=0)
    tiny = results.file_name("exploration", rand, preset="tiny", train_steps=0, eval_benchmark="4rooms-small")
    cpu = results.file_name("exploration", rand, preset="cpu", train_steps=0, eval_benchmark="4rooms-trivial")
    other = results.file_name("exploration", rand, preset="cpu", train_steps=0, eval_benchmark="4rooms-small")
    assert tiny == "tiny/exploration/random_none_none_on-4rooms-small_seed0.parquet"
    assert len({tiny, cpu, other}) == 3  # the bug: all three were exploration/random_none_none_seed0.parquet
    ulee = results.RunKey("ulee", "adversarial+bounded", benchmark="4rooms-trivial", seed=1)
    at32, at96 = (results.file_name("exploration", ulee, preset="cpu", train_steps=n) for n in (32, 96))
    assert at32 != at96 and at32.endswith("ulee-adversarial-bounded_4rooms-trivial_none_seed1_step32.parquet")
    same = results.file_name("exploration", ulee, preset="cpu", eval_benchmark="4rooms-trivial", train_steps=32)
    assert "_on-" not in same  # evaluated where it trained: no suffix
    with pytest.raises(ValueError, match="preset='cpux'.*allowed values"):
        results.file_name("exploration", rand, preset="cpux", train_steps=0)


def test_the_flat_layout_migrates_to_keys_with_bytes_unchanged(tmp_path):
    _write(tmp_path / "new", "exploration", "random", 0)
    _write(tmp_path / "new", "pretrain", "ulee", 1, steps=1000, E=25)
    flat = tmp_path / "results"
    for f in (tmp_path / "new").rglob("*.parquet"):  # the old layout: <protocol>/<name without preset/step>
        (flat / f.parent.name).mkdir(parents=True, exist_ok=True)
        (flat / f.parent.name / f"old_{f.name}").write_bytes(f.read_bytes())
    moved = results.migrate_flat_layout(flat, log=lambda *_: None)
    assert len(moved) == 2
    for f in (tmp_path / "new").rglob("*.parquet"):
        assert (flat / f.relative_to(tmp_path / "new")).read_bytes() == f.read_bytes()
    assert not (flat / "exploration").exists() and not (flat / "pretrain").exists()
    assert results.migrate_flat_layout(flat, log=lambda *_: None) == []  # idempotent


# ---- the batch driver ------------------------------------------------------------------------------------------


FAKE = str(Path(__file__).parent / "fake_notebooks.py") + ":record"  # a job action: notes its call, marks the task


def _fake_run(cwd: Path, preset: str = "tiny", **kw) -> list[dict]:
    """The plan run by Snakemake in cwd with the fake notebook; what it called this time, in order."""
    calls = Path(cwd) / "calls.jsonl"
    before = len(calls.read_text().splitlines()) if calls.exists() else 0
    kw.setdefault("log", lambda *_: None)
    try:
        pipeline.run(preset, cwd=cwd, action=FAKE, **kw)
    finally:
        got = [json.loads(line) for line in calls.read_text().splitlines()[before:]] if calls.exists() else []
    return got


def _names(calls: list[dict]) -> list[str]:
    return [c["task"] for c in calls]


def _in_dependency_order(names: list[str], preset: str = "tiny") -> bool:
    after = {t.name: t.after for t in plans.tasks_for(plans.PLANS[preset])}
    return all(names.index(d) < names.index(n) for n in names for d in after[n] if d in names)


def test_pipeline_skips_done_tasks_and_resumes(tmp_path):
    (tmp_path / "crash_once").write_text("finetune-ppo-ft1-seed0")
    names = [t.name for t in plans.tasks_for(plans.PLANS["tiny"])]
    # two jobs at once (--jobs 2): half the wall time of this test's four runs of the plan
    with pytest.raises(cli.UserError, match="failed: finetune-ppo-ft1-seed0 .*simulated crash"):
        _fake_run(tmp_path, jobs=2)
    first = _names([json.loads(x) for x in (tmp_path / "calls.jsonl").read_text().splitlines()])
    assert "figures" not in first and "finetune-ppo-ft1-seed0" in first  # Snakemake stops at a failure
    assert _in_dependency_order(first)
    again = _names(_fake_run(tmp_path, jobs=2))
    assert "finetune-ppo-ft1-seed0" in again and again[-1] == "figures" and _in_dependency_order(again)
    assert not (set(first) - {"finetune-ppo-ft1-seed0"}) & set(again)  # finished tasks are skipped
    assert set(first) | set(again) == set(names) and len(again) == len(set(again))  # each once
    assert _fake_run(tmp_path, jobs=2) == []  # all done: nothing, the figures included
    assert _names(_fake_run(tmp_path, force=True, only=["figures"])) == ["figures"]
    with pytest.raises(ValueError, match="unknown preset"):
        pipeline.run("huge", cwd=tmp_path)
    with pytest.raises(ValueError, match=r"unknown task\(s\) \['nope'\]; allowed values"):
        pipeline.run("tiny", cwd=tmp_path, only=["nope"])


def test_the_options_map_onto_snakemakes_own(tmp_path):
    """--only: targets (the markers); --force: --forcerun of them (--forceall without --only), and the
    lost-run rule counts them as still to run; --dry-run: --dry-run; --jobs N: N jobs of the preset's threads;
    after --: Snakemake's options, unchanged."""
    cmd = pipeline.snakemake_command(pipeline.RunOptions("cpu", jobs=3, extra=("--executor", "slurm")), tmp_path)
    cores = cmd[cmd.index("--cores") + 1]
    assert cmd[1:3] == ["-m", "snakemake"] and cores == str(3 * plans.RESOURCES["cpu"]["threads"])
    assert cmd[-2:] == ["--executor", "slurm"] and "--dry-run" not in cmd and "--forceall" not in cmd
    assert "devices=2" in cmd and "preset=cpu" in cmd  # the plan's own device choice, checked here
    only = ["evaluate-random-seed0", "figures"]
    cmd = pipeline.snakemake_command(pipeline.RunOptions("cpu", force=True, only=only, dry_run=True), tmp_path)
    markers = [f"results/records/cpu/{t}.done.json" for t in only]
    assert cmd[3:5] == markers and cmd[cmd.index("--forcerun") + 1 : cmd.index("--forcerun") + 3] == markers
    assert "--dry-run" in cmd and f"rerun={','.join(only)}" in cmd
    assert "--forceall" in pipeline.snakemake_command(pipeline.RunOptions("cpu", force=True), tmp_path)
    assert pipeline.RunOptions("cpu", extra=["-n"]).dry_run  # Snakemake's own flag after -- is a dry run too
    with pytest.raises(ValueError, match="jobs=0: allowed values"):
        pipeline.RunOptions("cpu", jobs=0)
    with pytest.raises(ValueError, match="--devices 3: the cpu preset"):
        pipeline.RunOptions("cpu", devices=3)


def test_the_options_map_folders_an_action_file_and_a_profile_onto_snakemakes_config(tmp_path, monkeypatch):
    """--results / --runs reach the Snakefile's config under their own names; an action file and a profile
    named from here become absolute (Snakemake's jobs run in the working directory, elsewhere); a profile that
    does not exist here, and a path after another option, stay as given."""
    monkeypatch.chdir(pipeline.ROOT)
    extra = ("--profile", "profiles/slurm", "--workflow-profile", "no-such-profile", "--directory", "profiles/slurm")
    o = pipeline.RunOptions(
        "tiny", results_dir="res", runs_dir="rn", action="tests/fake_notebooks.py:record", extra=extra
    )
    cmd = pipeline.snakemake_command(o, tmp_path)
    config = cmd[cmd.index("--config") + 1 : cmd.index("--config") + 6]
    fake = pipeline.ROOT / "tests" / "fake_notebooks.py"
    assert config == ["preset=tiny", "results=res", "runs=rn", "devices=0", f"action={fake}:record"]
    assert cmd[-6:] == [
        "--profile",
        str(pipeline.ROOT / "profiles" / "slurm"),
        "--workflow-profile",
        "no-such-profile",
        "--directory",
        "profiles/slurm",
    ]
    module = pipeline.snakemake_command(pipeline.RunOptions("tiny", action="tests.fake_notebooks:record"), tmp_path)
    assert "action=tests.fake_notebooks:record" in module  # a module, not a file: unchanged


def test_the_options_map_accepts_every_device_count_that_splits_the_minibatches_up_to_one_per_device():
    n = plans.minibatch_envs("cpu")  # 16 environments per PPO minibatch at the cpu preset
    divisors = [d for d in range(1, n + 1) if n % d == 0]
    assert divisors[-1] == n and [pipeline.checked_devices("cpu", d) for d in divisors] == divisors
    for bad in (n + 1, 2 * n, 3):
        with pytest.raises(ValueError, match=f"--devices {bad}: the cpu preset"):
            pipeline.checked_devices("cpu", bad)
    assert pipeline.checked_devices("cpu", 0) == 0  # all the devices there are


def test_dependencies_point_at_pretraining_runs():
    """Figs. 4 and 5 at CPU scale: every seed fine-tunes for 8 batches from the 96-batch ULEE and DIAYN
    checkpoints (after the task that trained them there), evaluated at batches 0, 1, 2, 4 and 8; tiny starts
    from its runs' own budget."""
    plan = plans.PLANS["cpu"]
    tasks = {t.name: t for t in plans.tasks_for(plan)}
    for seed in plan.seeds:
        for name, src, mapping in (
            (f"finetune-finetune_meta-b96-ft8-seed{seed}", "ulee", "f_counts"),
            (f"finetune-finetune_diayn-b96-ft8-seed{seed}", "diayn", "f_counts"),
            (f"meta-rl2-ulee-b96-ft8-seed{seed}", "ulee", "f_counts"),
        ):
            ft = tasks[name]
            assert ft.after == (f"pretrain-{src}-{mapping}-b96-seed{seed}",)
            assert ft.params["init_from"] == plans.run_dir_of(plan, "runs", src, mapping, seed)
            assert ft.params["init_step"] == 96 and ft.params["total_steps"] == 8 * 64 * 5120
            assert ft.params["eval_steps"] == [0, 1, 2, 4, 8] and ft.params["keep_every"] == 1
        for scratch in (
            f"finetune-ppo-ft8-seed{seed}",
            f"finetune-rnd-ft8-seed{seed}",
            f"meta-rl2-scratch-ft8-seed{seed}",
        ):
            assert tasks[scratch].after == () and tasks[scratch].params["init_from"] == ""
    tiny = {t.name: t for t in plans.tasks_for(plans.PLANS["tiny"])}
    ft = tiny["finetune-finetune_meta-ft1-seed0"]
    assert ft.after == ("pretrain-ulee-f_counts-seed0",) and "init_step" not in ft.params
    assert set(tasks["figures"].after) == set(tasks) - {"figures"}
    with pytest.raises(ValueError, match="finetune_from=40 is not a budget of ulee-f_counts"):
        dataclasses.replace(plan, finetune_from=40)
    with pytest.raises(ValueError, match=r"finetune_eval \[16\] lies past"):
        dataclasses.replace(plan, finetune_eval=(0, 16))


@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_each_run_is_evaluated_before_the_next_run_starts(preset):
    """One worker runs the first ready task in plan order, so a sweep stopped part-way leaves evaluated runs: the
    random policy leads its seed and benchmark, and every pretraining is followed by its own evaluation, then by
    the fine-tuning runs that start from it."""
    tasks = plans.tasks_for(plans.PLANS[preset])
    names = [t.name for t in tasks]
    for i, name in enumerate(names):
        if name.startswith("pretrain-"):
            assert names[i + 1] == "evaluate-" + name.removeprefix("pretrain-"), names[i : i + 2]
    for t in tasks:  # and every task that reads only its checkpoint (fine-tuning from it) follows at once
        if len(t.after) == 1:
            between = tasks[names.index(t.after[0]) + 1 : names.index(t.name)]
            assert all(b.after == t.after for b in between), (t.name, [b.name for b in between])
    first = {}  # each seed and benchmark's first task
    assert names[-2:] == ["fig1-environments", "figures"]  # Fig. 1 (no run behind it), then the figures
    for name in names[:-2]:
        first.setdefault(re.search(r"(-\drooms-[a-z]+)?-seed\d+$", name).group(0), name)
    assert len(first) == len(plans.PLANS[preset].seeds) * len(plans.PLANS[preset].benchmarks)
    assert all(n.startswith("evaluate-random") for n in first.values()), first


# ---- every notebook under papermill at tiny parameters -----------------------------------------------------------

# one task per notebook (benchmark inspection below): pretrain, evaluate, finetune, figures
NOTEBOOK_TASKS = [
    "evaluate-random-seed0",
    "pretrain-ulee-f_counts-seed0",
    "calibrate-ulee-f_counts-seed0",
    "finetune-ppo-ft1-seed0",
]


def _committed_outputs() -> list[str]:
    """The results and figures files git holds or would add (every file under them without git)."""
    got = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "results", "figures"],
        cwd=pipeline.ROOT,
        capture_output=True,
        text=True,
    ).stdout.split()
    if got:
        return got
    return [str(p.relative_to(pipeline.ROOT)) for d in ("results", "figures") for p in (pipeline.ROOT / d).rglob("*")]


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    """The tiny plan's notebooks (one task each, the random policy's evaluation among them) run in a copy of the
    repository's committed results and figures."""
    cwd = tmp_path_factory.mktemp("sweep")
    copied = {}  # what was copied, as copied (a background run may add files to the checkout meanwhile)
    for rel in _committed_outputs():
        if (pipeline.ROOT / rel).is_file():
            (cwd / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(pipeline.ROOT / rel, cwd / rel)
            copied[rel] = hashlib.sha256((cwd / rel).read_bytes()).hexdigest()
    (cwd / "copied.json").write_text(json.dumps(copied))
    # the other tasks count as done (stand-in markers), so that Snakemake runs these targets and nothing else
    records = cwd / "results" / "records" / "tiny"
    records.mkdir(parents=True, exist_ok=True)
    for t in plans.tasks_for(plans.PLANS["tiny"]):
        if t.name not in NOTEBOOK_TASKS + ["figures"]:
            (records / f"{t.name}.done.json").write_text(json.dumps(dict(task=t.name, stand_in=True)))
    terminal = StringIO()
    with contextlib.redirect_stderr(terminal):  # what the pipeline streams while a notebook runs
        # the figures in a second run: as a target beside the others, they would make Snakemake rerun every
        # stand-in downstream of a task that runs ("input files updated by another job")
        pipeline.run("tiny", cwd=cwd, only=NOTEBOOK_TASKS, log=lambda *_: None)
        pipeline.run("tiny", cwd=cwd, only=["figures"], log=lambda *_: None)
    (cwd / "terminal.txt").write_text(terminal.getvalue())
    return cwd


def test_a_training_task_streams_one_line_per_chunk_to_the_terminal_and_its_log(tiny_sweep):
    import nbformat

    task = "pretrain-ulee-f_counts-seed0"
    log = (tiny_sweep / "results" / "records" / "tiny" / pipeline.LOGS / f"{task}.log").read_text().splitlines()
    params = next(t for t in plans.tasks_for(plans.PLANS["tiny"]) if t.name == task).params
    cfg = config.preset("ulee", "tiny", **({"total_steps": params["total_steps"]} if params["total_steps"] else {}))
    chunks = list(range(cfg.batches_per_chunk, cfg.num_batches + 1, cfg.batches_per_chunk))
    assert len(chunks) >= 2  # a compiling chunk and a timed one
    assert [line.split(" sps")[0] for line in log] == [f"{task}: batch {b}/{cfg.num_batches}" for b in chunks]
    assert "sps compiling eta ?" in log[0] and all("compiling" not in line for line in log[1:])
    for name in registry.method("ulee").headline:
        assert all(f" {name} " in line for line in log)
    streamed = (tiny_sweep / "terminal.txt").read_text()
    assert all(f"  {line}" in streamed for line in log)  # every line reached the terminal as it was written
    # under the pipeline the log is the display: the record holds no progress bar of the training
    nb = nbformat.read(tiny_sweep / "results" / "records" / "tiny" / f"{task}.ipynb", as_version=4)
    outputs = [o.get("text", "") for c in nb.cells for o in c.get("outputs", []) if o.get("name") == "stderr"]
    assert not any("training:" in t for t in outputs)


def test_the_tiny_plan_leaves_every_committed_result_and_figure_byte_identical(tiny_sweep):
    committed = json.loads((tiny_sweep / "copied.json").read_text())
    assert any(r.startswith("results/cpu/exploration/random_") for r in committed)  # the file it used to rewrite
    digest = lambda r: hashlib.sha256((tiny_sweep / r).read_bytes()).hexdigest()
    changed = [r for r, before in committed.items() if digest(r) != before]
    assert changed == []
    tiny = sorted(str(p.relative_to(tiny_sweep)) for p in (tiny_sweep / "results" / "tiny").rglob("*.parquet"))
    readers = {"training": training_results.read, "calibration": calibration_results.read}
    read = lambda p: readers.get(Path(p).parent.name, results.read)(tiny_sweep / p)
    assert tiny and all(read(p).preset.eq("tiny").all() for p in tiny)
    assert any(Path(p).parent.name == "training" for p in tiny)  # the pretrain notebook wrote its metrics
    assert any(Path(p).parent.name == "calibration" for p in tiny)  # the calibration notebook its goals
    every = {o for f in figures.FIGURES for o in figures.outputs(f)}
    assert {p.name for p in (tiny_sweep / "figures" / "tiny").iterdir()} >= every


def test_notebooks_execute_and_write_valid_results(tiny_sweep):
    import nbformat

    records = tiny_sweep / "results" / "records" / "tiny"
    for name in NOTEBOOK_TASKS + ["figures"]:
        nb = nbformat.read(records / f"{name}.ipynb", as_version=4)
        pm = nb.metadata["papermill"]
        assert not pm["exception"] and pm["parameters"]  # no error; papermill recorded the parameters
        assert json.loads((records / f"{name}.done.json").read_text())["task"] == name
        for f in (records / f"{name}.ipynb", records / f"{name}.done.json"):  # no machine paths in records
            assert str(tiny_sweep.resolve()) not in f.read_text() and str(pipeline.ROOT) not in f.read_text()
    df = results.load(tiny_sweep / "results", preset="tiny")
    assert set(df.protocol) == {"exploration", "adaptation", "minigrid", "pretrain", "finetune"}
    assert set(df.method) == {"random", "ulee", "ppo"}
    assert (tiny_sweep / "figures" / "tiny" / "fig2_exploration.png").exists()


def test_benchmark_inspection_notebook_renders_fig1_as_the_plans_ask(tmp_path):
    import papermill as pm
    from PIL import Image

    task = plans.environments_task(plans.PLANS["cpu"])
    assert task.params["figure_benchmarks"] == ["4rooms-trivial", "4rooms-small", "6rooms-small"]
    assert task.params["figure_path"] == "figures/cpu/fig1_environments.png" and task.params["split_seed"] == 100
    assert "fig1-environments" in [t.name for t in plans.tasks_for(plans.PLANS["paper"])]
    built = pipeline.build_notebook("benchmark_inspection", tmp_path)
    out = tmp_path / "out.ipynb"
    # the plan's task at a smaller size: two benchmarks, two environments each, the 4,000-ruleset files
    params = dict(task.params, figure_benchmarks=["4rooms-trivial", "6rooms-small"], num_show=2, num_rulesets=4000)
    params["figure_path"] = "figs/fig1.png"
    pm.execute_notebook(
        built, out, parameters=params, kernel_name=pipeline.KERNEL, cwd=str(tmp_path), progress_bar=False
    )
    import nbformat

    nb = nbformat.read(out, as_version=4)
    assert any(o.get("output_type") == "display_data" for c in nb.cells for o in c.get("outputs", []))
    w, h = Image.open(tmp_path / "figs" / "fig1.png").size
    assert 0.8 < (w / 2) / (h / 2) < 1.2  # a 2 x 2 grid of (nearly square) environment panels


def test_records_carry_no_machine_paths_even_with_an_environment_elsewhere(tmp_path):
    """A record written in one checkout (a worktree) by a kernel of another checkout's environment: the
    checkout's paths become relative, the environment's become .venv (warnings name site-packages files)."""
    repo, env = tmp_path / "wt", tmp_path / "elsewhere" / ".venv"
    repo.mkdir()
    record = repo / "r.ipynb"
    record.write_text(
        f'"input_path": "{repo}/notebooks/x.ipynb", "cwd": "{repo}", '
        f'"warn": "{env}/lib/python3.11/site-packages/tqdm/auto.py:21: TqdmWarning"'
    )
    pipeline.relativize_record(record, repo, env=str(env))
    text = record.read_text()
    assert str(tmp_path) not in text
    assert text == (
        '"input_path": "notebooks/x.ipynb", "cwd": ".", '
        '"warn": ".venv/lib/python3.11/site-packages/tqdm/auto.py:21: TqdmWarning"'
    )


def test_paper_plan_writes_every_series_the_figures_and_table_draw():
    """The needs come from the figures' own records (figures.needs); the plan's tasks declare what they write."""
    plan = plans.PLANS["paper"]
    written = {o for t in plans.tasks_for(plan) for o in t.outputs}
    need = figures.needs(plan.benchmarks, plan.seeds, plan.minigrid_benchmark)
    assert need - written == set()
    assert set(plan.benchmarks) == set(figures.BENCHMARKS) and plan.seeds == (0, 1, 2, 3)
    written = {(o.protocol, *dataclasses.astuple(o.key)) for o in written}  # (protocol, method, ..., seed)
    # every ablation of the paper (and learning progress) on every benchmark, f_grid runs on 4Rooms-Small only
    for v in figures.ULEE_VARIANTS:
        for b in figures.BENCHMARKS:
            assert ("exploration", "ulee", v, "f_counts", b, 3) in written
    grid = {(o[1], o[4]) for o in written if o[3] == "f_grid"}
    assert grid == {("ulee", "4rooms-small"), ("diayn", "4rooms-small")}
    assert ("meta_finetune", "ulee", "adversarial+bounded", "f_grid", "4rooms-small", 0) in written
    # the dependencies name tasks of the plan, and every output's producer depends on its checkpoint
    names = {t.name for t in plans.tasks_for(plan)}
    assert all(d in names for t in plans.tasks_for(plan) for d in t.after)


# The paper's figures and table, read off its text (§4, the captions, Table 2): the lines each one draws, and
# where a line is drawn on 4Rooms-Small only (f_grid: "we evaluate f_grid exclusively on 4Rooms-Small").
ABLATIONS = {f"ULEE ({a})" for a in plans.ULEE_ABLATIONS} | {"ULEE (adversarial+learning_progress)"}
PAPER_FIGURES = {
    "fig2_exploration": ({"Random", "ULEE", "DIAYN"} | ABLATIONS, set()),
    "fig3a_adaptation": ({"Random", "ULEE", "DIAYN"} | ABLATIONS, {"ULEE (f_grid)"}),
    "fig3b_percentiles": ({"Random", "ULEE", "DIAYN"} | ABLATIONS, {"ULEE (f_grid)"}),
    "fig3c_pretraining": ({"ULEE", "DIAYN"} | ABLATIONS, {"ULEE (f_grid)"}),  # "across all views ... f_grid"
    "fig4_finetuning": ({"PPO", "RND", "ULEE", "DIAYN"}, set()),
    "fig5_meta_finetuning": ({"RL2", "ULEE"}, {"ULEE (f_grid)"}),
    "minigrid_table": ({"Random", "DIAYN", "DIAYN (f_grid)", "ULEE", "ULEE (f_grid)"}, set()),
}


def test_the_figures_draw_the_papers_lines():
    """The records' series against the paper's own list: a line missing from a record (and so from the plan)
    fails here, which the plan-covers-needs test cannot see. Names are the method labels (Fig. 4 renames them
    for display: "PPO fine-tuned from ULEE")."""
    beyond_paper = {"fig_lead_vs_pretraining"}
    assert set(figures.needs_table()) - beyond_paper == set(PAPER_FIGURES)
    for fig, (everywhere, small_only) in PAPER_FIGURES.items():
        series = figures.FIGURES[fig].series
        drawn = {figures.label(s.key.method, s.key.goal_mapping, s.key.ablation): s.benchmarks for s in series}
        assert set(drawn) == everywhere | small_only, fig
        assert all(drawn[lab] == ("4rooms-small",) for lab in small_only), fig
        assert all(drawn[lab] == () for lab in everywhere if fig != "minigrid_table"), fig


def test_the_critical_path_and_the_makespan_match_a_hand_computed_plan(monkeypatch):
    """Five tasks whose hours are set by hand: a (3 h) -> b (1 h) -> d (2 h); c (4 h); e (1 h) after c and b.
    Critical path a, b, d = 6 h. On 2 devices list scheduling (longest chain behind first) runs a | c, then
    b at 3, d at 4 and e at 4 (c ends at 4): done at 6. On 1: the total, 11 h. On 9: the critical path."""
    hours = dict(a=3.0, b=1.0, c=4.0, d=2.0, e=1.0)
    after = dict(a=(), b=("a",), c=(), d=("b",), e=("c", "b"))
    params = dict(results_dir="results", preset="tiny", figures_dir="f")
    tasks = [plans.Task(n, "figures", params, after[n]) for n in hours]
    plan = plans.PLANS["tiny"]
    real = estimates.estimate_hours
    with monkeypatch.context() as m:
        m.setattr(estimates, "estimate_hours", lambda t, p: hours[t.name])
        assert estimates.critical_path(tasks, plan) == (6.0, ["a", "b", "d"])
        assert estimates.makespan(tasks, plan, 1) == 11.0
        assert estimates.makespan(tasks, plan, 2) == 6.0
        assert estimates.makespan(tasks, plan, 9) == 6.0
        with pytest.raises(ValueError, match="lists later or not at all"):
            estimates.critical_path(tasks[::-1], plan)
        assert estimates.critical_path([], plan) == (0.0, [])
        # the longer of two chains, not the one whose names sort last: z (1 h), a (5 h), m (1 h) after both
        hours.update(z=1.0, a=5.0, m=1.0)
        zam = [plans.Task(n, "figures", params, deps) for n, deps in (("z", ()), ("a", ()), ("m", ("z", "a")))]
        assert estimates.critical_path(zam, plan) == (6.0, ["a", "m"])
        # the ready task with the most work behind it first: p (1 h) -> q (5 h), r (2 h), s (2 h) on 2 devices.
        # p and r at 0, q at 1 (ends 6), s at 2 (ends 4): 6 h; shortest chain first would start r, s: 8 h
        hours.update(p=1.0, q=5.0, r=2.0, s=2.0)
        pqrs = [plans.Task(n, "figures", params, deps) for n, deps in (("p", ()), ("q", ("p",)), ("r", ()), ("s", ()))]
        assert estimates.makespan(pqrs, plan, 2) == 6.0
        with pytest.raises(ValueError, match="devices=0"):
            estimates.makespan(tasks, plan, 0)
    # the paper plan: never below its critical path, nor below the total over the devices
    paper = plans.PLANS["paper"]
    every = plans.tasks_for(paper)
    total = sum(real(t, paper) for t in every)
    for n in (1, 4, 16, 64):
        span = estimates.makespan(every, paper, n)
        assert span >= max(estimates.critical_path(every, paper)[0], total / n) - 1e-9
    assert estimates.makespan(every, paper, 1) == pytest.approx(total)


def test_list_prints_every_task_with_dependencies_and_hours(capsys):
    pipeline.main(["--preset", "paper", "--list"])
    out = capsys.readouterr().out
    for t in plans.tasks_for(plans.PLANS["paper"]):
        assert t.name in out
    assert "after: pretrain-ulee-f_counts-4rooms-small-seed0" in out and "device-hours" in out
    # ULEE's 5e9 pre-training steps at 4,000 steps/s are ~347 h before evaluation
    line = next(l for l in out.splitlines() if "pretrain-ulee-f_counts-4rooms-small-seed0 " in l)
    assert 347 <= float(line.split()[1]) < 400
    plan, tasks = plans.PLANS["paper"], plans.tasks_for(plans.PLANS["paper"])
    hours, chain = estimates.critical_path(tasks, plan)
    assert f"critical path {hours:.1f} h ({len(chain)} tasks): {' -> '.join(chain)}" in out
    assert f"16: {estimates.makespan(tasks, plan, 16):.1f} h" in out


def test_report_exploration_table_and_paired_ratio(fixture_results):
    from ulee_core import report

    table = report.exploration_table(fixture_results, "4rooms-small", episode=20)
    # by hand: per seed, the share of environments with a success in any of the 20 episodes
    df = results.load(fixture_results, protocol="exploration")
    for (method, seed), g in df.groupby(["method", "seed"]):
        lab = figures.label(method, g.goal_mapping.iloc[0], g.ablation.iloc[0])
        expect = 100 * results.reached_curve(results.episodes_matrix(g, "success"))[-1]
        assert np.isclose(table.loc[lab, seed], expect)
    assert np.isclose(table.loc["ULEE", "std"], np.std([table.loc["ULEE", 0], table.loc["ULEE", 1]], ddof=1))
    r, lo, hi = report.ratio_ci(fixture_results, "4rooms-small", "ULEE", "Random", resamples=2000)
    assert np.isclose(r, table.loc["ULEE", [0, 1]].mean() / table.loc["Random", [0, 1]].mean())  # equal env counts
    assert lo <= r <= hi
    same, lo1, hi1 = report.ratio_ci(fixture_results, "4rooms-small", "ULEE", "ULEE", resamples=500)
    assert same == lo1 == hi1 == 1.0  # paired: a method against itself has no spread
    with pytest.raises(ValueError, match="allowed values"):
        report.ratio_ci(fixture_results, "4rooms-small", "ULEE", "PPO")
    assert "| ULEE |" in report.markdown(table)


def test_report_adaptation_and_pretraining_tables_match_a_plain_loop(fixture_results):
    from ulee_core import report

    ad = report.adaptation_table(fixture_results, "4rooms-small")
    df = results.load(fixture_results, protocol="adaptation")
    for (method, seed), g in df.groupby(["method", "seed"]):
        lab = figures.label(method, g.goal_mapping.iloc[0], g.ablation.iloc[0])
        m = results.episodes_matrix(g)  # (N, 30): every environment runs every episode, so the cell is the plain mean
        assert np.isclose(ad.loc[lab, seed], m.mean())
        if seed == 0:
            first0, last0 = m[:, 0].mean(), m[:, -1].mean()
        else:  # the first/last-episode columns average the two seeds' means
            assert np.isclose(ad.loc[lab, "episode 1"], (first0 + m[:, 0].mean()) / 2)
            assert np.isclose(ad.loc[lab, "episode 30"], (last0 + m[:, -1].mean()) / 2)
    assert np.isclose(ad.loc["ULEE", "std"], np.std(ad.loc["ULEE", [0, 1]], ddof=1))

    pt = report.pretraining_table(fixture_results, "4rooms-small")
    df = results.load(fixture_results, protocol="pretrain")
    assert list(pt.columns) == [0, 1000, 2000]
    for (seed, steps), g in df.groupby(["seed", "train_steps"]):
        m = results.episodes_matrix(g)  # (N, 25): the figure's curve is the mean of each lifetime's last 5 episodes
        assert np.isclose(pt.loc[("ULEE", seed), steps], m[:, -5:].mean())
    assert "| ULEE, seed 1 |" in report.markdown(pt, digits=3)
    with pytest.raises(ValueError, match="no pretrain results for benchmark .6rooms-small."):
        report.pretraining_table(fixture_results, "6rooms-small")


def test_a_marked_run_whose_directory_is_gone_is_trained_again_before_its_evaluation(tmp_path, capsys):
    """A fresh clone has the committed markers but no run directories (checkpoints stay out of git): the
    pre-training a task still to run reads gets the checkpoint it reads as an output, so Snakemake itself runs
    it again first, and says why."""
    records = tmp_path / "results" / "records" / "tiny"
    records.mkdir(parents=True)
    waiting = {"evaluate-ulee-f_counts-seed0", "finetune-finetune_meta-ft1-seed0"}
    for t in plans.tasks_for(plans.PLANS["tiny"]):
        if t.name not in waiting:
            (records / f"{t.name}.done.json").write_text(json.dumps(dict(task=t.name)))
    ran = _names(_fake_run(tmp_path))
    # the figures (marked done) are drawn again last: new results came in
    assert ran[0] == "pretrain-ulee-f_counts-seed0" and sorted(ran[1:3]) == sorted(waiting) and ran[3:] == ["figures"]
    ulee_dir = plans.run_dir_of(plans.PLANS["tiny"], "runs", "ulee", "f_counts", 0)
    said = capsys.readouterr().err
    assert re.search(rf"reason: Missing output files: {ulee_dir}/checkpoint-digests/2.sha256", said), said[-3000:]
    # with the run directory there (the retraining left it), nothing is trained again
    (records / "evaluate-ulee-f_counts-seed0.done.json").unlink()
    assert _names(_fake_run(tmp_path)) == ["evaluate-ulee-f_counts-seed0", "figures"]
    # and a run directory nobody still to run reads is not trained again when it is gone
    shutil.rmtree(tmp_path / ulee_dir)
    assert _fake_run(tmp_path) == []


def test_a_gone_run_whose_checkpoint_is_shipped_is_read_from_the_box_not_trained_again(tmp_path, capsys):
    """The fresh clone of the test above, with ULEE's checkpoint shipped under results/tiny/checkpoints/: its
    evaluation and the fine-tuning from it read the shipped checkpoint; nothing is trained."""
    records = tmp_path / "results" / "records" / "tiny"
    records.mkdir(parents=True)
    waiting = {"evaluate-ulee-f_counts-seed0", "finetune-finetune_meta-ft1-seed0"}
    tasks = {t.name: t for t in plans.tasks_for(plans.PLANS["tiny"])}
    for name in tasks:
        if name not in waiting:
            (records / f"{name}.done.json").write_text(json.dumps(dict(task=name)))
    run = Path(tasks["evaluate-ulee-f_counts-seed0"].params["checkpoint"]).name
    batch = max(tasks["evaluate-ulee-f_counts-seed0"].params["steps"])
    shipped = tmp_path / "results" / "tiny" / results.SHIPPED_DIR / run
    shipped.mkdir(parents=True)
    (shipped / results.SHIPPED_RECORD).write_text(json.dumps(dict(batch=batch)))
    calls = _fake_run(tmp_path)
    assert sorted(_names(calls)[:2]) == sorted(waiting) and _names(calls)[2:] == ["figures"]  # nothing retrained
    seen = {c["task"]: c["params"] for c in calls}
    where = f"results/tiny/{results.SHIPPED_DIR}/{run}"
    assert seen["evaluate-ulee-f_counts-seed0"]["checkpoint"] == where
    assert seen["finetune-finetune_meta-ft1-seed0"]["init_from"] == where
    said = capsys.readouterr().err
    assert said.count("reads the shipped checkpoint") == 2, said[-3000:]
    # a shipped checkpoint of another batch than the one a task reads is no substitute
    assert results.shipped_checkpoint(tmp_path / "results", "tiny", run, [batch + 1]) is None
    assert results.shipped_checkpoint(tmp_path / "results", "tiny", run, [-1]) == shipped
    assert results.shipped_checkpoint(tmp_path / "results", "tiny", "another-run", []) is None


def test_the_cpu_plan_continues_ulee_and_diayn_to_96_batches_with_a_lead_curve():
    plan = plans.PLANS["cpu"]
    tasks = {t.name: t for t in plans.tasks_for(plan)}
    for run in ("ulee-f_counts", "diayn-f_counts"):
        base, longer = tasks[f"pretrain-{run}-seed1"], tasks[f"pretrain-{run}-b96-seed1"]
        assert base.params["total_steps"] == 32 * 64 * 5120 and longer.params["total_steps"] == 96 * 64 * 5120
        assert {k: v for k, v in longer.params.items() if k != "total_steps"} == {
            k: v for k, v in base.params.items() if k != "total_steps"
        }  # the same run (directory, config), continued
        assert longer.after == (base.name,)  # after it, never beside it (one run directory, one lock)
        assert tasks[f"evaluate-{run}-seed1"].params["steps"] == [32]  # the 32-batch results stay at 32
        ev = tasks[f"evaluate-{run}-b96-seed1"]
        assert ev.params["steps"] == [96] and ev.after == (longer.name,)
        assert set(ev.params["protocols"]) == {"exploration", "adaptation", "minigrid"}
        lead = tasks[f"lead-{run}-seed1"]
        assert lead.params["steps"] == [8, 16, 32, 48, 64] and lead.params["protocols"] == ["exploration"]
    assert "pretrain-ulee-adversarial-uniform-f_counts-b96-seed0" not in tasks  # its collapse at 32 is the finding
    lp = tasks["pretrain-ulee-adversarial-learning_progress-f_counts-seed2"]
    assert lp.params["overrides"]["ulee.sampling"] == "learning_progress"
    assert lp.params["total_steps"] == 32 * 64 * 5120
    names = list(tasks)  # the continued run is evaluated before the next run starts
    assert names.index("lead-ulee-f_counts-seed0") < names.index("pretrain-ulee-adversarial-uniform-f_counts-seed0")
    with pytest.raises(ValueError, match=r"lead_steps \[12\] are not kept checkpoints"):
        dataclasses.replace(plan, lead_steps=(12,))
    with pytest.raises(ValueError, match="must ascend"):
        dataclasses.replace(plan, pretraining=(plans.Pretraining("ulee", extend_to=(16,)),))


def test_the_cpu_plan_calibrates_each_ulee_seed_at_8_32_and_96_batches():
    plan = plans.PLANS["cpu"]
    tasks = {t.name: t for t in plans.tasks_for(plan)}
    for seed in plan.seeds:
        cal = tasks[f"calibrate-ulee-f_counts-seed{seed}"]
        assert cal.notebook == "calibration" and cal.after == (f"pretrain-ulee-f_counts-b96-seed{seed}",)
        assert cal.params["steps"] == [8, 32, 96] and cal.params["rounds"] * 64 == 512
        assert cal.params["run_dir"] == tasks[f"pretrain-ulee-f_counts-seed{seed}"].params["runs_dir"] + (
            f"/cpu/ulee-adversarial-bounded-f_counts-4rooms-trivial-seed{seed}"
        )
    assert not [n for n in tasks if n.startswith("calibrate-") and "uniform" in n]  # ULEE itself only
    assert estimates.estimate_hours(tasks["calibrate-ulee-f_counts-seed0"], plan) > 0
    with pytest.raises(ValueError, match=r"calibration_steps \[12\] are not kept checkpoints"):
        dataclasses.replace(plan, calibration_steps=(12,))


def test_devices_reach_the_training_and_evaluation_notebooks(tmp_path, monkeypatch):
    """--devices N is a parameter of the notebooks that split environments over devices (training and
    evaluation), not of the figures or the calibration (its lifetimes run on one device); the marker records
    it."""
    import papermill

    seen = {}
    monkeypatch.setattr(papermill, "execute_notebook", lambda nb, out, parameters, **kw: seen.update({nb: parameters}))
    tasks = {t.notebook: t for t in plans.tasks_for(plans.PLANS["tiny"])}
    assert set(tasks) == {"evaluate", "pretrain", "finetune", "calibration", "figures"}
    for notebook, task in tasks.items():
        marker = pipeline.execute(task, tmp_path / "records", tmp_path, tmp_path, devices=2)
        expect = 2 if notebook in ("pretrain", "finetune", "evaluate") else None
        assert seen[tmp_path / f"{notebook}.ipynb"].get("devices") == expect == marker["params"].get("devices")


def test_the_cpu_plan_splits_over_2_devices_unless_told(tmp_path):
    """The cpu plan's measured choice (2 virtual CPU devices) reaches every task without --devices; --devices 1
    overrides it; tiny keeps all devices (0)."""
    assert plans.PLANS["cpu"].devices == 2 and plans.PLANS["tiny"].devices == 0
    first = _fake_run(tmp_path, "cpu", only=["evaluate-random-seed0"])
    second = _fake_run(tmp_path, "cpu", only=["evaluate-random-seed1"], devices=1)
    got = [(c["task"], c["devices"]) for c in first + second]
    assert got == [("evaluate-random-seed0", 2), ("evaluate-random-seed1", 1)]
    with pytest.raises(ValueError, match="--devices 3: the cpu preset's PPO minibatches"):
        _fake_run(tmp_path, "cpu", only=["evaluate-random-seed2"], devices=3)


def test_records_relativize_whole_path_components_only(tmp_path):
    """--runs beside the repository, in a folder whose name starts with the repository's: once '.-work/pruns'."""
    repo = tmp_path / "repo"
    record = tmp_path / "r.ipynb"
    record.write_text(
        f'{{"runs_dir": "{repo}-work/pruns", "results": "{repo}/results/cpu", "cwd": "{repo}", '
        f'"venv": "{tmp_path}/env/lib/python3.11/site-packages/x.py", "deeper": "{repo}.old/x"}}'
    )
    pipeline.relativize_record(record, repo, env=str(tmp_path / "env"))
    got = json.loads(record.read_text())
    assert got == {
        "runs_dir": f"{repo}-work/pruns",  # a sibling: not the repository, left as it is
        "results": "results/cpu",
        "cwd": ".",
        "venv": ".venv/lib/python3.11/site-packages/x.py",
        "deeper": f"{repo}.old/x",
    }


def test_records_relativize_an_environment_by_its_resolved_path_and_the_longest_prefix_first(tmp_path):
    """The environment given through a symlink (as `sys.prefix` often is) still matches the resolved paths that
    warnings print; an environment inside the repository under another name is `.venv`, not `envs/py311`
    (its own, longer prefix is replaced before the repository's)."""
    repo = tmp_path / "repo"
    (repo / "envs" / "py311").mkdir(parents=True)
    (tmp_path / "link").symlink_to(repo / "envs" / "py311")
    record = tmp_path / "r.ipynb"
    site = "lib/python3.11/site-packages/x.py"
    record.write_text(f'{{"warning": "{repo}/envs/py311/{site}", "results": "{repo}/results"}}')
    pipeline.relativize_record(record, repo, env=str(tmp_path / "link"))
    assert json.loads(record.read_text()) == {"warning": f".venv/{site}", "results": "results"}


# ---- what is drawn, against plain means over seeds ------------------------------------------------------------


def _plain_reached(root, method) -> dict:
    """seed -> % of environments whose goal was reached by episode j (j = 1..E), by a plain loop over the rows."""
    df = results.load(root, protocol="exploration", method=method)
    out = {}
    for seed, g in df.groupby("seed"):
        envs = sorted(g.env_index.unique())
        E = int(g.episode.max())
        curve = []
        for j in range(1, E + 1):
            hit = [bool(g[(g.env_index == e) & (g.episode <= j)].success.any()) for e in envs]
            curve.append(100 * sum(hit) / len(envs))
        out[seed] = curve
    return out


def test_fig2_draws_each_seed_and_their_plain_mean(fixture_results):
    figures.style()
    fig = figures.render("fig2_exploration", fixture_results / "tiny")
    ax = fig.axes[0]
    pal = figures.palette(["Random", "ULEE", "DIAYN"])
    for method, lab in (("random", "Random"), ("ulee", "ULEE"), ("diayn", "DIAYN")):
        per_seed = _plain_reached(fixture_results, method)
        colour = matplotlib.colors.to_rgba(pal[lab])
        drawn = [ln for ln in ax.lines if matplotlib.colors.to_rgba(ln.get_color()) == colour and len(ln.get_xdata())]
        bold = [ln for ln in drawn if ln.get_linewidth() >= 2]
        faint = [ln for ln in drawn if ln.get_linewidth() < 1]
        assert len(bold) == 1 and len(faint) == len(per_seed) == 2  # one line per seed, one mean
        np.testing.assert_allclose(bold[0].get_ydata(), np.mean(list(per_seed.values()), axis=0))
        got = sorted(tuple(np.round(ln.get_ydata(), 9)) for ln in faint)
        assert got == sorted(tuple(np.round(v, 9)) for v in per_seed.values())


def test_fig3a_bands_span_the_lowest_to_the_highest_seed(fixture_results):
    """The band is the seeds' range (a std band went below 0 for a non-negative return), the line their mean."""
    figures.style()
    fig = figures.render("fig3a_adaptation", fixture_results / "tiny")
    ax = fig.axes[0]
    df = results.load(fixture_results, protocol="adaptation", method="ulee")
    per_seed = np.array([[g[g.episode == j]["return"].mean() for j in range(1, 31)] for _, g in df.groupby("seed")])
    mean, low, high = per_seed.mean(axis=0), per_seed.min(axis=0), per_seed.max(axis=0)
    colour = matplotlib.colors.to_rgba(figures.palette(["ULEE"])["ULEE"])
    band = [c for c in ax.collections if isinstance(c, matplotlib.collections.PolyCollection)
            and np.allclose(c.get_facecolor()[0][:3], colour[:3])]  # fmt: skip
    assert len(band) == 1
    verts = band[0].get_paths()[0].vertices
    for j in range(30):  # at episode j+1 the band spans the lowest seed .. the highest
        ys = verts[np.isclose(verts[:, 0], j + 1), 1]
        np.testing.assert_allclose([ys.min(), ys.max()], [low[j], high[j]], atol=1e-9)
    line = [ln for ln in ax.lines if matplotlib.colors.to_rgba(ln.get_color()) == colour and len(ln.get_xdata())]
    np.testing.assert_allclose(line[0].get_ydata(), mean)


def test_the_notebook_kernels_run_without_xlas_cpp_log_unless_asked(tmp_path, monkeypatch):
    """Step 21 §4: the pipeline's kernels inherit TF_CPP_MIN_LOG_LEVEL=3 (a value the user set stays), and on the
    pinned jaxlib that level drops XLA's C++ ERROR lines (the "Very slow compile?" alarm is one): a compile
    that logs one (an unwritable --xla_dump_to) prints it at level 0 and nothing at the pipeline's level."""
    monkeypatch.delenv("TF_CPP_MIN_LOG_LEVEL", raising=False)
    assert [c["tf"] for c in _fake_run(tmp_path, only=["evaluate-random-seed0"])] == ["3"]
    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "0")
    assert [c["tf"] for c in _fake_run(tmp_path, only=["evaluate-random-seed0"], force=True)] == ["0"]
    code = "import jax; (jax.numpy.ones(3) + 1).block_until_ready()"

    def xla_errors(level: str) -> int:
        env = dict(
            os.environ, TF_CPP_MIN_LOG_LEVEL=level, XLA_FLAGS="--xla_dump_to=/proc/no-such-dir", JAX_PLATFORMS="cpu"
        )
        err = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True).stderr
        return sum(line.startswith("E") and "dump.cc" in line for line in err.splitlines())

    assert xla_errors("0") > 0 and xla_errors(pipeline.KERNEL_ENVIRONMENT["TF_CPP_MIN_LOG_LEVEL"]) == 0

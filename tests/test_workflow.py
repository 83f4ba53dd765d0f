"""The plan as a Snakemake workflow (step 22 §1): ulee_core.workflow translates plans.tasks_for into one job per
task, and workflow/Snakefile turns those into rules that Snakemake's own dry run schedules: every task once,
a finished task (its marker there) never again, whatever the markers' file times."""

import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ulee_core import estimates, plans, results, workflow

ROOT = Path(__file__).resolve().parents[1]
SNAKEMAKE = Path(sys.executable).parent / "snakemake"


def test_every_task_is_one_job_with_its_dependencies_markers_and_the_plans_resources():
    for preset in plans.PLANS:
        plan, tasks = plans.PLANS[preset], plans.tasks_for(plans.PLANS[preset])
        jobs = workflow.jobs(preset)
        assert [j.task.name for j in jobs] == [t.name for t in tasks]
        assert len({j.rule for j in jobs}) == len(jobs) and all(re.fullmatch(r"[A-Za-z_]\w*", j.rule) for j in jobs)
        marker = {t.name: f"results/records/{preset}/{t.name}.done.json" for t in tasks}
        for j, t in zip(jobs, tasks):
            assert j.marker == marker[t.name] and j.inputs == tuple(marker[d] for d in t.after) and j.lost == ()
            assert j.runtime == max(1, math.ceil(60 * estimates.estimate_hours(t, plan)))
            drawing = t.notebook in ("figures", "benchmark_inspection")
            assert j.gpus == (0 if drawing or preset != "paper" else 1)
            assert j.threads == (1 if drawing else plans.RESOURCES[preset]["threads"])
    assert workflow.rule_name("pretrain-ulee-f_counts-b96-seed0") == "pretrain_ulee_f_counts_b96_seed0"
    with pytest.raises(ValueError, match="preset='huge'; allowed values"):
        workflow.jobs("huge")


def _dry_run(workdir: Path, preset: str = "tiny") -> dict[str, int]:
    """Snakemake's own dry run of the preset's plan in workdir: {rule: jobs} of what it would run."""
    cmd = [str(SNAKEMAKE), "-s", str(ROOT / "workflow" / "Snakefile"), "-d", str(workdir), "-n", "--cores", "2"]
    out = subprocess.run(
        [*cmd, "--config", f"preset={preset}"],
        capture_output=True,
        text=True,
        cwd=workdir,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    assert out.returncode == 0, out.stderr[-2000:]
    text = out.stdout + out.stderr
    table = text[text.index("job ") : text.index("total")] if "total" in text else ""
    return {m[1]: int(m[2]) for m in re.finditer(r"^(\w+)\s+(\d+)$", table, re.M)}


def test_snakemakes_dry_run_schedules_each_unfinished_task_once_and_no_finished_one(tmp_path):
    tasks = plans.tasks_for(plans.PLANS["tiny"])
    first = _dry_run(tmp_path)
    assert first == {**{workflow.rule_name(t.name): 1 for t in tasks}, "all": 1}
    # finished tasks: their markers, written newest first (a dependency's marker is newer than its readers'):
    # file times only order nothing here (the inputs are `ancient`), so none of them runs again
    records = tmp_path / "results" / "records" / "tiny"
    records.mkdir(parents=True)
    left = {"evaluate-ulee-f_counts-seed0", "figures"}
    for i, t in enumerate(reversed(tasks)):
        if t.name not in left:
            m = records / f"{t.name}.done.json"
            m.write_text(json.dumps(dict(task=t.name)))
            os.utime(m, (time.time() + i, time.time() + i))
    # the run directory the evaluation still to run reads is there (without it, test_pipeline: trained again)
    ulee_dir = tmp_path / plans.run_dir_of(plans.PLANS["tiny"], "runs", "ulee", "f_counts", 0)
    ulee_dir.mkdir(parents=True)
    (ulee_dir / "done.json").write_text("{}")
    assert _dry_run(tmp_path) == {"evaluate_ulee_f_counts_seed0": 1, "figures": 1, "all": 1}


def test_the_cpu_plan_reports_every_committed_task_as_done(tmp_path):
    """Step 22 §3, the migration: today's committed markers are Snakemake's outputs as they are. In a fresh
    clone's state (the committed markers and shipped checkpoints, no run directory), Snakemake's dry run
    schedules exactly the tasks without a committed marker, the figures after them, and nothing committed:
    no finished pre-training is trained again (what a task still to run reads from it is shipped, or is
    trained by a task still to run)."""
    committed = ROOT / "results" / "records" / "cpu"
    markers = sorted(committed.glob("*.done.json"))  # copied first: a background run may add one meanwhile
    (tmp_path / "results" / "records" / "cpu").mkdir(parents=True)
    for m in markers:
        shutil.copy2(m, tmp_path / "results" / "records" / "cpu" / m.name)
    for shipped in (ROOT / "results" / "cpu" / results.SHIPPED_DIR).glob(f"*/{results.SHIPPED_RECORD}"):
        to = tmp_path / shipped.relative_to(ROOT)
        to.parent.mkdir(parents=True)
        shutil.copy2(shipped, to)
    done = {m.name.removesuffix(".done.json") for m in markers}
    tasks = plans.tasks_for(plans.PLANS["cpu"])
    left = {workflow.rule_name(t.name) for t in tasks if t.name not in done}
    # markers of tasks no longer in the plan: the fine-tuning of an earlier plan (from the 32-batch runs, before
    # the -ft<batches> names); Snakemake leaves them alone
    former = done - {t.name for t in tasks}
    assert all(re.fullmatch(r"(finetune|meta)-[\w-]+-seed0", n) and "-ft" not in n for n in former), former
    assert {"figures", "pretrain-ulee-f_counts-b96-seed0", "evaluate-ulee-f_counts-b96-seed0"} <= done
    assert _dry_run(tmp_path, "cpu") == {**{r: 1 for r in left | {"figures"}}, "all": 1}
    # every marker there: nothing to do, the figures included, whatever the markers' times
    for t in tasks:
        (tmp_path / "results" / "records" / "cpu" / f"{t.name}.done.json").touch()
    assert _dry_run(tmp_path, "cpu") == {}


# ---- the SLURM executor, without a cluster ----------------------------------------------------------------------

FAKE = str(Path(__file__).parent / "fake_notebooks.py") + ":record"
SLURM_COMMANDS = ("sbatch", "srun", "sacct", "squeue", "sinfo", "scancel", "scontrol")
# the profile as a cluster user runs it, with status checks every second instead of every minute
SLURM = ["--profile", str(ROOT / "profiles" / "slurm"), "--slurm-init-seconds-before-status-checks", "1"]
SLURM += ["--seconds-between-status-checks", "1", "--slurm-no-account"]


def _fake_slurm(tmp_path: Path, monkeypatch) -> Path:
    """tests/fake_slurm.py on PATH as SLURM's commands; returns the folder where it notes what it was given."""
    bin_dir, state = tmp_path / "bin", tmp_path / "slurm"
    bin_dir.mkdir()
    state.mkdir()
    for name in SLURM_COMMANDS:
        (bin_dir / name).write_text(
            f'#!/bin/sh\nexec {sys.executable} {ROOT / "tests" / "fake_slurm.py"} {name} "$@"\n'
        )
        (bin_dir / name).chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("FAKE_SLURM", str(state))
    return state


def _submitted(state: Path) -> list[dict]:
    """Each sbatch call: its rule (from --comment) and options, in the order they came."""
    subs = [json.loads(line) for line in (state / "submitted.jsonl").read_text().splitlines()]
    return [dict(s["opts"], rule=s["opts"]["--comment"].removeprefix("rule_")) for s in subs]


def test_the_tiny_plan_completes_through_the_slurm_executor_with_the_plans_resources(tmp_path, monkeypatch):
    """Step 22 §2: the SLURM profile submits one sbatch job per task, after the jobs it runs after, each asking
    for the plan's resources (time limit = the estimate in minutes, CPUs, memory, a GPU only where the plan
    says, the figures on the CPU partition); the fake cluster runs each locally, and the plan completes."""
    from ulee_core import pipeline

    state = _fake_slurm(tmp_path, monkeypatch)
    work = tmp_path / "work"
    pipeline.run("tiny", cwd=work, action=FAKE, extra=SLURM, log=lambda *_: None)
    subs, jobs = _submitted(state), {j.rule: j for j in workflow.jobs("tiny")}
    order = [s["rule"] for s in subs]
    assert sorted(order) == sorted(jobs)  # every task, each once, as a job of its own
    for s in subs:
        j = jobs[s["rule"]]
        assert (s["-t"], s["--mem"], s["--cpus-per-task"]) == (str(j.runtime), str(j.mem_mb), str(j.threads))
        assert "--gpus" not in s and s["-p"] == ("cpu" if j.task.notebook == "figures" else "gpu")
        assert all(order.index(workflow.rule_name(d)) < order.index(s["rule"]) for d in j.task.after)
    assert all((work / j.marker).exists() for j in jobs.values())
    # a training job of the paper preset: one GPU, 8 CPUs, 64 GB, its estimate (356 h) as the time limit
    pretrain = "pretrain-ulee-f_counts-4rooms-trivial-seed0"
    pipeline.run("paper", cwd=tmp_path / "paper", action=FAKE, only=[pretrain], extra=SLURM, log=lambda *_: None)
    s, j = _submitted(state)[-1], {j.task.name: j for j in workflow.jobs("paper")}[pretrain]
    assert s["rule"] == j.rule and s["--gpus"] == "1" and (s["--cpus-per-task"], s["--mem"]) == ("8", "64000")
    assert s["-t"] == str(j.runtime) and j.runtime > 300 * 60

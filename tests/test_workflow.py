"""The plan as a Snakemake workflow (step 22 §1): ulee_core.workflow translates plans.tasks_for into one job per
task, and workflow/Snakefile turns those into rules that Snakemake's own dry run schedules: every task once,
a finished task (its marker there) never again, whatever the markers' file times."""

import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ulee_core import estimates, plans, workflow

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
            assert j.marker == marker[t.name] and j.inputs == tuple(marker[d] for d in t.after)
            assert j.runtime == max(1, math.ceil(60 * estimates.estimate_hours(t, plan)))
            drawing = t.notebook in ("figures", "benchmark_inspection")
            assert j.gpus == (0 if drawing or preset != "paper" else 1)
            assert j.threads == (1 if drawing else workflow.RESOURCES[preset]["threads"])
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
    assert _dry_run(tmp_path) == {"evaluate_ulee_f_counts_seed0": 1, "figures": 1, "all": 1}

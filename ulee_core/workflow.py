"""The plan as a Snakemake workflow (step 22): one job per plan task (`plans.tasks_for`), translated, never
restated. workflow/Snakefile builds one rule per Job: its inputs are the markers of the tasks it runs after
(marked `ancient`: they order, their times never trigger a rerun), its output the task's marker
<results>/records/<preset>/<task>.done.json, its resources from the plan (runtime from estimates.estimate_hours,
threads, memory and GPUs per preset), and its action `run_task`, the pipeline's own `execute` (papermill, the
record kept relative and path-clean). No JAX.

    .venv/bin/snakemake -s workflow/Snakefile --cores 2 --config preset=cpu [-n]
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from pathlib import Path

from ulee_core import estimates, pipeline, plans

# per preset: what one job asks of its machine (a cpu job uses the whole 2-core host; a paper job one GPU)
RESOURCES = {
    "tiny": dict(threads=2, mem_mb=4_000, gpus=0),
    "cpu": dict(threads=2, mem_mb=12_000, gpus=0),
    "paper": dict(threads=8, mem_mb=64_000, gpus=1),
}
DRAWING = ("figures", "benchmark_inspection")  # notebooks that only draw: one CPU, no GPU


@dataclasses.dataclass(frozen=True)
class Job:
    """One plan task as a Snakemake job."""

    task: plans.Task
    rule: str
    """A Snakemake rule name (an identifier) unique in the plan."""
    marker: str
    """Its output: the task's marker, relative to the working directory."""
    inputs: tuple[str, ...]
    """The markers of the tasks it runs after."""
    runtime: int
    """Minutes (the plan's estimate, at least 1): Snakemake's `runtime` resource, a cluster's time limit."""
    threads: int
    mem_mb: int
    gpus: int


def rule_name(task: str) -> str:
    """A task name as a Snakemake rule name: letters, digits and underscores ("pretrain-ulee-f_counts-b96-seed0"
    -> "pretrain_ulee_f_counts_b96_seed0")."""
    return "t_" + re.sub(r"\W", "_", task) if task[:1].isdigit() else re.sub(r"\W", "_", task)


def marker_path(results_dir: str, preset: str, task: str) -> str:
    return f"{results_dir}/records/{preset}/{task}.done.json"


def jobs(preset: str, results_dir: str = "results", runs_dir: str = "runs") -> list[Job]:
    """Every task of the preset's plan as a Job, in the plan's order."""
    if preset not in plans.PLANS:
        raise ValueError(f"preset={preset!r}; allowed values: {list(plans.PLANS)}")
    plan = plans.PLANS[preset]
    out, names = [], {}
    for t in plans.tasks_for(plan, runs_dir, results_dir):
        rule = rule_name(t.name)
        if rule in names:
            raise ValueError(f"tasks {names[rule]!r} and {t.name!r} share the Snakemake rule name {rule!r}")
        names[rule] = t.name
        res = RESOURCES[preset] if t.notebook not in DRAWING else dict(RESOURCES[preset], threads=1, gpus=0)
        out.append(
            Job(
                t,
                rule,
                marker_path(results_dir, preset, t.name),
                tuple(marker_path(results_dir, preset, d) for d in t.after),
                max(1, math.ceil(60 * estimates.estimate_hours(t, plan))),
                **res,
            )
        )
    return out


def run_task(preset: str, task: str, results_dir: str = "results", runs_dir: str = "runs", devices: int = -1):
    """A job's action: the task's notebook built and executed by pipeline.execute in the working directory,
    with the pipeline's kernel environment (devices < 0: the plan's own choice); returns its marker."""
    every = {t.name: t for t in plans.tasks_for(plans.PLANS[preset], runs_dir, results_dir)}
    if task not in every:
        raise ValueError(f"task={task!r}: not in the {preset} plan")
    cwd = Path.cwd()
    records = cwd / results_dir / "records" / preset
    built = cwd / results_dir / "records" / ".notebooks"
    pipeline.build_notebook(every[task].notebook, built)
    for k, v in pipeline.KERNEL_ENVIRONMENT.items():
        os.environ.setdefault(k, v)
    chosen = pipeline._checked_devices(preset, None if devices < 0 else devices)
    return pipeline.execute(every[task], records, built, cwd, chosen)

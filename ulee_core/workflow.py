"""The plan as a Snakemake workflow (step 22): one job per plan task (`plans.tasks_for`), translated, never
restated. workflow/Snakefile builds one rule per Job:

- inputs: the markers of the tasks it runs after, `ancient` (they order; their file times never trigger a
  rerun), except the figures' while any other task is still to run: plain, so that the figures are drawn again
  after new results;
- output: the task's marker <results>/records/<preset>/<task>.done.json, and, for a finished pre-training whose
  run directory is gone while a task still to run reads it (a fresh clone: checkpoints stay out of git), the
  checkpoint that task reads, so that Snakemake itself trains the run again first (its reason says "missing
  output"), unless that checkpoint is shipped (results/<preset>/checkpoints/<run>): the reader then reads that;
- resources from the plan: `runtime` in minutes from estimates.estimate_hours, threads, memory and GPUs per
  preset;
- action: `run_task`, the pipeline's own `execute` (papermill, the record kept relative and path-clean), or the
  function the config's `action` names (tests: a fake notebook).

    python -m ulee_core.pipeline --preset cpu          # make reproduce: Snakemake with the options below
    .venv/bin/snakemake -s workflow/Snakefile --cores 2 --config preset=cpu [-n] [--dag]
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import math
import os
import sys
from pathlib import Path

from ulee_core import estimates, pipeline, plans, results
from ulee_core.registry import RANDOM

RESOURCES = plans.RESOURCES
DRAWING = ("figures", "benchmark_inspection")  # notebooks that only draw: one CPU, no GPU
READS = ("checkpoint", "init_from", "run_dir")  # the parameters that name a run directory a task reads
DIGEST_DIR = "checkpoint-digests"  # runs.DIGEST_DIR (runs imports JAX): <run>/checkpoint-digests/<batch>.sha256


@dataclasses.dataclass(frozen=True)
class Job:
    """One plan task as a Snakemake job."""

    task: plans.Task
    rule: str
    """A Snakemake rule name (an identifier) unique in the plan."""
    marker: str
    """Its output: the task's marker, relative to the working directory."""
    inputs: tuple[str, ...]
    """The markers of the tasks it runs after (and the lost checkpoints it reads: `lost`)."""
    runtime: int
    """Minutes (the plan's estimate, at least 1): Snakemake's `runtime` resource, a cluster's time limit."""
    threads: int
    mem_mb: int
    gpus: int
    lost: tuple[str, ...] = ()
    """Outputs beyond the marker: the checkpoints of its run that a task still to run reads, gone from this
    working directory (so the job runs again although it is marked done)."""
    ordering_only: bool = True
    """Its inputs only order it (`ancient`); False for the figures while other tasks are still to run: a newer
    marker draws them again."""


rule_name = plans.rule_name


def marker_path(results_dir: str, preset: str, task: str) -> str:
    return f"{results_dir}/records/{preset}/{task}.done.json"


def reads(task: plans.Task) -> tuple[str, str] | None:
    """(parameter, run directory) of the run a task reads, or None (the random policy, a training from scratch)."""
    for key in READS:
        path = task.params.get(key)
        if path and path != RANDOM.name:
            return key, path
    return None


def _steps_read(task: plans.Task) -> list[int]:
    return list(task.params.get("steps") or [task.params.get("init_step", -1)])


def shipped_instead(task: plans.Task, cwd: Path) -> plans.Task | None:
    """The task reading the shipped checkpoint of its run, if its run directory is gone from cwd and the
    checkpoint it reads is shipped (results/<preset>/checkpoints/<run>, `python -m ulee_core.ship`)."""
    read = reads(task)
    if read is None or (Path(cwd) / read[1] / "done.json").exists():
        return None
    key, path = read
    preset = task.params.get("preset") or Path(path).parent.name
    root = Path(cwd) / task.params.get("results_dir", "results")
    shipped = results.shipped_checkpoint(root, preset, Path(path).name, _steps_read(task))
    if shipped is None:
        return None
    where = os.path.relpath(shipped, Path(cwd))
    return dataclasses.replace(task, params={**task.params, key: where})


def stage_batches(task: plans.Task, preset: str) -> int:
    """The batch a pre-training task trains its run to (config.TrainConfig.num_batches' rounding)."""
    return max(1, round(task.params["total_steps"] / plans.batch_steps(preset)))


def lost_checkpoints(preset: str, tasks: list[plans.Task], cwd: Path, results_dir: str, rerun=()) -> dict:
    """{(finished pre-training task, task still to run that reads its run): the checkpoint digest of that
    stage} for each run directory that is gone while a task still to run (no marker, or named in `rerun`) reads
    it and no shipped checkpoint serves it. Snakemake runs a job again for a missing output only if a job
    needs that output, so the reader gets the digest as an input and the pre-training as an output."""
    by_name = {t.name: t for t in tasks}
    done = lambda name: name not in rerun and (Path(cwd) / marker_path(results_dir, preset, name)).exists()
    lost: dict[tuple[str, str], str] = {}
    for t in tasks:
        read = reads(t)
        if done(t.name) or read is None or (Path(cwd) / read[1] / "done.json").exists():
            continue
        if shipped_instead(t, cwd) is not None:
            continue
        for dep in t.after:
            d = by_name[dep]
            if d.notebook == "pretrain" and done(dep):
                lost[(dep, t.name)] = f"{read[1]}/{DIGEST_DIR}/{stage_batches(d, preset)}.sha256"
    return lost


def jobs(preset: str, results_dir: str = "results", runs_dir: str = "runs", cwd=".", rerun=()) -> list[Job]:
    """Every task of the preset's plan as a Job, in the plan's order (cwd: the working directory whose run
    directories and markers decide the lost-run outputs; rerun: tasks forced to run again)."""
    if preset not in plans.PLANS:
        raise ValueError(f"preset={preset!r}; allowed values: {list(plans.PLANS)}")
    plan = plans.PLANS[preset]
    every = plans.tasks_for(plan, runs_dir, results_dir)
    lost = lost_checkpoints(preset, every, Path(cwd), results_dir, set(rerun))
    gone_out: dict[str, set] = {}  # pre-training -> the checkpoints its readers need again
    gone_in: dict[str, set] = {}  # reader -> the checkpoints it needs again
    for (dep, reader), digest in lost.items():
        gone_out.setdefault(dep, set()).add(digest)
        gone_in.setdefault(reader, set()).add(digest)
    # new results to come: the figures' inputs are plain files then, so the figures are drawn again after them;
    # otherwise `ancient`, so that a fresh clone's marker times (git's checkout order) redraw nothing
    marked = lambda t: t.name not in rerun and (Path(cwd) / marker_path(results_dir, preset, t.name)).exists()
    to_come = any(t.notebook != "figures" and not marked(t) for t in every)
    out, names = [], {}
    for t in every:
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
                (*(marker_path(results_dir, preset, d) for d in t.after), *sorted(gone_in.get(t.name, ()))),
                max(1, math.ceil(60 * estimates.estimate_hours(t, plan))),
                **res,
                lost=tuple(sorted(gone_out.get(t.name, ()))),
                ordering_only=t.notebook != "figures" or not to_come,
            )
        )
    return out


def execute_task(task: plans.Task, records: Path, cwd: Path, devices: int) -> dict:
    """The default action: the task's notebook built from its jupytext source and executed with papermill."""
    built = Path(records).parent / ".notebooks" / task.name  # a folder per job: jobs run side by side
    pipeline.build_notebook(task.notebook, built)
    return pipeline.execute(task, records, built, Path(cwd), devices)


def load_action(spec: str):
    """'module:function' or 'path/to/file.py:function' -> the function (the job action the config names)."""
    where, _, name = spec.rpartition(":")
    if not where or not name:
        raise ValueError(f"action={spec!r}: expected 'module:function' or 'file.py:function'")
    if where.endswith(".py"):
        loaded = importlib.util.spec_from_file_location(Path(where).stem, where)
        module = importlib.util.module_from_spec(loaded)
        loaded.loader.exec_module(module)
    else:
        module = importlib.import_module(where)
    return getattr(module, name)


def run_task(preset: str, task: str, results_dir="results", runs_dir="runs", devices: int = -1, action="") -> dict:
    """A job's action: the task (reading its run's shipped checkpoint if the run directory is gone) executed in
    the working directory with the pipeline's kernel environment (devices < 0: the plan's own choice) by
    `execute_task`, or by the function `action` names; returns its marker."""
    every = {t.name: t for t in plans.tasks_for(plans.PLANS[preset], runs_dir, results_dir)}
    if task not in every:
        raise ValueError(f"task={task!r}: not in the {preset} plan")
    cwd = Path.cwd()
    chosen = every[task]
    shipped = shipped_instead(chosen, cwd)
    if shipped is not None:
        key = reads(chosen)[0]
        said = f"{task}: {chosen.params[key]} is gone; it reads the shipped checkpoint {shipped.params[key]}"
        print(said, file=sys.stderr, flush=True)
        chosen = shipped
    pipeline.with_kernel_environment(os.environ)  # a plain `snakemake` run's kernels get it too
    n = pipeline.checked_devices(preset, None if devices < 0 else devices)
    run = load_action(action) if action else execute_task
    return run(chosen, cwd / results_dir / "records" / preset, cwd, n)

"""Batch reproduction: every run a preset names, executed as papermill notebooks, then the figures.

    python -m ulee_core.pipeline --preset cpu [--jobs 1] [--force] [--only TASK ...] [--dry-run]
                                 [--devices N] [--shard I/N] [--list]

Each task executes one notebook of notebooks/ (built from its jupytext py:percent source) with papermill; the
executed notebook is kept as the run's record under <results>/records/<preset>/<task>.ipynb (papermill records
the parameters in its metadata), and a marker <task>.done.json is written when it succeeds. Tasks with a
marker are skipped unless --force, so an interrupted reproduction continues where it stopped (a training run
itself also resumes from its last checkpoint). Independent tasks run in parallel with --jobs N.

Many machines: `--shard I/N` runs the I-th of N deterministic shares of the plan (shares are whole dependency
groups, so no share waits for another; balanced by estimated device-hours), with runs/ and results/ on a shared
file system. A task is claimed atomically (an exclusive-create claim file beside its marker) before it runs, and
skipped if its marker appeared meanwhile, so workers started in any order run each task once; a task another
worker holds is waited for, and taken over if that worker dies (a dead pid on this host, or a claim whose
heartbeat has stopped for an hour). The figures task runs in the share that finds every other marker present;
otherwise run `--only figures` once the shares are done. `--list` prints every task with its dependencies,
share and estimated device-hours.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path

from ulee_core import cli, estimates, io, notebook_params, schedule
from ulee_core import progress as progress_lib
from ulee_core import results as results
from ulee_core.plans import PLANS, Plan, Task, minibatch_envs, tasks_for
from ulee_core.registry import RANDOM

ROOT = Path(__file__).resolve().parent.parent
KERNEL_ENVIRONMENT = {
    # one compile cache across notebooks
    "JAX_COMPILATION_CACHE_DIR": str(Path.home() / ".cache" / "ulee-repro" / "jax"),
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "2",
    # XLA's C++ log below FATAL: its "Very slow compile?" alarm (an ERROR line on every long CPU compile, e.g.
    # 28 min for a cpu ULEE chunk beside other work) filled the records and the terminal; Python errors are
    # unaffected. `TF_CPP_MIN_LOG_LEVEL=0 make reproduce` shows the log again.
    "TF_CPP_MIN_LOG_LEVEL": "3",
}
NOTEBOOKS = ROOT / "notebooks"
KERNEL = "python3"


def build_notebook(stem: str, out_dir: Path) -> Path:
    """notebooks/<stem>.py (jupytext py:percent) -> an .ipynb with the project kernel, for papermill."""
    import jupytext

    nb = jupytext.read(NOTEBOOKS / f"{stem}.py")
    nb.metadata["kernelspec"] = {"name": KERNEL, "display_name": "Python 3", "language": "python"}
    path = out_dir / f"{stem}.ipynb"
    text = jupytext.writes(nb, fmt="ipynb")
    io.write_text(path, text)
    return path


def relativize_record(path: Path, cwd: Path, env: str | None = None) -> None:
    """Rewrite absolute machine paths in a record (papermill's input/output paths, warnings' file paths) as
    paths relative to the run's working directory (the repository), and the Python environment's (`env`,
    default sys.prefix: site-packages in warnings, wherever the environment lives) as `.venv`, the project's
    environment, so records carry no machine paths."""
    text = Path(path).read_text()
    env = str(Path(env or sys.prefix).resolve())
    names = {str(Path(cwd).resolve()): ".", str(ROOT): ".", env: ".venv"}
    for prefix in sorted(names, key=len, reverse=True):  # the longest first: a venv inside the repository
        # whole path components only: /repo must not turn /repo-work/runs (a sibling folder) into .-work/runs
        text = re.sub(re.escape(prefix) + r"/(?=[\w.\-+@~])", "" if names[prefix] == "." else names[prefix] + "/", text)
        text = re.sub(re.escape(prefix) + r"(?![\w.\-+@~/])", names[prefix], text)
    io.write_text(path, text)


def kill_children(grace: float = 5.0) -> None:
    """Stop every process this one started, its notebooks' kernels first among them: jupyter starts each kernel
    in a session of its own, so a Ctrl-C to the terminal's process group never reaches it."""
    import psutil

    children = psutil.Process().children(recursive=True)
    for c in children:
        with contextlib.suppress(psutil.Error):
            c.terminate()
    _, alive = psutil.wait_procs(children, timeout=grace)
    for c in alive:
        with contextlib.suppress(psutil.Error):
            c.kill()
    psutil.wait_procs(alive, timeout=grace)  # return once they are gone (and reaped), not while dying


@contextlib.contextmanager
def stop_on_signals():
    """While the plan runs, SIGINT (Ctrl-C) and SIGTERM stop it: the running notebooks' kernels are killed, so
    their tasks fail and get no marker, no further task starts, and KeyboardInterrupt leaves `run` (the command
    line: `error: interrupted`, exit 130). A rerun resumes each training run from its last checkpoint."""
    if threading.current_thread() is not threading.main_thread():  # signals reach the main thread only
        yield
        return

    def stop(signum, _frame):
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not interrupt the clean-up
        kill_children()
        raise KeyboardInterrupt(signal.Signals(signum).name)

    before = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


def takes(notebook: str, name: str) -> bool:
    """The notebook has that parameter (`devices`, `progress_log`), read off its parameters cell."""
    return name in notebook_params.parameters(notebook)


LOGS = "logs"  # <records>/logs/<task>.log: the progress lines of each task's training (git-ignored)


def execute(task: Task, records: Path, built: Path, cwd: Path, devices: int = 0) -> dict:
    """Run one task's notebook; returns its marker (raises on failure, leaving no marker). devices > 0: the
    training and evaluation notebooks split their environments over that many devices (0: all)."""
    import papermill as pm

    records.mkdir(parents=True, exist_ok=True)
    out = records / f"{task.name}.ipynb"
    # papermill rewrites the notebook as it runs: it lives in .running/ (git-ignored) until it ends, and moves
    # beside the markers, its machine paths made relative, whether it succeeded or not
    running = records / ".running" / f"{task.name}.ipynb"
    running.parent.mkdir(parents=True, exist_ok=True)
    params = dict(task.params, devices=devices) if devices and takes(task.notebook, "devices") else dict(task.params)
    # papermill shows nothing until a notebook ends: a training notebook's kernel appends one line per chunk to
    # the task's log (its parameter progress_log), streamed here to the terminal as it grows
    log_file = records / LOGS / f"{task.name}.log"
    log_file.parent.mkdir(parents=True, exist_ok=True)
    given = dict(params)
    if takes(task.notebook, "progress_log"):
        given["progress_log"] = os.path.relpath(log_file.resolve(), Path(cwd).resolve())
    notebook_params.check(task.notebook, given)  # papermill would inject a misspelled name and run on
    t0 = time.perf_counter()
    try:
        with progress_lib.Follow(log_file, lambda line: print(f"  {line}", file=sys.stderr)):
            pm.execute_notebook(
                built / f"{task.notebook}.ipynb",
                running,
                parameters=given,
                kernel_name=KERNEL,
                cwd=str(cwd),
                progress_bar=False,
                log_output=False,
                # the kernel's own start-up warnings ("running over TCP without encryption": a kernel on this
                # machine only) said once per notebook buried the progress lines
                extra_arguments=["--IPKernelApp.log_level=ERROR"],
            )
    finally:
        if running.exists():
            relativize_record(running, cwd)
            os.replace(running, out)
    marker = dict(
        task=task.name,
        notebook=task.notebook,
        params=params,
        seconds=time.perf_counter() - t0,
        record=str(out.resolve().relative_to(Path(cwd).resolve()))
        if out.resolve().is_relative_to(Path(cwd).resolve())
        else out.name,
    )
    io.write_json(marker, records / f"{task.name}.done.json")
    return marker


def _with_lost_runs(pending: list[Task], every: list[Task], cwd: Path, log) -> list[Task]:
    """Add back the finished tasks whose run directory a pending task reads but which is gone: markers and
    results live in git, run directories (checkpoints) do not, so a fresh clone that evaluates a committed
    pre-training run has to train it again first, unless the checkpoint it reads is shipped
    (results/<preset>/checkpoints/<run>, runs.ship): then the task reads that instead."""
    by_name = {t.name: t for t in every}
    again = {}
    pending = list(pending)  # tasks that read a shipped checkpoint are replaced in this copy
    for i, t in enumerate(pending):
        key = "checkpoint" if t.params.get("checkpoint") else "init_from"
        path = t.params.get(key)
        if not path or path == RANDOM.name or (cwd / path / "done.json").exists():
            continue
        steps = t.params.get("steps") or [t.params.get("init_step", -1)]
        preset = t.params.get("preset") or Path(path).parent.name
        root = cwd / t.params.get("results_dir", "results")
        shipped = results.shipped_checkpoint(root, preset, Path(path).name, steps)
        if shipped is not None:  # the checkpoint it reads is in the box: no retraining
            pending[i] = dataclasses.replace(t, params={**t.params, key: str(shipped.relative_to(cwd))})
            log(f"  {t.name}: {path} is gone; it reads the shipped checkpoint {pending[i].params[key]}")
            continue
        for dep in t.after:
            if dep not in again and all(p.name != dep for p in pending):
                again[dep] = by_name[dep]
                log(f"  {dep}: marked done, but {path} (which {t.name} reads) is gone: running it again")
    order = {t.name: i for i, t in enumerate(every)}
    return sorted([*pending, *again.values()], key=lambda t: order[t.name])


def run(
    preset: str = "cpu",
    jobs: int = 1,
    force: bool = False,
    only=None,
    dry_run: bool = False,
    results_dir: str = "results",
    runs_dir: str = "runs",
    cwd: Path = ROOT,
    log=print,
    devices: int | None = None,
    shard: tuple[int, int] | None = None,
    claim_poll: float = 30.0,
    stale_claim: float = schedule.STALE_CLAIM_SECONDS,
) -> list[dict]:
    """Execute the preset's plan (or its share `shard` = (I, N)); returns the markers of the tasks run now.
    Any number of workers may run one plan at once, started in any order: a task is claimed before it runs and
    skipped if its marker appeared meanwhile; a task another worker holds is waited for (checked every
    claim_poll seconds) and taken over if that worker dies (its claim, refreshed while it runs, goes stale)."""
    if preset not in PLANS:
        raise ValueError(f"unknown preset {preset!r}; allowed values: {list(PLANS)}")
    devices = _checked_devices(preset, devices)
    plan = PLANS[preset]
    every = tasks_for(plan, runs_dir, results_dir)
    tasks = _selected(every, plan, only, shard)
    records = Path(cwd) / results_dir / "records" / preset
    moved = results.migrate_flat_layout(Path(cwd) / results_dir, log=lambda *_: None)
    if moved:  # results of the layout before presets had their own roots: moved (bytes unchanged) to their keys
        log(f"moved {len(moved)} results files to <results>/<preset>/ (docs/results-schema.md)")
    pending = _pending(tasks, every, records, force, Path(cwd), log)
    label = f"{preset}" + (f" share {shard[0]}/{shard[1]}" if shard else "")
    log(f"{label}: {len(tasks)} tasks, {len(tasks) - len(pending)} already done, {len(pending)} to run")
    if dry_run:
        for t in pending:
            log(f"  would run {t.name} ({t.notebook}.ipynb)")
        return []
    built = Path(cwd) / results_dir / "records" / ".notebooks"
    for stem in sorted({t.notebook for t in pending}):
        build_notebook(stem, built)
    for k, v in KERNEL_ENVIRONMENT.items():  # kernels inherit the environment (a value set by the user stays)
        os.environ.setdefault(k, v)
    t_all = time.perf_counter()
    work = schedule.Schedule(pending, [t.name for t in every], records, force, shard is not None, log)
    with stop_on_signals():
        markers = work.run(
            jobs, lambda t: execute(t, records, built, Path(cwd), devices), claim_poll, stale_claim, label
        )
    total = time.perf_counter() - t_all
    _write_summary(records, preset, markers, total, shard)
    log(f"{label}: ran {len(markers)} tasks in {total / 60:.1f} min")
    return markers


def _pending(tasks: list[Task], every: list[Task], records: Path, force: bool, cwd: Path, log) -> list[Task]:
    """The tasks to run now: those without a marker (all with force), the figures again whenever anything else
    runs, and the finished tasks whose lost run directory a pending task reads."""
    is_done = lambda name: (records / f"{name}.done.json").exists()
    pending = [t for t in tasks if force or not is_done(t.name)]
    if any(t.notebook != "figures" for t in pending):  # new results: the figures are drawn again last
        pending += [t for t in tasks if t.notebook == "figures" and t not in pending]
    return _with_lost_runs(pending, every, cwd, log)


def _write_summary(records: Path, preset: str, markers: list[dict], total: float, shard) -> None:
    summary = dict(
        preset=preset, tasks=len(markers), seconds=total, per_task={m["task"]: m["seconds"] for m in markers}
    )
    if shard:
        summary["shard"] = f"{shard[0]}/{shard[1]}"
    io.write_json(summary, records / (f"last_run.share{shard[0]}of{shard[1]}.json" if shard else "last_run.json"))


def _checked_devices(preset: str, devices: int | None) -> int:
    """--devices for the notebooks: the plan's own choice when None (measured per preset); 0 = all; otherwise
    a count the preset's PPO minibatches split evenly over."""
    if devices is None:
        devices = PLANS[preset].devices
    if devices < 0:
        raise ValueError(f"devices={devices}: allowed values are 0 (all) or a positive device count")
    allowed = [d for d in range(1, minibatch_envs(preset) + 1) if minibatch_envs(preset) % d == 0]
    if devices and devices not in allowed:
        raise ValueError(
            f"--devices {devices}: the {preset} preset's PPO minibatches of {minibatch_envs(preset)} environments "
            f"split evenly over {allowed} devices only"
        )
    return devices


def _selected(every: list[Task], plan: Plan, only, shard) -> list[Task]:
    """The tasks `--only` names (refusing unknown names) of this worker's share."""
    tasks = every
    if only:
        names = [t.name for t in every]
        unknown = sorted(set(only) - set(names))
        if unknown:
            raise ValueError(f"unknown task(s) {unknown}; allowed values: {names}")
        tasks = [t for t in tasks if t.name in only]
    if shard is not None:
        where = estimates.shares(every, plan, shard[1])
        tasks = [t for t in tasks if where.get(t.name, shard[0]) == shard[0]]
    return tasks


def main(argv=None):
    ap = cli.ArgumentParser(prog="python -m ulee_core.pipeline", description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="cpu", choices=list(PLANS))
    ap.add_argument("--jobs", type=int, default=1, help="independent notebooks run in parallel")
    ap.add_argument("--force", action="store_true", help="rerun tasks that already finished")
    ap.add_argument("--only", nargs="*", default=None, help="run only these tasks")
    ap.add_argument("--dry-run", action="store_true", help="list the tasks that would run")
    ap.add_argument("--results", default="results")
    ap.add_argument("--runs", default="runs")
    ap.add_argument(
        "--devices",
        type=int,
        default=None,
        help="devices each training or evaluation notebook uses (0: all; default: the plan's, 2 for cpu)",
    )
    ap.add_argument("--shard", default=None, metavar="I/N", help="run the I-th of N shares of the plan (0-based)")
    ap.add_argument("--list", action="store_true", help="print every task, its dependencies, share and device-hours")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        ap.error(f"--jobs must be >= 1, got {args.jobs}")
    try:
        shard = estimates.parse_shard(args.shard) if args.shard else None
    except ValueError as e:
        ap.error(str(e))
    if args.list:
        tasks = tasks_for(PLANS[args.preset], args.runs, args.results)
        print("\n".join(estimates.listing(PLANS[args.preset], tasks, shard[1] if shard else 1)))
        return
    run(
        args.preset,
        args.jobs,
        args.force,
        args.only,
        args.dry_run,
        args.results,
        args.runs,
        devices=args.devices,
        shard=shard,
    )


if __name__ == "__main__":
    sys.exit(cli.run(main))

"""Batch reproduction: every run a preset names, executed as papermill notebooks, then the figures, scheduled
by Snakemake (workflow/Snakefile, one job per plan task: ulee_core.workflow).

    python -m ulee_core.pipeline --preset cpu [--jobs 1] [--force] [--only TASK ...] [--dry-run]
                                 [--devices N] [--list] [-- SNAKEMAKE OPTIONS ...]

Each task executes one notebook of notebooks/ (built from its jupytext py:percent source) with papermill
(`execute`); the executed notebook is kept as the run's record under <results>/records/<preset>/<task>.ipynb
(papermill records the parameters in its metadata), and a marker <task>.done.json, the job's output, is written
when it succeeds. Snakemake runs what has no marker (every committed task counts as done), in dependency order,
`--jobs` at once; an interrupted reproduction (Ctrl-C, SIGKILL, a lost machine) continues where it stopped: the
unfinished task has no marker, Snakemake's incomplete-output and lock state is cleared, and its training run
resumes from its last checkpoint. The options map onto Snakemake's: --only -> targets (the tasks' markers),
--force -> --forcerun / --forceall, --dry-run -> --dry-run, --jobs N -> --cores N x the preset's threads per job;
anything after `--` goes to Snakemake unchanged (a cluster: `-- --profile profiles/slurm`, docs/reference.md).
`--list` prints every task with its dependencies and estimated device-hours, the critical path and the
makespan on N devices.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from ulee_core import cli, estimates, io, notebook_params
from ulee_core import progress as progress_lib
from ulee_core import results as results
from ulee_core.plans import PLANS, RESOURCES, Task, minibatch_envs, rule_name, tasks_for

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
# the kernel's own start-up warnings ("running over TCP without encryption": a kernel on this machine only), said
# once per notebook, buried the progress lines (also `make inspect`'s)
KERNEL_ARGUMENTS = ["--IPKernelApp.log_level=ERROR"]
NOTEBOOKS = ROOT / "notebooks"
KERNEL = "python3"


def with_kernel_environment(env: dict) -> dict:
    """env with KERNEL_ENVIRONMENT's values where it has none (a value set by the user stays): the notebooks'
    kernels inherit it."""
    for k, v in KERNEL_ENVIRONMENT.items():
        env.setdefault(k, v)
    return env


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
                extra_arguments=KERNEL_ARGUMENTS,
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


SNAKEFILE = ROOT / "workflow" / "Snakefile"
# Snakemake's own options, always: a job killed mid-run (its outputs marked incomplete) runs again, and only a
# missing or (for the figures) older file triggers a job, never a changed rule or its code, which would rerun
# hours of finished training after an edit of the Snakefile
SNAKEMAKE_ALWAYS = ("--rerun-incomplete", "--rerun-triggers", "mtime", "--printshellcmds")
OWNER = "ulee-pipeline.owner"  # .snakemake/<OWNER>: the pid of the pipeline whose Snakemake holds the lock


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """What a run of the plan is asked to do (the command line's options), checked when made."""

    preset: str = "cpu"
    """Whose plan: one of plans.PLANS."""
    jobs: int = 1
    """Notebooks run side by side (Snakemake: --cores jobs x the preset's threads per job); >= 1."""
    force: bool = False
    """Run finished tasks again (Snakemake: --forcerun of --only's tasks, --forceall without --only)."""
    only: tuple[str, ...] = ()
    """These tasks and what they need that has not run (Snakemake's targets); () = the whole plan."""
    dry_run: bool = False
    """List what would run (Snakemake: --dry-run); also when `extra` holds Snakemake's own -n / --dry-run."""
    results_dir: str = "results"
    """Results root, relative to the working directory."""
    runs_dir: str = "runs"
    """Run directories' root, relative to the working directory."""
    devices: int | None = None
    """Devices each training or evaluation notebook uses (0: all; None: the plan's own choice)."""
    action: str = ""
    """A job's action instead of the notebook: 'module:function' or 'file.py:function' (tests)."""
    extra: tuple[str, ...] = ()
    """Further Snakemake options, unchanged (--profile profiles/slurm, --executor ...)."""

    def __post_init__(self):
        if self.preset not in PLANS:
            raise ValueError(f"unknown preset {self.preset!r}; allowed values: {list(PLANS)}")
        if self.jobs < 1:
            raise ValueError(f"jobs={self.jobs}: allowed values are integers >= 1")
        object.__setattr__(self, "only", tuple(self.only or ()))
        object.__setattr__(self, "extra", tuple(self.extra))
        if {"-n", "--dry-run", "--dryrun"} & set(self.extra):  # Snakemake's own flag after --
            object.__setattr__(self, "dry_run", True)
        checked_devices(self.preset, self.devices)


def snakemake_command(o: RunOptions, cwd: Path = ROOT) -> list[str]:
    """The Snakemake command line that runs the preset's plan as the options ask: --only's tasks as targets
    (their markers), --force as --forcerun (or --forceall), --dry-run as -n, --jobs N as N jobs of the preset's
    threads each, then `extra` (--executor slurm, --profile ...)."""
    preset, only, results_dir, action = o.preset, o.only, o.results_dir, o.action
    every = tasks_for(PLANS[preset], o.runs_dir, results_dir)
    tasks = selected(every, only)
    marker = lambda t: f"{results_dir}/records/{preset}/{t.name}.done.json"
    # the targets first: Snakemake's --config and --forcerun take every word after them
    targets = [marker(t) for t in tasks] if only else []
    cmd = [sys.executable, "-m", "snakemake", *targets, "-s", str(SNAKEFILE), "-d", str(Path(cwd).resolve())]
    cmd += ["--cores", str(o.jobs * RESOURCES[preset]["threads"]), *SNAKEMAKE_ALWAYS]
    if action.partition(":")[0].endswith(".py"):  # a file: by its absolute path (Snakemake's jobs run in cwd)
        action = str(Path(action.partition(":")[0]).resolve()) + ":" + action.partition(":")[2]
    devices = checked_devices(preset, o.devices)
    config = dict(preset=preset, results=results_dir, runs=o.runs_dir, devices=devices, action=action)
    if o.force:
        config["rerun"] = ",".join(t.name for t in tasks)
    cmd += ["--config", *(f"{k}={v}" for k, v in config.items())]
    if o.force:
        cmd += ["--forceall"] if not only else ["--forcerun", *(marker(t) for t in tasks)]
    if o.dry_run:
        cmd += ["--dry-run"]
    extra = list(o.extra)
    for i in range(1, len(extra)):  # a profile named from here (Snakemake runs in cwd, which may be elsewhere)
        if extra[i - 1] in ("--profile", "--workflow-profile") and Path(extra[i]).exists():
            extra[i] = str(Path(extra[i]).resolve())
    return cmd + extra


def run(preset: str = "cpu", cwd: Path = ROOT, log=print, **options) -> list[dict]:
    """Run the preset's plan (or --only's tasks and what they need) through Snakemake in cwd, its output
    streamed to stderr; returns the markers of the tasks that finished now. `options`: RunOptions' fields. One
    pipeline at a time per working directory; Snakemake's lock, left by a pipeline that was killed, is released
    first."""
    o = RunOptions(preset, **options)
    cmd = snakemake_command(o, cwd)
    only, results_dir, force, dry_run = o.only, o.results_dir, o.force, o.dry_run
    every = tasks_for(PLANS[preset], o.runs_dir, results_dir)
    tasks = selected(every, only)
    records = Path(cwd) / results_dir / "records" / preset
    moved = results.migrate_flat_layout(Path(cwd) / results_dir, log=lambda *_: None)
    if moved:  # results of the layout before presets had their own roots: moved (bytes unchanged) to their keys
        log(f"moved {len(moved)} results files to <results>/<preset>/ (docs/results-schema.md)")
    done = sum((records / f"{t.name}.done.json").exists() for t in tasks)
    again = " (all again: --force)" if force else ""
    log(f"{preset}: {len(tasks)} tasks, {done} already done, {len(tasks) - done} to run{again}")
    env = with_kernel_environment(dict(os.environ))
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])  # for the Snakefile
    t0 = time.time()
    with contextlib.nullcontext() if dry_run else _one_pipeline(Path(cwd), cmd, env), stop_on_signals():
        rc, lines = _stream(cmd, env, Path(cwd))
    if rc != 0:
        raise cli.UserError(_failure(lines, rc, records, {rule_name(t.name): t.name for t in every}))
    if dry_run:
        return []
    new = [m for m in sorted(records.glob("*.done.json")) if m.stat().st_mtime >= t0 - 1]
    markers = [json.loads(m.read_text()) for m in new]
    total = time.time() - t0
    summary = dict(
        preset=preset, tasks=len(markers), seconds=total, per_task={m["task"]: m.get("seconds") for m in markers}
    )
    io.write_json(summary, records / "last_run.json")
    log(f"{preset}: ran {len(markers)} tasks in {total / 60:.1f} min")
    return markers


def _stream(cmd: list[str], env: dict, cwd: Path) -> tuple[int, list[str]]:
    """Run Snakemake, its lines (and its jobs': the notebooks' progress lines) written to stderr as they come;
    (exit status, its last lines)."""
    kept: collections.deque = collections.deque(maxlen=400)
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        for line in proc.stdout:
            kept.append(line.rstrip("\n"))
            print(line, end="", file=sys.stderr, flush=True)
    finally:
        rc = proc.wait()
    return rc, list(kept)


def _failure(lines: list[str], rc: int, records: Path, names: dict) -> str:
    """Snakemake's failure as one sentence: which tasks failed and why (their records say more), or the lock."""
    text = "\n".join(lines)
    if "LockException" in text or "cannot be locked" in text:
        return (
            f"another Snakemake holds {records.parents[2]} (.snakemake/locks); if none runs there, release it with "
            "`.venv/bin/snakemake -s workflow/Snakefile --unlock`"
        )
    failed = [names.get(r, r) for r in dict.fromkeys(re.findall(r"^Error in rule (\w+):", text, re.M))]
    why = []
    for i, line in enumerate(lines):
        if line.strip().startswith("RuleException"):
            why += [x.strip() for x in lines[i + 1 : i + 3] if x.strip()]
    said = "; ".join(dict.fromkeys(why)) or next((x for x in reversed(lines) if x.strip()), "no output")
    where = f" (records: {records})" if failed else ""
    return f"snakemake stopped (exit {rc}), failed: {', '.join(failed) or 'before any job'}{where}: {said}"


@contextlib.contextmanager
def _one_pipeline(cwd: Path, cmd: list[str], env: dict):
    """This process alone runs a pipeline in cwd (an flock, which the kernel releases however we end).
    Snakemake's own lock, left by a pipeline that was killed (its owner file is still there), is released
    first, and one this pipeline's Snakemake leaves when stopped, on the way out."""
    import fcntl

    state = cwd / ".snakemake"
    state.mkdir(parents=True, exist_ok=True)
    handle = open(state / "ulee-pipeline.lock", "a+")  # noqa: SIM115  (held until the block ends)
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise cli.UserError(
            f"another `python -m ulee_core.pipeline` is running in {cwd}; wait for it to end, or stop it"
        ) from None
    owner, locks = state / OWNER, state / "locks"
    unlock = [*cmd[:3], *cmd[cmd.index("-s") : cmd.index("--cores")], "--unlock"]
    try:
        if owner.exists() and any(locks.glob("*")):  # its pipeline was killed: the lock is nobody's now
            subprocess.run(unlock, cwd=cwd, env=env, capture_output=True, check=False)
        io.write_text(owner, f"{os.getpid()}\n")
        yield
    finally:
        if any(locks.glob("*")):  # stopped mid-run: Snakemake had no time to let go
            subprocess.run(unlock, cwd=cwd, env=env, capture_output=True, check=False)
        owner.unlink(missing_ok=True)
        handle.close()


def checked_devices(preset: str, devices: int | None) -> int:
    """--devices for the notebooks: the plan's own choice when None (measured per preset); 0 = all; otherwise
    a count the preset's PPO minibatches split evenly over."""
    if preset not in PLANS:
        raise ValueError(f"unknown preset {preset!r}; allowed values: {list(PLANS)}")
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


def selected(every: list[Task], only) -> list[Task]:
    """The tasks `--only` names (refusing unknown names), or every task."""
    if not only:
        return every
    names = [t.name for t in every]
    unknown = sorted(set(only) - set(names))
    if unknown:
        raise ValueError(f"unknown task(s) {unknown}; allowed values: {names}")
    return [t for t in every if t.name in only]


def main(argv=None):
    ap = cli.ArgumentParser(prog="python -m ulee_core.pipeline", description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="cpu", choices=list(PLANS))
    ap.add_argument("--jobs", type=int, default=1, help="notebooks run side by side (Snakemake: --cores N x threads)")
    ap.add_argument("--force", action="store_true", help="rerun tasks that already finished (Snakemake: --forcerun)")
    ap.add_argument("--only", nargs="*", default=None, help="run only these tasks, and what they need (targets)")
    ap.add_argument("--dry-run", action="store_true", help="list the jobs that would run (Snakemake: --dry-run)")
    ap.add_argument("--results", default="results")
    ap.add_argument("--runs", default="runs")
    ap.add_argument(
        "--devices",
        type=int,
        default=None,
        help="devices each training or evaluation notebook uses (0: all; default: the plan's, 2 for cpu)",
    )
    ap.add_argument("--list", action="store_true", help="print every task, its dependencies and device-hours")
    ap.add_argument(
        "snakemake", nargs="*", default=[], help="after --: Snakemake's own options (--executor slurm, --profile ...)"
    )
    args = ap.parse_args(argv)
    if args.jobs < 1:
        ap.error(f"--jobs must be >= 1, got {args.jobs}")
    if args.list:
        tasks = tasks_for(PLANS[args.preset], args.runs, args.results)
        print("\n".join(estimates.listing(PLANS[args.preset], tasks)))
        return
    run(
        args.preset,
        jobs=args.jobs,
        force=args.force,
        only=args.only,
        dry_run=args.dry_run,
        results_dir=args.results,
        runs_dir=args.runs,
        devices=args.devices,
        extra=args.snakemake,
    )


if __name__ == "__main__":
    sys.exit(cli.run(main))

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

import concurrent.futures as cf
import contextlib
import dataclasses
import json
import os
import re
import signal
import socket
import sys
import threading
import time
from pathlib import Path

from ulee_core import cli, io, progress
from ulee_core import results as results_lib
from ulee_core.plans import PLANS, Plan, Task, batch_steps, default_budget, minibatch_envs, preset_facts, tasks_for

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = ROOT / "notebooks"
KERNEL = "python3"


# Measured rates behind `--list`'s estimates: steps per second of one 2-core CPU host (docs/performance.md, one
# machine and window; machines of this kind differ up to 3x). Training counts policy steps at the cpu preset's
# 64 environments. A method (or method:mapping) without a measured rate of its own uses RL2's: PPO, RND, the
# fine-tuning methods and DIAYN (f_counts) were not measured alone. No GPU figure has been measured yet, so
# paper-preset estimates are CPU-hours too.
PAPER_NET_RATES = {
    "rl2": 5_400.0,
    "ulee": 4_000.0,
    "diayn:f_grid": 2_228.0,
    "eval": 10_000.0,  # the paper network acting (bench/eval_speed.py)
    "eval:random": 115_000.0,
}
# the cpu preset's smaller network (docs/cpu-scale.md, the network sweep): ULEE 41.3 s per 327,680-step batch;
# exploration 115 episodes/s (x 256 steps, an upper bound), random 730 episodes/s. The others are scaled from
# the paper network's rates by ULEE's speed-up (not measured alone).
_SMALL = 327_680 / 41.3 / PAPER_NET_RATES["ulee"]
CPU_NET_RATES = {
    **{k: v * _SMALL for k, v in PAPER_NET_RATES.items() if not k.startswith("eval")},
    "eval": 115 * 256.0,
    "eval:random": 730 * 256.0,
}
RATES = {"tiny": CPU_NET_RATES, "cpu": CPU_NET_RATES, "paper": PAPER_NET_RATES}
RATES_BASIS = "2-core CPU host, 1 device (docs/performance.md, docs/cpu-scale.md); no GPU figure measured yet"


def estimate_hours(task: Task, plan: Plan) -> float:
    """Device-hours of a task from RATES: its training steps over the method's rate, plus its evaluation steps
    (runs x episodes x the preset's episode horizon, an upper bound, at every evaluation point; MiniGrid
    episodes at a quarter of their 2,560-step horizon) over the evaluation rate. A guide, not a measurement."""
    p = task.params
    rates = RATES[plan.preset]
    horizon = preset_facts(plan.preset).episode_steps  # goals reached end episodes earlier
    if task.notebook in ("figures", "benchmark_inspection"):  # drawing: seconds to a minute, no training
        return 0.0
    if task.notebook == "evaluate":
        steps = 0
        for proto in p["protocols"]:
            runs, eps = plan.sizes[proto]
            per_episode = (2560 // 4) * (len(plan.minigrid_envs) or 14) if proto == "minigrid" else horizon
            steps += runs * eps * per_episode
        points = 1 if p["checkpoint"] == "random" else max(1, len(p.get("steps") or ()))  # checkpoints evaluated
        return points * steps / rates["eval:random" if p["checkpoint"] == "random" else "eval"] / 3600
    if task.notebook == "calibration":  # one lifetime (with its PPO updates) per goal round and checkpoint
        lifetimes = len(p["steps"]) * p["rounds"] * batch_steps(plan.preset)
        return lifetimes / rates["ulee"] / 3600
    fixed = p.get("kind") == "fixed"
    train = int(p.get("total_steps") or default_budget(plan.preset, bool(fixed)))
    rate = rates.get(f"{p['method']}:{p.get('goal_mapping')}", rates.get(p["method"], rates["rl2"]))
    points = train // batch_steps(plan.preset) // max(1, int(p.get("keep_every", 1))) + 1
    points = len(p["eval_steps"]) if p.get("eval_steps") else points  # fine-tuning evaluated at chosen batches
    if task.notebook == "pretrain":
        runs, eps = p.get("curve_runs", 0), p.get("curve_episodes", 0)
    else:
        runs, eps = p.get("eval_runs", 0), p.get("eval_episodes", 0)
    evals = points * runs * eps * horizon
    return (train / rate + evals / rates["eval"]) / 3600


def groups(tasks: list[Task]) -> list[list[Task]]:
    """The plan's tasks (without the final figures task) as connected dependency groups, in plan order."""
    names = {t.name: t for t in tasks if t.notebook != "figures"}
    parent = {n: n for n in names}

    def find(n):
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    for t in names.values():
        for d in t.after:
            if d in names:
                parent[find(d)] = find(t.name)
    out: dict[str, list[Task]] = {}
    for t in names.values():
        out.setdefault(find(t.name), []).append(t)
    return list(out.values())


def shares(tasks: list[Task], plan: Plan, n: int) -> dict[str, int]:
    """Task name -> share index in 0..n-1: whole dependency groups, largest estimated first, each to the least
    loaded share (ties: the lowest index). Deterministic; the figures task belongs to every share."""
    load = [0.0] * n
    where: dict[str, int] = {}
    sized = [(sum(estimate_hours(t, plan) for t in g), g) for g in groups(tasks)]
    for hours, g in sorted(sized, key=lambda x: (-x[0], x[1][0].name)):
        i = min(range(n), key=lambda k: (load[k], k))
        load[i] += hours
        for t in g:
            where[t.name] = i
    return where


def parse_shard(text: str) -> tuple[int, int]:
    """ "I/N" with 0 <= I < N (a SLURM array passes $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT)."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard={text!r}: expected I/N with integers 0 <= I < N, e.g. 0/4") from None
    if not 0 <= i < n:
        raise ValueError(f"--shard={text!r}: I must lie in 0..{n - 1} for N={n}")
    return i, n


def listing(plan: Plan, tasks: list[Task], n_shards: int = 1) -> list[str]:
    where = shares(tasks, plan, n_shards)
    lines = [f"{plan.preset}: {len(tasks)} tasks; estimated device-hours from {RATES_BASIS}"]
    total = 0.0
    width = max(len(t.name) for t in tasks)
    for t in tasks:
        h = estimate_hours(t, plan)
        total += h
        share = f"share {where[t.name]}/{n_shards}" if t.name in where else "last"
        after = ", ".join(t.after) if t.notebook != "figures" else "every other task"
        lines.append(f"  {t.name:<{width}} {h:9.2f} h  {share:<11} after: {after or '-'}")
    lines.append(f"  total {total:.1f} device-hours")
    return lines


STALE_CLAIM_SECONDS = 3600.0  # a claim its worker has not refreshed for this long is taken over (a dead host)


def claim(records: Path, name: str, stale_after: float = STALE_CLAIM_SECONDS) -> bool:
    """Atomically claim a task for this worker (O_CREAT | O_EXCL on a shared file system). A claim left by a
    dead process of this host, or one not refreshed (heartbeat) for stale_after seconds, is taken over; a live
    one is respected."""
    path = records / f"{name}.claim"
    records.mkdir(parents=True, exist_ok=True)
    me = dict(host=socket.gethostname(), pid=os.getpid(), time=time.time())
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)  # the umask applies, as open()
        except FileExistsError:
            try:
                other = json.loads(path.read_text() or "{}")
                age = time.time() - path.stat().st_mtime
            except (OSError, json.JSONDecodeError):
                return False
            dead_here = other.get("host") == me["host"] and not _alive(int(other.get("pid", -1)))
            if dead_here or age > stale_after:
                path.unlink(missing_ok=True)  # its worker died (or its host went silent): take it over
                continue
            return False
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        return True
    return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return pid > 0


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


DEVICE_NOTEBOOKS = ("pretrain", "finetune", "evaluate")  # the notebooks that take `devices`
LOGS = "logs"  # <records>/logs/<task>.log: the progress lines of each task's training (git-ignored)
TRAINING_NOTEBOOKS = ("pretrain", "finetune")  # the notebooks that take `progress_log`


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
    params = dict(task.params, devices=devices) if devices and task.notebook in DEVICE_NOTEBOOKS else task.params
    # papermill shows nothing until a notebook ends: a training notebook's kernel appends one line per chunk to
    # the task's log (its parameter progress_log), streamed here to the terminal as it grows
    log_file = records / LOGS / f"{task.name}.log"
    log_file.parent.mkdir(parents=True, exist_ok=True)
    given = dict(params)
    if task.notebook in TRAINING_NOTEBOOKS:
        given["progress_log"] = os.path.relpath(log_file.resolve(), Path(cwd).resolve())
    t0 = time.perf_counter()
    try:
        with progress.Follow(log_file, lambda line: print(f"  {line}", file=sys.stderr)):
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
        if not path or path == "random" or (cwd / path / "done.json").exists():
            continue
        steps = t.params.get("steps") or [t.params.get("init_step", -1)]
        preset = t.params.get("preset") or Path(path).parent.name
        root = cwd / t.params.get("results_dir", "results")
        shipped = results_lib.shipped_checkpoint(root, preset, Path(path).name, steps)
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
    stale_claim: float = STALE_CLAIM_SECONDS,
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
    moved = results_lib.migrate_flat_layout(Path(cwd) / results_dir, log=lambda *_: None)
    if moved:  # results of the layout before presets had their own roots: moved (bytes unchanged) to their keys
        log(f"moved {len(moved)} results files to <results>/<preset>/ (docs/results-schema.md)")
    is_done = lambda name: (records / f"{name}.done.json").exists()
    pending = [t for t in tasks if force or not is_done(t.name)]
    if any(t.notebook != "figures" for t in pending):  # new results: the figures are drawn again last
        pending += [t for t in tasks if t.notebook == "figures" and t not in pending]
    pending = _with_lost_runs(pending, every, Path(cwd), log)
    label = f"{preset}" + (f" share {shard[0]}/{shard[1]}" if shard else "")
    log(f"{label}: {len(tasks)} tasks, {len(tasks) - len(pending)} already done, {len(pending)} to run")
    if dry_run:
        for t in pending:
            log(f"  would run {t.name} ({t.notebook}.ipynb)")
        return []
    built = Path(cwd) / results_dir / "records" / ".notebooks"
    for stem in sorted({t.notebook for t in pending}):
        build_notebook(stem, built)
    env_defaults = {
        "JAX_COMPILATION_CACHE_DIR": str(Path.home() / ".cache" / "ulee-repro" / "jax"),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "2",
    }
    for k, v in env_defaults.items():  # kernels inherit the environment: one compile cache across notebooks
        os.environ.setdefault(k, v)
    t_all = time.perf_counter()
    work = _Schedule(pending, [t.name for t in every], records, force, shard is not None, log)
    with stop_on_signals():
        markers = work.run(
            jobs, lambda t: execute(t, records, built, Path(cwd), devices), claim_poll, stale_claim, label
        )
    total = time.perf_counter() - t_all
    summary = dict(
        preset=preset, tasks=len(markers), seconds=total, per_task={m["task"]: m["seconds"] for m in markers}
    )
    if shard:
        summary["shard"] = f"{shard[0]}/{shard[1]}"
    io.write_json(summary, records / (f"last_run.share{shard[0]}of{shard[1]}.json" if shard else "last_run.json"))
    log(f"{label}: ran {len(markers)} tasks in {total / 60:.1f} min")
    return markers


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
        where = shares(every, plan, shard[1])
        tasks = [t for t in tasks if where.get(t.name, shard[0]) == shard[0]]
    return tasks


class _Schedule:
    """One worker's pass over its pending tasks: in plan order, each once its dependencies are done here,
    claimed before it runs, skipped when another worker's marker appears, waited for while another worker
    holds it."""

    def __init__(self, pending: list[Task], every: list[str], records: Path, force: bool, sharded: bool, log):
        self.pending, self.every, self.records = pending, every, records
        self.force, self.sharded, self.log = force, sharded, log
        self.names = {t.name for t in pending}
        self.done: set[str] = set()
        self.skipped: set[str] = set()
        self.held: set[str] = set()  # claimed by another worker: waited for (its marker, or its claim taken over)
        self.rerun = {t.name for t in pending if self.is_done(t.name)}  # --force, a lost run, the figures
        self.bar = None

    def is_done(self, name: str) -> bool:
        return (self.records / f"{name}.done.json").exists()

    def blocked(self, t: Task) -> bool:
        """A dependency that cannot run here."""
        return any(d in self.skipped for d in t.after)

    def ready_to_run(self, t: Task) -> bool:
        if t.notebook == "figures" and self.sharded:  # every share's results first
            return all(self.is_done(n) for n in self.every if n != t.name)
        return all(d not in self.names or d in self.done for d in t.after)

    def finished_elsewhere(self, name: str) -> bool:
        """Another worker ran it since this worker listed its tasks: its marker is there (never with --force)."""
        if self.force or name in self.rerun or not self.is_done(name):
            return False
        self.done.add(name)
        self.held.discard(name)
        self.bar.update(1)
        self.log(f"  {name}: done by another worker")
        return True

    def run(self, jobs: int, execute_task, claim_poll: float, stale_claim: float, label: str) -> list[dict]:
        from tqdm.auto import tqdm

        markers: list[dict] = []
        self.bar = tqdm(total=len(self.pending), unit="task", desc=f"reproduce ({label})", file=sys.stderr)
        pool = cf.ThreadPoolExecutor(max_workers=jobs)
        running: dict = {}
        try:
            while len(self.done) + len(self.skipped) < len(self.pending):
                self._start_ready(pool, running, jobs, execute_task, stale_claim)
                if not running:
                    if self.held:  # only other workers' tasks (or their dependents) are left: look again later
                        time.sleep(claim_poll)
                    continue
                finished, _ = cf.wait(running.values(), timeout=claim_poll, return_when=cf.FIRST_COMPLETED)
                for name in running:  # heartbeat: a claim refreshed while its task runs is never taken as stale
                    try:
                        os.utime(self.records / f"{name}.claim")
                    except OSError:
                        pass
                for name, fut in list(running.items()):
                    if fut in finished:
                        try:
                            marker = fut.result()  # a failed notebook raises here: its record shows the cell
                        finally:
                            (self.records / f"{name}.claim").unlink(missing_ok=True)
                        markers.append(marker)
                        self.done.add(name)
                        del running[name]
                        self.bar.update(1)
                        self.log(f"  {name}: {marker['seconds']:.0f}s")
        except KeyboardInterrupt:  # stop_on_signals killed the kernels: release the claims, start nothing new
            for name in running:
                (self.records / f"{name}.claim").unlink(missing_ok=True)
            pool.shutdown(wait=False, cancel_futures=True)
            self.bar.close()
            raise
        except BaseException:  # a failed notebook: the others running finish first, as they always did
            pool.shutdown()
            self.bar.close()
            raise
        pool.shutdown()
        self.bar.close()
        return markers

    def _start_ready(self, pool, running: dict, jobs: int, execute_task, stale_claim: float) -> None:
        """Submit every task that may start now, in plan order, while fewer than `jobs` run."""
        for t in self.pending:
            if t.name in self.done or t.name in self.skipped or t.name in running or self.finished_elsewhere(t.name):
                continue
            last = t.notebook == "figures" and self.sharded
            settled = lambda o: o is t or o.name in self.done or o.name in self.skipped
            if last and not all(settled(o) for o in self.pending):
                continue  # decided once this share's own tasks are through
            if self.blocked(t) or (last and not self.ready_to_run(t)):
                self.skipped.add(t.name)
                why = "a dependency runs elsewhere" if self.blocked(t) else "other shares' tasks are not done yet"
                self.log(f"  {t.name}: not run here ({why}); run `--only {t.name}` once they are")
                continue
            if len(running) < jobs and self.ready_to_run(t):
                if not claim(self.records, t.name, stale_claim):
                    if t.name not in self.held:
                        self.log(
                            f"  {t.name}: claimed by another worker ({self.records / (t.name + '.claim')}); waiting"
                        )
                    self.held.add(t.name)
                    continue
                if self.finished_elsewhere(t.name):  # it ended between the marker check and the claim
                    (self.records / f"{t.name}.claim").unlink(missing_ok=True)
                    continue
                self.held.discard(t.name)
                running[t.name] = pool.submit(execute_task, t)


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
        shard = parse_shard(args.shard) if args.shard else None
    except ValueError as e:
        ap.error(str(e))
    if args.list:
        tasks = tasks_for(PLANS[args.preset], args.runs, args.results)
        print("\n".join(listing(PLANS[args.preset], tasks, shard[1] if shard else 1)))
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

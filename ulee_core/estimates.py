"""How long the plan's tasks take: measured rates, each task's estimated device-hours (Snakemake's `runtime`
of its job), the plan's critical path and its makespan on N devices, and the `--list` table. A guide for
planning (docs/performance.md), never a measurement."""

from __future__ import annotations

from ulee_core.plans import Plan, Task, batch_steps, default_budget, preset_facts
from ulee_core.protocols import protocol_spec
from ulee_core.registry import RANDOM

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
            minigrid = protocol_spec(proto).source == "minigrid"
            per_episode = (2560 // 4) * (len(plan.minigrid_envs) or 14) if minigrid else horizon
            steps += runs * eps * per_episode
        points = 1 if p["checkpoint"] == RANDOM.name else max(1, len(p.get("steps") or ()))  # checkpoints evaluated
        return points * steps / rates["eval:random" if p["checkpoint"] == RANDOM.name else "eval"] / 3600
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


def critical_path(tasks: list[Task], plan: Plan) -> tuple[float, list[str]]:
    """The longest chain of dependent tasks by estimated hours: (its hours, its tasks in order). The plan lists a
    task after everything it runs after (plans.tasks_for), so one pass in plan order finds it."""
    best: dict[str, tuple[float, list[str]]] = {}
    for t in tasks:
        missing = [d for d in t.after if d not in best]
        if missing:
            raise ValueError(f"task {t.name!r} runs after {missing}, which the plan lists later or not at all")
        before = max((best[d] for d in t.after), key=lambda x: x[0], default=(0.0, []))
        best[t.name] = (before[0] + estimate_hours(t, plan), [*before[1], t.name])
    return max(best.values(), key=lambda x: x[0], default=(0.0, []))


def makespan(tasks: list[Task], plan: Plan, devices: int) -> float:
    """Hours the plan takes on `devices` machines of the estimates' kind, one task each at a time: a list-
    scheduling simulation over the estimates (a free machine takes the ready task with the longest chain of
    work still behind it). Never below the critical path, nor below the total / devices."""
    if devices < 1:
        raise ValueError(f"devices={devices}: allowed values are integers >= 1")
    hours = {t.name: estimate_hours(t, plan) for t in tasks}
    readers: dict[str, list[str]] = {t.name: [] for t in tasks}
    for t in tasks:
        for d in t.after:
            readers[d].append(t.name)
    tail: dict[str, float] = {}
    for t in reversed(tasks):  # the longest chain from each task to the plan's end, itself included
        tail[t.name] = hours[t.name] + max((tail[r] for r in readers[t.name]), default=0.0)
    waiting = {t.name: len(t.after) for t in tasks}
    ready = [t.name for t in tasks if not t.after]
    running: list[tuple[float, str]] = []  # (finish time, task)
    now, free = 0.0, devices
    while ready or running:
        ready.sort(key=lambda n: -tail[n])
        while free and ready:
            name = ready.pop(0)
            running.append((now + hours[name], name))
            free -= 1
        running.sort()
        now, name = running.pop(0)
        free += 1
        for r in readers[name]:
            waiting[r] -= 1
            if not waiting[r]:
                ready.append(r)
    return now


def listing(plan: Plan, tasks: list[Task], devices=(1, 2, 4, 8, 16, 32)) -> list[str]:
    """--list: every task with its estimate and dependencies, the total, the critical path and the makespan the
    plan allows on each number of devices."""
    lines = [f"{plan.preset}: {len(tasks)} tasks; estimated device-hours from {RATES_BASIS}"]
    width = max(len(t.name) for t in tasks)
    for t in tasks:
        after = ", ".join(t.after) if t.notebook != "figures" else "every other task"
        lines.append(f"  {t.name:<{width}} {estimate_hours(t, plan):9.2f} h  after: {after or '-'}")
    total = sum(estimate_hours(t, plan) for t in tasks)
    hours, chain = critical_path(tasks, plan)
    lines.append(f"  total {total:.1f} device-hours")
    lines.append(f"  critical path {hours:.1f} h ({len(chain)} tasks): {' -> '.join(chain)}")
    spans = ", ".join(f"{n}: {makespan(tasks, plan, n):.1f} h" for n in devices)
    lines.append(f"  makespan on N devices (list scheduling over the estimates) {spans}")
    return lines

"""How long the plan's tasks take and how they split over machines: measured rates, each task's estimated
device-hours, dependency groups and the shares of `--shard I/N`, and the `--list` table. A guide for planning
(docs/performance.md), never a measurement."""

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

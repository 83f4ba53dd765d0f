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

import argparse
import concurrent.futures as cf
import dataclasses
import json
import os
import socket
import sys
import time
from pathlib import Path

from ulee_core import cli, io, registry
from ulee_core import results as results_lib

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = ROOT / "notebooks"
KERNEL = "python3"


@dataclasses.dataclass(frozen=True)
class Task:
    """One notebook execution."""

    name: str
    """Unique id (file names of the record and marker)."""
    notebook: str
    """Notebook stem in notebooks/."""
    params: dict
    """papermill parameters (literals only)."""
    after: tuple[str, ...] = ()
    """Tasks that must finish first (their checkpoints are inputs)."""
    outputs: tuple = ()
    """The results series it writes (Output), which the figures' needs are checked against."""


MAIN_ULEE = "adversarial+bounded"  # ULEE itself (ULEEConfig.ablation)


def ulee_overrides(ablation: str) -> dict:
    """Config overrides of a ULEE variant named as ULEEConfig.ablation ("goal_search+sampling[+sed]")."""
    parts = ablation.split("+")
    if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != "sed"):
        raise ValueError(f"ULEE variant {ablation!r}: expected goal_search+sampling[+sed], e.g. random+uniform")
    out = {"ulee.goal_search": parts[0], "ulee.sampling": parts[1]}
    if len(parts) == 3:
        out["ulee.difficulty"] = "sed"
    return out


@dataclasses.dataclass(frozen=True)
class Pretraining:
    """One pre-training run per benchmark and seed of a plan."""

    method: str
    """"ulee" or "diayn"."""
    mapping: str = "f_counts"
    """Goal mapping."""
    ablation: str = ""
    """ULEE variant (ULEEConfig.ablation; "" = the main method); "" for DIAYN."""
    benchmarks: tuple[str, ...] = ()
    """Only on these benchmarks (() = every benchmark of the plan)."""
    extend_to: tuple[int, ...] = ()
    """Continue the same run past the plan's budget to these batch counts, ascending: one task each, evaluated
    at its end (the plan's protocols) and, at the plan's lead_steps, with the exploration protocol."""

    @property
    def variant(self) -> str:
        return (self.ablation or MAIN_ULEE) if self.method == "ulee" else ""

    @property
    def name(self) -> str:
        v = self.variant.replace("+", "-")
        return f"{self.method}{'-' + v if v and v != MAIN_ULEE.replace('+', '-') else ''}-{self.mapping}"


# per preset (config.preset's values; pipeline imports no JAX): steps per batch, and the budget of a training
# run whose plan says 0 (pre-training / meta-training, fixed-task fine-tuning)
# environments per PPO minibatch of every training run of a preset (config.preset: num_envs / num_minibatches,
# tests/test_faults.py checks it against the configs): --devices must divide it
MINIBATCH_ENVS = {"tiny": 2, "cpu": 16, "paper": 128}
BATCH_STEPS = {"tiny": 4 * 64, "cpu": 64 * 5120, "paper": 2048 * 5120}
DEFAULT_BUDGET = {"tiny": (4 * 64 * 3,) * 2, "cpu": (64 * 5120 * 32,) * 2, "paper": (5_000_000_000, 1_000_000_000)}


@dataclasses.dataclass(frozen=True)
class Plan:
    """What a preset reproduces, and at which sizes."""

    preset: str
    benchmarks: tuple[str, ...]
    seeds: tuple[int, ...]
    pretrain_steps: int  # per pre-training run (0: the preset's budget)
    finetune_steps: int  # per fine-tuning run
    fixed_tasks: int  # Fig. 4 task-set size
    sizes: dict  # protocol -> [runs, episodes]
    pretraining: tuple[Pretraining, ...]
    minigrid_benchmark: str  # whose pre-training runs (and the random policy) the MiniGrid table evaluates
    minigrid_envs: tuple[str, ...] = ()  # () = all 14
    meta_steps: int = 0  # per meta fine-tuning run (0: = finetune_steps)
    meta_from: tuple[Pretraining, ...] = (Pretraining("ulee"),)  # Fig. 5: RL2 from these (and from scratch)
    finetune: bool = True  # Fig. 4 runs (PPO, RND, from ULEE and from DIAYN (f_counts))
    finetune_seeds: tuple[int, ...] = ()  # seeds of the Fig. 4 and Fig. 5 runs (() = every seed)
    keep_every: int = 1  # evaluation points: every n-th batch's checkpoint (and batch 0)
    budget_note: str = ""  # what the plan's sizes mean (shown by --list)
    lead_steps: tuple[int, ...] = ()  # batches at which an extended run's exploration is measured (the lead curve)
    finetune_from: int = 0  # pre-training batch Figs. 4 and 5 start from (0: the plan's budget, pretrain_batches)
    finetune_eval: tuple[int, ...] = ()  # fine-tuning batches evaluated (() = every kept checkpoint)
    devices: int = 0  # devices the notebooks split environments over unless --devices says (0: all they see)

    @property
    def finetune_batches(self) -> int:
        return max(1, round(self.finetune_steps / BATCH_STEPS[self.preset]))

    @property
    def meta_batches(self) -> int:
        return max(1, round((self.meta_steps or self.finetune_steps) / BATCH_STEPS[self.preset]))

    @property
    def pretrain_batches(self) -> int:
        """Batches of a pre-training run at the plan's budget (config.TrainConfig.num_batches' rounding)."""
        return max(1, round((self.pretrain_steps or DEFAULT_BUDGET[self.preset][0]) / BATCH_STEPS[self.preset]))

    def __post_init__(self):
        for p in self.pretraining:
            stages = (self.pretrain_batches, *p.extend_to)
            if list(stages) != sorted(set(stages)):
                raise ValueError(
                    f"Plan {self.preset}: {p.name} extend_to={p.extend_to} must ascend past the "
                    f"plan's {self.pretrain_batches} batches"
                )
            kept = {0, *stages} | set(range(0, stages[-1] + 1, self.keep_every))
            missing = sorted(set(self.lead_steps) - kept) if p.extend_to else []
            if missing:
                raise ValueError(
                    f"Plan {self.preset}: lead_steps {missing} are not kept checkpoints of {p.name} "
                    f"(keep_every={self.keep_every})"
                )
        for p in self.pretraining + self.meta_from:
            if p.method == "ulee":
                ulee_overrides(p.variant)
            unknown = set(p.benchmarks) - set(self.benchmarks)
            if unknown:
                raise ValueError(f"Plan {self.preset}: {p.name} names benchmarks {sorted(unknown)} not in the plan")
        sources = [p for p in self.pretraining if (p.method, p.variant, p.mapping) in FINETUNE_SOURCES]
        for p in sources + [q for q in self.pretraining for m in self.meta_from if q.name == m.name]:
            stages = (self.pretrain_batches, *p.extend_to)
            if self.finetune_from and self.finetune_from not in stages:
                raise ValueError(
                    f"Plan {self.preset}: finetune_from={self.finetune_from} is not a budget of {p.name} "
                    f"(allowed values: {list(stages)})"
                )
        late = [b for b in self.finetune_eval if b > min(self.finetune_batches, self.meta_batches)]
        if late:
            raise ValueError(f"Plan {self.preset}: finetune_eval {late} lies past the fine-tuning runs' budget")
        if self.minigrid_benchmark not in self.benchmarks:
            raise ValueError(
                f"Plan {self.preset}: minigrid_benchmark={self.minigrid_benchmark!r} not in its benchmarks"
            )

    def pretraining_on(self, benchmark: str) -> tuple[Pretraining, ...]:
        return tuple(p for p in self.pretraining if not p.benchmarks or benchmark in p.benchmarks)


PAPER_BENCHMARKS = ("4rooms-trivial", "4rooms-small", "6rooms-small")
# Fig. 4's runs: (method, the pre-training run it starts from (method, variant, mapping), or None: from scratch)
FINETUNE_METHODS = (
    ("ppo", None),
    ("rnd", None),
    ("finetune_meta", ("ulee", MAIN_ULEE, "f_counts")),
    ("finetune_diayn", ("diayn", "", "f_counts")),
)
FINETUNE_SOURCES = {src for _, src in FINETUNE_METHODS if src}
ULEE_ABLATIONS = ("random+bounded", "adversarial+uniform", "random+uniform", "adversarial+bounded+sed")

PLANS = {
    # seconds per task: the notebook tests and a smoke run of the whole pipeline
    "tiny": Plan(
        "tiny",
        ("4rooms-small",),
        (0,),
        4 * 64 * 2,
        4 * 64,
        4,
        {
            "exploration": [8, 20],
            "adaptation": [8, 30],
            "minigrid": [4, 3],
            "pretrain": [4, 25],  # the size of tests/test_baselines.py's curve: one compiled program for both
            "finetune": [4, 30],
            "meta_finetune": [8, 25],
        },
        (Pretraining("ulee"), Pretraining("ulee", "f_grid"), Pretraining("diayn"), Pretraining("diayn", "f_grid")),
        "4rooms-small",
        ("Empty-8x8", "DoorKey-5x5"),
    ),
    # step 11's CPU-scale evidence (docs/cpu-scale.md): 4Rooms-Trivial, 3 seeds, ULEE, its uniform-sampling
    # ablation, DIAYN and the random policy at the sizes an 8 CPU-hour budget on 2 cores allows
    "cpu": Plan(
        "cpu",
        ("4rooms-trivial",),
        (0, 1, 2),
        64 * 5120 * 32,
        64 * 5120 * 8,
        64,
        {
            "exploration": [1024, 20],
            "adaptation": [1024, 30],
            "minigrid": [16, 30],
            "pretrain": [256, 25],
            "finetune": [64, 30],
            "meta_finetune": [64, 25],
        },
        (
            Pretraining("ulee", extend_to=(96,)),
            Pretraining("ulee", ablation="adversarial+uniform"),
            Pretraining("diayn", extend_to=(96,)),
            Pretraining("ulee", ablation="adversarial+learning_progress"),
        ),
        "4rooms-trivial",
        keep_every=8,
        lead_steps=(8, 16, 32, 48, 64),  # with the 96-batch evaluation: the lead over pre-training (3x budget)
        # Figs. 4 and 5 at CPU scale: 8 batches (2.6M steps) from the 96-batch pre-training runs, every seed
        finetune_from=96,
        finetune_eval=(0, 1, 2, 4, 8),
        # 2 virtual CPU devices: 1.68x evaluation, 1.20x RL2 and 1.16x ULEE training on a 2-core host
        # (docs/performance.md, "Step 15")
        devices=2,
    ),
    # the paper's configuration unchanged (one GPU per run), every benchmark, ablation and seed, plus the
    # learning-progress sampling scheme the paper proposes as future work
    "paper": Plan(
        "paper",
        PAPER_BENCHMARKS,
        (0, 1, 2, 3),
        0,
        1_000_000_000,
        2048,
        {
            "exploration": [16_384, 20],
            "adaptation": [16_384, 30],
            "minigrid": [2048, 30],
            "pretrain": [1024, 25],
            "finetune": [2048, 30],
            "meta_finetune": [1024, 25],
        },
        (
            Pretraining("ulee"),
            *(Pretraining("ulee", ablation=a) for a in ULEE_ABLATIONS),
            Pretraining("ulee", ablation="adversarial+learning_progress"),
            Pretraining("diayn"),
            Pretraining("ulee", "f_grid", benchmarks=("4rooms-small",)),
            Pretraining("diayn", "f_grid", benchmarks=("4rooms-small",)),
        ),
        "4rooms-small",
        meta_steps=5_000_000_000,
        meta_from=(Pretraining("ulee"), Pretraining("ulee", "f_grid", benchmarks=("4rooms-small",))),
        keep_every=10,
    ),
}


def run_dir_of(plan: Plan, runs_dir: str, method: str, mapping: str, seed: int, benchmark: str = "", ablation=""):
    """The pre-training notebook's run directory (registry.run_dir_name; ULEE's variant, main by default)."""
    abl = (ablation or MAIN_ULEE) if method == "ulee" else ""
    bench = benchmark or plan.benchmarks[0]
    return str(Path(runs_dir) / plan.preset / registry.run_dir_name(method, abl, mapping, bench, seed))


@dataclasses.dataclass(frozen=True)
class Output:
    """One results series a task writes: what the figures select on (ulee_core.figures.Series)."""

    protocol: str
    method: str  # results method id ("random", "ulee", "diayn", "ppo", "rnd", "rl2")
    ablation: str
    mapping: str
    benchmark: str  # where it was trained (the random policy: where it was evaluated; "" for its MiniGrid runs)
    seed: int


def _readers_follow_their_run(tasks: list[Task]) -> list[Task]:
    """Each pre-training run followed at once by the tasks that read only its checkpoint (its evaluation first,
    then fine-tuning from it). One worker runs the first ready task in plan order, so a sweep stopped part-way
    (a session's end) leaves evaluated runs, and a run's checkpoint, which git does not keep, is used while the
    machine still has it."""
    readers: dict[str, list[Task]] = {}
    for t in tasks:
        if len(t.after) == 1:
            readers.setdefault(t.after[0], []).append(t)
    placed = {r.name for rs in readers.values() for r in rs}
    out = []
    for t in tasks:
        if t.name not in placed:
            out += [t, *readers.get(t.name, [])]
    return out


def _stage_task(pretrain_task: str, batches: int, plan_batches: int) -> str:
    """The task that trains a pre-training run to `batches` (0 or the plan's budget: the run's own task; a
    larger count: the task that continued it there)."""
    if not batches or batches == plan_batches:
        return pretrain_task
    stem, _, seed = pretrain_task.rpartition("-")
    return f"{stem}-b{batches}-{seed}"


def tasks_for(plan: Plan, runs_dir="runs", results_dir="results") -> list[Task]:
    common = dict(preset=plan.preset, runs_dir=runs_dir, results_dir=results_dir, progress=False)
    tasks: list[Task] = []
    mg = list(plan.minigrid_envs)
    xland = ["exploration", "adaptation"]
    for seed in plan.seeds:
        s = f"seed{seed}"
        for bench in plan.benchmarks:
            b = "" if len(plan.benchmarks) == 1 else f"-{bench}"
            with_mg = lambda protos: protos + (["minigrid"] if bench == plan.minigrid_benchmark else [])
            ev = dict(
                results_dir=results_dir,
                benchmark=bench,
                sizes=plan.sizes,
                minigrid_envs=mg,
                progress=False,
                seed=seed,
                preset=plan.preset,
            )
            protos = with_mg(list(xland))
            rand_out = tuple(Output(pr, "random", "", "", bench if pr != "minigrid" else "", seed) for pr in protos)
            # the random policy first (minutes): each run's evaluation below has its baseline once it ends
            tasks.append(
                Task(
                    f"evaluate-random{b}-{s}", "evaluate", dict(ev, checkpoint="random", protocols=protos), (), rand_out
                )
            )
            pre = {}
            for p in plan.pretraining_on(bench):
                name = f"pretrain-{p.name}{b}-{s}"
                runs, eps = plan.sizes["pretrain"]
                over = ulee_overrides(p.variant) if p.method == "ulee" and p.variant != MAIN_ULEE else {}
                out = Output("pretrain", p.method, p.variant, p.mapping, bench, seed)
                tasks.append(
                    Task(
                        name,
                        "pretrain",
                        dict(
                            common,
                            benchmark=bench,
                            method=p.method,
                            goal_mapping=p.mapping,
                            overrides=over,
                            seed=seed,
                            total_steps=plan.pretrain_steps,
                            keep_every=plan.keep_every,
                            curve_runs=runs,
                            curve_episodes=eps,
                        ),
                        outputs=(out,),
                    )
                )
                rd = run_dir_of(plan, runs_dir, p.method, p.mapping, seed, bench, p.variant)
                pre[(p.method, p.variant, p.mapping)] = (name, rd)
                for batches in p.extend_to:  # the same run continued: a task of its own, right after it
                    params = dict(tasks[-1].params, total_steps=batches * BATCH_STEPS[plan.preset])
                    tasks.append(Task(f"pretrain-{p.name}{b}-b{batches}-{s}", "pretrain", params, outputs=(out,)))
            for p in plan.pretraining_on(bench):
                dep, rd = pre[(p.method, p.variant, p.mapping)]
                outs = tuple(Output(pr, p.method, p.variant, p.mapping, bench, seed) for pr in protos)
                ev_run = dict(ev, checkpoint=rd, protocols=protos)
                stages = [(dep, plan.pretrain_batches)]
                stages += [(f"pretrain-{p.name}{b}-b{n}-{s}", n) for n in p.extend_to]
                for stage, batches in stages:  # each budget evaluated at its own checkpoint
                    label = stage.removeprefix("pretrain-")
                    tasks.append(Task(f"evaluate-{label}", "evaluate", dict(ev_run, steps=[batches]), (stage,), outs))
                if p.extend_to and plan.lead_steps:  # the lead curve: exploration at the earlier checkpoints
                    steps = [x for x in plan.lead_steps if x < p.extend_to[-1]]
                    lead_out = (Output("exploration", p.method, p.variant, p.mapping, bench, seed),)
                    lead_params = dict(ev, checkpoint=rd, protocols=["exploration"], steps=steps)
                    tasks.append(
                        Task(f"lead-{dep.removeprefix('pretrain-')}", "evaluate", lead_params, (stage,), lead_out)
                    )
            tuned = not plan.finetune_seeds or seed in plan.finetune_seeds
            # Figs. 4 and 5: task names carry their budget (-ft<batches>) and, from a longer pre-training run than
            # the plan's, its batch (-b<n>), so that a plan whose fine-tuning changed never skips them as done
            from_b = f"-b{plan.finetune_from}" if plan.finetune_from else ""
            init = dict(init_step=plan.finetune_from) if plan.finetune_from else {}
            evals = dict(eval_steps=list(plan.finetune_eval), keep_every=1) if plan.finetune_eval else {}

            def source(key):  # (the task that trains the pre-training run to finetune_from, its run directory)
                return _stage_task(pre[key][0], plan.finetune_from, plan.pretrain_batches), pre[key][1]

            if plan.finetune and tuned:
                runs, eps = plan.sizes["finetune"]
                ft = dict(
                    common,
                    benchmark=bench,
                    kind="fixed",
                    seed=seed,
                    total_steps=plan.finetune_steps,
                    eval_runs=runs,
                    eval_episodes=eps,
                    **{"keep_every": plan.keep_every, **evals},
                )
                ft_b = f"-ft{plan.finetune_batches}"
                for method, src in FINETUNE_METHODS:
                    if src and src not in pre:
                        continue
                    out = Output("finetune", *(src or (method, "", "")), bench, seed)
                    if src:
                        dep, rd = source(src)
                        name, params = f"finetune-{method}{from_b}{ft_b}{b}-{s}", dict(ft, init_from=rd, **init)
                    else:
                        dep, name, params = None, f"finetune-{method}{ft_b}{b}-{s}", dict(ft, init_from="")
                    tasks.append(Task(name, "finetune", dict(params, method=method), (dep,) if dep else (), (out,)))
            runs, eps = plan.sizes["meta_finetune"]
            mf = dict(
                common,
                benchmark=bench,
                kind="meta",
                method="rl2",
                seed=seed,
                total_steps=plan.meta_steps or plan.finetune_steps,
                eval_runs=runs,
                eval_episodes=eps,
                **{"keep_every": plan.keep_every, **evals},
            )
            mt_b = f"-ft{plan.meta_batches}"
            meta = [p for p in plan.meta_from if (not p.benchmarks or bench in p.benchmarks) and tuned]
            if meta:
                out = Output("meta_finetune", "rl2", "", "", bench, seed)
                params = dict(mf, init_from="")
                tasks.append(Task(f"meta-rl2-scratch{mt_b}{b}-{s}", "finetune", params, (), (out,)))
            for p in meta:
                dep, rd = source((p.method, p.variant, p.mapping))
                out = Output("meta_finetune", p.method, p.variant, p.mapping, bench, seed)
                suffix = "ulee" if p.mapping == "f_counts" and p.variant == MAIN_ULEE else p.name
                name = f"meta-rl2-{suffix}{from_b}{mt_b}{b}-{s}"
                tasks.append(Task(name, "finetune", dict(mf, init_from=rd, **init), (dep,), (out,)))
    tasks = _readers_follow_their_run(tasks)
    tasks.append(
        Task(
            "figures",
            "figures",
            dict(results_dir=results_dir, preset=plan.preset, figures_dir=f"figures/{plan.preset}"),
            tuple(t.name for t in tasks),
        )
    )
    return tasks


# Measured rates behind `--list`'s estimates: steps per second of one 2-core CPU host (docs/performance.md,
# step 9, one machine and window; machines of this kind differ up to 3x). Training counts policy steps at the
# cpu preset's 64 environments; DIAYN (f_counts) and RND were not measured alone and use RL2's rate. No GPU
# figure has been measured yet, so paper-preset estimates are CPU-hours too.
PAPER_NET_RATES = {
    "rl2": 5_400.0,
    "ppo": 5_400.0,
    "rnd": 5_400.0,
    "finetune_meta": 5_400.0,
    "finetune_diayn": 5_400.0,
    "ulee": 4_000.0,
    "diayn": 5_400.0,
    "diayn:f_grid": 2_228.0,
    "eval": 10_000.0,  # the paper network acting (bench/eval_speed.py)
    "eval:random": 115_000.0,
}
# the cpu preset's smaller network (step 11's sweep, docs/cpu-scale.md): ULEE 41.3 s per 327,680-step batch;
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
EPISODE_STEPS = 256  # XLand episodes; an upper bound per episode (goals reached end episodes earlier)


def estimate_hours(task: Task, plan: Plan) -> float:
    """Device-hours of a task from RATES: its training steps over the method's rate, plus its evaluation steps
    (runs x episodes x EPISODE_STEPS at every evaluation point; MiniGrid episodes at a quarter of their 2,560-step
    horizon) over the evaluation rate. A guide for scheduling, not a measurement."""
    p = task.params
    rates = RATES[plan.preset]
    if task.notebook == "figures":
        return 0.0
    if task.notebook == "evaluate":
        steps = 0
        for proto in p["protocols"]:
            runs, eps = plan.sizes[proto]
            per_episode = (2560 // 4) * (len(plan.minigrid_envs) or 14) if proto == "minigrid" else EPISODE_STEPS
            steps += runs * eps * per_episode
        points = 1 if p["checkpoint"] == "random" else max(1, len(p.get("steps") or ()))  # checkpoints evaluated
        return points * steps / rates["eval:random" if p["checkpoint"] == "random" else "eval"] / 3600
    fixed = p.get("kind") == "fixed"
    train = int(p.get("total_steps") or DEFAULT_BUDGET[plan.preset][int(fixed)])
    rate = rates.get(f"{p['method']}:{p.get('goal_mapping')}", rates[p["method"]])
    points = train // BATCH_STEPS[plan.preset] // max(1, int(p.get("keep_every", 1))) + 1
    points = len(p["eval_steps"]) if p.get("eval_steps") else points  # fine-tuning evaluated at chosen batches
    if task.notebook == "pretrain":
        runs, eps = p.get("curve_runs", 0), p.get("curve_episodes", 0)
    else:
        runs, eps = p.get("eval_runs", 0), p.get("eval_episodes", 0)
    evals = points * runs * eps * EPISODE_STEPS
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
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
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


def relativize_record(path: Path, cwd: Path) -> None:
    """Rewrite absolute machine paths in a record (papermill's input/output paths, warnings' file paths) as
    paths relative to the run's working directory (the repository), so records carry no machine paths."""
    text = Path(path).read_text()
    for prefix in sorted({str(Path(cwd).resolve()), str(ROOT)}, key=len, reverse=True):
        text = text.replace(prefix + "/", "").replace(prefix, ".")
    io.write_text(path, text)


DEVICE_NOTEBOOKS = ("pretrain", "finetune", "evaluate")  # the notebooks that take `devices`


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
    t0 = time.perf_counter()
    try:
        pm.execute_notebook(
            built / f"{task.notebook}.ipynb",
            running,
            parameters=params,
            kernel_name=KERNEL,
            cwd=str(cwd),
            progress_bar=False,
            log_output=False,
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
    pre-training run has to train it again first."""
    by_name = {t.name: t for t in every}
    again = {}
    for t in pending:
        path = t.params.get("checkpoint") or t.params.get("init_from")
        if not path or path == "random" or (cwd / path / "done.json").exists():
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
    if devices is None:  # the plan's own choice (measured per preset)
        devices = PLANS[preset].devices
    if devices < 0:
        raise ValueError(f"devices={devices}: allowed values are 0 (all) or a positive device count")
    allowed = [d for d in range(1, MINIBATCH_ENVS[preset] + 1) if MINIBATCH_ENVS[preset] % d == 0]
    if devices and devices not in allowed:
        raise ValueError(
            f"--devices {devices}: the {preset} preset's PPO minibatches of {MINIBATCH_ENVS[preset]} environments "
            f"split evenly over {allowed} devices only"
        )
    plan = PLANS[preset]
    tasks = tasks_for(plan, runs_dir, results_dir)
    every = [t.name for t in tasks]
    if only:
        unknown = sorted(set(only) - set(every))
        if unknown:
            raise ValueError(f"unknown task(s) {unknown}; allowed values: {every}")
        tasks = [t for t in tasks if t.name in only]
    if shard is not None:
        where = shares(tasks_for(plan, runs_dir, results_dir), plan, shard[1])
        tasks = [t for t in tasks if where.get(t.name, shard[0]) == shard[0]]
    records = Path(cwd) / results_dir / "records" / preset
    moved = results_lib.migrate_flat_layout(Path(cwd) / results_dir, log=lambda *_: None)
    if moved:  # results of the layout before presets had their own roots: moved (bytes unchanged) to their keys
        log(f"moved {len(moved)} results files to <results>/<preset>/ (docs/results-schema.md)")
    is_done = lambda name: (records / f"{name}.done.json").exists()
    pending = [t for t in tasks if force or not is_done(t.name)]
    if any(t.notebook != "figures" for t in pending):  # new results: the figures are drawn again last
        pending += [t for t in tasks if t.notebook == "figures" and t not in pending]
    pending = _with_lost_runs(pending, tasks_for(plan, runs_dir, results_dir), Path(cwd), log)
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
    names = {t.name for t in pending}
    done, skipped, markers, t_all = set(), set(), [], time.perf_counter()
    held: set[str] = set()  # claimed by another worker: waited for (its marker, or its claim taken over)
    rerun = {t.name for t in pending if is_done(t.name)}  # run again on purpose (--force, a lost run, the figures)
    from tqdm.auto import tqdm

    bar = tqdm(total=len(pending), unit="task", desc=f"reproduce ({label})", file=sys.stderr)

    def blocked(t: Task) -> bool:
        """A dependency that cannot run here."""
        return any(d in skipped for d in t.after)

    def ready_to_run(t: Task) -> bool:
        if t.notebook == "figures" and shard is not None:  # every share's results first
            return all(is_done(n) for n in every if n != t.name)
        return all(d not in names or d in done for d in t.after)

    def finished_elsewhere(name: str) -> bool:
        """Another worker ran it since this worker listed its tasks: its marker is there (never with --force)."""
        if force or name in rerun or not is_done(name):
            return False
        done.add(name)
        held.discard(name)
        bar.update(1)
        log(f"  {name}: done by another worker")
        return True

    with cf.ThreadPoolExecutor(max_workers=jobs) as pool:
        running: dict = {}
        while len(done) + len(skipped) < len(pending):
            for t in pending:
                if t.name in done or t.name in skipped or t.name in running or finished_elsewhere(t.name):
                    continue
                last = t.notebook == "figures" and shard is not None
                if last and any(o.name not in done and o.name not in skipped for o in pending if o is not t):
                    continue  # decided once this share's own tasks are through
                if blocked(t) or (last and not ready_to_run(t)):
                    skipped.add(t.name)
                    why = "a dependency runs elsewhere" if blocked(t) else "other shares' tasks are not done yet"
                    log(f"  {t.name}: not run here ({why}); run `--only {t.name}` once they are")
                    continue
                if len(running) < jobs and ready_to_run(t):
                    if not claim(records, t.name, stale_claim):
                        if t.name not in held:
                            log(f"  {t.name}: claimed by another worker ({records / (t.name + '.claim')}); waiting")
                        held.add(t.name)
                        continue
                    if finished_elsewhere(t.name):  # it ended between the marker check and the claim
                        (records / f"{t.name}.claim").unlink(missing_ok=True)
                        continue
                    held.discard(t.name)
                    running[t.name] = pool.submit(execute, t, records, built, Path(cwd), devices)
            if not running:
                if held:  # only other workers' tasks (or their dependents) are left: look again in a while
                    time.sleep(claim_poll)
                continue
            finished, _ = cf.wait(running.values(), timeout=claim_poll, return_when=cf.FIRST_COMPLETED)
            for name in running:  # heartbeat: a claim refreshed while its task runs is never taken as stale
                try:
                    os.utime(records / f"{name}.claim")
                except OSError:
                    pass
            for name, fut in list(running.items()):
                if fut in finished:
                    try:
                        marker = fut.result()  # a failed notebook raises here: its record shows the cell
                    finally:
                        (records / f"{name}.claim").unlink(missing_ok=True)
                    markers.append(marker)
                    done.add(name)
                    del running[name]
                    bar.update(1)
                    log(f"  {name}: {marker['seconds']:.0f}s")
    bar.close()
    total = time.perf_counter() - t_all
    summary = dict(
        preset=preset, tasks=len(markers), seconds=total, per_task={m["task"]: m["seconds"] for m in markers}
    )
    if shard:
        summary["shard"] = f"{shard[0]}/{shard[1]}"
    io.write_json(summary, records / (f"last_run.share{shard[0]}of{shard[1]}.json" if shard else "last_run.json"))
    log(f"{label}: ran {len(markers)} tasks in {total / 60:.1f} min")
    return markers


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m ulee_core.pipeline", description=__doc__.split("\n")[0])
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

"""What the batch reproduction runs: each preset's plan (its benchmarks, seeds, budgets, evaluation sizes and
pre-training runs) and the notebook tasks it expands into, with their dependencies and the results series each
writes. No JAX, no execution: ulee_core.pipeline runs these tasks; ulee_core.figures' needs are tested
against them.
"""

from __future__ import annotations

import dataclasses
import functools
import re

from ulee_core import benchmarks, config, notebook_params, registry
from ulee_core.protocols import PROTOCOLS, final_protocols, protocol_spec
from ulee_core.registry import RANDOM
from ulee_core.results import Output, RunKey


@dataclasses.dataclass(frozen=True)
class Task:
    """One notebook execution."""

    name: str
    """Unique id (file names of the record and marker)."""
    notebook: str
    """Notebook stem in notebooks/."""
    params: notebook_params.TaskParams
    """Its notebook's parameters, typed (a dict given here is checked against the notebook's parameters cell
    and kept as a TaskParams: a misspelled name or a wrong kind fails when the plan is built)."""
    after: tuple[str, ...] = ()
    """Tasks that must finish first (their checkpoints are inputs)."""
    outputs: tuple = ()
    """The results series it writes (Output), which the figures' needs are checked against."""

    def __post_init__(self):
        if not isinstance(self.params, notebook_params.TaskParams) or self.params.notebook != self.notebook:
            object.__setattr__(self, "params", notebook_params.TaskParams(self.notebook, self.params))


MAIN_ULEE = config.MAIN_ULEE


@dataclasses.dataclass(frozen=True)
class Pretraining:
    """One pre-training run per benchmark and seed of a plan."""

    method: str
    """A pre-training method of the registry ("ulee", "diayn")."""
    mapping: str = "f_counts"
    """Goal mapping."""
    ablation: str = ""
    """The method's variant (config.variant_overrides; ULEE's ablation); "" = its main variant."""
    benchmarks: tuple[str, ...] = ()
    """Only on these benchmarks (() = every benchmark of the plan)."""
    extend_to: tuple[int, ...] = ()
    """Continue the same run past the plan's budget to these batch counts, ascending: one task each, evaluated
    at its end (the plan's protocols) and, at the plan's lead_steps, with the exploration protocol."""

    @property
    def variant(self) -> str:
        return self.ablation or config.main_variant(self.method)

    @property
    def is_main(self) -> bool:
        return self.variant == config.main_variant(self.method)

    @property
    def overrides(self) -> dict:
        """The config overrides of its variant ({} for the main one)."""
        return {} if self.is_main else config.variant_overrides(self.method, self.variant)

    @property
    def name(self) -> str:
        v = self.variant.replace("+", "-")
        return f"{self.method}{'' if self.is_main else '-' + v}-{self.mapping}"


def preset_facts(preset: str, method: str = "rl2") -> config.TrainConfig:
    """The preset's training configuration (a method's; the plan's sizes are read from it, never restated)."""
    return _preset(preset, method)


@functools.cache
def _preset(preset: str, method: str) -> config.TrainConfig:
    return config.preset(method, preset)


# per preset: what one job of the plan asks of its machine (a cpu job uses the whole 2-core host; a paper job one
# GPU and its host's share of CPUs and memory): Snakemake's threads / mem_mb / gpu resources (ulee_core.workflow)
RESOURCES = {
    "tiny": dict(threads=2, mem_mb=4_000, gpus=0),
    "cpu": dict(threads=2, mem_mb=12_000, gpus=0),
    "paper": dict(threads=8, mem_mb=64_000, gpus=1),
}


def rule_name(task: str) -> str:
    """A task name as an identifier (its Snakemake rule): letters, digits and underscores
    ("pretrain-ulee-f_counts-b96-seed0" -> "pretrain_ulee_f_counts_b96_seed0")."""
    return "t_" + re.sub(r"\W", "_", task) if task[:1].isdigit() else re.sub(r"\W", "_", task)


def batch_steps(preset: str) -> int:
    """Environment steps of one batch of a preset's runs (its pre-training and its fixed-task runs alike)."""
    return preset_facts(preset).steps_per_batch


def default_budget(preset: str, fixed_tasks: bool) -> int:
    """The budget of a preset's training run whose plan says 0: pre-training / meta-training, or fixed-task."""
    return preset_facts(preset, "ppo" if fixed_tasks else "rl2").total_steps


def minibatch_envs(preset: str) -> int:
    """Environments per PPO minibatch of every training run of a preset: --devices must divide it."""
    c = preset_facts(preset)
    return c.batch_envs // c.ppo.num_minibatches


@dataclasses.dataclass(frozen=True)
class Plan:
    """What a preset reproduces, and at which sizes."""

    preset: str
    benchmarks: tuple[str, ...]
    seeds: tuple[int, ...]
    pretrain_steps: int  # per pre-training run (0: the preset's budget)
    finetune_steps: int  # per fine-tuning run
    fixed_tasks: int  # Fig. 4 task-set size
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
    environments_figure: bool = True  # Fig. 1: the paper benchmarks' environments at s0 (no training behind it)
    calibration_steps: tuple[int, ...] = ()  # checkpoints of each main ULEE run whose d_hat is calibrated
    calibration_rounds: int = 8  # calibration goals per checkpoint: rounds x the preset's environments per batch

    @property
    def sizes(self) -> dict[str, list[int]]:
        """protocol -> [runs, episodes] in this plan (read from the protocols' rows, never restated)."""
        return {name: list(spec.size(self.preset)) for name, spec in PROTOCOLS.items()}

    @property
    def finetune_batches(self) -> int:
        return max(1, round(self.finetune_steps / batch_steps(self.preset)))

    @property
    def meta_batches(self) -> int:
        return max(1, round((self.meta_steps or self.finetune_steps) / batch_steps(self.preset)))

    @property
    def pretrain_batches(self) -> int:
        """Batches of a pre-training run at the plan's budget (config.TrainConfig.num_batches' rounding)."""
        return max(1, round((self.pretrain_steps or default_budget(self.preset, False)) / batch_steps(self.preset)))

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
            config.variant_overrides(p.method, p.variant)  # an unknown variant fails here, naming the form
            own = f"+dp-{config.preset_schedule(self.preset)}" if p.method == "ulee" else None
            if own and p.variant.endswith(own):  # its runs would be named without it: say the plain variant
                raise ValueError(
                    f"Plan {self.preset}: {p.name} names the preset's own predictor schedule; "
                    f"allowed values: {p.variant.removesuffix(own)!r}"
                )
            unknown = set(p.benchmarks) - set(self.benchmarks)
            if unknown:
                raise ValueError(f"Plan {self.preset}: {p.name} names benchmarks {sorted(unknown)} not in the plan")
        have = {(p.method, p.variant, p.mapping) for p in self.pretraining}
        needed = [(m.name, (m.method, m.variant, m.mapping)) for m in self.meta_from]
        needed += [(f"{s[0]} ({s[2]}) for fine-tuning", s) for s in sorted(FINETUNE_SOURCES) if self.finetune]
        lacking = [name for name, key in needed if key not in have]
        if lacking:
            raise ValueError(
                f"Plan {self.preset}: {lacking} start from pre-training runs the plan does not have "
                f"(its pretraining: {[p.name for p in self.pretraining]}); add them, or set meta_from / finetune"
            )
        sources = [p for p in self.pretraining if (p.method, p.variant, p.mapping) in FINETUNE_SOURCES]
        for p in sources + [q for q in self.pretraining for m in self.meta_from if q.name == m.name]:
            stages = (self.pretrain_batches, *p.extend_to)
            if self.finetune_from and self.finetune_from not in stages:
                raise ValueError(
                    f"Plan {self.preset}: finetune_from={self.finetune_from} is not a budget of {p.name} "
                    f"(allowed values: {list(stages)})"
                )
        for p in self.calibrated:
            stages = (self.pretrain_batches, *p.extend_to)
            kept = {0, *stages} | set(range(0, stages[-1] + 1, self.keep_every))
            missing = sorted(set(self.calibration_steps) - kept)
            if missing:
                raise ValueError(
                    f"Plan {self.preset}: calibration_steps {missing} are not kept checkpoints of {p.name} "
                    f"(allowed values: {sorted(kept)})"
                )
        late = [b for b in self.finetune_eval if b > min(self.finetune_batches, self.meta_batches)]
        if late:
            raise ValueError(f"Plan {self.preset}: finetune_eval {late} lies past the fine-tuning runs' budget")
        if self.minigrid_benchmark not in self.benchmarks:
            raise ValueError(
                f"Plan {self.preset}: minigrid_benchmark={self.minigrid_benchmark!r} not in its benchmarks"
            )

    @property
    def calibrated(self) -> tuple[Pretraining, ...]:
        """The pre-training runs whose Difficulty Predictor is calibrated: ULEE itself, each mapping."""
        if not self.calibration_steps:
            return ()
        return tuple(p for p in self.pretraining if p.method == "ulee" and p.is_main)

    def pretraining_on(self, benchmark: str) -> tuple[Pretraining, ...]:
        return tuple(p for p in self.pretraining if not p.benchmarks or benchmark in p.benchmarks)


PAPER_BENCHMARKS = tuple(benchmarks.BENCHMARKS)  # in the paper's order
# Fig. 4's runs: (method, the pre-training run it starts from (method, variant, mapping), or None: from scratch)
FINETUNE_METHODS = (
    ("ppo", None),
    ("rnd", None),
    ("finetune_meta", ("ulee", MAIN_ULEE, "f_counts")),
    ("finetune_diayn", ("diayn", "", "f_counts")),
)
FINETUNE_SOURCES = {src for _, src in FINETUNE_METHODS if src}
ULEE_ABLATIONS = config.ULEE_ABLATIONS
LEARNING_PROGRESS = config.ULEE_LEARNING_PROGRESS

PLANS = {
    # seconds per task: the notebook tests and a smoke run of the whole pipeline
    "tiny": Plan(
        "tiny",
        ("4rooms-small",),
        (0,),
        4 * 64 * 2,
        4 * 64,
        4,
        (Pretraining("ulee"), Pretraining("ulee", "f_grid"), Pretraining("diayn"), Pretraining("diayn", "f_grid")),
        "4rooms-small",
        ("Empty-8x8", "DoorKey-5x5"),
        environments_figure=False,  # Fig. 1's notebook has its own test (tests/test_pipeline.py)
        calibration_steps=(2,),
        calibration_rounds=1,
    ),
    # the CPU-scale evidence (docs/cpu-scale.md): 4Rooms-Trivial, 3 seeds, ULEE (to 96 batches), its uniform-
    # sampling and learning-progress variants, DIAYN (to 96) and the random policy, sized for 2-core hosts
    "cpu": Plan(
        "cpu",
        (config.CPU_BENCHMARK,),
        (0, 1, 2),
        64 * 5120 * 32,
        64 * 5120 * 8,
        64,
        (
            Pretraining("ulee", extend_to=(96,)),
            Pretraining("ulee", ablation="adversarial+uniform"),
            Pretraining("diayn", extend_to=(96,)),
            Pretraining("ulee", ablation=LEARNING_PROGRESS),
        ),
        "4rooms-trivial",
        keep_every=8,
        lead_steps=(8, 16, 32, 48, 64),  # with the 96-batch evaluation: the lead over pre-training (3x budget)
        # Figs. 4 and 5 at CPU scale: 8 batches (2.6M steps) from the 96-batch pre-training runs, every seed
        finetune_from=96,
        finetune_eval=(0, 1, 2, 4, 8),
        # 2 virtual CPU devices: faster evaluation and training on a 2-core host (docs/performance.md)
        devices=2,
        # is d_hat a predictor? 512 goals at three checkpoints of each ULEE seed (docs/cpu-scale.md §6)
        calibration_steps=(8, 32, 96),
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
        (
            Pretraining("ulee"),
            *(Pretraining("ulee", ablation=a) for a in ULEE_ABLATIONS),
            Pretraining("ulee", ablation=LEARNING_PROGRESS),
            Pretraining("diayn"),
            Pretraining("ulee", "f_grid", benchmarks=("4rooms-small",)),
            Pretraining("diayn", "f_grid", benchmarks=("4rooms-small",)),
        ),
        "4rooms-small",
        meta_steps=5_000_000_000,
        meta_from=(Pretraining("ulee"), Pretraining("ulee", "f_grid", benchmarks=("4rooms-small",))),
        keep_every=10,
        calibration_steps=(10, 100, 470),
        calibration_rounds=1,  # 2,048 goals per checkpoint
    ),
}


def run_dir_of(plan: Plan, runs_dir: str, method: str, mapping: str, seed: int, benchmark: str = "", ablation=""):
    """The pre-training notebook's run directory (registry.run_dir_name; ULEE's variant, main by default)."""
    abl = ablation or config.main_variant(method)
    bench = benchmark or plan.benchmarks[0]
    return str(registry.run_path(runs_dir, plan.preset, registry.run_dir_name(method, abl, mapping, bench, seed)))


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

    def with_readers(t: Task) -> list[Task]:
        # a continued run's stage is a reader too, after the readers of the stage before it (a stopped sweep
        # leaves each stage evaluated), and its own readers follow it
        after_it = sorted(readers.get(t.name, []), key=lambda r: r.notebook == "pretrain")
        return [t, *(x for r in after_it for x in with_readers(r))]

    return [x for t in tasks if t.name not in placed for x in with_readers(t)]


def _stage_task(pretrain_task: str, batches: int, plan_batches: int) -> str:
    """The task that trains a pre-training run to `batches` (0 or the plan's budget: the run's own task; a
    larger count: the task that continued it there)."""
    if not batches or batches == plan_batches:
        return pretrain_task
    stem, _, seed = pretrain_task.rpartition("-")
    return f"{stem}-b{batches}-{seed}"


def environments_task(plan: Plan) -> Task:
    """Fig. 1 from the benchmark-inspection notebook: four mu_eval environments of each paper benchmark at s0,
    from the split of the plan's first seed and the preset's benchmark size."""
    params = dict(
        benchmark=plan.benchmarks[0],
        figure_benchmarks=list(PAPER_BENCHMARKS),
        figure_path=f"figures/{plan.preset}/fig1_environments.png",
        num_rulesets=preset_facts(plan.preset).num_rulesets,
        split_seed=config.resolve_split_seed(plan.seeds[0]),
        num_show=4,
        seed=0,
    )
    return Task("fig1-environments", "benchmark_inspection", params)


def tasks_for(plan: Plan, runs_dir="runs", results_dir="results") -> list[Task]:
    """Every task of a plan, in the order one worker runs them: per seed and benchmark the random policy, the
    pre-training runs (each followed by the tasks that read only its checkpoint), Figs. 4 and 5's runs; then
    Fig. 1 and the figures."""
    tasks: list[Task] = []
    for seed in plan.seeds:
        for bench in plan.benchmarks:
            w = _Where(plan, seed, bench, runs_dir, results_dir)
            tasks.append(_random_task(w))  # minutes: each run's evaluation below has its baseline once it ends
            trained, pre = _pretraining_tasks(w)
            tasks += trained + _evaluation_tasks(w, pre) + _calibration_tasks(w, pre)
            tasks += _finetune_tasks(w, pre) + _meta_tasks(w, pre)
    tasks = _readers_follow_their_run(tasks)
    if plan.environments_figure:
        tasks.append(environments_task(plan))
    figures = dict(results_dir=results_dir, preset=plan.preset, figures_dir=f"figures/{plan.preset}")
    tasks.append(Task("figures", "figures", figures, tuple(t.name for t in tasks)))  # each Task checks its params
    return tasks


@dataclasses.dataclass(frozen=True)
class _Where:
    """One seed and benchmark of a plan: the names and parameters its tasks share."""

    plan: Plan
    seed: int
    bench: str
    runs_dir: str
    results_dir: str

    @property
    def s(self) -> str:  # task-name suffix
        return f"seed{self.seed}"

    @property
    def b(self) -> str:  # benchmark infix, when the plan has several
        return "" if len(self.plan.benchmarks) == 1 else f"-{self.bench}"

    @property
    def common(self) -> dict:  # every training notebook's
        p = self.plan
        return dict(preset=p.preset, runs_dir=self.runs_dir, results_dir=self.results_dir, progress=False)

    @property
    def protocols(self) -> list[str]:
        return final_protocols(with_minigrid=self.bench == self.plan.minigrid_benchmark)

    @property
    def ev(self) -> dict:  # every evaluation notebook's
        p = self.plan
        mg = list(p.minigrid_envs)
        return dict(
            results_dir=self.results_dir,
            benchmark=self.bench,
            sizes=p.sizes,
            minigrid_envs=mg,
            progress=False,
            seed=self.seed,
            preset=p.preset,
        )

    def key(self, p: Pretraining) -> RunKey:
        return RunKey(p.method, p.variant, p.mapping, self.bench, self.seed)

    @property
    def tuned(self) -> bool:  # Figs. 4 and 5 run on this seed
        return not self.plan.finetune_seeds or self.seed in self.plan.finetune_seeds

    @property
    def from_b(self) -> str:
        # Figs. 4 and 5: task names carry their budget (-ft<batches>) and, from a longer pre-training run than
        # the plan's, its batch (-b<n>), so that a plan whose fine-tuning changed never skips them as done
        return f"-b{self.plan.finetune_from}" if self.plan.finetune_from else ""

    @property
    def init(self) -> dict:
        return dict(init_step=self.plan.finetune_from) if self.plan.finetune_from else {}

    @property
    def evals(self) -> dict:
        fe = self.plan.finetune_eval
        return dict(eval_steps=list(fe), keep_every=1) if fe else {}


def _random_task(w: _Where) -> Task:
    # MiniGrid results name no training benchmark (the random policy never trained on one)
    bench = lambda pr: "" if protocol_spec(pr).source == "minigrid" else w.bench
    rand_key = lambda pr: RunKey(RANDOM.name, benchmark=bench(pr), seed=w.seed)
    outs = tuple(Output(pr, rand_key(pr)) for pr in w.protocols)
    params = dict(w.ev, checkpoint=RANDOM.name, protocols=w.protocols)
    return Task(f"evaluate-random{w.b}-{w.s}", "evaluate", params, (), outs)


def _pretraining_tasks(w: _Where) -> tuple[list[Task], dict]:
    """The pre-training runs (and their continuations to extend_to), and {(method, variant, mapping): (the task
    that trains it, its run directory)}."""
    plan, tasks, pre = w.plan, [], {}
    runs, eps = plan.sizes["pretrain"]
    for p in plan.pretraining_on(w.bench):
        name = f"pretrain-{p.name}{w.b}-{w.s}"
        out = Output("pretrain", w.key(p))
        params = dict(
            w.common,
            benchmark=w.bench,
            method=p.method,
            goal_mapping=p.mapping,
            overrides=p.overrides,
            seed=w.seed,
            total_steps=plan.pretrain_steps,
            keep_every=plan.keep_every,
            curve_runs=runs,
            curve_episodes=eps,
        )
        tasks.append(Task(name, "pretrain", params, outputs=(out,)))
        rd = run_dir_of(plan, w.runs_dir, p.method, p.mapping, w.seed, w.bench, p.variant)
        pre[(p.method, p.variant, p.mapping)] = (name, rd)
        before = name
        for batches in p.extend_to:  # the same run continued: a task of its own, after the stage before it
            longer = dict(params, total_steps=batches * batch_steps(plan.preset))
            stage = f"pretrain-{p.name}{w.b}-b{batches}-{w.s}"
            # after it, never beside it: both train one run directory (the second would be refused its lock),
            # and a run continued to more batches cannot be trained back to fewer
            tasks.append(Task(stage, "pretrain", longer, after=(before,), outputs=(out,)))
            before = stage
    return tasks, pre


def _evaluation_tasks(w: _Where, pre: dict) -> list[Task]:
    """Each pre-training budget evaluated at its own checkpoint, and an extended run's lead curve."""
    plan, tasks = w.plan, []
    for p in plan.pretraining_on(w.bench):
        dep, rd = pre[(p.method, p.variant, p.mapping)]
        outs = tuple(Output(pr, w.key(p)) for pr in w.protocols)
        ev_run = dict(w.ev, checkpoint=rd, protocols=w.protocols)
        stages = [(dep, plan.pretrain_batches)]
        stages += [(f"pretrain-{p.name}{w.b}-b{n}-{w.s}", n) for n in p.extend_to]
        for stage, batches in stages:
            label = stage.removeprefix("pretrain-")
            tasks.append(Task(f"evaluate-{label}", "evaluate", dict(ev_run, steps=[batches]), (stage,), outs))
        if p.extend_to and plan.lead_steps:  # the lead curve: exploration at the earlier checkpoints
            steps = [x for x in plan.lead_steps if x < p.extend_to[-1]]
            lead_out = (Output("exploration", w.key(p)),)
            lead_params = dict(w.ev, checkpoint=rd, protocols=["exploration"], steps=steps)
            tasks.append(Task(f"lead-{dep.removeprefix('pretrain-')}", "evaluate", lead_params, (stage,), lead_out))
    return tasks


def _calibration_tasks(w: _Where, pre: dict) -> list[Task]:
    """The Difficulty Predictor's calibration at the plan's calibration_steps of each main ULEE run, after the
    stage that trains it furthest (its checkpoints are then all there)."""
    plan, tasks = w.plan, []
    for p in plan.calibrated:
        if p.benchmarks and w.bench not in p.benchmarks:
            continue
        dep, rd = pre[(p.method, p.variant, p.mapping)]
        last = _stage_task(dep, p.extend_to[-1], plan.pretrain_batches) if p.extend_to else dep
        params = dict(
            run_dir=rd,
            steps=list(plan.calibration_steps),
            rounds=plan.calibration_rounds,
            results_dir=w.results_dir,
        )
        tasks.append(Task(f"calibrate-{p.name}{w.b}-{w.s}", "calibration", params, (last,)))
    return tasks


def _source(w: _Where, pre: dict, key) -> tuple[str, str]:
    """(the task that trains a pre-training run to finetune_from, its run directory)."""
    return _stage_task(pre[key][0], w.plan.finetune_from, w.plan.pretrain_batches), pre[key][1]


def _finetune_tasks(w: _Where, pre: dict) -> list[Task]:
    """Fig. 4: PPO and RND from scratch, and fine-tuning from the plan's ULEE and DIAYN runs."""
    plan = w.plan
    if not (plan.finetune and w.tuned):
        return []
    runs, eps = plan.sizes["finetune"]
    ft = dict(
        w.common,
        benchmark=w.bench,
        kind="fixed",
        seed=w.seed,
        total_steps=plan.finetune_steps,
        eval_runs=runs,
        eval_episodes=eps,
        **{"keep_every": plan.keep_every, **w.evals},
    )
    ft_b = f"-ft{plan.finetune_batches}"
    tasks = []
    for method, src in FINETUNE_METHODS:
        if src and src not in pre:
            continue
        out = Output("finetune", RunKey(*(src or (method, "", "")), w.bench, w.seed))
        if src:
            dep, rd = _source(w, pre, src)
            name, params = f"finetune-{method}{w.from_b}{ft_b}{w.b}-{w.s}", dict(ft, init_from=rd, **w.init)
        else:
            dep, name, params = None, f"finetune-{method}{ft_b}{w.b}-{w.s}", dict(ft, init_from="")
        tasks.append(Task(name, "finetune", dict(params, method=method), (dep,) if dep else (), (out,)))
    return tasks


def _meta_tasks(w: _Where, pre: dict) -> list[Task]:
    """Fig. 5: RL2 from scratch and meta fine-tuning from the plan's meta_from runs."""
    plan = w.plan
    runs, eps = plan.sizes["meta_finetune"]
    mf = dict(
        w.common,
        benchmark=w.bench,
        kind="meta",
        method="rl2",
        seed=w.seed,
        total_steps=plan.meta_steps or plan.finetune_steps,
        eval_runs=runs,
        eval_episodes=eps,
        **{"keep_every": plan.keep_every, **w.evals},
    )
    mt_b = f"-ft{plan.meta_batches}"
    meta = [p for p in plan.meta_from if (not p.benchmarks or w.bench in p.benchmarks) and w.tuned]
    tasks = []
    if meta:
        out = Output("meta_finetune", RunKey("rl2", "", "", w.bench, w.seed))
        tasks.append(Task(f"meta-rl2-scratch{mt_b}{w.b}-{w.s}", "finetune", dict(mf, init_from=""), (), (out,)))
    for p in meta:
        dep, rd = _source(w, pre, (p.method, p.variant, p.mapping))
        suffix = p.method if p.mapping == "f_counts" and p.is_main else p.name
        name = f"meta-rl2-{suffix}{w.from_b}{mt_b}{w.b}-{w.s}"
        out = Output("meta_finetune", w.key(p))
        tasks.append(Task(name, "finetune", dict(mf, init_from=rd, **w.init), (dep,), (out,)))
    return tasks

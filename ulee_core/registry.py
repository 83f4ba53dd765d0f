"""The one table of training methods (no JAX): what each method is, how presets configure it, what it may
start from, how results and figures name it, and which module implements it.

Adding a method or a baseline means a `Method` record (here, or `register(Method(...))` from any module) and
a module with the interface below; nothing else dispatches on method names: configuration, training,
evaluation, results, the plans and their estimates read the record (docs/architecture.md, "How to add a
method"; tests/test_registry.py adds one from the test module alone).

Implementation interface (the record's `module`, usually one of `ulee_core.methods`):
    init_state(cfg, train_bench, eval_bench, key, pretrained=None) -> state
        pure: the run's initial state (a flax pytree with `batch`, the batches done); pretrained: the policy
        variables of init_from's checkpoint
    make_batch_fn(cfg) -> one_batch(state, train_bench) -> (state, metrics)
        jittable, one batch; the driver scans cfg.batches_per_chunk of them into one program
    prepare(cfg, state, eval_bench, key, mesh=None) -> state
        optional host-side step before training (DIAYN fine-tuning's skill choice); on a fresh run only
    skill_schedule(cfg, state) -> episodes.SkillSchedule | None
        optional: how a skill-conditioned policy picks each evaluation episode's skill (DIAYN: every skill
        twice, then the best; fine-tuned: each task's own); absent or None: the policy has no skills
The module is imported on first use (`implementation`), so this table stays importable without JAX. A
method's own options (a TrainConfig field named by `options`) validate themselves against the run, name its
variant and add the environment steps a batch spends outside its lifetimes (ulee_core.config.MethodOptions).
"""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path

MEMORY_MODES = ("lifetime", "episodic")
ENCODERS = ("meta", "standard", "skill")


@dataclasses.dataclass(frozen=True)
class Method:
    """One training method of the paper."""

    name: str
    """Method id (`TrainConfig.method`, `--method`)."""
    label: str
    """Name in figures and tables."""
    module: str
    """Module implementing it (see the interface above)."""
    encoder: str
    """Policy input encoder: "meta" (obs, d_t, a_{t-1}, r_{t-1}), "standard" (obs) or "skill" (obs + skill)."""
    memory: str
    """Attention memory: "lifetime" (meta-learners) or "episodic"."""
    ent_coef: float
    """PPO entropy coefficient (the paper's table)."""
    colour: str
    """Fixed figure colour (colourblind palette), shared by every figure."""
    fixed_tasks: bool = False
    """Trains on the seed's fixed task set from mu_eval (Fig. 4), environments carried across batches."""
    steps_per_update: int = 256
    """Steps per environment between PPO updates (DIAYN: 512)."""
    num_critics: int = 1
    """Value heads (RND: extrinsic and intrinsic)."""
    init_from: tuple[str, ...] = ()
    """Methods whose checkpoint may initialise this one."""
    requires_init: bool = False
    """`init_from` is required (fine-tuning)."""
    pretraining: bool = False
    """Unsupervised pre-training: its pre-training curve is evaluated (Fig. 3c)."""
    results_as_source: bool = False
    """Results are labelled with the method it was initialised from (fine-tuning: "ULEE", "DIAYN")."""
    options: str = ""
    """The TrainConfig field holding this method's own options (config.MethodOptions: checked against the
    run, naming its variant, adding a batch's extra environment steps); "" = none."""
    headline: tuple[str, ...] = ("episodes/return", "ppo/entropy")
    """Metrics (namespaced names) on each progress line of a training run under the pipeline."""
    metrics: tuple[tuple[str, str], ...] = ()
    """The method's own metrics, (namespaced name, meaning) each, emitted under those names by its batch; the
    shared ones (ppo/..., episodes/..., host/...) and the built-in methods' are training_results.METRICS."""
    distributions: tuple[tuple[str, str], ...] = ()
    """Values per environment (or per candidate) its batch emits under these namespaced names, (name, meaning)
    each: drawn as TensorBoard histograms at each batch (ulee_core.event_files), never kept in metrics.parquet."""

    def __post_init__(self):
        if self.encoder not in ENCODERS:
            raise ValueError(f"Method.encoder={self.encoder!r}; allowed values: {list(ENCODERS)}")
        if self.memory not in MEMORY_MODES:
            raise ValueError(f"Method.memory={self.memory!r}; allowed values: {list(MEMORY_MODES)}")
        if self.requires_init and not self.init_from:
            raise ValueError(f"Method {self.name!r} requires init_from but allows no source method")
        for name, _ in self.metrics + self.distributions:
            if name.count("/") != 1 or not all(name.split("/")):
                raise ValueError(f"Method {self.name!r}: metric {name!r}; allowed: a name '<group>/<metric>'")

    @property
    def skill_policy(self) -> bool:
        """DIAYN's skill-conditioned policy (frozen per-skill logit bias, fan-in output init)."""
        return self.encoder == "skill"


_PPO = "ulee_core.methods.extrinsic_ppo"  # PPO on the tasks' own rewards: RL2, PPO and fine-tuning
METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("rl2", "RL2", _PPO, "meta", "lifetime", 0.005, "#029e73", init_from=("ulee",)),
        Method("ppo", "PPO", _PPO, "standard", "episodic", 0.005, "#cc78bc", fixed_tasks=True),
        Method(
            "rnd",
            "RND",
            "ulee_core.methods.rnd",
            "standard",
            "episodic",
            0.005,
            "#ca9161",
            fixed_tasks=True,
            num_critics=2,
            options="rnd",
        ),
        Method(
            "ulee",
            "ULEE",
            "ulee_core.methods.ulee",
            "meta",
            "lifetime",
            0.005,
            "#0173b2",
            pretraining=True,
            options="ulee",
            headline=("episodes/return", "goal_search/reward", "predictor/loss", "predictor/slice_heldout_mse"),
            distributions=(
                ("curriculum/goal_difficulty", "realised difficulty d_tilde of the batch's goals, one per environment"),
                ("curriculum/candidate_predicted_difficulty", "d_hat of every goal-search candidate of the batch"),
            ),
        ),
        Method(
            "diayn",
            "DIAYN",
            "ulee_core.methods.diayn",
            "skill",
            "episodic",
            0.03,
            "#de8f05",
            steps_per_update=512,
            pretraining=True,
            options="diayn",
            headline=("episodes/return", "skills/reward", "discriminator/loss"),
        ),
        Method(
            "finetune_meta",
            "ULEE",
            _PPO,
            "meta",
            "lifetime",
            0.005,
            "#0173b2",
            fixed_tasks=True,
            init_from=("ulee", "rl2"),
            requires_init=True,
            results_as_source=True,
        ),
        # the paper fine-tunes DIAYN with entropy 0.01
        Method(
            "finetune_diayn",
            "DIAYN",
            _PPO,
            "skill",
            "episodic",
            0.01,
            "#de8f05",
            fixed_tasks=True,
            init_from=("diayn",),
            requires_init=True,
            results_as_source=True,
        ),
    )
}

# Method ids in results files: every method that is its own source, plus the random policy.
RANDOM = Method("random", "Random", "", "standard", "episodic", 0.0, "#949494")
RESULT_METHODS: dict[str, Method] = {"random": RANDOM, **{n: m for n, m in METHODS.items() if not m.results_as_source}}
# variants that share a method's figures get colours of their own (colourblind palette; dashes tell them apart
# in greyscale too)
VARIANT_COLOURS = {
    "ULEE (f_grid)": "#56b4e9",
    "DIAYN (f_grid)": "#ece133",
    "ULEE (adversarial+learning_progress)": "#d55e00",
    "ULEE (adversarial+uniform)": "#7a5195",
    "ULEE (random+bounded)": "#fbafe4",
    "ULEE (random+uniform)": "#3d3d3d",
    "ULEE (adversarial+bounded+sed)": "#00a2a5",
}


def register(m: Method) -> Method:
    """Add a method to the table (a test's or a user's own): every reader of the table sees it from now on."""
    if m.name in METHODS or m.name == RANDOM.name:
        raise ValueError(f"method {m.name!r} is already registered; registered: {list(METHODS)}")
    if not m.module:
        raise ValueError(f"Method {m.name!r}: module names the module implementing it")
    METHODS[m.name] = m
    if not m.results_as_source:
        RESULT_METHODS[m.name] = m
    return m


def unregister(name: str) -> None:
    """Remove a method added with `register` (tests clean up after themselves)."""
    METHODS.pop(name, None)
    RESULT_METHODS.pop(name, None)


def method(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; allowed values: {list(METHODS)}")
    return METHODS[name]


def implementation(name: str):
    """The module implementing a method (imported on first use)."""
    return importlib.import_module(method(name).module)


def pretraining_methods() -> tuple[str, ...]:
    return tuple(n for n, m in METHODS.items() if m.pretraining)


def run_path(runs_dir, preset: str, name: str) -> Path:
    """Where a run directory lives: <runs_dir>/<preset>/<name> (the plans and every training notebook)."""
    return Path(runs_dir) / preset / name


def finetune_dir_name(kind: str, method: str, init_from: str, init_step: int, benchmark: str, seed: int) -> str:
    """The directory name of a fine-tuning run, kind "fixed" (Fig. 4) or "meta" (Fig. 5): named after the run
    it starts from (and that run's batch, init_step >= 0) or "scratch"."""
    tag = (Path(init_from).name + (f"-b{init_step}" if init_step >= 0 else "")) if init_from else "scratch"
    return f"{kind}-{method}-{tag}-{benchmark}-seed{seed}"


def run_dir_name(method: str, ablation: str, goal_mapping: str, benchmark: str, seed: int) -> str:
    """The directory name of a pre-training run (the notebooks and the pipeline plan share it)."""
    variant = ablation if ablation else "base"
    return f"{method}-{variant}-{goal_mapping}-{benchmark}-seed{seed}".replace("+", "-")

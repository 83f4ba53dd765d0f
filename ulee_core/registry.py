"""The one table of training methods (no JAX): what each method is, how presets configure it, what it may
start from, how results and figures name it, and which module implements it.

Adding a method or a baseline means adding a `Method` here and writing its module under `ulee_core/methods/`
with the interface below; nothing else dispatches on method names (docs/architecture.md).

Implementation interface (a module of `ulee_core.methods`):
    init_state(cfg, key, pretrained=None) -> state     pure: the run's initial state (a flax pytree)
    make_batch_fn(cfg) -> chunk(state, train_bench) -> (state, metrics)   jittable, cfg.batches_per_chunk batches
    prepare(cfg, state, eval_bench, key) -> state      optional host-side step before training (DIAYN's skill
                                                       choice); the driver calls it on a fresh run only
The module is imported on first use (`implementation`), so this table stays importable without JAX.
"""

from __future__ import annotations

import dataclasses
import importlib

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

    def __post_init__(self):
        if self.encoder not in ENCODERS:
            raise ValueError(f"Method.encoder={self.encoder!r}; allowed values: {list(ENCODERS)}")
        if self.memory not in MEMORY_MODES:
            raise ValueError(f"Method.memory={self.memory!r}; allowed values: {list(MEMORY_MODES)}")
        if self.requires_init and not self.init_from:
            raise ValueError(f"Method {self.name!r} requires init_from but allows no source method")

    @property
    def skill_policy(self) -> bool:
        """DIAYN's skill-conditioned policy (frozen per-skill logit bias, fan-in output init)."""
        return self.encoder == "skill"


_RL2 = "ulee_core.methods.rl2"
METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("rl2", "RL2", _RL2, "meta", "lifetime", 0.005, "#029e73", init_from=("ulee",)),
        Method("ppo", "PPO", _RL2, "standard", "episodic", 0.005, "#cc78bc", fixed_tasks=True),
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
        ),
        Method("ulee", "ULEE", "ulee_core.methods.ulee", "meta", "lifetime", 0.005, "#0173b2", pretraining=True),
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
        ),
        Method(
            "finetune_meta",
            "ULEE",
            _RL2,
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
            _RL2,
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
VARIANT_COLOURS = {"ULEE (f_grid)": "#56b4e9", "DIAYN (f_grid)": "#ece133"}


def method(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; allowed values: {list(METHODS)}")
    return METHODS[name]


def implementation(name: str):
    """The module implementing a method (imported on first use)."""
    return importlib.import_module(method(name).module)


def pretraining_methods() -> tuple[str, ...]:
    return tuple(n for n, m in METHODS.items() if m.pretraining)


def run_dir_name(method: str, ablation: str, goal_mapping: str, benchmark: str, seed: int) -> str:
    """The directory name of a pre-training run (the notebooks and the pipeline plan share it)."""
    variant = ablation if ablation else "base"
    return f"{method}-{variant}-{goal_mapping}-{benchmark}-seed{seed}".replace("+", "-")

"""Training configurations and the named presets: every configuration type (network, PPO, ULEE, DIAYN, RND,
the run) and the facts derived from them, at the JAX-free bottom of the package, so that the plan, the results
and the figures read them instead of restating them.

Presets:
- `tiny`: seconds on a CPU; a toy network, 4 environments, 16-step episodes. For tests and notebook defaults.
- `cpu`: the paper's lifetimes and a smaller network (hidden 128, 4 heads, memory 64: docs/deviations.md 27) on
  a 2-core machine: 64 environments per batch, 4 PPO minibatches, 32 batches (docs/cpu-scale.md).
- `paper`: the paper's values unchanged (2048 environments x 5120-step lifetimes, 5e9 steps); one GPU.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import functools
import math
import re
import typing
from collections.abc import Sequence

from ulee_core import registry
from ulee_core.benchmarks import BENCHMARKS
from ulee_core.registry import ENCODERS

METHODS = tuple(registry.METHODS)  # the built-in methods (command-line choices); registry.METHODS is the table
GOAL_SEARCH = ("adversarial", "random")
GOAL_SAMPLING = ("bounded", "uniform", "gaussian", "gaussian_weights", "learning_progress")
DIFFICULTY = ("post_adaptation", "sed")
MAPPINGS = ("f_counts", "f_grid")  # goal mappings f (ulee_core.goal_mappings implements them)


GATE2_ORDERS = ("gtrxl", "authors")
OUTPUT_INITS = ("orthogonal", "fan_in_uniform")


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Architecture of every policy (paper Appendix "Architectures")."""

    encoder: str = "meta"
    """Input encoder: "meta" (obs + d_t + a_{t-1} + r_{t-1}: RL², ULEE), "standard" (obs only: PPO, goal search,
    RND) or "skill" (obs + DIAYN skill)."""
    num_layers: int = 2
    """Transformer blocks."""
    hidden: int = 192
    """Residual width."""
    num_heads: int = 4
    """Attention heads (head size = hidden / num_heads = 48)."""
    memory_len: int = 128
    """Cached steps each layer attends to (effective horizon memory_len * num_layers = 256)."""
    gating_bias: float = 2.0
    """Initial bias b_g of the GRU gates' update gate (keeps blocks near the identity at init)."""
    gate2_order: str = "gtrxl"
    """Second gate of each block: "gtrxl" = Gate2(h, ReLU(f)) as published; "authors" = Gate2(f, ReLU(h)), the
    swapped order of the authors' code (see docs/deviations.md)."""
    head_hidden: Sequence[int] = (256, 256)
    """Actor and critic MLP hidden sizes."""
    embed_dim: int = 16
    """Tile, colour, action and skill embedding size."""
    num_critics: int = 1
    """Value heads (RND uses 2: extrinsic and intrinsic)."""
    num_skills: int = 0
    """DIAYN skills (encoder "skill"); with skill_bias_scale > 0 a frozen per-skill logit bias is added."""
    skill_bias_scale: float = 0.0
    """Scale of DIAYN's frozen orthogonal per-skill logit bias (8 in the paper; 0 disables it)."""
    output_init: str = "orthogonal"
    """Initialiser of the actor and critic output layers: "orthogonal" (actor 0.01, critic 1.0: every policy
    of the authors but DIAYN's) or "fan_in_uniform" (variance_scaling(1.0, fan_in, uniform): the authors' DIAYN
    policy, which sets the logits' scale against the frozen x8 skill bias)."""

    def __post_init__(self):
        if self.encoder not in ENCODERS:
            raise ValueError(f"NetworkConfig.encoder={self.encoder!r}; allowed values: {list(ENCODERS)}")
        if self.output_init not in OUTPUT_INITS:
            raise ValueError(f"NetworkConfig.output_init={self.output_init!r}; allowed values: {list(OUTPUT_INITS)}")
        if self.gate2_order not in GATE2_ORDERS:
            raise ValueError(f"NetworkConfig.gate2_order={self.gate2_order!r}; allowed values: {list(GATE2_ORDERS)}")
        if self.hidden % self.num_heads:
            raise ValueError(f"NetworkConfig.hidden={self.hidden} must be divisible by num_heads={self.num_heads}")
        for name in ("num_layers", "hidden", "num_heads", "memory_len", "embed_dim", "num_critics"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"NetworkConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.encoder == "skill" and self.num_skills < 1:
            raise ValueError("NetworkConfig.num_skills must be >= 1 with encoder='skill'")
        object.__setattr__(self, "head_hidden", tuple(int(h) for h in self.head_hidden))

    @property
    def head_dim(self) -> int:
        return self.hidden // self.num_heads


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (defaults: the paper's table; ent_coef differs per method)."""

    lr: float = 2e-4
    """Adam learning rate."""
    adam_eps: float = 1e-5
    """Adam epsilon."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_eps: float = 0.2
    """Policy ratio clip (also the value clip range)."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    ent_coef: float = 0.005
    """Entropy bonus coefficient."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    update_epochs: int = 1
    """Passes over each update window."""
    num_minibatches: int = 16
    """Minibatches over the environment axis (whole sequences)."""
    chunk_len: int = 64
    """Steps per recomputed chunk (gradient window)."""

    def __post_init__(self):
        for name in ("lr", "adam_eps", "clip_eps", "max_grad_norm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PPOConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("gamma", "gae_lambda"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"PPOConfig.{name} must lie in [0, 1], got {getattr(self, name)!r}")
        for name in ("update_epochs", "num_minibatches", "chunk_len"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"PPOConfig.{name} must be >= 1, got {getattr(self, name)!r}")


class MethodOptions:
    """A method's own options (the TrainConfig field its registry record names in `options`): how they constrain
    the run, which variant of the method they make, and the steps a batch spends outside its lifetimes. The
    defaults suit options that do none of this."""

    def check_run(self, run: TrainConfig) -> None:
        """Raise ValueError (naming the field) where these options do not fit the run's sizes."""

    @property
    def variant(self) -> str:
        """The paper's name of this variant of the method ("" = the method itself, no variants)."""
        return ""

    def variant_in(self, run: TrainConfig) -> str:
        """The variant as a run of this preset names it in results keys and run directories (default: `variant`)."""
        return self.variant

    @classmethod
    def variant_overrides(cls, variant: str) -> dict:
        """The config overrides ("field.sub": value) that select `variant`."""
        if variant:
            raise ValueError(f"{cls.__name__} has no variants; got {variant!r}")
        return {}

    def extra_env_steps(self, run: TrainConfig) -> int:
        """Environment steps per environment and batch outside its lifetime (counted in env_steps)."""
        return 0

    def for_mapping(self, mapping: str, given: set[str]):
        """These options as a preset sets them for a goal mapping (`given`: fields the caller set explicitly)."""
        return self


@dataclasses.dataclass(frozen=True)
class DIAYNConfig(MethodOptions):
    """DIAYN pre-training (paper Appendix "DIAYN skills", authors' DIAYN config)."""

    num_skills: int = 10
    """Latent skills z (uniform prior); a new skill is drawn at every episode start."""
    discriminator_lr: float = 3e-4
    """Adam learning rate of q(z | f(s)) (eps 1e-5, no clipping)."""
    discriminator_epochs: int = 1
    """Passes over each update window's transitions."""
    discriminator_minibatches: int = 64
    """Minibatches per pass (must divide steps_per_update * num_envs)."""
    discriminator_hidden: int = 256
    """Width of the discriminator's two hidden layers."""
    reward_scale: float = 1.0 / 256
    """r = scale * (log q(z | f(s_t)) + log num_skills); the authors divide by 256."""
    skill_episodes: int = 10
    """Fine-tuning: episodes per skill and environment used to pick the best skill (not counted)."""

    def __post_init__(self):
        for name in (
            "num_skills",
            "discriminator_epochs",
            "discriminator_minibatches",
            "discriminator_hidden",
            "skill_episodes",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"DIAYNConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if not self.discriminator_lr > 0:
            raise ValueError(f"DIAYNConfig.discriminator_lr must be > 0, got {self.discriminator_lr!r}")

    def check_run(self, run: TrainConfig) -> None:
        if (run.steps_per_update * run.batch_envs) % self.discriminator_minibatches:
            raise ValueError(
                f"diayn.discriminator_minibatches={self.discriminator_minibatches} must divide "
                f"steps_per_update * num_envs = {run.steps_per_update * run.batch_envs}"
            )


@dataclasses.dataclass(frozen=True)
class RNDConfig(MethodOptions):
    """Random network distillation from scratch (paper Appendix "RND target and predictor", authors' RND)."""

    output_dim: int = 256
    """Target/predictor output size: 256 with f_counts; `preset` sets the paper's 64 with f_grid."""
    hidden: int = 256
    """Width of the two hidden layers."""
    predictor_lr: float = 1e-4
    """Predictor Adam learning rate; `preset` sets the paper's 1e-5 with f_grid."""
    predictor_epochs: int = 1
    """Passes over each update window."""
    predictor_minibatches: int = 64
    """Minibatches per pass (must divide steps_per_update * fixed_tasks)."""
    gamma_int: float = 0.99
    """Discount of the intrinsic return (also of the running return that normalises it)."""
    ext_coef: float = 1.0
    """Weight of the extrinsic advantage."""
    int_coef: float = 0.1
    """Weight of the intrinsic advantage."""

    def __post_init__(self):
        for name in ("output_dim", "hidden", "predictor_epochs", "predictor_minibatches"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"RNDConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if not self.predictor_lr > 0 or not 0 <= self.gamma_int <= 1:
            raise ValueError("RNDConfig.predictor_lr must be > 0 and gamma_int in [0, 1]")

    def check_run(self, run: TrainConfig) -> None:
        if (run.steps_per_update * run.batch_envs) % self.predictor_minibatches:
            raise ValueError(
                f"rnd.predictor_minibatches={self.predictor_minibatches} must divide "
                f"steps_per_update * fixed_tasks = {run.steps_per_update * run.batch_envs}"
            )

    def for_mapping(self, mapping: str, given: set[str]) -> RNDConfig:
        """The appendix's RND for f_grid benchmarks: 64-d output, predictor lr 1e-5 (unless set explicitly)."""
        if mapping != "f_grid":
            return self
        grid = {k: v for k, v in (("output_dim", 64), ("predictor_lr", 1e-5)) if k not in given}
        return dataclasses.replace(self, **grid)


@dataclasses.dataclass(frozen=True)
class ULEEConfig(MethodOptions):
    """ULEE's goal curriculum (paper §3, Algorithm 1, Appendix "ULEE-specific hyperparameters")."""

    goal_search: str = "adversarial"
    """"adversarial" (a Goal-search Policy trained on predicted difficulty) or "random" (uniform actions)."""
    sampling: str = "bounded"
    """Goal selection among candidates: "bounded" (uniform over LB <= d_hat <= UB, else over all), "uniform",
    "gaussian" (nearest d_hat to a N(mean, std) target), "gaussian_weights" (weights N(d_hat; mean, std)) or
    "learning_progress" (weights |d_hat_tau - d_hat_(tau - lp_window)| + lp_floor: the paper's Appendix "Learning
    Progress" LP_post score, with the Difficulty Predictor chosen for d_tilde (docs/deviations.md); not in the
    paper's experiments)."""
    difficulty: str = "post_adaptation"
    """Empirical difficulty: "post_adaptation" (last K episodes of the lifetime, Eq. 2) or "sed" (K extra
    single episodes from fresh memory after the lifetime: the ULEE (SED) ablation)."""
    search_episodes: int = 2
    """Goal-search episodes per environment before the lifetime (k)."""
    subsample: int = 15
    """Every n-th visited state from t = 0 is a candidate (n)."""
    lower_bound: float = 0.1
    """LB of bounded sampling (inclusive)."""
    upper_bound: float = 0.9
    """UB of bounded sampling (inclusive)."""
    gaussian_mean: float = 0.6
    """Target difficulty mean of the Gaussian schemes."""
    gaussian_std: float = 0.2
    """Target difficulty std of the Gaussian schemes."""
    success_episodes: int = 5
    """K: episodes whose success rate defines the empirical difficulty."""
    buffer_batches: int = 5
    """Batches of (s_g, xi_M, d_tilde) triples kept in the Difficulty Predictor's FIFO buffer."""
    predictor_lr: float = 1e-4
    """Difficulty Predictor Adam learning rate (eps 1e-5, no gradient clipping)."""
    predictor_epochs: int = 2
    """Passes over the buffer per batch."""
    predictor_minibatch: int = 256
    """Buffer rows per Difficulty Predictor step (must divide buffer_batches * num_envs)."""
    predictor_holdout: int = 0
    """Every n-th environment of each batch pushed into B_g is a held-out row: the Difficulty Predictor never
    trains on it, and its error there, against the training rows' mean as a constant, measures generalisation
    on goals of the same kind as its training rows (the `predictor/slice_*` metrics). 0 = none, every row
    trains (the paper); otherwise >= 2 (docs/deviations.md 25)."""
    predictor_chunk: int = 2240
    """(s0, state) pairs per Difficulty Predictor forward chunk (bounds memory of scoring and rewards; the cpu
    preset uses 256, which is fastest on CPU: 16,384 goal-search states in 0.90 s against 1.37 s at 2,240)."""
    predictor_hidden: int = 256
    """Width of the predictor's two hidden layers."""
    signed_difference: bool = True
    """Feed s0 - s_g as a signed difference; False = the authors' uint8 difference that wraps (1 - 3 = 254)."""
    search_updates: int = 3
    """Goal-search Policy PPO updates per batch, one full episode each."""
    search_ent_coef: float = 0.01
    """Goal-search Policy entropy coefficient."""
    search_reward_scale: float = 1.0 / 256
    """r_gs = scale * d_hat(f(s_t), xi_M); the authors divide by 256 (Eq. 3 has no scale)."""
    lp_window: int = 10
    """Learning-progress sampling: the measurement window Delta tau, in batches. The score at batch tau compares
    the Difficulty Predictor of tau with the predictor of exactly tau - Delta tau (before batch Delta tau: with
    the initial predictor, the oldest there is)."""
    lp_floor: float = 0.01
    """Learning-progress sampling: added to every candidate's score, so none has zero probability."""

    def __post_init__(self):
        for name, allowed in (("goal_search", GOAL_SEARCH), ("sampling", GOAL_SAMPLING), ("difficulty", DIFFICULTY)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"ULEEConfig.{name}={getattr(self, name)!r}; allowed values: {list(allowed)}")
        for name in (
            "search_episodes",
            "subsample",
            "success_episodes",
            "buffer_batches",
            "predictor_epochs",
            "predictor_minibatch",
            "predictor_chunk",
            "predictor_hidden",
            "search_updates",
            "lp_window",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ULEEConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if not 0.0 <= self.lower_bound <= self.upper_bound <= 1.0:
            raise ValueError(
                f"ULEEConfig bounds must satisfy 0 <= lower_bound <= upper_bound <= 1, got "
                f"({self.lower_bound}, {self.upper_bound})"
            )
        if self.predictor_holdout < 0 or self.predictor_holdout == 1:
            raise ValueError(
                f"ULEEConfig.predictor_holdout={self.predictor_holdout!r}; allowed values: 0 (no held-out rows) "
                "or an integer >= 2 (every n-th environment of a batch held out)"
            )
        if not self.gaussian_std > 0 or not self.predictor_lr > 0:
            raise ValueError("ULEEConfig.gaussian_std and predictor_lr must be > 0")
        if not self.lp_floor > 0:
            raise ValueError(
                f"ULEEConfig.lp_floor must be > 0 (no candidate without probability), got {self.lp_floor!r}"
            )

    @property
    def ablation(self) -> str:
        """The paper's name of this variant: "adversarial+bounded" is ULEE itself; "sed" marks ULEE (SED)."""
        name = f"{self.goal_search}+{self.sampling}"
        return name + "+sed" if self.difficulty == "sed" else name

    @property
    def variant(self) -> str:
        return self.ablation

    @property
    def predictor_schedule(self) -> str:
        """The Difficulty Predictor's training schedule as a name: buffer batches, epochs, minibatch rows and the
        held-out slice, e.g. "buffer10-epochs4-mb8" or "buffer10-epochs1-mb8-holdout5"."""
        name = f"buffer{self.buffer_batches}-epochs{self.predictor_epochs}-mb{self.predictor_minibatch}"
        return name + (f"-holdout{self.predictor_holdout}" if self.predictor_holdout else "")

    def variant_in(self, run: TrainConfig) -> str:
        """The ablation, and "+dp-<predictor_schedule>" when the run's Difficulty Predictor schedule is not its
        preset's: a run of another schedule never shares a results key or a run directory with the preset's
        (e.g. "adversarial+bounded+dp-buffer10-epochs4-mb8")."""
        if self.predictor_schedule == preset_schedule(run.preset):
            return self.ablation
        return f"{self.ablation}+dp-{self.predictor_schedule}"

    @classmethod
    def variant_overrides(cls, variant: str) -> dict:
        """ "goal_search+sampling[+sed][+dp-<schedule>]" -> the overrides of ulee.goal_search, ulee.sampling
        (ulee.difficulty; the predictor schedule's buffer_batches, predictor_epochs, predictor_minibatch and
        predictor_holdout, which a schedule without "-holdout<n>" sets to 0)."""
        parts = variant.split("+")
        schedule = parts.pop() if parts[-1].startswith("dp-") else None
        if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] != "sed"):
            raise ValueError(
                f"ULEE variant {variant!r}: expected goal_search+sampling[+sed][+dp-<schedule>], e.g. random+uniform"
            )
        out = {"ulee.goal_search": parts[0], "ulee.sampling": parts[1]}
        if len(parts) == 3:
            out["ulee.difficulty"] = "sed"
        if schedule is not None:
            out.update(parse_schedule(schedule.removeprefix("dp-")))
        return out

    def extra_env_steps(self, run: TrainConfig) -> int:
        """The goal search: k search episodes, plus the Goal-search Policy's update episodes when adversarial
        (512 + 768 per environment at paper size); SED's extra episodes are excluded, as in the paper."""
        search = self.search_episodes * run.episode_steps
        return search + (self.search_updates * run.episode_steps if self.goal_search == "adversarial" else 0)

    def check_run(self, run: TrainConfig) -> None:
        if (self.buffer_batches * run.num_envs) % self.predictor_minibatch:
            raise ValueError(
                f"ulee.predictor_minibatch={self.predictor_minibatch} must divide the buffer "
                f"capacity ulee.buffer_batches * num_envs = {self.buffer_batches * run.num_envs}"
            )
        if run.episode_steps % min(run.ppo.chunk_len, run.episode_steps):
            raise ValueError(
                f"episode_steps={run.episode_steps} must be a multiple of ppo.chunk_len="
                f"{run.ppo.chunk_len} (one goal-search update is one episode)"
            )


PRESETS = ("tiny", "cpu", "paper")
MAIN_ULEE = ULEEConfig().ablation  # "adversarial+bounded": ULEE itself; every other ULEEConfig is an ablation
_SCHEDULE = re.compile(r"buffer(\d+)-epochs(\d+)-mb(\d+)(?:-holdout(\d+))?")


def parse_schedule(name: str) -> dict:
    """A ULEEConfig.predictor_schedule name -> its overrides (ulee.buffer_batches, ...; no held-out slice: 0)."""
    m = _SCHEDULE.fullmatch(name)
    if m is None:
        raise ValueError(
            f"predictor schedule {name!r}: expected buffer<B>-epochs<E>-mb<M>[-holdout<H>], e.g. buffer10-epochs1-mb8"
        )
    b, e, mb, h = m.groups()
    return {
        "ulee.buffer_batches": int(b),
        "ulee.predictor_epochs": int(e),
        "ulee.predictor_minibatch": int(mb),
        "ulee.predictor_holdout": int(h or 0),
    }


def split_schedule(variant: str) -> tuple[str, str]:
    """A variant name -> (its variant without the schedule, its Difficulty Predictor schedule or ""):
    "adversarial+uniform+dp-buffer10-epochs4-mb8" -> ("adversarial+uniform", "buffer10-epochs4-mb8")."""
    base, sep, schedule = variant.partition("+dp-")
    return (base, schedule) if sep else (variant, "")


# the cpu preset's schedule before step 18 (steps 13-17 trained every committed cpu ULEE result with it); those
# results are the variants "<ablation>+dp-buffer10-epochs4-mb8" (ulee_core.relabel, docs/deviations.md 25)
OLD_CPU_SCHEDULE = "buffer10-epochs4-mb8"


@functools.cache
def preset_schedule(name: str) -> str:
    """The Difficulty Predictor schedule a preset trains with (its ULEE runs are named without it)."""
    return preset("ulee", name).ulee.predictor_schedule


# the paper's ablations of ULEE (Fig. 2, 3), and the Appendix's learning-progress scheme (not in its experiments)
ULEE_ABLATIONS = ("random+bounded", "adversarial+uniform", "random+uniform", "adversarial+bounded+sed")
ULEE_LEARNING_PROGRESS = "adversarial+learning_progress"
SPLIT_SEED_OFFSET = 100  # the authors' notebooks split mu_train/mu_eval with seed + 100


def resolve_split_seed(seed: int, split_seed: int = -1) -> int:
    """The seed of a run's mu_train/mu_eval split: `split_seed`, or seed + 100 when it is negative (default)."""
    return seed + SPLIT_SEED_OFFSET if split_seed < 0 else split_seed


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run: method, data, budget and hyperparameters."""

    method: str = "rl2"
    """"rl2" (meta-learner on fresh mu_train lifetimes; from scratch, or from `init_from` for meta fine-tuning),
    "ppo" / "rnd" (episodic PPO / PPO + RND from scratch on the seed's fixed tasks), "ulee" (unsupervised
    meta-learning on self-imposed goals in mu_unsup), "diayn" (unsupervised skills in mu_unsup),
    "finetune_meta" (a ULEE meta-learner continuing one lifetime on the fixed tasks) or "finetune_diayn"
    (a DIAYN policy with its best skill per task, fine-tuned on the fixed tasks)."""
    preset: str = "paper"
    """Name of the preset these values came from (recorded in results)."""
    benchmark: str = "4rooms-small"
    """Paper benchmark (ulee_core.benchmarks.BENCHMARKS)."""
    seed: int = 0
    """Training seed."""
    split_seed: int = -1
    """Seed of the 90/10 mu_train/mu_eval split; -1 means seed + 100 (resolve_split_seed)."""
    num_rulesets: int = 1_000_000
    """Rulesets generated for the benchmark (the paper uses 1M; tiny uses fewer to generate instantly)."""
    num_envs: int = 2048
    """Environments per batch."""
    lifetime: int = 5120
    """Steps per environment per batch (a lifetime for meta-learners)."""
    steps_per_update: int = 256
    """Steps per environment between PPO updates."""
    episode_steps: int = 256
    """Episode horizon (max_steps) of the XLand benchmark: 256 in the paper; tiny uses 16."""
    goal_mapping: str = "f_counts"
    """Goal mapping f of self-imposed goals (and DIAYN's discriminator): "f_counts" or "f_grid"."""
    total_steps: int = 5_000_000_000
    """Training budget in environment steps (the number of batches is rounded to the nearest integer)."""
    batches_per_chunk: int = 1
    """Batches per jitted chunk (the driver checkpoints and writes metrics after each chunk)."""
    fixed_tasks: int = 2048
    """Method "ppo": number of fixed tasks, drawn from mu_eval."""
    network: NetworkConfig = NetworkConfig()
    """Policy architecture."""
    ppo: PPOConfig = PPOConfig()
    """PPO hyperparameters."""
    ulee: ULEEConfig = ULEEConfig()
    """ULEE's goal curriculum (method "ulee" only)."""
    diayn: DIAYNConfig = DIAYNConfig()
    """DIAYN (methods "diayn", "finetune_diayn")."""
    rnd: RNDConfig = RNDConfig()
    """RND (method "rnd")."""
    init_from: str = ""
    """Run directory whose checkpoint initialises the policy (fresh optimiser): required by the finetune_*
    methods, optional for rl2 (meta fine-tuning from ULEE)."""
    init_step: int = -1
    """Batch of init_from's checkpoint to start from (-1: its latest intact one). The run records the batch it
    started from in its init.json either way."""

    def __post_init__(self):
        if self.method not in registry.METHODS:
            raise ValueError(f"TrainConfig.method={self.method!r}; allowed values: {list(registry.METHODS)}")
        if self.preset not in PRESETS:
            raise ValueError(f"TrainConfig.preset={self.preset!r}; allowed values: {list(PRESETS)}")
        if self.benchmark not in BENCHMARKS:
            raise ValueError(f"TrainConfig.benchmark={self.benchmark!r}; allowed values: {sorted(BENCHMARKS)}")
        if self.goal_mapping not in MAPPINGS:
            raise ValueError(f"TrainConfig.goal_mapping={self.goal_mapping!r}; allowed values: {list(MAPPINGS)}")
        for name in (
            "num_envs",
            "lifetime",
            "steps_per_update",
            "total_steps",
            "batches_per_chunk",
            "num_rulesets",
            "fixed_tasks",
            "episode_steps",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if self.lifetime % self.steps_per_update:
            raise ValueError(
                f"TrainConfig.lifetime={self.lifetime} must be a multiple of steps_per_update={self.steps_per_update}"
            )
        if self.steps_per_update % min(self.ppo.chunk_len, self.steps_per_update):
            raise ValueError(
                f"TrainConfig.steps_per_update={self.steps_per_update} must be a multiple of "
                f"ppo.chunk_len={self.ppo.chunk_len}"
            )
        envs = self.batch_envs
        spec = registry.method(self.method)
        fixed = spec.fixed_tasks
        if envs % self.ppo.num_minibatches:
            raise ValueError(
                f"{'fixed_tasks' if fixed else 'num_envs'}={envs} must be a multiple "
                f"of ppo.num_minibatches={self.ppo.num_minibatches}"
            )
        if spec.requires_init and not self.init_from:
            raise ValueError(
                f"TrainConfig.init_from is required by method {self.method!r}: the run directory of "
                f"the pre-trained {registry.method(spec.init_from[0]).label} policy"
            )
        if self.init_from and not spec.init_from:
            users = [n for n, m in registry.METHODS.items() if m.init_from]
            raise ValueError(f"TrainConfig.init_from is only used by methods {users}, not {self.method!r}")
        if self.init_step < -1 or (self.init_step >= 0 and not self.init_from):
            raise ValueError(
                f"TrainConfig.init_step={self.init_step!r}: a checkpoint batch (>= 0) of init_from, or -1 for its "
                f"latest; it needs init_from"
            )
        if self.options is not None:
            self.options.check_run(self)

    @property
    def memory_mode(self) -> str:
        return registry.method(self.method).memory

    @property
    def fixed_task_run(self) -> bool:
        """Trains on the seed's fixed task set, environments and memory carried across batches."""
        return registry.method(self.method).fixed_tasks

    @property
    def resolved_split_seed(self) -> int:
        return resolve_split_seed(self.seed, self.split_seed)

    @property
    def batch_envs(self) -> int:
        return self.fixed_tasks if self.fixed_task_run else self.num_envs

    @property
    def steps_per_batch(self) -> int:
        return self.batch_envs * self.lifetime

    @property
    def num_batches(self) -> int:
        return max(1, round(self.total_steps / self.steps_per_batch))

    @property
    def env_steps_per_batch(self) -> int:
        """All environment steps of a batch: its lifetimes' plus what the method's options add (ULEE's goal
        search)."""
        extra = self.options.extra_env_steps(self) if self.options is not None else 0
        return self.steps_per_batch + self.batch_envs * extra

    @property
    def options(self) -> MethodOptions | None:
        """The method's own options (its registry record's `options` field), or None."""
        name = registry.method(self.method).options
        return getattr(self, name) if name else None

    @property
    def variant(self) -> str:
        """The method's variant as results name it (ULEE's ablation; "" for a method without variants)."""
        return self.options.variant_in(self) if self.options is not None else ""

    @property
    def updates_per_batch(self) -> int:
        return self.lifetime // self.steps_per_update

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# one layer: a tiny program traces and compiles ~14 % faster (the suite is compile-bound); the network tests
# that check memory passing between layers use the paper's two (tests/test_agent_core.py, test_fidelity.py)
TINY_NET = NetworkConfig(num_layers=1, hidden=32, num_heads=2, memory_len=16, head_hidden=(32, 32))
# the cpu preset's smaller network: at equal CPU time on 4Rooms-Trivial it explores better than the paper's
# (docs/cpu-scale.md, the network sweep; docs/deviations.md 27)
CPU_NET = NetworkConfig(hidden=128, num_heads=4, memory_len=64, head_hidden=(128, 128))
CPU_BATCHES = 32  # the cpu preset's budget: 32 batches x 64 envs x 5120 steps (docs/cpu-scale.md)
CPU_BENCHMARK = "4rooms-trivial"  # the cpu preset's (and plan's) benchmark (docs/cpu-scale.md)


def _preset_network(spec: registry.Method, name: str) -> NetworkConfig:
    """The preset's network with the method's encoder, critics and (DIAYN) skill conditioning."""
    net = {"tiny": TINY_NET, "cpu": CPU_NET}.get(name, NetworkConfig())
    skill = dict(num_skills=DIAYNConfig().num_skills, skill_bias_scale=8.0, output_init="fan_in_uniform")
    return dataclasses.replace(
        net, encoder=spec.encoder, num_critics=spec.num_critics, **(skill if spec.skill_policy else {})
    )


def _preset_fields(spec: registry.Method, name: str) -> dict:
    """TrainConfig fields of a method at a named preset, before overrides."""
    net = _preset_network(spec, name)
    ent = spec.ent_coef  # the entropy coefficients of the paper's table (DIAYN fine-tuning: 0.01, as it says)
    spu = spec.steps_per_update  # DIAYN updates every 512 steps
    base: dict = dict(method=spec.name, preset=name)
    if name == "tiny":
        base.update(
            num_rulesets=4000,
            num_envs=4,
            lifetime=64,
            steps_per_update=32,
            total_steps=4 * 64 * 3,
            episode_steps=16,
            fixed_tasks=4,
            network=net,
            ppo=PPOConfig(ent_coef=ent, num_minibatches=2, chunk_len=16),
            ulee=ULEEConfig(subsample=5, predictor_minibatch=4, predictor_chunk=64, predictor_holdout=2),
            diayn=DIAYNConfig(discriminator_minibatches=2, skill_episodes=2),
            rnd=RNDConfig(predictor_minibatches=2),
        )
    elif name == "cpu":
        base.update(
            benchmark=CPU_BENCHMARK,  # the cpu plan's: `train --preset cpu` trains what the plan trains
            num_rulesets=1_000_000,
            num_envs=64,
            lifetime=5120,
            steps_per_update=spu,
            total_steps=64 * 5120 * CPU_BATCHES,
            fixed_tasks=64,
            network=net,
            ppo=PPOConfig(ent_coef=ent, num_minibatches=4),
            # step 18's pick (S5, docs/deviations.md 25): of five schedules swept on seed 0 at 32 batches, the
            # one whose predictor beats a constant on a held-out slice of B_g by the most (0.58x its error),
            # grades the band (in-band slope 0.63) and does not memorise (held-out / train 1.23): buffer 10
            # batches, 2 epochs, minibatch 16 = 80 Adam steps per batch, every 5th environment held out.
            # Step 13's schedule (buffer 10, 4 epochs, minibatch 8, no slice) is the variant
            # "...+dp-buffer10-epochs4-mb8" (OLD_CPU_SCHEDULE)
            ulee=ULEEConfig(
                predictor_minibatch=16, predictor_epochs=2, buffer_batches=10, predictor_chunk=256, predictor_holdout=5
            ),
        )
    else:
        base.update(
            steps_per_update=spu,
            network=net,
            ppo=PPOConfig(ent_coef=ent),
            total_steps=1_000_000_000 if spec.fixed_tasks else 5_000_000_000,
        )
    return base


def preset(method: str = "rl2", name: str = "paper", **overrides) -> TrainConfig:
    """A TrainConfig for a method at a named preset, with field overrides (nested: "ppo.lr", "network.hidden")."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; allowed values: {list(PRESETS)}")
    spec = registry.method(method)
    base = dict(_preset_fields(spec, name), method=method)
    overrides = dict(overrides)
    if "init_from" in overrides:  # validated together with the method
        base["init_from"] = str(overrides.pop("init_from"))
    cfg = apply_overrides(TrainConfig(**base), overrides)
    if spec.options:  # the method's options as the paper sets them for this goal mapping (RND with f_grid)
        given = {k.split(".", 1)[1] for k in overrides if k.startswith(spec.options + ".")}
        adapted = cfg.options.for_mapping(cfg.goal_mapping, given)
        if adapted is not cfg.options:
            cfg = dataclasses.replace(cfg, **{spec.options: adapted})
    return cfg


def apply_overrides(cfg, overrides: dict):
    """Replace (possibly nested, dotted) fields; unknown names fail with the allowed ones."""
    nested: dict[str, dict] = {}
    flat: dict = {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[key] = value
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    for key in list(flat) + list(nested):
        if key not in fields:
            raise ValueError(f"unknown field {key!r} of {type(cfg).__name__}; allowed values: {sorted(fields)}")
    for key, sub in nested.items():
        flat[key] = apply_overrides(getattr(cfg, key), sub)
    hints = typing.get_type_hints(type(cfg))
    for key, value in list(flat.items()):
        if isinstance(value, str) and hints.get(key) in (int, float, bool):
            flat[key] = _parse(value, hints[key], key)
        elif isinstance(value, float) and hints.get(key) is int:  # 1e6 from a notebook: fine; 4.7: refused
            flat[key] = _parse(repr(value), int, key)
        elif isinstance(value, str) and typing.get_origin(hints.get(key)) in (collections.abc.Sequence, tuple, list):
            # "128,128" or "[128, 128]": a sequence of ints (network.head_hidden)
            items = [x for x in value.strip("[]() ").split(",") if x.strip()]
            flat[key] = tuple(_parse(x.strip(), int, key) for x in items)
    return dataclasses.replace(cfg, **flat)


def _parse(text: str, typ, key):
    """A --set value as the field's type: bool (true/false/1/0), a finite float, or an integer written as one
    ("4", "1e6", "1_000"; never "4.7", "inf" or "1e400", which int(float(...)) would silently cut or overflow)."""
    what = {bool: "true or false", int: "an integer", float: "a finite number"}[typ]
    bad = ValueError(f"field {key!r} expects {what}, got {text!r}")
    if typ is bool:
        if text.lower() not in ("true", "false", "1", "0"):
            raise bad
        return text.lower() in ("true", "1")
    try:
        value = float(text)
    except ValueError:
        raise bad from None
    if not math.isfinite(value):
        raise bad
    if typ is float:
        return value
    try:
        return int(text)
    except ValueError:
        if not value.is_integer():
            raise bad from None
        return int(value)


def from_dict(d: dict) -> TrainConfig:
    """A TrainConfig from its to_dict() (a run's config.json): every nested configuration rebuilt as its type."""
    d = dict(d)
    if "ulee" in d and "lp_interval" in d["ulee"]:  # the field's name before the window was fixed (same default)
        d["ulee"] = {("lp_window" if k == "lp_interval" else k): v for k, v in d["ulee"].items()}
    hints = typing.get_type_hints(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        if dataclasses.is_dataclass(hints[f.name]) and isinstance(d.get(f.name), dict):
            d[f.name] = hints[f.name](**d[f.name])
    return TrainConfig(**d)


def _options_type(method: str):
    name = registry.method(method).options
    return typing.get_type_hints(TrainConfig)[name] if name else MethodOptions


def main_variant(method: str) -> str:
    """The variant a method runs by default ("adversarial+bounded" for ULEE; "" for one without variants)."""
    return _options_type(method)().variant


def variant_overrides(method: str, variant: str) -> dict:
    """The config overrides that select a named variant of a method (ValueError for an unknown one)."""
    return _options_type(method).variant_overrides(variant)

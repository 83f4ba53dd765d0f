"""Looking inside a run: one lifetime step by step, where the agent goes, ULEE's curriculum on fresh
environments, and whether the Difficulty Predictor's d_hat matches the difficulty it is trained on.

Every function returns plain numpy data (drawn by `inspection_views`); `notebooks/inspect_run.py` only calls
and displays them. The policies run through the same `rollout.collect` as training and evaluation, and ULEE's
curriculum through the phase functions of `methods.ulee` (the same code as a training batch).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from ulee_core import benchmarks, calibration_results, curriculum, driver, evaluate, io, rollout
from ulee_core import envs as envs_lib
from ulee_core import episodes as episodes_lib
from ulee_core import runs as run_dirs
from ulee_core.methods import ulee
from ulee_core.registry import RANDOM

# ---- which checkpoint ------------------------------------------------------------------------------------------


def resolve_run_dir(run_dir: str) -> str:
    """A run directory (or shipped checkpoint) as given if it exists, else the same relative path from the
    repository root if that exists (a notebook's kernel may start elsewhere); the random policy's name stays. A
    path found in neither place is an error naming both."""
    if run_dir == RANDOM.name or Path(run_dir).exists():
        return run_dir
    here = Path(__file__).resolve().parent.parent / run_dir
    if not Path(run_dir).is_absolute() and here.exists():
        return str(here)
    raise FileNotFoundError(
        f"run_dir={run_dir!r}: no such run directory here or under {here.parent}; give a run directory, a shipped "
        f"checkpoint (results/<preset>/checkpoints/<run>) or {RANDOM.name!r}"
    )


def load_checkpoint(run_dir, step: int | None = None) -> run_dirs.Checkpoint:
    """A run's checkpoint (the newest intact one by default). Batch 0 is the method's fresh state from the run's
    seed (what the run started from) when the run kept no checkpoint of it."""
    if step == 0 and 0 not in run_dirs.checkpoint_steps(run_dir):
        cfg = run_dirs.load_config(run_dir)
        return run_dirs.Checkpoint(config=cfg, state=driver.initial_state(cfg, *run_dirs.load_splits(cfg)), step=0)
    return run_dirs.load_state(run_dir, step=step, log=lambda *_: None)


# ---- one lifetime, step by step ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LifetimeRecord:
    """The first `episodes` episodes of one environment's lifetime, one row per step (pre-action state)."""

    grid: np.ndarray  # (T, H, W, 2) uint8 (tile, colour) before the step's action
    pos: np.ndarray  # (T, 2) int32 agent (row, col)
    direction: np.ndarray  # (T,) int32 agent direction (0 up, 1 right, 2 down, 3 left)
    view: np.ndarray  # (T, V, V, 2) uint8 the agent's observation
    action: np.ndarray  # (T,) int32
    reward: np.ndarray  # (T,) float32 reward of the step
    done: np.ndarray  # (T,) bool the step ended an episode
    episode: np.ndarray  # (T,) int32 episode (0-based) each step belongs to
    skill: np.ndarray  # (T,) int32 DIAYN skill of the step (0 for other policies)
    goal: np.ndarray  # (goal_dim,) int the environment's mu_eval goal encoding (xminigrid)
    label: str  # who acted, for titles

    @property
    def num_steps(self) -> int:
        return int(self.action.shape[0])

    @property
    def num_episodes(self) -> int:
        return int(self.episode[-1]) + 1 if self.num_steps else 0

    def episode_returns(self) -> np.ndarray:
        """(E,) summed reward of each episode."""
        return np.bincount(self.episode, weights=self.reward, minlength=self.num_episodes)

    def first_steps(self) -> np.ndarray:
        """(E,) index of each episode's first step."""
        return np.flatnonzero(np.r_[True, self.done[:-1]])

    def last_steps(self) -> np.ndarray:
        """(E,) index of each episode's last step (where it reached the goal or ran out of steps)."""
        return np.flatnonzero(self.done)

    def reached(self) -> np.ndarray:
        """(T,) bool: the step reached the goal (positive reward)."""
        return self.reward > 0


@functools.cache
def _lifetime_fn(policy: rollout.Policy | None, env: envs_lib.LifetimeEnv, steps: int):
    def run(variables, ruleset, key, schedule):
        k_reset, k_act = jax.random.split(key)
        rs = jax.tree.map(lambda x: x[None], ruleset)
        state = jax.vmap(env.reset)(rs, k_reset[None])
        net = policy.net if policy is not None else None
        agent = rollout.init_agent(net, 1) if net is not None else episodes_lib.random_agent(1)
        agent = agent.replace(skill=schedule[:, 0])
        extras = rollout.Extras(skill_schedule=schedule, record_states=True, record_memory=False)
        _, _, tr = rollout.collect(rollout.Actor(policy, variables), env, rs, state, agent, k_act, steps, extras)
        return tr

    return jax.jit(run)


def record_lifetime(
    who: evaluate.Evaluated,
    benchmark: str | None = None,
    env_index: int = 0,
    episodes: int = 4,
    key: jax.Array | None = None,
    protocol: str = "exploration",
) -> LifetimeRecord:
    """Run `who` (a checkpoint's policy or the random policy) for `episodes` episodes of one environment: the
    env_index-th of the protocol's environments for the run's seed (mu_eval draws of the exploration protocol
    by default). DIAYN runs each skill in turn in a random order (as the exploration protocol); a fine-tuned
    DIAYN policy keeps its task's skill. benchmark defaults to the run's own (required for the random policy)."""
    if episodes < 1:
        raise ValueError(f"episodes={episodes}; allowed values: >= 1")
    if env_index < 0:
        raise ValueError(f"env_index={env_index}; allowed values: >= 0")
    bench = benchmark or who.ident["benchmark"]
    if bench not in benchmarks.BENCHMARKS:
        raise ValueError(f"benchmark={bench!r}; allowed values: {sorted(benchmarks.BENCHMARKS)}")
    where = evaluate.protocol_environments(protocol, who, env_index + 1, bench)
    env, ruleset = where.env, jax.tree.map(lambda x: x[env_index], where.rulesets)
    key = jax.random.key(who.ident["seed"]) if key is None else key
    k_run, k_skill = jax.random.split(jax.random.fold_in(key, env_index))
    if who.skills is not None:  # the method's schedule (DIAYN: every skill in turn; fine-tuned: the task's)
        schedule = who.skills.one_lifetime(k_skill, env_index, episodes)
    else:
        schedule = np.zeros((1, episodes), np.int32)
    tr = _lifetime_fn(who.policy, env, episodes * env.max_steps)(
        who.variables, ruleset, k_run, jnp.asarray(schedule, jnp.int32)
    )
    tr = jax.device_get(tr)
    done = np.asarray(tr.done[:, 0])
    steps = int(np.flatnonzero(done)[episodes - 1]) + 1  # every episode ends by max_steps
    cut = lambda x: np.asarray(x[:steps, 0])
    episode = np.concatenate([[0], np.cumsum(done[: steps - 1])]).astype(np.int32)
    label = who.ident["method"] + (f" ({who.ident['ablation']})" if who.ident.get("ablation") else "")
    return LifetimeRecord(
        grid=cut(tr.grid),
        pos=cut(tr.agent_pos).astype(np.int32),
        direction=cut(tr.agent_dir).astype(np.int32),
        view=cut(tr.inputs.obs),
        action=cut(tr.action).astype(np.int32),
        reward=cut(tr.reward).astype(np.float32),
        done=cut(tr.done).astype(bool),
        episode=episode,
        skill=schedule[0, np.minimum(episode, episodes - 1)].astype(np.int32),
        goal=np.asarray(ruleset.goal),
        label=f"{label}, {who.ident['train_steps']:,} training steps",
    )


def record_first_success(
    who: evaluate.Evaluated, benchmark: str | None = None, episodes: int = 4, search: int = 16
) -> tuple[int, LifetimeRecord, bool]:
    """(env_index, record, found): the first of the protocol's environments, in index order 0, 1, ...,
    search - 1, whose recorded lifetime reaches its goal at least once; env 0's when none of them does
    (found False). The rule a notebook states when it shows "a lifetime with a success"."""
    if search < 1:
        raise ValueError(f"search={search}; allowed values: >= 1")
    first = None
    for i in range(search):
        record = record_lifetime(who, benchmark, env_index=i, episodes=episodes)
        first = record if first is None else first
        if record.reached().any():
            return i, record, True
    return 0, first, False


def visitation(pos: np.ndarray, groups: np.ndarray, num_groups: int, shape: tuple[int, int]) -> np.ndarray:
    """Steps spent on each cell, per group (an episode, a skill). pos: (T, 2) (row, col); groups: (T,) in
    [0, num_groups) -> (num_groups, H, W) counts."""
    counts = np.zeros((num_groups, *shape), np.int64)
    np.add.at(counts, (np.asarray(groups), pos[:, 0], pos[:, 1]), 1)
    return counts


def episode_visitation(record: LifetimeRecord) -> np.ndarray:
    """(E, H, W) steps per cell in each episode of the lifetime."""
    return visitation(record.pos, record.episode, record.num_episodes, record.grid.shape[1:3])


def skill_visitation(record: LifetimeRecord, num_skills: int) -> np.ndarray:
    """(S, H, W) steps per cell under each DIAYN skill."""
    return visitation(record.pos, record.skill, num_skills, record.grid.shape[1:3])


# ---- goal encodings as text ---------------------------------------------------------------------------------------

# xminigrid's goal ids (xminigrid.core.goals) and what their arguments are
_GOALS = {
    0: ("no goal", 0),
    1: ("hold {0}", 1),
    2: ("stand on {0}", 1),
    3: ("go next to {0}", 1),
    4: ("put {0} next to {1}", 2),
    5: ("put {0} on a position", 1),
    6: ("go to a position", 0),
    7: ("put {0} above {1}", 2),
    8: ("put {0} right of {1}", 2),
    9: ("put {0} below {1}", 2),
    10: ("put {0} left of {1}", 2),
    11: ("stand below {0}", 1),
    12: ("stand left of {0}", 1),
    13: ("stand above {0}", 1),
    14: ("stand right of {0}", 1),
}
_TILES = {1: "floor", 3: "ball", 4: "square", 5: "pyramid", 6: "goal", 7: "key", 11: "hexagon", 12: "star"}
_COLOURS = ("", "red", "green", "blue", "purple", "yellow", "grey", "black", "orange", "white", "brown", "pink")


def describe_goal(goal: np.ndarray) -> str:
    """A readable sentence for an xminigrid goal encoding (id, tile, colour, ...)."""
    goal = [int(v) for v in np.asarray(goal)]
    if goal[0] not in _GOALS:
        return f"goal {goal}"
    text, args = _GOALS[goal[0]]
    tiles = [
        f"{_COLOURS[goal[2 + 2 * i]] if goal[2 + 2 * i] < len(_COLOURS) else '?'} "
        f"{_TILES.get(goal[1 + 2 * i], 'tile')}".strip()
        for i in range(args)
    ]
    return text.format(*tiles)


def counts_change(s0_grid: np.ndarray, grid: np.ndarray) -> str:
    """What f_counts sees change from s0 to a candidate goal state (grids (H, W, 2)): the objects whose count
    went down (picked up) or up (put down, or made by a rule), e.g. "-red ball, +green key"; "none" when the
    counts are s0's (a goal f_counts cannot tell from the start). Floor, walls and empty cells are left out."""

    def count(g):
        objects = g[..., 0] > 2  # 0 empty, 1 floor, 2 wall
        pairs, n = np.unique(g[objects].reshape(-1, 2), axis=0, return_counts=True)
        return {tuple(int(v) for v in p): int(k) for p, k in zip(pairs, n)}

    before, after = count(s0_grid), count(grid)
    name = lambda p: f"{_COLOURS[p[1]] if p[1] < len(_COLOURS) else '?'} {_TILES.get(p[0], 'tile')}"
    parts = []
    for p in sorted(set(before) | set(after)):
        d = after.get(p, 0) - before.get(p, 0)
        if d:
            parts.append(("+" if d > 0 else "-") + (f"{abs(d)} " if abs(d) > 1 else "") + name(p))
    return ", ".join(parts) or "none"


def goal_cells(goal: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """(K, 2) the (row, col) cells of `grid` (H, W, 2: tile, colour; s0 for a lifetime) that hold an object its
    goal names (one or two (tile, colour) pairs of the encoding), in row-major order; (0, 2) when none does."""
    goal = [int(v) for v in np.asarray(goal)]
    _, args = _GOALS.get(goal[0], ("", 0))
    hit = np.zeros(grid.shape[:2], bool)
    for i in range(args):
        hit |= (grid[..., 0] == goal[1 + 2 * i]) & (grid[..., 1] == goal[2 + 2 * i])
    return np.argwhere(hit)


# ---- the benchmarks themselves (paper Fig. 1) ---------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BenchmarkSample:
    """mu_eval environments of one paper benchmark at their initial state s0."""

    benchmark: str  # benchmarks.BENCHMARKS key
    name: str  # the paper's name, e.g. "4Rooms-Small"
    grid: np.ndarray  # (N, H, W, 2) uint8 (tile, colour)
    pos: np.ndarray  # (N, 2) the agent's (row, col)
    direction: np.ndarray  # (N,) the agent's direction
    goal: np.ndarray  # (N, G) xminigrid goal encodings
    num_rules: np.ndarray  # (N,) rules besides the goal


def sample_environments(
    benchmark: str, num: int = 4, seed: int = 0, num_rulesets: int = 1_000_000, split_seed: int = 100
) -> BenchmarkSample:
    """`num` environments of a benchmark's mu_eval (the split of `split_seed`, as the runs of seed
    split_seed - 100 see it), drawn with key(seed) and reset with key(seed + 1)."""
    if num < 1:
        raise ValueError(f"num={num}; allowed values: >= 1")
    spec = benchmarks.benchmark_spec(benchmark)
    _, mu_eval = envs_lib.split(envs_lib.load_benchmark(spec.benchmark, num=num_rulesets, verbose=False), split_seed)
    env = envs_lib.LifetimeEnv.xland(benchmark)
    rulesets = envs_lib.sample_rulesets(mu_eval, jax.random.key(seed), num)
    states = jax.vmap(env.reset)(rulesets, jax.random.split(jax.random.key(seed + 1), num)).timestep.state
    rules = np.asarray(rulesets.rules)
    return BenchmarkSample(
        benchmark=benchmark,
        name=spec.name,
        grid=np.asarray(states.grid),
        pos=np.asarray(states.agent.position),
        direction=np.asarray(states.agent.direction),
        goal=np.asarray(rulesets.goal),
        num_rules=np.any(rules != 0, axis=-1).sum(axis=-1),
    )


# ---- ULEE's curriculum --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CurriculumSample:
    """A fresh batch of environments as a ULEE checkpoint's curriculum sees them."""

    s0_grid: np.ndarray  # (B, H, W, 2) xi_M
    s0_pos: np.ndarray  # (B, 2)
    grid: np.ndarray  # (B, C, H, W, 2) candidate goal states
    pos: np.ndarray  # (B, C, 2)
    d_hat: np.ndarray  # (B, C) predicted difficulty of each candidate
    chosen: np.ndarray  # (B,) the candidate the run's sampling scheme picked
    picks: np.ndarray  # (B, C) share of `draws` independent draws that picked each candidate
    lower_bound: float
    upper_bound: float
    sampling: str
    batch: int  # batches the checkpoint had trained


def _require_ulee(checkpoint: run_dirs.Checkpoint) -> None:
    if checkpoint.config.method != "ulee":
        raise ValueError(f"the curriculum belongs to ULEE runs; this run's method={checkpoint.config.method!r}")


def _fresh_batch(cfg, state, train_bench, key, num_envs: int):
    """Environments, s0, goal-search candidates and their d_hat, as the first phases of a ULEE batch."""
    k_env, k_search = jax.random.split(key)
    envs = ulee.sample_environments(cfg, train_bench, k_env, num_envs)
    xi = ulee.initial_states(cfg, envs)
    candidates = ulee.search_goals(cfg, state.goal_search, envs, k_search)
    return envs, xi, candidates, ulee.predict_difficulties(cfg, state.predictor, xi, candidates)


def curriculum_sample(
    checkpoint: run_dirs.Checkpoint, num_envs: int = 4, key: jax.Array | None = None, draws: int = 256
) -> CurriculumSample:
    """num_envs fresh mu_unsup environments, their candidate goals (the checkpoint's goal search), d_hat of each,
    one goal drawn by the run's sampling scheme and the pick frequencies over `draws` draws."""
    _require_ulee(checkpoint)
    cfg, state = checkpoint.config, checkpoint.state
    key = jax.random.key(cfg.seed) if key is None else key
    k_batch, k_pick = jax.random.split(key)
    train_bench, _ = run_dirs.load_splits(cfg)
    _, xi, candidates, d_hat = _fresh_batch(cfg, state, train_bench, k_batch, num_envs)
    lp = None
    if cfg.ulee.sampling == "learning_progress":
        lp = ulee.learning_progress(cfg, state, xi, candidates, d_hat)[0]
    picks = jax.vmap(lambda k: curriculum.sample_goals(cfg.ulee, d_hat, k, lp))(jax.random.split(k_pick, draws))
    C = d_hat.shape[1]
    freq = jax.nn.one_hot(picks, C).mean(axis=0)
    return CurriculumSample(
        s0_grid=np.asarray(xi.grid),
        s0_pos=np.asarray(xi.pos),
        grid=np.asarray(candidates.grid),
        pos=np.asarray(candidates.pos),
        d_hat=np.asarray(d_hat),
        chosen=np.asarray(picks[0]),
        picks=np.asarray(freq),
        lower_bound=cfg.ulee.lower_bound,
        upper_bound=cfg.ulee.upper_bound,
        sampling=cfg.ulee.sampling,
        batch=int(checkpoint.step),
    )


# ---- is the Difficulty Predictor right? ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Calibration:
    """Predicted difficulty against the realised post-adaptation failure rate of the same goals."""

    d_hat: np.ndarray  # (N,) predicted before the goals were attempted
    d_tilde: np.ndarray  # (N,) realised: 1 - success over the K-episode protocol the predictor is trained on
    table: pd.DataFrame  # per d_hat bin: lo, hi, goals, mean_predicted, realised
    batch: int

    @property
    def mean_abs_error(self) -> float:
        return float(np.mean(np.abs(self.d_hat - self.d_tilde)))


def calibration_table(d_hat: np.ndarray, d_tilde: np.ndarray, bins: int = 10) -> pd.DataFrame:
    """Goals binned by predicted difficulty on [0, 1] (equal widths, the last bin closed): per bin its edges,
    the number of goals, their mean d_hat and their mean realised d_tilde (NaN in an empty bin)."""
    return calibration_results.reliability(d_hat, d_tilde, bins)


@functools.cache
def _calibration_fn(cfg):
    def run(state, train_bench, key):
        k_batch, k_select, k_life, k_sed = jax.random.split(key, 4)
        envs, xi, candidates, d_hat = _fresh_batch(cfg, state, train_bench, k_batch, cfg.num_envs)
        chosen = ulee.select_goals(cfg, candidates, d_hat, k_select)
        life = ulee.live_lifetimes(cfg, state.policy, envs, chosen.goals, k_life)
        if cfg.ulee.difficulty == "sed":
            d_tilde = ulee.single_episode_difficulty(cfg, life.state, envs, chosen.goals, k_sed)
        else:
            d_tilde = curriculum.ring_difficulty(life.aux)
        return jnp.take_along_axis(d_hat, chosen.index[:, None], axis=1)[:, 0], d_tilde

    return jax.jit(run)


def calibration(
    checkpoint: run_dirs.Checkpoint,
    key: jax.Array | None = None,
    rounds: int = 1,
    bins: int = 10,
    sampling: str = "uniform",
) -> Calibration:
    """d_hat of goals the checkpoint's goal search proposes, against their realised difficulty under the very
    protocol the predictor learns from: a lifetime of the checkpoint's Pre-trained Policy under the goal (with
    its PPO updates, thrown away afterwards), d_tilde over its last K episodes (or K fresh episodes for SED).
    sampling: how each environment's goal is drawn from its candidates; "uniform" (default) covers the whole
    range of d_hat, the run's own scheme only its bounds. rounds: batches of cfg.num_envs environments."""
    _require_ulee(checkpoint)
    allowed = ("uniform", "bounded")
    if sampling not in allowed:
        raise ValueError(f"sampling={sampling!r}; allowed values: {list(allowed)}")
    cfg = checkpoint.config
    cfg = dataclasses.replace(cfg, ulee=dataclasses.replace(cfg.ulee, sampling=sampling))
    key = jax.random.key(cfg.seed) if key is None else key
    train_bench, _ = run_dirs.load_splits(cfg)
    state = ulee.ULEEState(**{f.name: getattr(checkpoint.state, f.name) for f in dataclasses.fields(ulee.ULEEState)})
    fn = _calibration_fn(cfg)
    pairs = [jax.device_get(fn(state, train_bench, jax.random.fold_in(key, r))) for r in range(rounds)]
    d_hat = np.concatenate([np.asarray(p[0]) for p in pairs])
    d_tilde = np.concatenate([np.asarray(p[1]) for p in pairs])
    return Calibration(
        d_hat=d_hat, d_tilde=d_tilde, table=calibration_table(d_hat, d_tilde, bins), batch=checkpoint.step
    )


def calibration_key(cfg) -> dict:
    """The calibration results key of a ULEE run: calibration_results.KEY's columns."""
    return dict(
        preset=cfg.preset,
        method=cfg.method,
        ablation=cfg.ulee.ablation,
        schedule=cfg.ulee.predictor_schedule,
        benchmark=cfg.benchmark,
        goal_mapping=cfg.goal_mapping,
        seed=cfg.seed,
    )


def calibration_frame(checkpoint: run_dirs.Checkpoint, cal: Calibration) -> pd.DataFrame:
    """A checkpoint's calibration goals as calibration results rows (calibration_results.COLUMNS)."""
    cfg = checkpoint.config
    return calibration_results.frame(
        cal.d_hat,
        cal.d_tilde,
        batch=int(checkpoint.step),
        train_steps=int(checkpoint.step) * cfg.steps_per_batch,
        lower_bound=cfg.ulee.lower_bound,
        upper_bound=cfg.ulee.upper_bound,
        **calibration_key(cfg),
    )


def calibrate_run(run_dir, steps, results_dir="results", rounds: int = 8, log=print) -> Path:
    """The calibration protocol at each of a ULEE run's checkpoints `steps` (rounds x num_envs goals each, the
    same fresh environments at every checkpoint), added to its file under <results_dir>/<preset>/calibration/.
    A checkpoint the file already holds is not measured again. Returns the file's path."""
    cfg = run_dirs.load_config(run_dir)
    if cfg.method != "ulee":
        raise ValueError(f"{run_dir}: calibration needs a ULEE run (it has a Difficulty Predictor), got {cfg.method!r}")
    kept = run_dirs.checkpoint_steps(run_dir)
    absent = [s for s in steps if s not in kept and s != 0]
    if absent:
        raise ValueError(f"{run_dir}: no checkpoint of batch(es) {absent}; kept: {kept}")
    path = Path(results_dir) / calibration_results.file_name(**calibration_key(cfg))
    for step in steps:
        if path.exists() and step in set(calibration_results.read(path).batch):
            log(f"{path}: batch {step} measured already")
            continue
        t0 = time.perf_counter()
        ck = load_checkpoint(run_dir, step)
        cal = calibration(ck, rounds=rounds)
        meta = dict(ulee=dataclasses.asdict(cfg.ulee), rounds=rounds, num_envs=cfg.num_envs)
        calibration_results.write(
            calibration_frame(ck, cal), results_dir, code_version=io.code_version(), config=meta,
            run_dir=Path(run_dir).name,
        )  # fmt: skip
        seconds = time.perf_counter() - t0
        log(f"{path}: batch {step}, {len(cal.d_hat)} goals, MAE {cal.mean_abs_error:.3f} ({seconds:.0f} s)")
    return path

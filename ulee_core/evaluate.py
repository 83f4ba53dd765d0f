"""Evaluation protocols of the paper (§4.3, Appendix "Experimental Procedures"), as functions of a policy, a
benchmark, a seed and a size, plus the command line. The protocols' sizes are `ulee_core.protocols`.

Every protocol runs fresh lifetimes (`episodes.run_lifetimes`): n environments, each for E sequential episodes,
memory starting empty; actions are sampled. On the XLand benchmarks s0 is fixed for the whole lifetime;
MiniGrid uses XLand-MiniGrid's default configuration, a fresh s0 at every episode (`minigrid_s0`, recorded in
the results metadata). The result is a per-(environment, episode) table in the results schema.

A skill-conditioned policy runs its lifetimes as its method's `skill_schedule` hook says (registry interface),
nothing here names a method: a pre-trained DIAYN policy explores 2 episodes per skill, the skills in a random
order with each used once before any repeat, and on adaptation runs 10 more with the best skill (highest mean
return in its episodes, ties to the lowest id), in the same lifetime (`methods.diayn.ExploreThenBest`); a
fine-tuned one keeps each task's skill (`episodes.FixedSkills`).

Evaluation environments come from a key derived from the training seed and the protocol, so for one seed every
method sees the same environments (paired comparisons) and different seeds see independent ones; the curve
protocols (Fig. 3c, Fig. 5) also fold in the checkpoint's training steps: a fresh set at every evaluation point,
the same set for every method at that point. mu_eval is that of the evaluated run's own split seed.
"""

from __future__ import annotations

import sys

if __name__ == "__main__":
    # `python -m ulee_core.evaluate --devices N`: N virtual CPU devices exist only if asked for before xminigrid
    # (imported below) starts JAX's backends
    from ulee_core import cli as cli
    from ulee_core import sharding as sharding

    sharding.start_cpu_devices(cli.devices_in(sys.argv[1:]))

import dataclasses
import functools
import numbers
import os
import time
from pathlib import Path

import jax
import pandas as pd

from ulee_core import benchmarks, cli, config, io, registry, results, rollout, sharding, training_results
from ulee_core import envs as envs_lib
from ulee_core import learner as learner_lib
from ulee_core import runs as run_dirs
from ulee_core.episodes import Chunking, EpisodeLog, Lifetimes, SkillSchedule, clear_compiled, run_lifetimes
from ulee_core.protocols import PROTOCOLS, protocol_spec
from ulee_core.registry import RANDOM

EVAL_SEED_OFFSET = 10_000  # evaluation keys: key(EVAL_SEED_OFFSET + seed), folded with the protocol


def eval_key(seed: int, protocol: str, train_steps: int = 0) -> jax.Array:
    """The evaluation key of a (training seed, protocol): independent of the method. Curve protocols fold in
    the evaluated checkpoint's training steps (a fresh environment set per evaluation point); the others
    ignore train_steps, so a run's final checkpoint and the random policy see the same environments."""
    key = jax.random.fold_in(jax.random.key(EVAL_SEED_OFFSET + seed), protocol_spec(protocol).salt)
    if protocol_spec(protocol).curve:
        # fold_in takes 32 bits: fold the step count in two halves (paper budgets exceed 2^32)
        key = jax.random.fold_in(jax.random.fold_in(key, int(train_steps) >> 32), int(train_steps) & 0xFFFFFFFF)
    return key


# ---- protocols ---------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Evaluated:
    """A policy to evaluate: network + variables (None for random) and its identity in the results."""

    policy: rollout.Policy | None
    variables: object
    ident: dict
    """Its results columns: a results.RunKey's, with preset, train_steps and init_steps (`key` reads it back)."""
    skills: SkillSchedule | None = None
    """How a skill-conditioned policy picks each episode's skill (its method's `skill_schedule` hook); None:
    no skills."""
    episode_steps: int = 256
    """XLand episode horizon of the run (256 in the paper; tiny runs use 16)."""
    num_rulesets: int = 1_000_000
    """Size of the benchmark the run's split came from."""
    split_seed: int = -1
    """Seed of the run's mu_train/mu_eval split; -1 means seed + 100 (TrainConfig.split_seed's default)."""

    @property
    def resolved_split_seed(self) -> int:
        return config.resolve_split_seed(self.ident["seed"], self.split_seed)

    @property
    def key(self) -> results.RunKey:
        return results.RunKey(**{f.name: self.ident[f.name] for f in dataclasses.fields(results.RunKey)})


def random_policy(seed: int, preset: str = "cpu", split_seed: int = -1) -> Evaluated:
    """The uniform random policy, evaluated in the environments of `preset` (tiny: 16-step episodes, 4k
    rulesets; otherwise the paper's 256 and 1M) and split so that it pairs with the trained runs of that
    preset and seed."""
    sized = config.preset("rl2", preset, seed=seed, split_seed=split_seed)
    return Evaluated(
        None,
        None,
        dict(results.RunKey(RANDOM.name, seed=seed).columns(), preset=preset, train_steps=0),
        episode_steps=sized.episode_steps,
        num_rulesets=sized.num_rulesets,
        split_seed=sized.resolved_split_seed,
    )


def from_checkpoint(run_dir, step: int | None = None) -> Evaluated:
    """The policy of a training run directory (latest checkpoint, or `step`). A run initialised from another
    is labelled with that run's method (fine-tuned ULEE / DIAYN; RL² initialised from ULEE is "ulee")."""
    run = run_dirs.load_state(run_dir, step=step)
    cfg, state, batch = run.config, run.state, run.step
    ident = dict(run_ident(run_dir, cfg), train_steps=batch * cfg.steps_per_batch)
    hook = getattr(registry.implementation(cfg.method), "skill_schedule", None)
    return Evaluated(
        rollout.Policy(cfg.network, cfg.memory_mode),
        state.policy.variables,
        ident,
        skills=hook(cfg, state) if hook is not None else None,
        episode_steps=cfg.episode_steps,
        num_rulesets=cfg.num_rulesets,
        split_seed=cfg.resolved_split_seed,
    )


def run_ident(run_dir, cfg: config.TrainConfig | None = None) -> dict:
    """A run's identity in the results: its results.RunKey's columns (a run initialised from another carries
    that run's method, ablation and goal mapping), its preset and init_steps."""
    cfg = cfg or run_dirs.load_config(run_dir)
    src = run_dirs.load_config(cfg.init_from) if cfg.init_from else cfg
    mapping = src.goal_mapping if registry.method(src.method).pretraining else ""
    key = results.RunKey(src.method, src.variant, mapping, cfg.benchmark, cfg.seed)
    return dict(key.columns(), preset=cfg.preset, init_steps=run_dirs.init_steps(run_dir))


def export_training(run_dir, results_dir) -> Path:
    """Write a run's per-batch metrics (its metrics.parquet) as training results under
    <results_dir>/<preset>/training/ (training_results); returns the path."""
    run_dir = Path(run_dir)
    path = run_dir / "metrics.parquet"
    if not path.exists():
        raise FileNotFoundError(f"{path}: the run has no metrics yet (train it first)")
    cfg = run_dirs.load_config(run_dir)
    df = training_results.frame(pd.read_parquet(path), **run_ident(run_dir, cfg), trainer=cfg.method)
    return training_results.write(
        df, results_dir, code_version=io.code_version(), config=dataclasses.asdict(cfg), run_dir=run_dir.name
    )


@dataclasses.dataclass(frozen=True)
class Environments:
    """The environments a protocol runs `who` in, one lifetime each: the environment, its tasks, their s0 keys."""

    env: envs_lib.LifetimeEnv
    rulesets: object  # batched RuleSet (runs, ...); None on MiniGrid
    reset_keys: object = None  # (runs,) each task's own s0 key (the fixed task sets); None: drawn from the key


def evaluation_environments(
    protocol: str,
    benchmark: str,
    seed: int,
    runs: int,
    num_rulesets: int = 1_000_000,
    split_seed: int | None = None,
    episode_steps: int = 256,
    train_steps: int = 0,
):
    """The Environments of an XLand protocol (rulesets (runs, ...), reset keys (runs,) or None): fresh mu_eval
    draws, or the seed's fixed task set with its own reset keys (the s0 the fine-tuning runs train on). split_seed: the
    evaluated run's (None: seed + 100); train_steps: the checkpoint's (curve protocols draw a set per point)."""
    split = config.resolve_split_seed(seed, -1 if split_seed is None else split_seed)
    mu_eval = _mu_eval(benchmark, num_rulesets, split)
    keys = None
    if protocol_spec(protocol).source == "fixed":
        tasks = learner_lib.fixed_task_set(mu_eval, seed, runs)
        rulesets, keys = tasks.rulesets, tasks.reset_keys
    else:
        rulesets = envs_lib.sample_rulesets(mu_eval, jax.random.fold_in(eval_key(seed, protocol, train_steps), 1), runs)
    return Environments(_xland_env(benchmark, episode_steps), rulesets, keys)


def protocol_environments(
    protocol: str,
    who: Evaluated,
    runs: int,
    benchmark: str | None = None,
    num_rulesets: int | None = None,
    episode_steps: int | None = None,
) -> Environments:
    """The XLand environments `evaluate` runs `who` on: evaluation_environments with the run's own seed, split
    seed, benchmark size, horizon and (curve protocols) checkpoint steps."""
    bench = benchmark or who.ident["benchmark"]
    if not bench:
        raise ValueError(f"protocol {protocol!r} needs --benchmark (allowed values: {sorted(benchmarks.BENCHMARKS)})")
    return evaluation_environments(
        protocol,
        bench,
        who.ident["seed"],
        runs,
        num_rulesets or who.num_rulesets,
        split_seed=who.resolved_split_seed,
        episode_steps=episode_steps or who.episode_steps,
        train_steps=who.ident["train_steps"],
    )


@functools.lru_cache(maxsize=4)
def _mu_eval(benchmark: str, num_rulesets: int, split_seed: int):
    """mu_eval of a benchmark split, loaded once per process (decompressing 1M rulesets takes seconds)."""
    spec = benchmarks.benchmark_spec(benchmark)
    bench = envs_lib.load_benchmark(spec.benchmark, num=num_rulesets, verbose=num_rulesets >= 100_000)
    return envs_lib.split(bench, split_seed)[1]


def _xland_env(benchmark: str, episode_steps: int) -> envs_lib.LifetimeEnv:
    return envs_lib.LifetimeEnv.xland(benchmark, "extrinsic", max_steps=episode_steps)


@dataclasses.dataclass(frozen=True)
class _Target:
    """One environment family a protocol runs: a MiniGrid environment, or the benchmark's fixed tasks."""

    eval_benchmark: str
    where: Environments
    key: jax.Array
    desc: str = ""  # the progress bar's
    label: str = ""  # the log line's


def _minigrid_targets(key, names, horizon: str, s0: str):
    """Every MiniGrid environment in order, each built when its turn comes, with its own key."""
    for i, name in enumerate(list(names or benchmarks.MINIGRID_ENVS)):
        env = minigrid_env(name, horizon, s0)
        yield _Target(name, Environments(env, None), jax.random.fold_in(key, i), desc=name, label=f"{name:22s}")


def _xland_targets(protocol: str, who, key, o: EvalOptions, runs: int):
    bench = o.benchmark or who.ident["benchmark"]
    where = protocol_environments(protocol, who, runs, bench, o.num_rulesets, o.episode_steps)
    yield _Target(bench, where, key, desc=protocol, label=f"{protocol} on {bench}:")


@dataclasses.dataclass(frozen=True)
class EvalOptions:
    """How `evaluate` runs a protocol, beyond which protocol and whose policy: its sizes (None: the protocol's own,
    ulee_core.protocols, or the evaluated run's), where (the XLand benchmark, the MiniGrid variant) and how
    (chunks, devices, a progress bar). The one record that `evaluate`, `evaluate_and_save` and the command line
    share; `evaluate(protocol, who, runs=4)` overrides one field."""

    benchmark: str | None = None
    """XLand benchmark evaluated on, one of benchmarks.BENCHMARKS (None: the evaluated run's own); MiniGrid
    ignores it."""
    runs: int | None = None
    """Environments, one lifetime each, per benchmark or MiniGrid environment (None: the protocol's)."""
    episodes: int | None = None
    """Episodes per lifetime (None: the protocol's)."""
    num_rulesets: int | None = None
    """Size of the benchmark that mu_eval is split from (None: the evaluated run's)."""
    episode_steps: int | None = None
    """XLand episode horizon (None: the evaluated run's)."""
    minigrid_envs: tuple[str, ...] | None = None
    """MiniGrid environments to run, in order (None: all of benchmarks.MINIGRID_ENVS)."""
    minigrid_horizon: str = "default"
    """MiniGrid episode horizon, one of envs.MINIGRID_HORIZONS."""
    minigrid_s0: str = "per_episode"
    """MiniGrid start states, one of envs.S0_MODES: a fresh s0 every episode (XLand-MiniGrid's default, the
    paper) or one per lifetime."""
    env_chunk: int = 2048
    """Environments per compiled chunk: a memory bound; the episodes do not depend on it."""
    devices: int | None = None
    """Devices the environments are split over (None: all this process sees; the same episodes on any count)."""
    progress: bool = True
    """A progress bar per environment family."""

    def __post_init__(self):
        for name in ("runs", "episodes", "num_rulesets", "episode_steps", "env_chunk", "devices"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1):
                raise ValueError(f"EvalOptions.{name}={v!r}: must be an integer >= 1 (or None: the default)")
        if self.benchmark is not None and self.benchmark not in benchmarks.BENCHMARKS:
            allowed = sorted(benchmarks.BENCHMARKS)
            raise ValueError(f"EvalOptions.benchmark={self.benchmark!r}; allowed values: {allowed}")
        for name, allowed in (("minigrid_horizon", envs_lib.MINIGRID_HORIZONS), ("minigrid_s0", envs_lib.S0_MODES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"EvalOptions.{name}={getattr(self, name)!r}; allowed values: {list(allowed)}")
        if self.minigrid_envs is not None:
            object.__setattr__(self, "minigrid_envs", tuple(self.minigrid_envs))  # a list from a command line

    @classmethod
    def of(cls, options: EvalOptions | None = None, **fields) -> EvalOptions:
        """options (default: every field's default) with `fields` replaced; an unknown field is an error naming
        it and the allowed ones."""
        allowed = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(fields) - set(allowed))
        if unknown:
            raise TypeError(f"unknown evaluation option(s) {unknown}; allowed: {allowed}")
        options = cls() if options is None else options
        return dataclasses.replace(options, **fields) if fields else options


def evaluate(protocol: str, who: Evaluated, options: EvalOptions | None = None, log=print, **fields) -> pd.DataFrame:
    """Run a protocol; returns the results frame (schema of ulee_core.results), its s0 mode in
    `df.attrs["s0"]` ("fixed" on XLand; options.minigrid_s0 on MiniGrid). `fields` replace options' fields
    (EvalOptions.of). num_rulesets and episode_steps default to the evaluated run's own; mu_eval is the run's
    split."""
    o = EvalOptions.of(options, **fields)
    mesh = sharding.env_mesh(o.devices)
    mesh = mesh if mesh.devices.size > 1 else None
    spec = protocol_spec(protocol)
    runs, episodes = o.runs or spec.runs, o.episodes or spec.episodes
    key = eval_key(who.ident["seed"], protocol, who.ident["train_steps"])
    if spec.source == "minigrid":
        where = _minigrid_targets(key, o.minigrid_envs, o.minigrid_horizon, o.minigrid_s0)
    else:
        where = _xland_targets(protocol, who, key, o, runs)
    frames, k = [], min(spec.last_k, episodes)
    for t in where:
        how = Chunking(env_chunk=o.env_chunk, mesh=mesh, progress=o.progress, desc=t.desc)
        ep = run_episodes(who, t.where, t.key, runs, episodes, how=how)
        frames.append(results.frame(ep, **who.ident, protocol=protocol, eval_benchmark=t.eval_benchmark))
        mean = results.last_k_mean(ep.returns, k).mean()
        log(f"{t.label} mean return over the last {k} of {episodes} episodes: {mean:.4f}")
    df = pd.concat(frames, ignore_index=True)
    df.attrs["s0"] = o.minigrid_s0 if spec.source == "minigrid" else "fixed"
    return df


def run_episodes(
    who: Evaluated,
    where: Environments,
    key,
    runs: int,
    episodes: int,
    how: Chunking | None = None,
    record_starts: bool = False,
) -> EpisodeLog:
    """`episodes` episodes of `who` in each of `runs` environments of `where` (rulesets (runs, ...), or None on
    MiniGrid): one lifetime each, a skill-conditioned policy's in the phases of its skill schedule
    (`who.skills`). where.reset_keys: (runs,), drawn from key if None."""
    k_roll, k_skill = jax.random.split(key)
    reset_keys = where.reset_keys
    if reset_keys is None:  # the keys run_lifetimes would draw from k_roll; named here so that all phases share them
        reset_keys = jax.random.split(k_roll, runs + 1)[:runs]

    def run(phase_key, n: int, skills=None, first_episode: int = 0) -> EpisodeLog:
        what = Lifetimes(
            where.env,
            where.rulesets,
            runs,
            n,
            skills,
            reset_keys,
            first_episode=first_episode,
            record_starts=record_starts,
        )
        return run_lifetimes(who.policy, who.variables, what, phase_key, how)

    if who.skills is None:
        return run(k_roll, episodes)
    return who.skills.lifetimes(run, k_roll, k_skill, runs, episodes)


def pretraining_curve(
    run_dir,
    results_dir,
    runs: int | None = None,
    episodes: int | None = None,
    progress: bool = False,
    log=print,
    devices: int | None = None,
) -> list[Path]:
    """Fig. 3c for a pre-training run (ULEE or DIAYN): the "pretrain" protocol at every kept checkpoint, each
    on its own fresh mu_eval set; one results file per checkpoint (a checkpoint whose file exists is skipped:
    a run continued to a larger budget adds its new points). Returns the written paths."""
    cfg = run_dirs.load_config(run_dir)
    if cfg.method not in registry.pretraining_methods():
        raise ValueError(
            f"{run_dir} holds a {cfg.method!r} run; the pre-training curve is for methods "
            f"{list(registry.pretraining_methods())}"
        )
    written = []
    for step in run_dirs.checkpoint_steps(run_dir):
        who = from_checkpoint(run_dir, step)
        meta = dict(run_dir=str(run_dir), step=step, devices=devices or jax.device_count())
        sizes = dict(runs=runs, episodes=episodes, progress=progress, devices=devices)
        written.append(evaluate_and_save("pretrain", who, results_dir, meta, log=log, **sizes))
    return [p for p in written if p is not None]


def clear_caches() -> None:
    """Drop the cached mu_eval sets and the compiled evaluation programs."""
    _mu_eval.cache_clear()
    clear_compiled()


def minigrid_env(name: str, horizon: str, s0: str = "per_episode") -> envs_lib.LifetimeEnv:
    return envs_lib.LifetimeEnv.minigrid(name, horizon, s0)


def results_path(results_dir, who: Evaluated, protocol: str, benchmark: str | None = None) -> Path:
    """Where `save` writes this evaluation (the same results.file_name key), known before running it: a
    notebook skips an evaluation whose file exists."""
    i = who.ident
    xland = protocol_spec(protocol).source != "minigrid"
    return Path(results_dir) / results.file_name(
        protocol,
        who.key,
        preset=i["preset"],
        eval_benchmark=(benchmark or i["benchmark"]) if xland else "",
        train_steps=i["train_steps"],
        init_steps=i.get("init_steps", 0),
    )


def save(df, results_dir, who: Evaluated, protocol: str, wall_seconds: float, config: dict | None = None):
    """Write one protocol's rows of an evaluation under results_dir at its key (results.key_of: the preset,
    checkpoint and evaluation benchmark are part of it); returns the path."""
    sub = df[df.protocol == protocol]
    return results.write(
        sub,
        Path(results_dir) / results.key_of(sub, f"{protocol} of {who.ident}"),
        code_version=io.code_version(),
        config=config or {},
        wall_seconds=wall_seconds,
        runs=int(sub.env_index.nunique()),
        episodes=int(sub.episode.max()),
        s0=df.attrs.get("s0", "fixed"),
    )


def evaluate_and_save(
    protocol: str, who: Evaluated, results_dir, meta: dict, log=print, options: EvalOptions | None = None, **fields
) -> Path | None:
    """`evaluate(protocol, who, options, **fields)` saved under results_dir with `meta` as its config, unless
    that results file exists already (a run continued to a larger budget keeps the points it has): the path
    written, or None when it was kept. The one "skip, evaluate, save" step of every notebook and of
    pretraining_curve."""
    o = EvalOptions.of(options, **fields)
    path = results_path(results_dir, who, protocol, o.benchmark)
    if path.exists():
        log(f"{path} exists; not evaluated again")
        return None
    t0 = time.perf_counter()
    df = evaluate(protocol, who, o, log=log)
    return save(df, results_dir, who, protocol, time.perf_counter() - t0, meta)


# ---- command line --------------------------------------------------------------------------------------------------


def export_main(argv) -> None:
    """`python -m ulee_core.evaluate training RUN_DIR... [--results DIR]`: runs' metrics as training results."""
    ap = cli.ArgumentParser(
        prog="python -m ulee_core.evaluate training",
        description="Write training runs' per-batch metrics as training results (<results>/<preset>/training/).",
    )
    ap.add_argument("run_dirs", nargs="+", help="training run directories")
    ap.add_argument("--results", default="results", help="results root (default: results)")
    args = ap.parse_args(argv)
    for run_dir in args.run_dirs:
        print(f"wrote {export_training(run_dir, args.results)}")


def _parser() -> cli.ArgumentParser:
    """The command line of `python -m ulee_core.evaluate PROTOCOL` (the `training` export has its own)."""
    ap = cli.ArgumentParser(
        prog="python -m ulee_core.evaluate",
        description="Run an evaluation protocol of the paper and write its results parquet (docs/results-schema.md).",
    )
    ap.add_argument("protocol", choices=list(PROTOCOLS), help="(or `training RUN_DIR...`: export runs' metrics)")
    who = ap.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", help="a training run directory (its latest checkpoint)")
    who.add_argument("--policy", choices=[registry.RANDOM.name], help="evaluate the uniform random policy")
    ap.add_argument("--step", type=int, default=None, help="checkpoint batch to load (default: the latest)")
    ap.add_argument("--benchmark", default=None, help=f"XLand benchmark, one of {sorted(benchmarks.BENCHMARKS)}")
    ap.add_argument("--runs", type=int, default=None, help="environments (default: the protocol's paper size)")
    ap.add_argument("--episodes", type=int, default=None, help="episodes per environment (default: the protocol's)")
    ap.add_argument("--seed", type=int, default=0, help="training seed the evaluation belongs to (random policy)")
    ap.add_argument("--preset", default="cpu", choices=list(results.PRESETS), help="preset label (random policy)")
    ap.add_argument(
        "--split-seed",
        type=int,
        default=-1,
        help="(random policy) mu_eval split seed of the runs it "
        "pairs with (default: seed + 100); a checkpoint uses its own",
    )
    ap.add_argument("--num-rulesets", type=int, default=None, help="benchmark size (default: the run's, or 1M)")
    ap.add_argument("--env-chunk", type=int, default=2048, help="environments per compiled chunk (memory bound)")
    ap.add_argument("--minigrid-envs", nargs="*", default=None, help="subset of MiniGrid environments")
    ap.add_argument("--minigrid-horizon", choices=list(envs_lib.MINIGRID_HORIZONS), default="default")
    ap.add_argument(
        "--minigrid-s0",
        choices=list(envs_lib.S0_MODES),
        default="per_episode",
        help="MiniGrid: a fresh s0 every episode (xminigrid's default, the paper) or one per lifetime",
    )
    ap.add_argument(
        "--devices",
        type=int,
        default=None,
        help="devices the environments are split over (default: all; on a CPU host N > 1 makes N virtual devices)",
    )
    ap.add_argument("--out", required=True, help="output parquet file")
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["training"]:
        return export_main(argv[1:])
    ap = _parser()
    args = ap.parse_args(argv)
    for name in ("runs", "episodes", "env_chunk", "devices"):
        v = getattr(args, name)
        if v is not None and v < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    out = Path(args.out)
    if out.is_dir():  # said before the evaluation runs, not after
        raise ValueError(f"--out {out}: is a folder; give the path of a .parquet file to write")
    if out.parent.is_dir() and not os.access(out.parent, os.W_OK):
        io.refuse_unwritable(out)
    if args.policy:
        who = random_policy(args.seed, args.preset, args.split_seed)
    else:
        who = from_checkpoint(args.checkpoint, args.step)
    options = EvalOptions(
        benchmark=args.benchmark,
        runs=args.runs,
        episodes=args.episodes,
        env_chunk=args.env_chunk,
        progress=not args.no_progress,
        num_rulesets=args.num_rulesets,
        minigrid_envs=args.minigrid_envs,
        minigrid_horizon=args.minigrid_horizon,
        minigrid_s0=args.minigrid_s0,
        devices=args.devices,
    )
    t0 = time.perf_counter()
    df = evaluate(args.protocol, who, options)
    wall = time.perf_counter() - t0
    results.write(
        df,
        args.out,
        code_version=io.code_version(),
        config=dict(vars(args)),
        wall_seconds=wall,
        runs=int(df.env_index.nunique()),
        episodes=int(df.episode.max()),
        s0=df.attrs["s0"],
    )
    print(f"wrote {len(df):,} rows to {args.out} in {wall:.1f}s ({len(df) / wall:,.0f} episodes/s)")


if __name__ == "__main__":
    sys.exit(cli.run(main))

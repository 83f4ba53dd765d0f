"""Offline XLand-MiniGrid rulesets: a re-implementation of the upstream ruleset generator, and its files.

The paper's `trivial-1m` and `small-1m` were produced by XLand-MiniGrid's ruleset generator (seed 42) before
its de-duplication fix, so duplicates are kept. xminigrid downloads those files from a hub, which cannot work
offline, so this module regenerates them. It follows the upstream algorithm draw for draw: the same calls to
Python's `random` in the same order, the same set-difference candidate lists (whose iteration order is part of
the sequence), the same encodings, padding and dtypes. Packing uses numpy (the upstream `jnp.vstack` packing is
quadratic on current jax), so 1M rulesets take seconds, not months.

Command line:
    python -m ulee_core.rulesets generate NAME [--num N] [--seed S] [--dedup] --out PATH
    python -m ulee_core.rulesets summary [NAME ...]
"""

from __future__ import annotations

import bz2
import dataclasses
import hashlib
import os
import pickle
import random
import sys
import time
from collections.abc import Iterable
from itertools import product
from pathlib import Path

import numpy as np

from ulee_core import cli, io
from ulee_core import progress as progress_lib

# Tile and colour ids of xminigrid.core.constants (kept literal so that generation needs no jax import).
EMPTY, FLOOR, WALL, BALL, SQUARE, PYRAMID, GOAL, KEY = 0, 1, 2, 3, 4, 5, 6, 7
HEX, STAR = 11, 12
RED, GREEN, BLUE, PURPLE, YELLOW, GREY, BLACK, ORANGE, WHITE, BROWN, PINK = range(1, 12)

# The generator's colour list, in its order (all colours but EMPTY and BLACK).
COLORS = [RED, GREEN, BLUE, PURPLE, YELLOW, GREY, WHITE, BROWN, PINK, ORANGE]
# Left-hand "near" objects may be GOAL tiles (walkable, not pickable): 70 objects.
NEAR_TILES_LHS = list(product([BALL, SQUARE, PYRAMID, KEY, STAR, HEX, GOAL], COLORS))
# Pickable objects: 60.
NEAR_TILES_RHS = list(product([BALL, SQUARE, PYRAMID, KEY, STAR, HEX], COLORS))
HOLD_TILES = list(product([BALL, SQUARE, PYRAMID, KEY, STAR, HEX], COLORS))
# Products of distractor rules may be black floor, standing in for "the object disappears".
PROD_TILES = list(product([BALL, SQUARE, PYRAMID, KEY, STAR, HEX], COLORS)) + [(FLOOR, BLACK)]

# Encoding ids (xminigrid.core.goals / rules) in the generator's sampling order.
# Goals: AgentHold, AgentNear, AgentNearUp, AgentNearDown, AgentNearLeft, AgentNearRight,
#        TileNear, TileNearUp, TileNearDown, TileNearLeft, TileNearRight.
GOAL_IDS = (1, 3, 11, 13, 14, 12, 4, 7, 9, 10, 8)
# Rules, same order of classes: AgentHold, AgentNear{,Up,Down,Left,Right}, TileNear{,Up,Down,Left,Right}.
RULE_IDS = (1, 2, 8, 10, 11, 9, 3, 4, 6, 7, 5)
# Goal ids whose upstream `encode()` does not force uint8 (jnp default int32): their presence makes the
# stacked `goals` array int32, as in every real upstream file.
INT32_GOAL_IDS = frozenset(range(7, 15))
RULE_ENCODING_LEN = 7

# Cached sets: `list(set(a) - set(b))` below must see a set built exactly like upstream's `set(a)`, so that
# its iteration order (part of the random draw sequence) is identical.
_SETS = {id(lst): set(lst) for lst in (NEAR_TILES_LHS, NEAR_TILES_RHS, HOLD_TILES, PROD_TILES)}


def _diff(list1: list, list2: list) -> list:
    """Upstream's `diff`: a set difference returned as a list, in set iteration order."""
    return list(_SETS[id(list1)] - set(list2))


@dataclasses.dataclass(frozen=True)
class GeneratorConfig:
    """Flags of the upstream ruleset generator (its argparse defaults)."""

    chain_depth: int = 1
    """Depth of the main task tree (levels of rules that must be triggered before the goal)."""
    sample_depth: bool = False
    """Draw the depth uniformly from 0..chain_depth for each ruleset instead of always using chain_depth."""
    prune_chain: bool = False
    """Prune tree branches: a pruned tile is placed directly among the initial objects, with no rule."""
    prune_prob: float = 0.5
    """Probability of pruning a branch (only with prune_chain)."""
    num_distractor_rules: int = 0
    """Number (or maximum number, with sample_distractor_rules) of dead-end distractor rules."""
    sample_distractor_rules: bool = False
    """Draw the number of distractor rules uniformly from 0..num_distractor_rules."""
    num_distractor_objects: int = 0
    """Objects placed in the world that play no part in the goal (drawn with replacement)."""

    def __post_init__(self):
        for name in ("chain_depth", "num_distractor_rules", "num_distractor_objects"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 0:
                raise ValueError(f"GeneratorConfig.{name} must be a non-negative int, got {value!r}")
        if not 0.0 <= self.prune_prob <= 1.0:
            raise ValueError(f"GeneratorConfig.prune_prob must lie in [0, 1], got {self.prune_prob!r}")

    def space_size(self) -> int | None:
        """Number of distinct goal+rules encodings, where it is known in closed form (depth 0, no rules)."""
        if self.chain_depth == 0 and self.num_distractor_rules == 0:
            hold, near = len(HOLD_TILES), len(NEAR_TILES_LHS) * 5
            tile_near = len(NEAR_TILES_LHS) * len(NEAR_TILES_RHS) * 5
            return hold + near + tile_near
        return None


# The paper's two distributions (upstream `scripts/generate_benchmarks.sh`).
PRESETS: dict[str, GeneratorConfig] = {
    "trivial-1m": GeneratorConfig(chain_depth=0, num_distractor_objects=3),
    "small-1m": GeneratorConfig(
        chain_depth=1,
        prune_chain=True,
        prune_prob=0.3,
        sample_distractor_rules=True,
        num_distractor_rules=2,
        num_distractor_objects=2,
    ),
}


# File names xminigrid 0.9.1 uses for these benchmarks in its data directory (the paper-era `_v2` files).
OFFICIAL_FILENAMES = {"trivial-1m": "trivial_1m_v2", "small-1m": "small_1m_v2"}
DEFAULT_NUM = 1_000_000
DEFAULT_SEED = 42
# Consecutive rejected draws after which de-duplicated generation gives up (the space is exhausted).
MAX_CONSECUTIVE_COLLISIONS = 1_000_000


class SpaceExhaustedError(RuntimeError):
    """De-duplicated generation asked for more rulesets than the goal+rules space holds."""


# ----------------------------------------------------------------------------------------------------------
# Sampling (one ruleset = plain tuples; upstream builds jax objects here, which only slows it down)
# ----------------------------------------------------------------------------------------------------------


def _sample_goal(rng: random.Random) -> tuple[tuple[int, ...], tuple]:
    goal_idx = rng.randint(0, 10)
    gid = GOAL_IDS[goal_idx]
    if goal_idx == 0:
        tile = rng.choice(HOLD_TILES)
        return (gid, *tile, 0, 0), (tile,)
    if goal_idx <= 5:
        tile = rng.choice(NEAR_TILES_LHS)
        return (gid, *tile, 0, 0), (tile,)
    tile_a = rng.choice(NEAR_TILES_LHS)
    tile_b = rng.choice(NEAR_TILES_RHS)
    return (gid, *tile_a, *tile_b), (tile_a, tile_b)


def _sample_rule(rng: random.Random, prod_tile: tuple, used_tiles: list) -> tuple[tuple[int, ...], tuple]:
    rule_idx = rng.randint(0, 10)
    rid = RULE_IDS[rule_idx]
    if rule_idx <= 5:  # AgentHold and AgentNear*: one pickable input
        tile = rng.choice(_diff(HOLD_TILES, used_tiles))
        return (rid, *tile, *prod_tile, 0, 0), (tile,)
    tile_a = rng.choice(_diff(NEAR_TILES_LHS, used_tiles))
    tile_b = rng.choice(_diff(NEAR_TILES_RHS, used_tiles))
    return (rid, *tile_a, *tile_b, *prod_tile), (tile_a, tile_b)


def _sample_ruleset(rng: random.Random, cfg: GeneratorConfig):
    """One ruleset as (goal encoding, list of rule encodings, list of init tiles, num_rules)."""
    used_tiles: list = []
    chain_tiles: list = []
    goal, goal_tiles = _sample_goal(rng)
    used_tiles.extend(goal_tiles)
    chain_tiles.extend(goal_tiles)

    rules: list = []
    init_tiles: list = []
    num_levels = rng.randint(0, cfg.chain_depth) if cfg.sample_depth else cfg.chain_depth
    if num_levels == 0:
        init_tiles.extend(goal_tiles)
        rules.append((0,) * RULE_ENCODING_LEN)  # EmptyRule placeholder

    for level in range(num_levels):
        next_chain_tiles: list = []
        while chain_tiles:
            prod_tile = chain_tiles.pop()
            if cfg.prune_chain and rng.random() < cfg.prune_prob:
                init_tiles.append(prod_tile)
                continue
            rule, rule_tiles = _sample_rule(rng, prod_tile, used_tiles)
            used_tiles.extend(rule_tiles)
            next_chain_tiles.extend(rule_tiles)
            rules.append(rule)
            if level == num_levels - 1:
                init_tiles.extend(rule_tiles)
        chain_tiles = next_chain_tiles

    init_tiles.extend(rng.choices(_diff(NEAR_TILES_LHS, used_tiles), k=cfg.num_distractor_objects))
    num_distractor_rules = cfg.num_distractor_rules
    if cfg.sample_distractor_rules:
        num_distractor_rules = rng.randint(0, num_distractor_rules)
    for _ in range(num_distractor_rules):
        prod_tile = rng.choice(_diff(PROD_TILES, used_tiles))
        # distractor inputs may reuse chain tiles: that is what makes dead ends
        rule, rule_tiles = _sample_rule(rng, prod_tile, used_tiles=[])
        rules.append(rule)
        init_tiles.extend(rule_tiles)

    if not rules:
        rules.append((0,) * RULE_ENCODING_LEN)
    num_rules = sum(1 for r in rules if r[0] != 0)
    return goal, rules, init_tiles, num_rules


def _encoding_key(goal: tuple, rules: list) -> tuple:
    """Upstream's de-duplication key: goal and rule encodings flattened (init tiles not included)."""
    key = goal
    for r in rules:
        key = key + r
    return key


def generate(
    name_or_config: str | GeneratorConfig,
    num: int = DEFAULT_NUM,
    seed: int = DEFAULT_SEED,
    dedup: bool = False,
    progress: bool = False,
) -> dict[str, np.ndarray]:
    """Generate `num` rulesets; returns numpy arrays goals (N,5), rules (N,R,7), init_tiles (N,T,2),
    num_rules (N,1) with upstream dtypes (goals int32 whenever a directional goal occurs, else uint8).

    dedup=False reproduces the paper-era files (duplicates kept: the pre-fix generator's resample loop never
    ran). dedup=True reproduces the fixed generator: a colliding goal+rules encoding is redrawn.
    """
    cfg = PRESETS[_check_name(name_or_config)] if isinstance(name_or_config, str) else name_or_config
    if not isinstance(num, int) or num <= 0:
        raise ValueError(f"num must be a positive int, got {num!r}")
    space = cfg.space_size()
    if dedup and space is not None and num > space:
        raise SpaceExhaustedError(
            f"dedup=True asks for {num:,} unique rulesets but this configuration has only {space:,} distinct "
            f"goal+rules encodings; use dedup=False (the paper's data) or num <= {space:,}"
        )
    rng = random.Random(seed)
    seen: set = set()
    goals, rules_list, tiles_list, num_rules = [], [], [], np.empty(num, dtype=np.uint8)
    bar = _progress(num, progress)
    for i in range(num):
        goal, rules, tiles, n = _sample_ruleset(rng, cfg)
        if dedup:
            key = _encoding_key(goal, rules)
            misses = 0
            while key in seen:
                misses += 1
                if misses > MAX_CONSECUTIVE_COLLISIONS:
                    raise SpaceExhaustedError(
                        f"dedup=True: {misses:,} consecutive duplicate draws after {i:,} unique rulesets; the "
                        f"goal+rules space looks exhausted"
                    )
                goal, rules, tiles, n = _sample_ruleset(rng, cfg)
                key = _encoding_key(goal, rules)
            seen.add(key)
        goals.append(goal)
        rules_list.append(rules)
        tiles_list.append(tiles)
        num_rules[i] = n
        if bar is not None and (i + 1) % 10_000 == 0:
            bar.update(10_000)
    if bar is not None:
        bar.close()
    return _pack(goals, rules_list, tiles_list, num_rules)


def _pack(goals: list, rules_list: list, tiles_list: list, num_rules: np.ndarray) -> dict[str, np.ndarray]:
    n = len(goals)
    goals_arr = np.asarray(goals, dtype=np.int64)
    goal_dtype = np.int32 if np.isin(goals_arr[:, 0], list(INT32_GOAL_IDS)).any() else np.uint8
    max_rules = max(map(len, rules_list))
    max_tiles = max(map(len, tiles_list))
    rules = np.zeros((n, max_rules, RULE_ENCODING_LEN), dtype=np.uint8)
    tiles = np.zeros((n, max_tiles, 2), dtype=np.uint8)
    # Group rows by length so the fill is vectorised rather than a Python loop over 1M rows.
    for arr, rows, width in ((rules, rules_list, RULE_ENCODING_LEN), (tiles, tiles_list, 2)):
        lengths = np.fromiter(map(len, rows), dtype=np.int64, count=n)
        for length in np.unique(lengths):
            idx = np.nonzero(lengths == length)[0]
            if length == 0:
                continue
            block = np.asarray([rows[i] for i in idx], dtype=np.uint8).reshape(len(idx), length, width)
            arr[idx, :length] = block
    return {
        "goals": goals_arr.astype(goal_dtype),
        "rules": rules,
        "init_tiles": tiles,
        "num_rules": num_rules.reshape(n, 1),
    }


def array_hash(arrays: dict) -> str:
    """sha256 over (name, dtype, shape, C-contiguous bytes) of goals, rules, init_tiles, num_rules."""
    h = hashlib.sha256()
    for name in ("goals", "rules", "init_tiles", "num_rules"):
        a = np.ascontiguousarray(np.asarray(arrays[name]))
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------------------
# Files, cache, loading and splitting
# ----------------------------------------------------------------------------------------------------------


def save(arrays: dict, path: str | os.PathLike, generation_config: dict | None = None) -> Path:
    """Write xminigrid's format (a bz2 pickle of a dict of arrays) atomically: temp file, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {k: np.asarray(arrays[k]) for k in ("goals", "rules", "init_tiles", "num_rules")}
    payload["generation_config"] = dict(generation_config or {})

    def write(tmp):
        with bz2.open(tmp, "wb") as f:
            pickle.dump(payload, f, protocol=pickle.HIGHEST_PROTOCOL)

    return io.atomic(path, write)


def data_dir() -> Path:
    """Where generated benchmarks are cached: $ULEE_DATA_DIR, else ~/.cache/ulee-repro/benchmarks."""
    env = os.environ.get("ULEE_DATA_DIR")
    return Path(env) if env else Path.home() / ".cache" / "ulee-repro" / "benchmarks"


def official_path(name: str) -> Path:
    """Where xminigrid keeps a downloaded official file ($XLAND_MINIGRID_DATA, default ~/.xland_minigrid)."""
    root = os.environ.get("XLAND_MINIGRID_DATA", os.path.expanduser("~/.xland_minigrid"))
    return Path(root) / OFFICIAL_FILENAMES[name]


def cache_path(name: str, num: int = DEFAULT_NUM, seed: int = DEFAULT_SEED, dedup: bool = False) -> Path:
    return data_dir() / f"{name}_n{num}_s{seed}{'_dedup' if dedup else ''}.pkl.bz2"


def _check_name(name: str) -> str:
    if name not in PRESETS:
        raise ValueError(f"unknown benchmark {name!r}; allowed values: {sorted(PRESETS)}")
    return name


def load_arrays(
    name: str, num: int = DEFAULT_NUM, seed: int = DEFAULT_SEED, dedup: bool = False, verbose: bool = True
) -> dict[str, np.ndarray]:
    """The benchmark as numpy arrays: an official xminigrid file if present, else our cached generation
    (generated and cached on first use, with a digest beside it; a cache file that fails its digest, has none
    or does not read is named, moved aside and generated again: generation is deterministic)."""
    _check_name(name)
    if num == DEFAULT_NUM and seed == DEFAULT_SEED and not dedup and official_path(name).exists():
        if verbose:
            print(f"[ulee_core.rulesets] using the official file {official_path(name)}", file=sys.stderr)
        return _read(official_path(name))
    path = cache_path(name, num, seed, dedup)
    if path.exists():
        try:
            return _read_cached(path)
        except CorruptCacheError as e:  # deterministic from its seed: set it aside and generate it again
            aside = path.with_name(f"{path.name}.corrupt-{time.time_ns()}")
            os.replace(path, aside)
            print(f"[ulee_core.rulesets] {e}; moved to {aside}, generating it again", file=sys.stderr)
    t0 = time.perf_counter()
    arrays = generate(name, num=num, seed=seed, dedup=dedup, progress=verbose and num >= 100_000)
    save(arrays, path, generation_config=_generation_config(name, num, seed, dedup))
    io.write_text(digest_path(path), io.sha256_file(path) + "\n")  # after the file: no digest, no trust
    if verbose:
        print(
            f"[ulee_core.rulesets] generated {name} (n={num:,}, seed={seed}) in "
            f"{time.perf_counter() - t0:.1f}s -> {path}",
            file=sys.stderr,
        )
    return arrays


class CorruptCacheError(ValueError):
    """A cached benchmark whose bytes are not those written, or that has no digest."""


def digest_path(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def _read_cached(path: Path) -> dict[str, np.ndarray]:
    """A cache file after its digest check (written beside it when it was generated)."""
    digest = digest_path(path)
    want = digest.read_text().strip() if digest.exists() else ""
    if len(want) != 64:
        raise CorruptCacheError(f"cached benchmark {path} has no digest ({digest} missing or damaged)")
    if io.sha256_file(path) != want:
        raise CorruptCacheError(f"cached benchmark {path} differs from its digest (damaged)")
    try:
        return _read(path)
    except Exception as e:  # noqa: BLE001 - bz2 / pickle raise several types for a damaged file
        raise CorruptCacheError(f"cached benchmark {path} does not read ({type(e).__name__})") from e


def _read(path: Path) -> dict[str, np.ndarray]:
    with bz2.open(path, "rb") as f:
        d = pickle.load(f)
    return {k: np.asarray(d[k]) for k in ("goals", "rules", "init_tiles", "num_rules")}


def _generation_config(name: str, num: int, seed: int, dedup: bool) -> dict:
    cfg = dataclasses.asdict(PRESETS[name])
    cfg.update(
        total_rulesets=num, random_seed=seed, dedup=dedup, generator="ulee_core.benchmarks"
    )  # the name files were written under: kept, caches stay valid
    return cfg


def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    return progress_lib.bar(total=total, unit="ruleset", unit_scale=True, desc="generating", file=sys.stderr)


def summary(arrays: dict) -> dict:
    """Counts used by docs, the bench and the summary command."""
    goals, nr = np.asarray(arrays["goals"]), np.asarray(arrays["num_rules"])[:, 0]
    key = np.concatenate([goals.astype(np.int64), np.asarray(arrays["rules"]).reshape(len(goals), -1)], axis=1)
    return {
        "rulesets": len(goals),
        "distinct_goal_rules": int(len(np.unique(key, axis=0))),
        "num_rules_share": {int(k): float(np.mean(nr == k)) for k in np.unique(nr)},
        "goal_id_share": {int(k): float(np.mean(goals[:, 0] == k)) for k in np.unique(goals[:, 0])},
        "shapes": {k: tuple(np.asarray(v).shape) for k, v in arrays.items()},
    }


def main(argv: Iterable[str] | None = None) -> int:
    parser = cli.ArgumentParser(prog="python -m ulee_core.rulesets", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser("generate", help="generate a benchmark file in xminigrid's format")
    g.add_argument("name", choices=sorted(PRESETS))
    g.add_argument("--num", type=int, default=DEFAULT_NUM)
    g.add_argument("--seed", type=int, default=DEFAULT_SEED)
    g.add_argument("--dedup", action="store_true", help="current upstream behaviour: redraw duplicates")
    g.add_argument("--out", required=True)
    s = sub.add_parser("summary", help="print statistics of the (cached) benchmarks")
    s.add_argument("names", nargs="*", default=sorted(PRESETS))
    s.add_argument("--num", type=int, default=DEFAULT_NUM)
    args = parser.parse_args(list(argv) if argv is not None else None)

    if args.command == "generate":
        t0 = time.perf_counter()
        try:
            arrays = generate(args.name, num=args.num, seed=args.seed, dedup=args.dedup, progress=True)
        except (SpaceExhaustedError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        save(arrays, args.out, generation_config=_generation_config(args.name, args.num, args.seed, args.dedup))
        print(f"{args.name}: {args.num:,} rulesets in {time.perf_counter() - t0:.1f}s -> {args.out}")
        print(f"hash={array_hash(arrays)[:16]} shapes={ {k: v.shape for k, v in arrays.items()} }")
        return 0
    for name in args.names:
        info = summary(load_arrays(_check_name(name), num=args.num))
        print(f"== {name}")
        for k, v in info.items():
            print(f"  {k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))

"""Where a ULEE batch spends its time: each phase of Algorithm 1 jitted and timed on its own (after compiling).

Same configuration as `train_speed.py --method ulee` (cpu preset, paper network, 64 envs, 5120-step lifetimes,
4Rooms-Small). Phases run on the initial state, in the batch's order, each fed the previous one's outputs.
Last line: one `<phase>_s=<seconds>` per phase timed, then `total_s`.
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
import jax  # noqa: E402

from ulee_core import config as config  # noqa: E402
from ulee_core import curriculum
from ulee_core import runs as run_dirs
from ulee_core.methods import ulee  # noqa: E402

PHASES = ("search_goals", "predict_difficulties", "live_lifetimes", "train_difficulty_predictor", "train_goal_search")


def timed(fn, *args):
    """(outputs, compile seconds, run seconds) of jit(fn)(*args), timed after compiling."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    t1 = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    return out, t1 - t0, time.perf_counter() - t1


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--lifetime", type=int, default=5120)
    ap.add_argument("--benchmark", default="4rooms-small")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument(
        "--skip",
        action="append",
        default=[],
        choices=PHASES,
        help="phases not to time (live_lifetimes is ~80%% of the batch); skipped phases' "
        "outputs are replaced by their inputs (the predictor, policy) or uniform goals",
    )
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a config field")
    args = ap.parse_args()
    overrides = dict(item.split("=", 1) for item in args.set)
    cfg = config.preset(
        "ulee",
        args.preset,
        num_envs=args.num_envs,
        fixed_tasks=args.num_envs,
        lifetime=args.lifetime,
        benchmark=args.benchmark,
        total_steps=args.num_envs * args.lifetime,
        **{"ppo.num_minibatches": max(1, args.num_envs // 16)},
        **overrides,
    )
    train_bench, eval_bench = run_dirs.load_splits(cfg)
    state = ulee.init_state(cfg, train_bench, eval_bench, jax.random.key(0))
    keys = jax.random.split(jax.random.key(1), 8)
    times = {}

    def run(name, fn, *a):
        if name in args.skip:
            return None
        out, c, r = timed(fn, *a)
        times[name] = r
        print(f"{name:28s} compile {c:6.1f}s  run {r:7.2f}s", flush=True)
        return out

    envs = jax.jit(lambda k: ulee.sample_environments(cfg, train_bench, k))(keys[0])
    xi = jax.jit(lambda e: ulee.initial_states(cfg, e))(envs)
    candidates = run(
        "search_goals", lambda gs, e, k: ulee.search_goals(cfg, gs, e, k), state.goal_search, envs, keys[1]
    )
    if candidates is None:  # the goal search's shapes without running it
        candidates = jax.jit(lambda e, k: ulee.search_goals(cfg, None, e, k))(envs, keys[1])
    d_hat = run(
        "predict_difficulties", lambda p, x, c: ulee.predict_difficulties(cfg, p, x, c), state.predictor, xi, candidates
    )
    if d_hat is None:
        d_hat = jax.numpy.full(candidates.pos.shape[:2], 0.5)
    chosen = jax.jit(lambda c, d, k: ulee.select_goals(cfg, c, d, k))(candidates, d_hat, keys[2])
    goal_states, goals = chosen.states, chosen.goals
    life = run(
        "live_lifetimes", lambda p, e, g, k: ulee.live_lifetimes(cfg, p, e, g, k), state.policy, envs, goals, keys[3]
    )
    d_tilde = jax.numpy.full((cfg.num_envs,), 0.5) if life is None else curriculum.ring_difficulty(life.aux)
    dp = run(
        "train_difficulty_predictor",
        lambda p, b, x, g, d, k: ulee.train_difficulty_predictor(cfg, p, b, x, g, d, k),
        state.predictor,
        state.buffer,
        xi,
        goal_states,
        d_tilde,
        keys[4],
    )
    predictor = state.predictor if dp is None else dp.predictor
    if state.goal_search is not None:
        run(
            "train_goal_search",
            lambda gs, p, e, x, k: ulee.train_goal_search(cfg, gs, p, e, x, k),
            state.goal_search,
            predictor,
            envs,
            xi,
            keys[5],
        )
    print(
        f"ulee ({cfg.ulee.ablation}) phases at {cfg.num_envs} envs x {cfg.lifetime} steps on "
        f"{jax.devices()[0].device_kind}; sum of timed phases {sum(times.values()):.1f}s"
    )
    print(" ".join(f"{k}_s={v:.2f}" for k, v in times.items()) + f" total_s={sum(times.values()):.2f}")


if __name__ == "__main__":
    main()

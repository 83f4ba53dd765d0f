"""The rollout step alone: one update window of `rollout.collect` with the paper network (RL²'s meta encoder,
lifetime memory), timed after compiling, in ms per step of all environments; optionally one PPO update of the
same window (`--ppo`) and a jax.profiler trace (`--trace DIR`, for Perfetto/TensorBoard).

Used to find and check the rollout's wastes (issue 15); `train_speed.py --account` gives the batch's account.
Last line: rollout_ms_per_step=<x> [ppo_s_per_update=<y>] compile_s=<z>.
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
import jax  # noqa: E402
from common import timed  # noqa: E402

from ulee_core import config as config  # noqa: E402
from ulee_core import learner as learner_lib  # noqa: E402
from ulee_core import ppo, registry, rollout  # noqa: E402
from ulee_core import runs as run_dirs


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=256, help="steps per window (the cpu preset's update window)")
    ap.add_argument("--benchmark", default="4rooms-trivial")
    ap.add_argument("--minibatches", type=int, default=16)
    ap.add_argument("--ppo", action="store_true", help="also time one PPO update of the window")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--trace", default=None, help="write a jax.profiler trace of one call to this folder")
    args = ap.parse_args()
    cfg = config.preset(
        "rl2",
        "cpu",
        num_envs=args.num_envs,
        fixed_tasks=args.num_envs,
        lifetime=20 * args.steps,
        benchmark=args.benchmark,
        total_steps=20 * args.steps * args.num_envs,
        **{"ppo.num_minibatches": args.minibatches},
    )
    train_bench, eval_bench = run_dirs.load_splits(cfg)
    policy, env = learner_lib.learner_of(cfg).policy, learner_lib.env_of(cfg)

    ts = registry.implementation(cfg.method).init_state(cfg, train_bench, eval_bench, jax.random.key(0)).policy
    carry = learner_lib.fixed_tasks(cfg, eval_bench)
    key = jax.random.key(1)

    def collect(ts, carry, k):
        es, ag, tr = rollout.collect(
            rollout.Actor(policy, ts.variables), env, carry.rulesets, carry.env, carry.agent, k, args.steps
        )
        return es, ag, tr

    t0 = time.perf_counter()
    f = jax.jit(collect).lower(ts, carry, key).compile()
    compile_s = time.perf_counter() - t0
    _, t, out = timed(f, ts, carry, key, repeats=args.repeats)
    line = f"rollout_ms_per_step={1e3 * t / args.steps:.3f}"
    print(f"rollout: {args.num_envs} envs x {args.steps} steps in {t:.3f} s = {1e3 * t / args.steps:.2f} ms/step")
    if args.ppo:
        es, ag, tr = out

        def update(ts, tr, k):
            last_v = rollout.bootstrap_value(policy, ts.variables, es, ag)
            adv, tgt = ppo.gae(tr.reward, tr.value[..., 0], tr.done, last_v[:, 0], cfg.ppo.gamma, cfg.ppo.gae_lambda)
            return ppo.update(policy, ts, tr, carry.window, adv, tgt[..., None], cfg.ppo, k)

        t0 = time.perf_counter()
        g = jax.jit(update).lower(ts, tr, key).compile()
        compile_s += time.perf_counter() - t0
        _, tp, _ = timed(g, ts, tr, key, repeats=args.repeats)
        print(f"PPO update of the window ({args.minibatches} minibatches): {tp:.3f} s")
        line += f" ppo_s_per_update={tp:.3f}"
    if args.trace:
        with jax.profiler.trace(args.trace):
            jax.block_until_ready(f(ts, carry, key))
        print(f"trace written to {args.trace}")
    print(f"{line} compile_s={compile_s:.1f}")


if __name__ == "__main__":
    main()

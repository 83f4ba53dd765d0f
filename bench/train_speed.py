"""Training throughput: policy steps/s of one full batch (collect + PPO updates), with the paper network.

For ULEE the batch includes goal search (512 collect + 768 training steps per env), difficulty prediction and
Difficulty Predictor training; policy steps/s counts the Pre-trained Policy's lifetime steps only, as the paper.

Also measures random-policy environment steps/s with the same number of environments in the same run, so the
ratio is machine-independent. Last line: policy_sps=<x> compile_s=<y> peak_rss_gib=<z>.
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))
import jax  # noqa: E402
from common import peak_rss_gib  # noqa: E402
from env_steps import measure  # noqa: E402

from ulee_core import config as config_lib  # noqa: E402
from ulee_core import registry, runs


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--method", default="rl2", choices=list(config_lib.METHODS))
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--lifetime", type=int, default=5120)
    ap.add_argument("--benchmark", default="4rooms-small")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument(
        "--minibatches",
        type=int,
        default=None,
        help="PPO minibatches per update (default: num_envs // 16, i.e. 16 envs per minibatch as in the cpu preset)",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a config field, e.g. --set ulee.predictor_minibatch=64",
    )
    args = ap.parse_args()
    bad = [item for item in args.set if "=" not in item]
    if bad:
        ap.error(f"--set expects FIELD=VALUE, got {bad}")
    overrides = dict(item.split("=", 1) for item in args.set)
    args.minibatches = args.minibatches or max(1, args.num_envs // 16)

    cfg = config_lib.preset(
        args.method,
        args.preset,
        num_envs=args.num_envs,
        fixed_tasks=args.num_envs,
        lifetime=args.lifetime,
        benchmark=args.benchmark,
        total_steps=args.num_envs * args.lifetime,
        **({"ppo.num_minibatches": args.minibatches} if args.minibatches else {}),
        **overrides,
    )
    train_bench, eval_bench = runs.load_splits(cfg)
    impl = registry.implementation(cfg.method)
    state = impl.init_state(cfg, train_bench, eval_bench, jax.random.key(0))
    fn = jax.jit(impl.make_batch_fn(cfg))
    t0 = time.perf_counter()
    compiled = fn.lower(state, train_bench).compile()
    compile_s = time.perf_counter() - t0
    # the executable is already compiled, so the first call measures steady-state work
    t0 = time.perf_counter()
    state, m = jax.block_until_ready(compiled(state, train_bench))
    dt = time.perf_counter() - t0
    sps = cfg.steps_per_batch / dt
    if cfg.method == "ulee":
        print(
            f"ulee ({cfg.ulee.ablation}): all env steps incl. goal search {cfg.env_steps_per_batch:,} -> "
            f"{cfg.env_steps_per_batch / dt:,.0f} env steps/s"
        )
    env_sps, _ = measure(args.benchmark, args.num_envs, train_bench)
    print(
        f"{args.method} on {jax.devices()[0].device_kind}: {args.num_envs} envs x {args.lifetime}-step lifetimes, "
        f"{cfg.updates_per_batch} PPO updates/batch, network hidden={cfg.network.hidden} M={cfg.network.memory_len}"
    )
    print(
        f"batch of {cfg.steps_per_batch:,} steps in {dt:.1f}s; random-policy env steps/s at {args.num_envs} envs: "
        f"{env_sps:,.0f}; training/env ratio = {sps / env_sps:.3f}"
    )
    print(f"policy_sps={sps:.0f} compile_s={compile_s:.1f} peak_rss_gib={peak_rss_gib():.2f}")


if __name__ == "__main__":
    main()

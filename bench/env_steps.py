"""Random-policy environment steps/s: the ceiling every training loop is compared against.

For R4-13x13 and R6-13x13 with real small-1m rulesets (one per environment, the meta-RL case), through
ulee_core's fixed-s0 LifetimeEnv, 256 steps in a jitted scan at 256/1024/4096 parallel environments.
Last line: env_sps=<R4, 1024 envs>.
"""

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
import jax  # noqa: E402
from common import timed  # noqa: E402

from ulee_core import benchmarks  # noqa: E402
from ulee_core import envs as envs_lib


def make_runner(env: envs_lib.LifetimeEnv, num_envs: int, steps: int):
    @jax.jit
    def run(bench, key):
        k_rs, k_reset, k_act = jax.random.split(key, 3)
        rulesets = envs_lib.sample_rulesets(bench, k_rs, num_envs)
        states = jax.vmap(env.reset)(rulesets, jax.random.split(k_reset, num_envs))

        def body(s, k):
            a = jax.random.randint(k, (num_envs,), 0, 6)
            s = jax.vmap(env.step)(rulesets, s, a, None)
            return s, s.timestep.reward.sum()

        _, rew = jax.lax.scan(body, states, jax.random.split(k_act, steps))
        return rew.sum()  # consumed, so XLA cannot drop the stepping

    return run


def measure(benchmark: str, num_envs: int, bench_arrays, steps: int = 256) -> tuple[float, float]:
    env = envs_lib.LifetimeEnv.xland(benchmark, "extrinsic")
    first, med, _ = timed(make_runner(env, num_envs, steps), bench_arrays, jax.random.key(0))
    return num_envs * steps / med, first


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num-envs", type=int, nargs="+", default=[256, 1024, 4096])
    ap.add_argument("--rulesets", type=int, default=100_000, help="rulesets of small-1m to sample from")
    args = ap.parse_args()
    bench = envs_lib.load_benchmark("small-1m", num=args.rulesets)
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}; small-1m rulesets (R=4, T=10)")
    results = {}
    for benchmark in ("4rooms-small", "6rooms-small"):
        for n in args.num_envs:
            sps, first = measure(benchmark, n, bench)
            results[(benchmark, n)] = sps
            env_id = benchmarks.BENCHMARKS[benchmark].env_id
            print(f"{env_id:26s} envs={n:5d}  {sps:10,.0f} steps/s  (first call {first:.1f}s)")
    key = ("4rooms-small", 1024) if ("4rooms-small", 1024) in results else next(iter(results))
    print(f"env_sps={results[key]:.0f}")


if __name__ == "__main__":
    main()

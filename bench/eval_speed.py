"""Evaluation throughput: episodes/s of the adaptation protocol (sequential episodes in fresh lifetimes), for
the random policy and for a paper-size meta-learner (randomly initialised: speed does not depend on the
weights), on the same machine in one run. Last line: random_eps=<x> policy_eps=<y> policy_sps=<z>.

`--devices N` (N > 1) times the exploration protocol of the meta-learner instead, its environments on 1 device
and split over N (virtual CPU devices on a CPU host), alternated `--repeats` times in one run, each after its
compile; it checks that both give the same episodes. Last line: one_eps=<x> n_eps=<y> scaling=<y/x>.
"""

import argparse
import os
import sys
import time

from ulee_core import cli, sharding

sharding.start_cpu_devices(cli.devices_in(sys.argv[1:]))  # before xminigrid starts JAX's backends

sys.path.insert(0, os.path.dirname(__file__))
import jax  # noqa: E402
import numpy as np  # noqa: E402
from common import paper_size_policy, peak_rss_gib  # noqa: E402

from ulee_core import evaluate as evaluate  # noqa: E402


def _sizes(args) -> dict:
    """The evaluate() sizes of this bench's command line."""
    return dict(
        benchmark=args.benchmark,
        runs=args.num_envs,
        episodes=args.episodes,
        env_chunk=args.num_envs,
        progress=False,
        num_rulesets=args.num_rulesets,
        log=lambda *_: None,
    )


def timed(who, args):
    kw = _sizes(args)
    evaluate.evaluate("adaptation", who, **kw)  # compile
    t0 = time.perf_counter()
    df = evaluate.evaluate("adaptation", who, **kw)
    dt = time.perf_counter() - t0
    return len(df) / dt, int(df.length.sum()) / dt


def scaling(who, args):
    """Exploration episodes/s on 1 device and on args.devices, alternated args.repeats times (medians)."""
    kw = _sizes(args)
    first = {d: evaluate.evaluate("exploration", who, devices=d, **kw) for d in (1, args.devices)}  # compile both
    same = first[1].equals(first[args.devices])
    rates = {1: [], args.devices: []}
    for _ in range(args.repeats):
        for d in rates:
            t0 = time.perf_counter()
            df = evaluate.evaluate("exploration", who, devices=d, **kw)
            rates[d].append(len(df) / (time.perf_counter() - t0))
    one, n = (float(np.median(rates[d])) for d in rates)
    print(
        f"exploration protocol on {jax.devices()[0].device_kind}, {args.num_envs} envs x {args.episodes} episodes of "
        f"{args.benchmark}, paper-size meta-learner: 1 device {one:,.1f} episodes/s, {args.devices} devices "
        f"{n:,.1f} episodes/s (medians of {args.repeats}, alternated; runs {rates}); same episodes: {same}"
    )
    print(f"one_eps={one:.1f} n_eps={n:.1f} scaling={n / one:.3f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num-envs", type=int, default=256)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--benchmark", default="4rooms-small")
    ap.add_argument("--num-rulesets", type=int, default=1_000_000)
    ap.add_argument("--devices", type=int, default=1, help="N > 1: time the exploration protocol on 1 and N devices")
    ap.add_argument("--repeats", type=int, default=3, help="(--devices) timed runs per device count")
    args = ap.parse_args()
    who = paper_size_policy(args.benchmark)
    if args.devices > 1:
        return scaling(who, args)
    r_eps, r_sps = timed(evaluate.random_policy(0), args)
    p_eps, p_sps = timed(who, args)
    print(
        f"adaptation protocol on {jax.devices()[0].device_kind}, {args.num_envs} envs x {args.episodes} episodes "
        f"of {args.benchmark}: random {r_eps:,.0f} episodes/s ({r_sps:,.0f} steps/s); paper-size meta-learner "
        f"{p_eps:,.1f} episodes/s ({p_sps:,.0f} steps/s); peak RSS {peak_rss_gib():.2f} GiB"
    )
    print(f"random_eps={r_eps:.0f} policy_eps={p_eps:.1f} policy_sps={p_sps:.0f}")


if __name__ == "__main__":
    main()

"""Helpers shared by the bench scripts: timing and peak memory."""

import resource
import time


def peak_rss_gib() -> float:
    """Peak resident memory of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def peak_device_gib() -> float:
    """Peak memory in use on this process's first device so far (GPU/TPU allocator statistics); nan where the
    backend keeps none (CPU)."""
    import jax

    stats = jax.local_devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use", float("nan")) / 2**30


def timed(fn, *args, repeats: int = 3):
    """(first-call seconds, median seconds of `repeats` further calls, last result); blocks on results."""
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, sorted(times)[len(times) // 2], out


def paper_size_policy(benchmark: str):
    """A randomly initialised paper-size meta-learner as an evaluate.Evaluated (evaluation speed does not
    depend on the weights), labelled as a ULEE checkpoint of the paper preset on `benchmark`."""
    import jax

    from ulee_core import config, evaluate, networks, rollout

    net = config.NetworkConfig()
    ident = dict(
        method="ulee", ablation="", benchmark=benchmark, goal_mapping="f_counts", seed=0, preset="paper", train_steps=0
    )
    return evaluate.Evaluated(rollout.Policy(net, "lifetime"), networks.init_params(net, jax.random.key(0)), ident)

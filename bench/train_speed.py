"""Training throughput: policy steps/s of one full batch (collect + PPO updates), with the paper network.

For ULEE the batch includes goal search (512 collect + 768 training steps per env), difficulty prediction and
Difficulty Predictor training; policy steps/s counts the Pre-trained Policy's lifetime steps only, as the paper.

Also measures random-policy environment steps/s with the same number of environments in the same run, so the
ratio is machine-independent. Last line: policy_sps=<x> compile_s=<y> peak_rss_gib=<z> peak_device_gib=<w> (nan on CPU).

`--account` adds a FLOP account of the batch's phases: each phase jitted alone on the batch's own shapes and
timed after compiling (the rollout of one update window, the PPO update's minibatch gathers, its forward and
backward passes with Adam, the K/V cache refresh; for ULEE also the goal search, the goal-search PPO updates,
the predictor's scoring of the candidates and its training), its share of the measured batch, its FLOPs per
policy step counted from the layer shapes (bench/flops.py, cross-checked there against XLA's cost analysis) and
its achieved GFLOP/s as a fraction of a float32 matmul peak measured in the same run. The Pre-trained Policy's
phases are timed on extrinsic-reward lifetimes of the same shapes.
"""

import argparse
import os
import sys
import time

from ulee_core import cli, sharding

# --devices, read before JAX starts (xminigrid starts the backends at import): on a CPU host it makes that many
# virtual CPU devices
sharding.start_cpu_devices(cli.devices_in(sys.argv[1:]))

import jax  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
import flops  # noqa: E402
from common import peak_device_gib, peak_rss_gib, timed  # noqa: E402
from env_steps import measure  # noqa: E402

from ulee_core import config as config  # noqa: E402
from ulee_core import driver, registry, sharding  # noqa: E402
from ulee_core import runs as run_dirs


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--method", default="rl2", choices=list(config.METHODS))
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
    ap.add_argument("--account", action="store_true", help="also print the per-phase FLOP account")
    ap.add_argument(
        "--devices",
        type=int,
        default=1,
        help="also time the batch with its environments split over this many devices (virtual CPU devices on a "
        "CPU host) and print scaling = that speed over the 1-device speed of this run",
    )
    args = ap.parse_args()
    bad = [item for item in args.set if "=" not in item]
    if bad:
        ap.error(f"--set expects FIELD=VALUE, got {bad}")
    overrides = dict(item.split("=", 1) for item in args.set)
    args.minibatches = args.minibatches or max(1, args.num_envs // 16)

    cfg = config.preset(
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
    train_bench, eval_bench = run_dirs.load_splits(cfg)
    impl = registry.implementation(cfg.method)
    state = impl.init_state(cfg, train_bench, eval_bench, jax.random.key(0))
    fn = driver.jit_chunk(cfg)  # one batch per chunk (batches_per_chunk=1): what the driver runs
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
    if args.account:
        account(cfg, state, train_bench, eval_bench, dt)
    if args.devices > 1:
        driver.check_divisible(cfg, args.devices)
        layout = driver.Layout(sharding.env_mesh(args.devices), run_dirs.abstract_state(cfg, train_bench, eval_bench))
        fresh = impl.init_state(cfg, train_bench, eval_bench, jax.random.key(0))
        state_n = sharding.put(fresh, layout.state)
        bench_n = sharding.put(train_bench, jax.tree.map(lambda _: layout.replicated, train_bench))
        with jax.set_mesh(layout.mesh):
            t0 = time.perf_counter()
            compiled_n = driver.jit_chunk(cfg, layout).lower(state_n, bench_n).compile()
            compile_n = time.perf_counter() - t0
            t0 = time.perf_counter()
            jax.block_until_ready(compiled_n(state_n, bench_n))
            dt_n = time.perf_counter() - t0
        sps_n = cfg.steps_per_batch / dt_n
        print(
            f"{args.devices} devices: batch in {dt_n:.1f}s (1 device: {dt:.1f}s), compile {compile_n:.1f}s; "
            f"policy_sps={sps_n:.0f} scaling={sps_n / sps:.3f}"
        )
    print(
        f"policy_sps={sps:.0f} compile_s={compile_s:.1f} peak_rss_gib={peak_rss_gib():.2f} "
        f"peak_device_gib={peak_device_gib():.2f}"
    )


def matmul_peak(n: int, repeats: int = 20) -> float:
    """float32 GFLOP/s of an (n, n) @ (n, n) matmul, median of `repeats` jitted calls."""
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    _, med, _ = timed(f, a, repeats=repeats)
    return flops.mm(n, n, n) / med / 1e9


def account(cfg, state, train_bench, eval_bench, batch_seconds: float):
    """The batch's phases: time, share, FLOPs per policy step, GFLOP/s and % of the peak."""
    from ulee_core import learner as learner_lib
    from ulee_core import ppo, rollout

    policy, env, U = learner_lib.policy_of(cfg), learner_lib.env_of(cfg), cfg.updates_per_batch
    ts = state.policy
    carry = learner_lib.fixed_tasks(cfg, eval_bench)
    key = jax.random.key(2)
    ch = min(cfg.ppo.chunk_len, cfg.steps_per_update)

    def collect(ts, carry, k):
        actor = rollout.Actor(policy, ts.variables)
        return rollout.collect(actor, env, carry.rulesets, carry.env, carry.agent, k, cfg.steps_per_update)

    def targets(ts, es, ag, tr):
        last_v = rollout.bootstrap_value(policy, ts.variables, es, ag)
        adv, tgt = ppo.gae(tr.reward, tr.value[..., 0], tr.done, last_v[:, 0], cfg.ppo.gamma, cfg.ppo.gae_lambda)
        return adv, tgt[..., None]

    def gathers(tr, window, adv, tgt, k):  # the update's data movement alone: chunk memories, epoch permutations
        seqs = ppo.sequences(tr, window, adv, tgt, ch)
        keys = jax.random.split(k, cfg.ppo.update_epochs)
        return [ppo.epoch_minibatches(seqs, kk, cfg.ppo.num_minibatches) for kk in keys]

    def update(ts, tr, window, adv, tgt, k):
        return ppo.update(policy, ts, tr, window, adv, tgt, cfg.ppo, k)

    def refresh(ts, carry):
        return rollout.refresh_cache(policy, ts.variables, carry.agent, carry.window)

    _, t_collect, (es, ag, tr) = timed(jax.jit(collect), ts, carry, key)
    adv, tgt = jax.jit(targets)(ts, es, ag, tr)
    _, t_gathers, _ = timed(jax.jit(gathers), tr, carry.window, adv, tgt, key)
    _, t_update, _ = timed(jax.jit(update), ts, tr, carry.window, adv, tgt, key)
    _, t_refresh, _ = timed(jax.jit(refresh), ts, carry)
    acc = flops.policy_account(cfg)
    S = cfg.steps_per_batch
    phases = {
        # seconds per batch, FLOPs per policy step (None: data movement)
        "rollout step": (U * t_collect, acc.rollout),
        "PPO minibatch gathers (chunk memories, permutation)": (U * t_gathers, None),
        "PPO forward+backward, Adam": (U * (t_update - t_gathers), acc.ppo),
        "K/V cache refresh": (U * t_refresh, acc.refresh),
    }
    total_flops = acc.total
    if cfg.method == "ulee":
        extra = ulee_phases(cfg, state, train_bench)
        phases.update(extra)
        total_flops += sum(f for _, f in extra.values())
    rest = batch_seconds - sum(t for t, _ in phases.values())
    peak_1024, peak_256 = matmul_peak(1024), matmul_peak(256)
    print(
        f"FLOP account, {cfg.num_envs} envs x {cfg.lifetime} steps, {U} updates of {cfg.steps_per_update} steps, "
        f"{cfg.ppo.num_minibatches} minibatches; matmul peak {peak_1024:.0f} GFLOP/s at 1024^2, "
        f"{peak_256:.0f} at 256^2 (float32, this run)"
    )
    print("| phase | s / batch | share | MFLOP / policy step | GFLOP/s | % of 1024^2 peak |")
    print("|---|---|---|---|---|---|")
    for name, (t, f) in phases.items():
        if f is None:
            print(f"| {name} | {t:.2f} | {t / batch_seconds:.0%} | (data movement) | | |")
            continue
        g = f * S / t / 1e9
        print(f"| {name} | {t:.2f} | {t / batch_seconds:.0%} | {f / 1e6:.2f} | {g:.1f} | {g / peak_1024:.0%} |")
    print(f"| rest (GAE, bootstrap values, metrics, method extras) | {rest:.2f} | {rest / batch_seconds:.0%} | | | |")
    total = total_flops * S / batch_seconds / 1e9
    print(f"| batch | {batch_seconds:.2f} | 100% | {total_flops / 1e6:.2f} | {total:.1f} | {total / peak_1024:.0%} |")
    print(f"account_gflops={total:.2f} peak_gflops={peak_1024:.1f} peak256_gflops={peak_256:.1f}")


def ulee_phases(cfg, state, train_bench) -> dict:
    """ULEE's phases besides the Pre-trained Policy's, timed alone on the batch's shapes: (seconds, FLOPs)."""
    import jax.numpy as jnp

    from ulee_core.methods import ulee

    acc = flops.ulee_account(cfg, ulee.search_learner(cfg).policy.net)
    k = jax.random.split(jax.random.key(3), 4)
    envs = jax.jit(lambda k: ulee.sample_environments(cfg, train_bench, k))(k[0])
    xi = jax.jit(lambda e: ulee.initial_states(cfg, e))(envs)
    _, t_search, cand = timed(jax.jit(lambda gs, e, k: ulee.search_goals(cfg, gs, e, k)), state.goal_search, envs, k[1])
    score = jax.jit(lambda p, x, c: ulee.predict_difficulties(cfg, p, x, c))
    _, t_score, _ = timed(score, state.predictor, xi, cand)
    goals = jax.tree.map(lambda x: x[:, 0], cand)  # any goal states of the batch's shapes
    train = jax.jit(lambda p, b, x, g, d, k: ulee.train_difficulty_predictor(cfg, p, b, x, g, d, k))
    d = jnp.full((cfg.num_envs,), 0.5)
    _, t_train, _ = timed(train, state.predictor, state.buffer, xi, goals, d, k[2])
    out = {"goal search (candidate collection)": (t_search, acc.goal_search)}
    if state.goal_search is not None:
        gs = jax.jit(lambda gs, p, e, x, k: ulee.train_goal_search(cfg, gs, p, e, x, k))
        _, t_gs, _ = timed(gs, state.goal_search, state.predictor, envs, xi, k[3])
        out["goal-search PPO (collect, predictor rewards, updates)"] = (t_gs, acc.goal_search_ppo)
    out["predictor scoring (candidates)"] = (t_score, acc.predictor_scoring)
    out["predictor training"] = (t_train, acc.predictor_training)
    return out


if __name__ == "__main__":
    main()

"""FLOPs of the paper network's phases, counted from the layer shapes (multiply-adds x 2; elementwise work,
softmax and LayerNorm are not counted: they are a few % of a phase and not what a matmul peak measures).

Used by `train_speed.py` to turn phase times into achieved GFLOP/s; `python bench/flops.py` prints the counts
for the cpu preset's network and cross-checks the rollout step and one training chunk against XLA's own cost
analysis of the same (unrolled, unlooped) computation.
"""

from __future__ import annotations

import dataclasses


def mm(m: int, k: int, n: int) -> int:
    """FLOPs of an (m, k) @ (k, n) matmul."""
    return 2 * m * k * n


def encoder_flops(net) -> int:
    """Per token: the patch-matmul convolutions of the 5x5 view and the input projection."""
    c, size, f = 2 * net.embed_dim, 5, 0
    widths = (16, 32, 64) if net.encoder == "meta" else (32, 32, 64)
    for w in widths:  # 2x2 VALID convolutions
        size -= 1
        f += mm(size * size, 4 * c, w)
        c = w
    if net.encoder != "meta":
        f += mm(size * size, c, 64)  # the 1x1 convolution
        c = 64
    extra = {"meta": net.embed_dim + 2, "skill": net.embed_dim}.get(net.encoder, 0)
    return f + mm(1, size * size * c + extra, net.hidden)


def block_dense_flops(net) -> int:
    """Per token and layer, the dense maps a token always pays: q, out, two GRU gates (6 maps each), the MLP."""
    E = net.hidden
    return mm(1, E, E) * (1 + 1 + 12 + 2)


def kv_flops(net) -> int:
    """Per token and layer: its key and value projections."""
    return 2 * mm(1, net.hidden, net.hidden)


def heads_flops(net) -> int:
    """Per token: actor and critic MLPs."""
    f, dims = 0, (net.hidden, *net.head_hidden)
    for a, b in zip(dims[:-1], dims[1:]):
        f += mm(1, a, b)
    actor = f + mm(1, dims[-1], 6)
    critic = f + mm(1, dims[-1], 1)
    return actor + net.num_critics * critic


def position_table_flops(net) -> int:
    """W_R R_d for d = 0..M, all layers (a rollout computes it once per update, training once per chunk)."""
    return net.num_layers * mm(net.memory_len + 1, net.hidden, net.hidden)


def rollout_step_flops(net) -> int:
    """One environment's policy step with the K/V cache: attention over M cached slots and the token."""
    K = net.memory_len + 1
    attend = 3 * mm(1, net.hidden, K)  # positional scores, content scores, attention-weighted values
    per_layer = kv_flops(net) + block_dense_flops(net) + attend
    return encoder_flops(net) + net.num_layers * per_layer + heads_flops(net)


def chunk_forward_flops(net, T: int) -> int:
    """One environment's training recomputation of a T-step chunk against its M cached inputs (forward)."""
    M, E = net.memory_len, net.hidden
    per_layer = (
        M * kv_flops(net)  # the cached inputs' keys and values under the current parameters
        + T * (kv_flops(net) + block_dense_flops(net))
        + mm(T, E, M + 1)  # positional scores against the (M+1)-row table
        + 2 * mm(T, E, M + T)  # content scores, attention-weighted values
    )
    return T * encoder_flops(net) + net.num_layers * per_layer + position_table_flops(net) + T * heads_flops(net)


def refresh_flops(net) -> int:
    """One environment's K/V cache refresh after an update: M cached inputs re-projected in every layer."""
    return net.num_layers * net.memory_len * kv_flops(net)


def predictor_flops(hidden: int = 256, size: int = 13, embed_dim: int = 16) -> int:
    """One (s0, s_g) pair through the Difficulty Predictor: the CNN on the 68-channel grid, then the MLP."""
    c, s, f = 2 + 2 + 2 * 2 * embed_dim, size, 0  # agent planes, difference channels, two embedded states
    for feat, k in ((64, 1), (32, 2), (32, 2), (64, 2), (16, 1)):
        s -= k - 1
        f += mm(s * s, k * k * c, feat)
        c = feat
    return f + mm(1, s * s * c + 4, hidden) + mm(1, hidden, hidden) + mm(1, hidden, 1)


@dataclasses.dataclass(frozen=True)
class ULEEAccount:
    """FLOPs per policy (lifetime) step of ULEE's other phases, beside the Pre-trained Policy's PolicyAccount."""

    goal_search: float
    """The Goal-search Policy's candidate collection (search_episodes episodes per environment)."""
    goal_search_ppo: float
    """Its PPO updates: collection, predictor rewards of every visited state, forward + backward."""
    predictor_scoring: float
    """d_hat of every candidate goal against its s0."""
    predictor_training: float
    """Forward + backward (2x) of the buffer's rows, predictor_epochs times."""

    @property
    def total(self) -> float:
        return self.goal_search + self.goal_search_ppo + self.predictor_scoring + self.predictor_training


def ulee_account(cfg, search_net) -> ULEEAccount:
    u, E, S = cfg.ulee, cfg.episode_steps, cfg.steps_per_batch
    B, T = cfg.num_envs, min(cfg.ppo.chunk_len, E)
    pair = predictor_flops(u.predictor_hidden)
    n_cand = len(range(0, u.search_episodes * E, u.subsample))
    adversarial = u.goal_search == "adversarial"
    search_step = rollout_step_flops(search_net) + pair + 3 * chunk_forward_flops(search_net, T) / T
    search_ppo = u.search_updates * E * search_step
    return ULEEAccount(
        goal_search=B * u.search_episodes * E * (rollout_step_flops(search_net) if adversarial else 0) / S,
        goal_search_ppo=B * search_ppo / S if adversarial else 0.0,
        predictor_scoring=B * n_cand * pair / S,
        predictor_training=3 * u.predictor_epochs * u.buffer_batches * B * pair / S,
    )


@dataclasses.dataclass(frozen=True)
class PolicyAccount:
    """FLOPs per policy (lifetime) step of an RL² / Pre-trained Policy batch, by phase."""

    rollout: float
    """The policy's forward step with the K/V cache."""
    ppo: float
    """PPO forward + backward (backward counted as 2x forward) over each epoch's chunks."""
    refresh: float
    """K/V cache refresh after each update, spread over the update's steps."""

    @property
    def total(self) -> float:
        return self.rollout + self.ppo + self.refresh


def policy_account(cfg) -> PolicyAccount:
    net, T = cfg.network, cfg.ppo.chunk_len
    return PolicyAccount(
        rollout=rollout_step_flops(net),
        ppo=3 * cfg.ppo.update_epochs * chunk_forward_flops(net, T) / T,
        refresh=refresh_flops(net) / cfg.steps_per_update,
    )


def xla_flops(fn, *args) -> float:
    """XLA's cost analysis of jit(fn)(*args): its "flops" (elementwise work included)."""
    import jax

    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0]
    return float(cost["flops"])


def cross_check(cfg, num_envs: int = 8) -> dict:
    """Analytic vs XLA FLOPs of one rollout step and of one chunk's forward (per environment)."""
    import jax
    import jax.numpy as jnp

    from ulee_core import networks as networks

    net, T = cfg.network, cfg.ppo.chunk_len
    model = networks.ActorCritic(net)
    variables = networks.init_params(net, jax.random.key(0))
    x1 = networks.dummy_input((num_envs,))
    cache = networks.empty_cache(net, num_envs)
    table = model.apply(variables, method=model.position_table)
    seg = jnp.zeros((num_envs,), jnp.int32)
    step = lambda v, x, c, p: model.apply(v, x, c, p, jnp.int32(5), seg, method=model.step)
    xT = networks.dummy_input((num_envs, T))
    memory = jnp.zeros((num_envs, net.memory_len, net.num_layers, net.hidden))
    times = jnp.broadcast_to(jnp.arange(T) + net.memory_len, (num_envs, T))
    seq = lambda v, x, m: model.apply(v, x, m, times, jnp.zeros_like(times), method=model.sequence)
    from ulee_core import difficulty_predictor as difficulty_predictor
    from ulee_core.curriculum import FullState

    pairs = FullState(grid=jnp.zeros((num_envs, 13, 13, 2), jnp.uint8), pos=jnp.zeros((num_envs, 2), jnp.int32))
    pred = difficulty_predictor.make_predictor(cfg.ulee.predictor_hidden)
    pred_vars = pred.init(jax.random.key(0), pairs, pairs)
    return dict(
        predictor_analytic=predictor_flops(cfg.ulee.predictor_hidden),
        predictor_xla=xla_flops(lambda v, a, b: pred.apply(v, a, b), pred_vars, pairs, pairs) / num_envs,
        rollout_analytic=rollout_step_flops(net),
        rollout_xla=xla_flops(step, variables, x1, cache, table) / num_envs,
        chunk_analytic=chunk_forward_flops(net, T),
        chunk_xla=xla_flops(seq, variables, xT, memory) / num_envs,
    )


def main():
    import argparse
    import os
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
    from ulee_core import config as config

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--method", default="rl2", choices=list(config.METHODS))
    ap.add_argument("--preset", default="cpu")
    args = ap.parse_args()
    cfg = config.preset(args.method, args.preset)
    acc = policy_account(cfg)
    print(
        f"{args.method} {args.preset}: per policy step rollout {acc.rollout / 1e6:.2f} MFLOP, PPO {acc.ppo / 1e6:.2f}, "
        f"refresh {acc.refresh / 1e6:.3f}, total {acc.total / 1e6:.2f} MFLOP"
    )
    c = cross_check(cfg)
    for k in ("rollout", "chunk", "predictor"):
        a, x = c[f"{k}_analytic"], c[f"{k}_xla"]
        print(f"{k}: analytic {a / 1e6:.2f} MFLOP, XLA cost analysis {x / 1e6:.2f} MFLOP (XLA / analytic {x / a:.3f})")
    print(" ".join(f"{k}={v:.4g}" for k, v in c.items()))


if __name__ == "__main__":
    main()

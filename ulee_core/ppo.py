"""PPO over whole environment sequences with Transformer-XL recomputation (paper Table "Hyperparameters").

One update = GAE on a time-major window, then `update_epochs` passes over `num_minibatches` minibatches of
whole environment sequences; each sequence is recomputed in `chunk_len`-step chunks against the rollout's
cached per-layer inputs (constants), so gradients flow through at most chunk_len steps.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.struct as struct
import jax
import jax.numpy as jnp
import optax
from flax.training.train_state import TrainState

from ulee_core import sharding
from ulee_core.config import PPOConfig
from ulee_core.networks import ActorCritic, PolicyInput
from ulee_core.rollout import Policy, Transition


class AgentTrainState(TrainState):
    """Parameters + optimiser state, plus non-trainable constants (DIAYN's skill bias)."""

    constants: Any = None

    @property
    def variables(self):
        v = {"params": self.params}
        if self.constants:
            v["constants"] = self.constants
        return v


@functools.cache
def make_optimizer(cfg: PPOConfig):
    """One optimiser object per config: TrainStates built from equal configs then have equal pytree metadata,
    so a jitted function compiled for one run is reused by the next (tests, notebooks)."""
    return optax.chain(
        optax.clip_by_global_norm(cfg.max_grad_norm),
        optax.inject_hyperparams(optax.adam)(learning_rate=cfg.lr, eps=cfg.adam_eps),
    )


def create_train_state(policy: Policy, variables, cfg: PPOConfig) -> AgentTrainState:
    # apply_fn is unused (the policy's methods are called explicitly); None keeps the metadata comparable
    # a strong int32 step, as it comes back from a checkpoint: fresh and resumed states then hit one compile
    return AgentTrainState.create(
        apply_fn=None, params=variables["params"], tx=make_optimizer(cfg), constants=variables.get("constants")
    ).replace(step=jnp.zeros((), jnp.int32))


def gae(rewards, values, dones, last_value, gamma: float, lam: float):
    """Generalised advantage estimation, time-major.

    rewards, dones: (T, B); values: (T, B); last_value: (B,) value of the input after the window.
    A_t = δ_t + γλ(1-done_t)A_{t+1}, δ_t = r_t + γ V_{t+1}(1-done_t) - V_t. Returns (advantages, targets)."""

    def body(carry, x):
        adv_next, v_next = carry
        r, v, d = x
        nonterminal = 1.0 - d.astype(jnp.float32)
        delta = r + gamma * v_next * nonterminal - v
        adv = delta + gamma * lam * nonterminal * adv_next
        return (adv, v), adv

    _, adv = jax.lax.scan(body, (jnp.zeros_like(last_value), last_value), (rewards, values, dones), reverse=True)
    return adv, adv + values


class LossInfo(struct.PyTreeNode):
    total: jax.Array
    actor: jax.Array
    value: jax.Array
    entropy: jax.Array
    approx_kl: jax.Array


def ppo_loss(logits, values, actions, old_logp, old_values, advantages, targets, cfg: PPOConfig) -> LossInfo:
    """Clipped PPO loss; advantages are normalised over the given (mini)batch.

    logits: (..., 6); values, old_values, targets: (..., C); actions, old_logp, advantages: (...)."""
    logp_all = jax.nn.log_softmax(logits)
    logp = jnp.take_along_axis(logp_all, actions[..., None], axis=-1)[..., 0]
    adv = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    log_ratio = logp - old_logp
    ratio = jnp.exp(log_ratio)
    actor = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv))
    v_clipped = old_values + jnp.clip(values - old_values, -cfg.clip_eps, cfg.clip_eps)
    # one clipped loss per value head, summed (RND has two heads)
    value = 0.5 * jnp.sum(
        jnp.mean(jnp.maximum((values - targets) ** 2, (v_clipped - targets) ** 2), axis=tuple(range(values.ndim - 1)))
    )
    entropy = jnp.mean(-jnp.sum(jnp.exp(logp_all) * logp_all, axis=-1))
    total = actor + cfg.vf_coef * value - cfg.ent_coef * entropy
    return LossInfo(total=total, actor=actor, value=value, entropy=entropy, approx_kl=jnp.mean((ratio - 1) - log_ratio))


class Sequences(struct.PyTreeNode):
    """An update window as whole environment sequences cut into chunks: every field has leading (N, nC) for N
    sequences of nC chunks (then chunk steps where a field is per step)."""

    inputs: PolicyInput  # (N, nC, ch, ...)
    action: jax.Array  # (N, nC, ch) int32
    logp: jax.Array  # (N, nC, ch) behaviour log-probabilities
    value: jax.Array  # (N, nC, ch, C) behaviour values
    advantage: jax.Array  # (N, nC, ch)
    target: jax.Array  # (N, nC, ch, C)
    times: jax.Array  # (N, nC, ch) int32 lifetime step
    seg_start: jax.Array  # (N, nC, ch) int32
    memory: jax.Array  # (N, nC, M, L, E) per-layer inputs of the M steps before each chunk


def sequences(traj: Transition, window, advantages, targets, chunk_len: int) -> Sequences:
    """The window (T, B) as B env-major sequences of T // chunk_len chunks, each with the M cached inputs that
    precede it. traj: Transition (T, B); window: (B, M, L, E); advantages: (T, B); targets: (T, B, C)."""
    T, B = traj.action.shape
    M = window.shape[1]
    n_chunks = T // chunk_len
    full_mem = jnp.concatenate([window, jnp.swapaxes(traj.memory_out, 0, 1)], axis=1)  # (B, M+T, L, E)
    # memory of chunk c: the M steps before it
    mem = jnp.stack([full_mem[:, c * chunk_len : c * chunk_len + M] for c in range(n_chunks)], axis=1)
    chunked = lambda x: jnp.swapaxes(x, 0, 1).reshape(B, n_chunks, chunk_len, *x.shape[2:])  # (T, B, ...) ->
    return Sequences(
        inputs=jax.tree.map(chunked, traj.inputs),
        action=chunked(traj.action),
        logp=chunked(traj.logp),
        value=chunked(traj.value),
        advantage=chunked(advantages),
        target=chunked(targets),
        times=chunked(jnp.broadcast_to(traj.times[:, None], (T, B))),
        seg_start=chunked(traj.seg_start),
        memory=mem,
    )


def epoch_minibatches(seqs: Sequences, key: jax.Array, num_minibatches: int) -> Sequences:
    """One epoch's random partition of the sequences: every field gets leading (num_minibatches, N // nM)."""
    B = seqs.action.shape[0]
    perm = jax.random.permutation(key, B)
    # each minibatch's sequences are split over the devices (the permutation is the one-device one)
    split = lambda x: sharding.constrain(x[perm].reshape(num_minibatches, B // num_minibatches, *x.shape[1:]), 1)
    return jax.tree.map(split, seqs)


def update(
    policy: Policy,
    state: AgentTrainState,
    traj: Transition,
    window,
    advantages,
    targets,
    cfg: PPOConfig,
    key: jax.Array,
):
    """PPO update on one window.

    traj: Transition (T, B); window: (B, M, L, E) per-layer inputs preceding the window;
    advantages: (T, B); targets: (T, B, C). Returns (state, LossInfo averaged over minibatches)."""
    T, B = traj.action.shape
    ch = min(cfg.chunk_len, T)
    if T % ch or B % cfg.num_minibatches:
        raise ValueError(
            f"window of {T} steps x {B} envs does not split into chunks of {ch} and {cfg.num_minibatches} minibatches"
        )
    seqs = sharding.constrain_tree(sequences(traj, window, advantages, targets, ch))

    def loss_fn(params, mb: Sequences):
        # (n, nC, ...) -> (n * nC, ...): every chunk is one recomputed sequence
        flat = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), mb)
        variables = {"params": params, **({"constants": state.constants} if state.constants else {})}
        logits, values = policy.model.apply(
            variables, flat.inputs, flat.memory, flat.times, flat.seg_start, method=ActorCritic.sequence
        )
        info = ppo_loss(logits, values, flat.action, flat.logp, flat.value, flat.advantage, flat.target, cfg)
        return info.total, info

    def minibatch(state, mb):
        grads, info = jax.grad(loss_fn, has_aux=True)(state.params, mb)
        return state.apply_gradients(grads=grads), info

    def epoch(state, k):
        return jax.lax.scan(minibatch, state, epoch_minibatches(seqs, k, cfg.num_minibatches))

    state, infos = jax.lax.scan(epoch, state, jax.random.split(key, cfg.update_epochs))
    return state, jax.tree.map(jnp.mean, infos)

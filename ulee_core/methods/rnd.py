"""RND from scratch on the seed's fixed tasks (paper §4.2, Appendix "RND target and predictor"; authors' RND).

Bonus: the mean squared error between a fixed random target network and a trained predictor on the
observation after each action (5x5 view: its 156-bin cell histogram for f_counts, a small CNN for f_grid),
computed with the pre-update predictor and divided by the running std of the per-environment, never-reset,
discounted intrinsic return (Chan/Welford merge over each window; no mean subtraction, no clipping).
Two value heads: extrinsic (episodic GAE) and intrinsic (non-episodic GAE); advantage = 1.0 A_ext + 0.1 A_int.
After each PPO update the predictor takes one epoch of MSE steps over the window.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from flax.training.train_state import TrainState

from ulee_core import goal_mappings, networks, optim, rollout
from ulee_core import learner as learner_lib
from ulee_core.config import TrainConfig
from ulee_core.methods import extrinsic_ppo

orth = nn.initializers.orthogonal(np.sqrt(2))


class RNDNetwork(nn.Module):
    """Observation (N, 5, 5, 2) uint8 -> embedding (N, out_dim). Target and predictor are two instances."""

    out_dim: int = 256
    hidden: int = 256
    mapping: str = "f_counts"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        if self.mapping == "f_counts":
            h = jax.vmap(goal_mappings.histogram)(obs)  # counts of the 25 observed cells (N, 156)
        else:
            h = networks.TileEmbedding(16)(obs)
            for feat in (32, 32, 64):
                h = nn.relu(networks.Conv(feat, (2, 2), padding="VALID", kernel_init=orth)(h))
            h = nn.relu(networks.Conv(64, (1, 1))(h))  # the standard encoder's 1x1 layer (default init), as the authors
            h = h.reshape(h.shape[0], -1)
        for _ in range(2):
            h = nn.relu(networks.Dense(self.hidden, kernel_init=orth)(h))
        return networks.Dense(self.out_dim, kernel_init=orth)(h)


class RunningMeanStd(struct.PyTreeNode):
    """Running mean/variance of a stream of batches (Chan et al. parallel merge)."""

    mean: jax.Array  # ()
    var: jax.Array  # ()
    count: jax.Array  # ()


def init_rms() -> RunningMeanStd:
    return RunningMeanStd(mean=jnp.zeros(()), var=jnp.ones(()), count=jnp.asarray(1e-4))


def update_rms(rms: RunningMeanStd, x: jax.Array) -> RunningMeanStd:
    """Merge the batch statistics of x (any shape) into rms."""
    b_mean, b_var, b_count = x.mean(), x.var(), x.size
    delta = b_mean - rms.mean
    total = rms.count + b_count
    m2 = rms.var * rms.count + b_var * b_count + delta**2 * rms.count * b_count / total
    return RunningMeanStd(mean=rms.mean + delta * b_count / total, var=m2 / total, count=total)


class RNDCarry(struct.PyTreeNode):
    """RND state carried across updates and batches."""

    predictor: TrainState
    target_params: object  # never trained
    returns: jax.Array  # (B,) running discounted intrinsic return per environment
    rms: RunningMeanStd
    key: jax.Array  # (2,) raw key data


def network_of(cfg: TrainConfig) -> RNDNetwork:
    return RNDNetwork(cfg.rnd.output_dim, cfg.rnd.hidden, cfg.goal_mapping)


def init_rnd(cfg: TrainConfig, key, num_envs: int) -> RNDCarry:
    k_t, k_p, k_run = jax.random.split(key, 3)
    net, dummy = network_of(cfg), jnp.zeros((1, 5, 5, 2), jnp.uint8)
    pred = TrainState.create(apply_fn=None, params=net.init(k_p, dummy)["params"], tx=optim.adam(cfg.rnd.predictor_lr))
    return RNDCarry(
        predictor=pred.replace(step=jnp.zeros((), jnp.int32)),
        target_params=net.init(k_t, dummy)["params"],
        returns=jnp.zeros(num_envs),
        rms=init_rms(),
        key=jax.random.key_data(k_run),
    )


def novelty(cfg: TrainConfig, pred_params, target_params, obs: jax.Array) -> jax.Array:
    """Per-sample mean squared prediction error. obs (N, 5, 5, 2) -> (N,)."""
    net = network_of(cfg)
    t = net.apply({"params": target_params}, obs)
    p = net.apply({"params": pred_params}, obs)
    return jnp.mean((p - jax.lax.stop_gradient(t)) ** 2, axis=-1)


def normalise(rnd: RNDCarry, bonus: jax.Array, gamma: float):
    """bonus (T, B) -> (rnd, bonus / sqrt(var + 1e-8)), the variance of forward discounted returns."""

    def acc(ret, b):
        ret = b + gamma * ret
        return ret, ret

    returns, seq = jax.lax.scan(acc, rnd.returns, bonus)
    rms = update_rms(rnd.rms, seq)
    return rnd.replace(returns=returns, rms=rms), bonus / jnp.sqrt(rms.var + 1e-8)


def next_observations(tr: rollout.Transition, env_state) -> jax.Array:
    """Observation after each action (after an episode end: s0's observation, as the authors): (T, B, 5, 5, 2)."""
    return jnp.concatenate([tr.inputs.obs[1:], env_state.timestep.observation[None]], axis=0)


def train_predictor(cfg: TrainConfig, rnd: RNDCarry, obs: jax.Array) -> RNDCarry:
    """One epoch (cfg.rnd.predictor_epochs) of MSE over a window's observations (N, 5, 5, 2)."""
    n = obs.shape[0]
    mb = n // cfg.rnd.predictor_minibatches
    key, k = jax.random.split(jax.random.wrap_key_data(rnd.key))

    def step(st, idx):
        g = jax.grad(lambda p: novelty(cfg, p, rnd.target_params, obs[idx]).mean())(st.params)
        return st.apply_gradients(grads=g), None

    pred, _ = optim.shuffled_epochs(step, rnd.predictor, k, n, mb, cfg.rnd.predictor_epochs)
    return rnd.replace(predictor=pred, key=jax.random.key_data(key))


def learner_of(cfg: TrainConfig) -> learner_lib.Learner:
    return learner_lib.Learner(
        learner_lib.policy_of(cfg),
        cfg.ppo,
        cfg.steps_per_update,
        critic_episodic=(True, False),
        critic_coefs=(cfg.rnd.ext_coef, cfg.rnd.int_coef),
    )


def make_hooks(cfg: TrainConfig):
    """(reward_fn, observe) for learner.run_updates; aux is the RNDCarry."""

    def reward_fn(rnd: RNDCarry, tr, env_state):
        T, B = tr.action.shape
        obs = next_observations(tr, env_state)
        bonus = novelty(cfg, rnd.predictor.params, rnd.target_params, obs.reshape(T * B, 5, 5, 2)).reshape(T, B)
        rnd, bonus = normalise(rnd, bonus, cfg.rnd.gamma_int)
        return rnd, jnp.stack([tr.reward, bonus], axis=-1)

    def observe(rnd: RNDCarry, tr, env_state):
        T, B = tr.action.shape
        return train_predictor(cfg, rnd, next_observations(tr, env_state).reshape(T * B, 5, 5, 2))

    return reward_fn, observe


# ---- the method interface (ulee_core.registry) -------------------------------------------------------------------


def init_state(
    cfg: TrainConfig, train_bench, eval_bench, key: jax.Array, pretrained=None
) -> extrinsic_ppo.TrainerState:
    """PPO from scratch on the fixed tasks, plus RND's target, predictor and normaliser (`aux`)."""
    return extrinsic_ppo.init_state(
        cfg, train_bench, eval_bench, key, pretrained, aux_init=lambda c, k: init_rnd(c, k, c.batch_envs)
    )


def make_batch_fn(cfg: TrainConfig):
    reward_fn, observe = make_hooks(cfg)
    hooks = extrinsic_ppo.Hooks(learner=learner_of(cfg), reward_fn=reward_fn, observe=observe)
    return extrinsic_ppo.make_batch_fn(cfg, hooks)

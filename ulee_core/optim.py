"""Optimisers and the shuffled minibatch loop shared by the auxiliary networks (Difficulty Predictor, DIAYN's
discriminator, RND's predictor); the policies' PPO optimiser lives in `ppo`."""

from __future__ import annotations

import functools

import jax
import optax

from ulee_core import sharding


@functools.cache
def adam(lr: float, eps: float = 1e-5) -> optax.GradientTransformation:
    """Adam without gradient clipping (the authors' auxiliary networks). One object per (lr, eps), so train
    states built from equal configs have equal pytree metadata and share compiled functions."""
    return optax.adam(lr, eps=eps)


def shuffled_epochs(step, state, key: jax.Array, n: int, minibatch: int, epochs: int):
    """`epochs` passes over n rows in shuffled minibatches of `minibatch` rows (n must be a multiple).

    step(state, idx (minibatch,) int32) -> (state, loss). Returns (state, losses (epochs, n // minibatch)).
    Over several devices each minibatch's rows are split across them (their gradients summed by XLA), when
    the minibatch divides evenly: the Difficulty Predictor's, DIAYN's discriminator's and RND's predictor's
    epochs all come through here."""
    split = sharding.constrain if minibatch % sharding.num_shards() == 0 else (lambda x: x)

    def epoch(st, k):
        return jax.lax.scan(step, st, split(jax.random.permutation(k, n).reshape(n // minibatch, minibatch), 1))

    return jax.lax.scan(epoch, state, jax.random.split(key, epochs))

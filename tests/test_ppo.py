"""ppo's loss by hand: advantage normalisation with a non-zero mean, the clipped value loss summed over heads."""

import jax.numpy as jnp
import numpy as np
import pytest

from ulee_core import config, ppo


def test_ppo_loss_normalises_advantages_with_a_nonzero_mean():
    cfg = config.PPOConfig(ent_coef=0.0, clip_eps=0.2)
    p = np.array([[0.4, 0.6], [0.5, 0.5], [0.9, 0.1], [0.3, 0.7]])
    logits = jnp.log(jnp.asarray(np.concatenate([p, np.full((4, 4), 1e-12)], axis=1), jnp.float32))
    actions = jnp.array([1, 0, 0, 1])
    old = np.array([0.5, 0.25, 0.9, 0.7])  # ratios 1.2, 2.0, 1.0, 1.0
    adv = np.array([3.0, 1.0, 2.0, 6.0])  # mean 3, not already normalised
    values = targets = jnp.zeros((4, 1))
    info = ppo.ppo_loss(logits, values, actions, jnp.log(jnp.asarray(old)), values, jnp.asarray(adv), targets, cfg)
    ratio = np.array([0.6, 0.5, 0.9, 0.7]) / old
    a = (adv - adv.mean()) / (adv.std() + 1e-8)  # by hand: [0, -1.069, -0.535, 1.604]
    expect = -np.mean(np.minimum(ratio * a, np.clip(ratio, 0.8, 1.2) * a))
    assert float(info.actor) == pytest.approx(expect, abs=1e-5)
    assert abs(expect - (-np.mean(np.minimum(ratio * adv, np.clip(ratio, 0.8, 1.2) * adv)))) > 0.5  # it matters


def test_ppo_value_loss_clips_and_sums_its_heads_by_hand():
    """Two value heads (RND's), the clipped branch decisive, logits with a leading (2, 2) batch."""
    cfg = config.PPOConfig(ent_coef=0.0, clip_eps=0.2)
    lg = np.random.default_rng(3).normal(size=(2, 2, 6))
    logits, actions = jnp.asarray(lg, jnp.float32), jnp.array([[0, 3], [5, 1]])
    old_logp = jnp.full((2, 2), np.log(1 / 6))
    adv = jnp.array([[1.0, -1.0], [1.0, -1.0]])
    old_v = np.array([[[0.0, 1.0], [0.0, 0.0]], [[2.0, 0.0], [0.0, -1.0]]])
    new_v = np.array([[[1.0, 1.1], [0.1, 0.0]], [[1.0, 0.0], [0.0, -1.5]]])
    targets = np.array([[[1.0, 0.0], [0.0, 0.0]], [[1.0, 1.0], [0.5, 0.0]]])
    info = ppo.ppo_loss(
        logits, jnp.asarray(new_v), actions, old_logp, jnp.asarray(old_v), adv, jnp.asarray(targets), cfg
    )
    clipped = old_v + np.clip(new_v - old_v, -0.2, 0.2)  # e.g. 0 -> 1 clipped to 0.2; 2 -> 1 clipped to 1.8
    per_head = np.maximum((new_v - targets) ** 2, (clipped - targets) ** 2).mean(axis=(0, 1))
    assert float(info.value) == pytest.approx(0.5 * per_head.sum(), abs=1e-6)
    assert 0.5 * per_head.sum() != pytest.approx(0.5 * ((new_v - targets) ** 2).mean(axis=(0, 1)).sum())  # clip matters
    logp_all = lg - np.log(np.exp(lg).sum(axis=-1, keepdims=True))
    ratio = np.exp(np.take_along_axis(logp_all, np.asarray(actions)[..., None], -1)[..., 0] - np.log(1 / 6))
    a = np.asarray(adv) / np.asarray(adv).std()
    actor = -np.mean(np.minimum(ratio * a, np.clip(ratio, 0.8, 1.2) * a))
    assert float(info.actor) == pytest.approx(actor, abs=1e-5)  # the action's log-probability on the last axis
    entropy = -(np.exp(logp_all) * logp_all).sum(axis=-1).mean()
    assert float(info.entropy) == pytest.approx(entropy, abs=1e-5)  # over the last axis of a 3-D batch
    assert float(info.approx_kl) == pytest.approx(np.mean((ratio - 1) - np.log(ratio)), abs=1e-5)
    assert float(info.total) == pytest.approx(actor + 0.5 * 0.5 * per_head.sum(), abs=1e-5)

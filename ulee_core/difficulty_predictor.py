"""ULEE's Difficulty Predictor d_hat_phi(g, xi_M) (paper §3.2.3, Eq. 5) and its FIFO goal buffer B_g.

Input: the full initial state s0 (= xi_M) and the goal state s_g, whatever the goal mapping (as the authors).
Encoder (authors' layout, 68 channels on the 13x13 grid): one-hot agent-position planes of s0 and s_g, the
difference s0.grid - s_g.grid (2 channels), and a shared tile/colour embedding of each state (2 x 32). A CNN
(1x1 64, 2x2 32, 2x2 32, 2x2 64, 1x1 16) is flattened (1,600) and the raw agent positions appended (1,604);
an MLP (256, 256, 1) with a sigmoid gives d_hat in (0, 1). 503,393 parameters at the default size.

The authors compute the difference in uint8, which wraps (1 - 3 = 254); `signed` (default) uses a signed
difference instead (docs/deviations.md).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct
from flax.training.train_state import TrainState

from ulee_core import optim, sharding
from ulee_core.curriculum import FullState
from ulee_core.networks import Conv, Dense, TileEmbedding


class DifficultyPredictor(nn.Module):
    """(s0, s_g) -> predicted difficulty d_hat = 1 - predicted post-adaptation success rate."""

    hidden: int = 256
    embed_dim: int = 16
    signed: bool = True

    @nn.compact
    def __call__(self, s0: FullState, goal: FullState) -> jax.Array:
        """s0, goal: FullState with leading (N,) -> (N,) in (0, 1)."""
        H, W = s0.grid.shape[-3:-1]

        def plane(pos):  # one-hot agent position (N, H, W, 1)
            return (jax.nn.one_hot(pos[..., 0], H)[..., :, None] * jax.nn.one_hot(pos[..., 1], W)[..., None, :])[
                ..., None
            ]

        diff = difference(s0.grid, goal.grid, self.signed)
        embed = TileEmbedding(self.embed_dim)  # shared by both states
        h = jnp.concatenate([plane(s0.pos), plane(goal.pos), diff, embed(s0.grid), embed(goal.grid)], axis=-1)
        for feat, k, pad in ((64, 1, "SAME"), (32, 2, "VALID"), (32, 2, "VALID"), (64, 2, "VALID"), (16, 1, "SAME")):
            h = nn.relu(Conv(feat, (k, k), padding=pad)(h))
        h = jnp.concatenate(
            [h.reshape(h.shape[0], -1), s0.pos.astype(jnp.float32), goal.pos.astype(jnp.float32)], axis=-1
        )
        for _ in range(2):
            h = nn.relu(Dense(self.hidden)(h))
        # small last layer: initial predictions ~0.5 everywhere, so bounded sampling starts out uniform
        out = Dense(1, kernel_init=nn.initializers.variance_scaling(0.01, "fan_in", "truncated_normal"))(h)
        return jax.nn.sigmoid(out[..., 0])


def difference(s0_grid: jax.Array, goal_grid: jax.Array, signed: bool) -> jax.Array:
    """The difference channels s0 - s_g as floats. grids: (..., H, W, 2) uint8.
    signed=False reproduces the authors' uint8 arithmetic, where a negative difference wraps to 256 - |d|."""
    if signed:
        return s0_grid.astype(jnp.float32) - goal_grid.astype(jnp.float32)
    return (s0_grid.astype(jnp.uint8) - goal_grid.astype(jnp.uint8)).astype(jnp.float32)


def make_predictor(hidden: int = 256, signed: bool = True) -> DifficultyPredictor:
    return DifficultyPredictor(hidden=hidden, signed=signed)


def _dummy(n: int = 1, size: int = 13) -> FullState:
    return FullState(grid=jnp.zeros((n, size, size, 2), jnp.uint8), pos=jnp.zeros((n, 2), jnp.int32))


def create_state(model: DifficultyPredictor, key: jax.Array, lr: float, size: int = 13) -> TrainState:
    """Parameters and Adam (eps 1e-5, no gradient clipping, as the authors)."""
    params = model.init(key, _dummy(1, size), _dummy(1, size))["params"]
    return TrainState.create(apply_fn=None, params=params, tx=optim.adam(lr)).replace(step=jnp.zeros((), jnp.int32))


def predict(model: DifficultyPredictor, params, s0: FullState, goal: FullState, chunk: int) -> jax.Array:
    """d_hat of N (s0, goal) pairs in chunks of `chunk` pairs (the first activation is N x 13 x 13 x 68 floats).

    s0, goal: FullState with leading (N,) -> (N,). Over S devices (a mesh's env axis) the N pairs are S
    blocks, one per device (env-major pairs: each device scores its own environments' candidates), each scored
    in chunks of chunk // S; on one device the plain chunked map."""
    one = lambda pair: model.apply({"params": params}, *jax.tree.map(lambda x: x[None], pair))[0]
    n, shards = goal.pos.shape[0], sharding.num_shards()
    if shards == 1 or n % shards:
        return jax.lax.map(one, (s0, goal), batch_size=chunk)
    blocks = jax.tree.map(lambda x: sharding.constrain(x.reshape(shards, n // shards, *x.shape[1:])), (s0, goal))
    per_device = jax.vmap(lambda pair: jax.lax.map(one, pair, batch_size=max(1, chunk // shards)))
    return sharding.constrain(per_device(blocks)).reshape(n)


# ------------------------------------------------------------------------------------------------------------
# Buffer B_g and training (Eq. 5)
# ------------------------------------------------------------------------------------------------------------


class GoalBuffer(struct.PyTreeNode):
    """FIFO over whole batches of (s_g, xi_M, d_tilde): the newest batch at the front, the oldest dropped."""

    s0: FullState  # (capacity, ...)
    goal: FullState  # (capacity, ...)
    target: jax.Array  # (capacity,) float32 empirical difficulty d_tilde
    size: jax.Array  # () int32 filled rows (the first `size` rows)


def empty_buffer(capacity: int, size: int = 13) -> GoalBuffer:
    return GoalBuffer(
        s0=_dummy(capacity, size),
        goal=_dummy(capacity, size),
        target=jnp.zeros(capacity, jnp.float32),
        size=jnp.asarray(0, jnp.int32),
    )


def push(buffer: GoalBuffer, s0: FullState, goal: FullState, target: jax.Array) -> GoalBuffer:
    """Insert one batch (leading (N,)): roll every array by N and write the batch at the front."""
    n = target.shape[0]
    cap = buffer.target.shape[0]

    def put(old, new):
        return jnp.roll(old, n, axis=0).at[:n].set(new.astype(old.dtype))

    return GoalBuffer(
        s0=jax.tree.map(put, buffer.s0, s0),
        goal=jax.tree.map(put, buffer.goal, goal),
        target=put(buffer.target, target),
        size=jnp.minimum(buffer.size + n, cap),
    )


def holdout_rows(capacity: int, batch_envs: int, every: int) -> jax.Array:
    """(capacity,) bool: the buffer rows the predictor never trains on. `push` writes whole batches at the
    front, so row r always holds environment r % batch_envs of some batch, and every `every`-th environment
    (0, every, 2 every, ...) of each pushed batch is held out; none when every == 0."""
    if every == 0:
        return jnp.zeros(capacity, bool)
    return (jnp.arange(capacity) % batch_envs) % every == 0


def masked_loss(pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Eq. 5 over the filled rows only: sum(mask (d_hat - d_tilde)^2) / max(sum(mask), 1)."""
    mask = mask.astype(jnp.float32)
    return jnp.sum(mask * (pred - target) ** 2) / jnp.maximum(mask.sum(), 1.0)


class PredictorFit(struct.PyTreeNode):
    """The Difficulty Predictor after fitting Eq. 5 on its buffer."""

    state: TrainState
    loss: jax.Array  # () mean minibatch loss of the fit


def train(
    model: DifficultyPredictor,
    state: TrainState,
    buffer: GoalBuffer,
    key: jax.Array,
    epochs: int,
    minibatch: int,
    holdout: jax.Array | None = None,
) -> PredictorFit:
    """`epochs` shuffled passes over the whole buffer array (empty rows masked out, as the authors; so are
    the held-out rows, holdout: (capacity,) bool, which never contribute a gradient)."""
    cap = buffer.target.shape[0]
    mask = jnp.arange(cap) < buffer.size
    if holdout is not None:
        mask = mask & ~holdout

    def loss_fn(params, idx):
        rows = jax.tree.map(lambda x: x[idx], (buffer.s0, buffer.goal))
        pred = model.apply({"params": params}, *rows)
        return masked_loss(pred, buffer.target[idx], mask[idx])

    grad_fn = jax.value_and_grad(loss_fn)

    def one_step(st, idx):
        loss, grads = grad_fn(st.params, idx)
        return st.apply_gradients(grads=grads), loss

    state, losses = optim.shuffled_epochs(one_step, state, key, cap, minibatch, epochs)
    return PredictorFit(state=state, loss=losses.mean())


# ------------------------------------------------------------------------------------------------------------
# Is it a predictor? Errors against a constant, inside and outside the sampling band
# ------------------------------------------------------------------------------------------------------------


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of x over mask; NaN where mask is empty (a metric the batch cannot report, dropped from results)."""
    n = mask.sum()
    return jnp.where(n > 0, jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(n, 1), jnp.nan)


def band_errors(d_hat: jax.Array, d_tilde: jax.Array, constant: jax.Array, lower: float, upper: float) -> dict:
    """The batch's new goals, split by their predicted difficulty: inside [lower, upper] (the band bounded
    sampling draws from) or outside. d_hat: (B,) predictions made before the fit; d_tilde: (B,) realised;
    constant: () the buffer's mean d_tilde before the push (NaN while the buffer is empty). Returns the
    predictor's and the constant's squared errors per part, and the share of goals inside."""
    inside = (d_hat >= lower) & (d_hat <= upper)
    err, const = (d_hat - d_tilde) ** 2, (constant - d_tilde) ** 2
    return dict(
        dp_heldout_frac_in_band=inside.mean(),
        dp_heldout_mse_in_band=masked_mean(err, inside),
        dp_prior_constant_mse_in_band=masked_mean(const, inside),
        dp_heldout_mse_out_band=masked_mean(err, ~inside),
        dp_prior_constant_mse_out_band=masked_mean(const, ~inside),
    )


def slice_errors(
    pred: jax.Array, target: jax.Array, filled: jax.Array, holdout: jax.Array, lower: float, upper: float
) -> dict:
    """The buffer after the fit, read on its two kinds of rows: the rows it trained on and the held-out slice
    (goals of the same kind, drawn by the same sampling, never trained on). pred, target: (capacity,) the fitted
    predictor's d_hat and d_tilde; filled, holdout: (capacity,) bool. The constant is the training rows' mean
    d_tilde, the best constant the fit could have learnt; "in band" selects rows by the fitted d_hat."""
    train_rows, held = filled & ~holdout, filled & holdout
    constant = masked_mean(target, train_rows)
    err, const = (pred - target) ** 2, (constant - target) ** 2
    inside = held & (pred >= lower) & (pred <= upper)
    return dict(
        dp_slice_train_mse=masked_mean(err, train_rows),
        dp_slice_heldout_mse=masked_mean(err, held),
        dp_slice_constant_mse=masked_mean(const, held),
        dp_slice_heldout_mse_in_band=masked_mean(err, inside),
        dp_slice_constant_mse_in_band=masked_mean(const, inside),
        dp_slice_rows=held.sum().astype(jnp.float32),
    )

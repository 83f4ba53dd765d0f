"""Networks: tile embeddings, observation encoders, the gated Transformer-XL (GTrXL) and actor-critic heads.

The transformer has two entry points that compute the same function:
- `step`: one token per environment against a cache of already-projected keys and values (the rollout). The
  parameters do not change during a rollout, so re-projecting the 128 cached steps at every step (what the
  authors' code does, ~40 MFLOP per step) is wasted work; caching K/V leaves ~3 MFLOP per step. After each
  update the cache is re-projected once from the cached per-layer inputs (`project_memory`), so acting always
  uses the current parameters, as the authors' per-step re-projection does.
- `sequence`: a chunk of tokens against a window of cached per-layer *inputs* (training), re-projected with
  the current parameters so gradients see them; the attention mask reproduces the rollout's key sets exactly.
Both use `attention_mask` below and the same per-layer position table W_R R_d, so their masks and position terms
cannot drift apart (`step` indexes the table by each slot's distance; `sequence` lays the chunk's distances out
with `relative_shift`, which is exact because a chunk's tokens are consecutive steps).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ulee_core.config import NetworkConfig

NUM_ACTIONS = 6
NUM_TILES, NUM_COLORS = 13, 12


class PolicyInput(struct.PyTreeNode):
    """Per-step policy input; leading axes are batch (and time) axes."""

    obs: jax.Array  # (..., 5, 5, 2) uint8 (tile, colour)
    prev_action: jax.Array  # (...,) int32; 0 at lifetime start
    prev_reward: jax.Array  # (...,) float32; 0 at lifetime start
    new_episode: jax.Array  # (...,) bool: d_t, o_t starts a new episode (False at lifetime start, as the authors)
    skill: jax.Array  # (...,) int32 DIAYN skill (0 when unused)


class KVCache(struct.PyTreeNode):
    """Projected keys/values of the last memory_len steps and the current one: a ring buffer of memory_len + 1
    slots, shared in time by all environments (step tau lives in slot tau % (M+1)).

    A step writes its own key and value into the ring first and then attends over the whole ring, so the
    write happens in place: attending to the old ring and the current token apart made XLA copy the ring at
    every step (2.3 ms of a 5.1 ms step at 64 envs, bench/rollout_step.py). One array per layer, slots next to
    the head size, so a step reads each layer's arrays as they are, contiguous batched matrices (slicing one
    (L, ...) array copied it first)."""

    keys: tuple[jax.Array, ...]  # L x (B, H, M+1, D)
    values: tuple[jax.Array, ...]  # L x (B, H, M+1, D)
    slot_time: jax.Array  # (M+1,) int32: lifetime step written into each slot, -1 = empty

    def map_env(self, on_env, on_shared=lambda x: x) -> KVCache:
        """Apply on_env to the per-environment arrays (B leading) and on_shared to the rest (sharding)."""
        return KVCache(
            keys=tuple(map(on_env, self.keys)),
            values=tuple(map(on_env, self.values)),
            slot_time=on_shared(self.slot_time),
        )


# ----------------------------------------------------------------------------------------------------------
# Masks and relative positions (shared by rollout and training)
# ----------------------------------------------------------------------------------------------------------


def attention_mask(query_time, query_seg_start, key_time, memory_len: int):
    """A key written at `key_time` is visible to a query at `query_time` iff it lies in the query's window of
    memory_len past steps (or is the query itself) and in the query's segment (episode or lifetime).

    Shapes broadcast: e.g. query (..., Q, 1) against keys (..., 1, K)."""
    return (
        (key_time <= query_time)
        & (key_time >= query_time - memory_len)
        & (key_time >= query_seg_start)
        & (key_time >= 0)
    )


def relative_shift(scores: jax.Array) -> jax.Array:
    """Position scores by distance -> by key, for a chunk of T consecutive query steps t0..t0+T-1 against the
    M + T keys of steps t0-M .. t0+T-1 (the M cached steps, then the chunk).

    scores: (..., T, M+1), entry (i, d) for query i at distance d. Returns (..., T, M+T), entry (i, k) =
    scores[i, i + M - k] where 0 <= i + M - k <= M, else 0: those keys are in the query's future or beyond its
    window, and attention_mask hides them. Transformer-XL's shift by padding and reshaping: it moves data only,
    so unlike a gather by distance its gradient is no scatter-add (the slow path of XLA:CPU's PPO backward)."""
    *lead, T, P = scores.shape
    K = P - 1 + T
    rev = scores[..., ::-1]  # column j holds distance M - j
    padded = jnp.pad(rev, [(0, 0)] * len(lead) + [(0, 0), (0, K + 1 - P)])  # (..., T, K+1)
    # row i of a (T, K+1) array read as rows of K starts i entries later: a shift right by i
    return padded.reshape(*lead, T * (K + 1))[..., : T * K].reshape(*lead, T, K)


def sinusoid(positions: jax.Array, dim: int) -> jax.Array:
    """Transformer-XL sinusoidal embedding: (P,) -> (P, dim), sines then cosines."""
    inv_freq = 1.0 / (10000 ** (jnp.arange(0, dim, 2, dtype=jnp.float32) / dim))
    ang = positions.astype(jnp.float32)[:, None] * inv_freq[None, :]
    return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], axis=-1)


# ----------------------------------------------------------------------------------------------------------
# Modules
# ----------------------------------------------------------------------------------------------------------

orth = nn.initializers.orthogonal


@jax.custom_vjp
def _matmul(x, kernel):
    """x (T, K) @ kernel (K, N)."""
    return x @ kernel


def _matmul_fwd(x, kernel):
    return x @ kernel, (x, kernel)


def _matmul_bwd(res, g):
    x, kernel = res
    # dkernel as (g^T x)^T, the same sums as autodiff's x^T g: XLA:CPU then hands the weight-gradient dot the
    # cotangent g in the layout it comes in and transposes the saved input x, where for x^T g it transposed g,
    # re-running g's whole fused elementwise backward chain (residual stream, gates, LayerNorms) in transposed
    # order, once per consumer (22 % of a PPO update at the cpu preset, bench/rollout_step.py --ppo)
    return g @ kernel.T, (g.T @ x).T


_matmul.defvjp(_matmul_fwd, _matmul_bwd)


class Conv(nn.Module):
    """A stride-1 2-D convolution (NHWC) computed as one matmul over its k x k patches.

    XLA:CPU runs the gradient of lax.conv inside loops (PPO's and the predictor's minibatch scans) 15-38x
    slower than the same gradient outside a loop; a matmul has no such slow path (bench/conv_grad.py). The
    parameters are nn.Conv's (same names "Conv_i"/kernel/bias, shapes and initialisers), so checkpoints and
    initial values are the same and the outputs equal nn.Conv's up to float summation order."""

    features: int
    kernel_size: tuple[int, int]
    padding: str = "VALID"
    """"VALID", or "SAME" for 1x1 kernels (where the two agree)."""
    kernel_init: object = nn.initializers.lecun_normal()
    bias_init: object = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: (..., H, W, C) -> (..., H - kh + 1, W - kw + 1, features)."""
        kh, kw = self.kernel_size
        if self.padding not in ("VALID", "SAME") or (self.padding == "SAME" and (kh, kw) != (1, 1)):
            raise ValueError(
                f"Conv.padding={self.padding!r} with kernel {self.kernel_size}; allowed values: "
                "'VALID', or 'SAME' for 1x1 kernels"
            )
        kernel = self.param("kernel", self.kernel_init, (kh, kw, x.shape[-1], self.features))
        bias = self.param("bias", self.bias_init, (self.features,))
        H, W = x.shape[-3] - kh + 1, x.shape[-2] - kw + 1
        # patch channels in the kernel's (i, j, c) row-major order
        patches = jnp.concatenate([x[..., i : i + H, j : j + W, :] for i in range(kh) for j in range(kw)], axis=-1)
        K = kh * kw * x.shape[-1]
        out = _matmul(patches.reshape(-1, K), kernel.reshape(K, self.features))  # kernel gradient as Dense's
        return out.reshape(*patches.shape[:-1], self.features) + bias


class Dense(nn.Module):
    """nn.Dense / nn.DenseGeneral over trailing axes, with the same parameter names, shapes and initial values
    (the kernel initialised flat as (in, out), as DenseGeneral does), computed as one (T, in) @ (in, out)
    matmul whose kernel gradient is ordered for XLA:CPU (see _matmul_bwd). Outputs equal nn.Dense's."""

    features: int | tuple[int, ...]
    """Output features: an int, or a shape such as (heads, head_dim)."""
    axis: int | tuple[int, ...] = -1
    """Trailing input axes contracted: -1, or (-2, -1) for (heads, head_dim) inputs."""
    use_bias: bool = True
    kernel_init: object = nn.initializers.lecun_normal()
    bias_init: object = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        out = (self.features,) if isinstance(self.features, int) else tuple(self.features)
        n_in = 1 if isinstance(self.axis, int) else len(self.axis)
        if (self.axis if isinstance(self.axis, int) else tuple(self.axis)) not in (-1, tuple(range(-n_in, 0))):
            raise ValueError(f"Dense.axis={self.axis!r}; allowed values: trailing axes such as -1 or (-2, -1)")
        lead, inp = x.shape[: x.ndim - n_in], x.shape[x.ndim - n_in :]
        K, N = int(np.prod(inp)), int(np.prod(out))
        kernel = self.param("kernel", lambda rng, shape: self.kernel_init(rng, (K, N)).reshape(shape), (*inp, *out))
        y = _matmul(x.reshape(-1, K), kernel.reshape(K, N)).reshape(*lead, *out)
        if self.use_bias:
            y = y + self.param("bias", lambda rng, shape: self.bias_init(rng, (N,)).reshape(shape), out)
        return y


class TileEmbedding(nn.Module):
    """(…, 2) uint8 cells -> (…, 2*embed) by separate tile and colour tables."""

    embed_dim: int = 16

    @nn.compact
    def __call__(self, cells):
        tiles = nn.Embed(NUM_TILES, self.embed_dim, name="tiles")(cells[..., 0].astype(jnp.int32))
        colors = nn.Embed(NUM_COLORS, self.embed_dim, name="colors")(cells[..., 1].astype(jnp.int32))
        return jnp.concatenate([tiles, colors], axis=-1)


class Encoder(nn.Module):
    """Observation (+ extra inputs) -> token of width `hidden`."""

    cfg: NetworkConfig

    @nn.compact
    def __call__(self, x: PolicyInput):
        cfg = self.cfg
        lead = x.obs.shape[:-3]
        h = TileEmbedding(cfg.embed_dim)(x.obs).reshape(-1, *x.obs.shape[-3:-1], 2 * cfg.embed_dim)
        conv = lambda f, k: Conv(f, (k, k), padding="VALID", kernel_init=orth(np.sqrt(2)))
        if cfg.encoder == "meta":
            for f in (16, 32, 64):
                h = nn.relu(conv(f, 2)(h))
        else:
            for f in (32, 32, 64):
                h = nn.relu(conv(f, 2)(h))
            h = nn.relu(Conv(64, (1, 1))(h))
        h = h.reshape(*lead, -1)
        parts = [h]
        if cfg.encoder == "meta":
            parts += [
                nn.Embed(NUM_ACTIONS, cfg.embed_dim, name="action_embed")(x.prev_action),
                x.prev_reward[..., None].astype(jnp.float32),
                x.new_episode[..., None].astype(jnp.float32),
            ]
        elif cfg.encoder == "skill":
            parts.append(nn.Embed(cfg.num_skills, cfg.embed_dim, name="skill_embed")(x.skill))
        return Dense(cfg.hidden, name="input_proj")(jnp.concatenate(parts, axis=-1))


class Gate(nn.Module):
    """GRU-style gate of GTrXL: x is the residual, y the update."""

    bias: float = 2.0

    @nn.compact
    def __call__(self, x, y):
        d = x.shape[-1]
        lin = lambda name: Dense(d, use_bias=False, name=name)
        r = nn.sigmoid(lin("Wr")(y) + lin("Ur")(x))
        bg = self.param("bg", nn.initializers.constant(self.bias), (d,))
        z = nn.sigmoid(lin("Wz")(y) + lin("Uz")(x) - bg)
        hh = jnp.tanh(lin("Wg")(y) + lin("Ug")(r * x))
        return (1.0 - z) * x + z * hh


class TransformerLayer(nn.Module):
    cfg: NetworkConfig

    def setup(self):
        cfg = self.cfg
        H, D = cfg.num_heads, cfg.head_dim
        self.ln1, self.ln2 = nn.LayerNorm(), nn.LayerNorm()
        self.q = Dense((H, D))
        self.k = Dense((H, D))
        self.v = Dense((H, D))
        self.r = Dense((H, D), use_bias=False)  # W_R: projects the sinusoid
        self.u_bias = self.param("u_bias", nn.initializers.zeros, (H, D))
        self.v_bias = self.param("v_bias", nn.initializers.zeros, (H, D))
        self.out = Dense(cfg.hidden, axis=(-2, -1))
        self.mlp1, self.mlp2 = Dense(cfg.hidden), Dense(cfg.hidden)
        self.gate1, self.gate2 = Gate(cfg.gating_bias), Gate(cfg.gating_bias)

    def project_kv(self, inputs):
        """Per-layer inputs (…, E) -> keys, values (…, H, D); LayerNorm is per token, so this is cacheable."""
        n = self.ln1(inputs)
        return self.k(n), self.v(n)

    def positions(self, num: int):
        """W_R R_d for distances d = 0..num-1: (num, H, D)."""
        return self.r(sinusoid(jnp.arange(num), self.cfg.hidden))

    def attend(self, x, q, keys, values, pos_scores, mask):
        """x: (…, Q, E) queries' layer inputs; q = self.q(ln1(x)) (…, Q, H, D); keys/values: (…, K, H, D);
        pos_scores: (…, H, Q, K); mask: (…, Q, K) bool. Returns the block output (…, Q, E)."""
        content = jnp.einsum("...qhd,...khd->...hqk", q + self.u_bias, keys)
        att = self.weights(content, pos_scores, mask)
        return self.block(x, jnp.einsum("...hqk,...khd->...qhd", att, values))

    def weights(self, content, pos_scores, mask):
        """Attention weights from content and position scores (…, H, Q, K) and the mask (…, Q, K) bool."""
        logits = (content + pos_scores) / np.sqrt(self.cfg.head_dim)
        logits = jnp.where(mask[..., None, :, :], logits, jnp.finfo(logits.dtype).min)
        return jax.nn.softmax(logits, axis=-1)

    def block(self, x, attended):
        """The rest of the block after attention: x (…, E) the layer input, attended (…, H, D) the heads'
        attention-weighted values. Returns the block output (…, E)."""
        a = self.out(attended)
        h = self.gate1(x, nn.relu(a))
        f = self.mlp2(nn.gelu(self.mlp1(self.ln2(h))))
        if self.cfg.gate2_order == "gtrxl":
            return self.gate2(h, nn.relu(f))
        return self.gate2(f, nn.relu(h))  # the authors' (swapped) order

    def query(self, x):
        """Queries of the layer inputs x (…, Q, E): (…, Q, H, D)."""
        return self.q(self.ln1(x))


class ActorCritic(nn.Module):
    """Encoder -> GTrXL -> separate actor and critic MLPs."""

    cfg: NetworkConfig

    def setup(self):
        cfg = self.cfg
        self.encoder = Encoder(cfg)
        self.layers = [TransformerLayer(cfg) for _ in range(cfg.num_layers)]
        hid = [Dense(h, kernel_init=orth(np.sqrt(2)), bias_init=nn.initializers.zeros) for h in cfg.head_hidden]
        self.actor_hidden = hid
        fan_in = nn.initializers.variance_scaling(1.0, "fan_in", "uniform")
        diayn = cfg.output_init == "fan_in_uniform"
        self.actor_out = Dense(NUM_ACTIONS, kernel_init=fan_in if diayn else orth(0.01))
        self.critic_hidden = [
            [Dense(h, kernel_init=orth(np.sqrt(2))) for h in cfg.head_hidden] for _ in range(cfg.num_critics)
        ]
        self.critic_out = [Dense(1, kernel_init=fan_in if diayn else orth(1.0)) for _ in range(cfg.num_critics)]
        if cfg.skill_bias_scale > 0:
            # DIAYN's frozen per-skill logit bias lives in its own collection so it never receives gradients.
            self.skill_bias = self.variable(
                "constants",
                "skill_bias",
                lambda: orth(cfg.skill_bias_scale)(self.make_rng("params"), (cfg.num_skills, NUM_ACTIONS)),
            )

    # ---- heads -----------------------------------------------------------------------------------------
    def heads(self, h, skill=None):
        """h: (…, E) -> logits (…, 6), values (…, num_critics)."""
        a = h
        for layer in self.actor_hidden:
            a = nn.relu(layer(a))
        logits = self.actor_out(a)
        if self.cfg.skill_bias_scale > 0:
            logits = logits + self.skill_bias.value[skill]
        values = []
        for hidden, out in zip(self.critic_hidden, self.critic_out):
            c = h
            for layer in hidden:
                c = nn.relu(layer(c))
            values.append(out(c)[..., 0])
        return logits, jnp.stack(values, axis=-1)

    # ---- rollout ----------------------------------------------------------------------------------------
    def position_table(self):
        """W_R R_d for d = 0..memory_len, per layer: (L, H, M+1, D). Constant while parameters are."""
        return jnp.stack([jnp.swapaxes(layer.positions(self.cfg.memory_len + 1), 0, 1) for layer in self.layers])

    def step(self, x: PolicyInput, cache: KVCache, pos_table, t, seg_start):
        """One step for B environments at lifetime step t (scalar int32).

        x: PolicyInput with leading (B,); cache: the ring holding steps t-M .. t-1; pos_table: (L, H, M+1, D)
        from position_table; seg_start: (B,) int32 start of each env's current segment.
        Returns logits (B, 6), values (B, C), memory_out (B, L, E) (each layer's input, for training) and the
        ring with this step's keys and values written into slot t % (M+1)."""
        M = self.cfg.memory_len
        slot = t % cache.slot_time.shape[0]
        slot_time = cache.slot_time.at[slot].set(t)  # (M+1,): the slot of step t-M-1 now holds step t
        mask = attention_mask(t, seg_start[:, None], slot_time[None, :], M)[:, None, :]  # (B, 1, M+1)
        dist = jnp.clip(t - slot_time, 0, M)  # (M+1,)
        h = self.encoder(x)  # (B, E)
        mems, keys, values = [], [], []
        for l, layer in enumerate(self.layers):
            mems.append(h)
            k_cur, v_cur = layer.project_kv(h)  # (B, H, D)
            k = cache.keys[l].at[:, :, slot].set(k_cur)  # (B, H, M+1, D)
            v = cache.values[l].at[:, :, slot].set(v_cur)
            q = layer.query(h)  # (B, H, D)
            content = jnp.einsum("bhd,bhsd->bhs", q + layer.u_bias, k)  # (B, H, M+1)
            pos = jnp.einsum("bhd,hsd->bhs", q + layer.v_bias, pos_table[l][:, dist])  # (B, H, M+1)
            att = layer.weights(content[:, :, None], pos[:, :, None], mask)[:, :, 0]  # (B, H, M+1)
            h = layer.block(h, jnp.einsum("bhs,bhsd->bhd", att, v))
            keys.append(k)
            values.append(v)
        logits, values_out = self.heads(h, x.skill)
        return (
            logits,
            values_out,
            jnp.stack(mems, 1),
            KVCache(keys=tuple(keys), values=tuple(values), slot_time=slot_time),
        )

    def project_memory(self, memory):
        """Keys and values of cached per-layer inputs under the current parameters, in the cache's layout.

        memory: (B, M, L, E) -> keys, values: L x (B, H, M, D) each, in memory order."""
        kv = [layer.project_kv(memory[:, :, l]) for l, layer in enumerate(self.layers)]  # (B, M, H, D) each
        return tuple(tuple(jnp.swapaxes(p[i], 1, 2) for p in kv) for i in (0, 1))

    # ---- training -------------------------------------------------------------------------------------
    def sequence(self, x: PolicyInput, memory, times, seg_start):
        """Recompute a chunk of T steps against the M cached per-layer inputs that preceded it.

        x: PolicyInput with leading (N, T); memory: (N, M, L, E) inputs of the M steps before the chunk (oldest
        first, constants from the rollout); times: (N, T) lifetime step of each chunk token, consecutive
        (times[:, i] = times[:, 0] + i, as every chunk of an update window is); seg_start: (N, T).
        Returns logits (N, T, 6) and values (N, T, C)."""
        M = self.cfg.memory_len
        h = self.encoder(x)  # (N, T, E)
        key_time = jnp.concatenate([times[:, :1] - M + jnp.arange(M)[None], times], axis=1)  # (N, M+T)
        mask = attention_mask(times[:, :, None], seg_start[:, :, None], key_time[:, None, :], M)  # (N, T, M+T)
        for l, layer in enumerate(self.layers):
            k_mem, v_mem = layer.project_kv(memory[:, :, l])  # (N, M, H, D)
            k_cur, v_cur = layer.project_kv(h)
            keys = jnp.concatenate([k_mem, k_cur], axis=1)
            vals = jnp.concatenate([v_mem, v_cur], axis=1)
            q = layer.query(h)  # (N, T, H, D)
            table = layer.positions(M + 1)  # (M+1, H, D)
            scores = jnp.einsum("nqhd,phd->nhqp", q + layer.v_bias, table)  # (N, H, T, M+1) by distance
            pos = relative_shift(scores)  # (N, H, T, M+T) by key
            h = layer.attend(h, q, keys, vals, pos, mask)
        return self.heads(h, x.skill)

    def __call__(self, x: PolicyInput):
        """Initialisation entry: touches every parameter. x with leading (N, T)."""
        N, T = x.prev_action.shape
        memory = jnp.zeros((N, self.cfg.memory_len, self.cfg.num_layers, self.cfg.hidden))
        times = jnp.broadcast_to(jnp.arange(T), (N, T))
        return self.sequence(x, memory, times, jnp.zeros((N, T), jnp.int32))


def dummy_input(lead: tuple[int, ...]) -> PolicyInput:
    return PolicyInput(
        obs=jnp.zeros((*lead, 5, 5, 2), jnp.uint8),
        prev_action=jnp.zeros(lead, jnp.int32),
        prev_reward=jnp.zeros(lead, jnp.float32),
        new_episode=jnp.zeros(lead, bool),
        skill=jnp.zeros(lead, jnp.int32),
    )


def init_params(cfg: NetworkConfig, key: jax.Array):
    """Variables {"params": ..., ["constants": ...]} of an ActorCritic."""
    return ActorCritic(cfg).init({"params": key}, dummy_input((1, 2)))


def empty_cache(cfg: NetworkConfig, num_envs: int) -> KVCache:
    shape = (num_envs, cfg.num_heads, cfg.memory_len + 1, cfg.head_dim)
    empty = tuple(jnp.zeros(shape) for _ in range(cfg.num_layers))
    return KVCache(keys=empty, values=empty, slot_time=jnp.full((cfg.memory_len + 1,), -1, jnp.int32))


def count_params(tree) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))

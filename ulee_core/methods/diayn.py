"""DIAYN pre-training baseline (paper §4.2, Appendix "DIAYN skills"; authors' DIAYN).

The skill policy (encoder "skill": observation + skill embedding, a frozen per-skill logit bias, episodic
memory) runs no-goal episodes in fresh mu_unsup environments, 5120 steps each per batch; a skill z is drawn
uniformly at every episode start. Every 512 steps: rewards r = (log q(z | f(s_t)) + log Z) / 256 from the
pre-update discriminator on the pre-action states, a PPO update (ent 0.03), then one epoch of cross-entropy
for the discriminator q(z | f(s)) (Adam 3e-4). f is the goal mapping: the f_counts histogram goes straight into
the MLP; f_grid uses a CNN over the full state (agent-position plane + tile/colour embedding).
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from flax.training.train_state import TrainState

from ulee_core import episodes as episodes_lib
from ulee_core import goal_mappings, networks, optim, ppo, rollout
from ulee_core import learner as learner_lib
from ulee_core.config import TrainConfig
from ulee_core.methods import extrinsic_ppo
from ulee_core.ppo import AgentTrainState


class Discriminator(nn.Module):
    """q(z | f(s)): logits over skills from a full state."""

    num_skills: int
    mapping: str = "f_counts"
    hidden: int = 256
    embed_dim: int = 16

    @nn.compact
    def __call__(self, grid: jax.Array, pos: jax.Array) -> jax.Array:
        """grid: (N, H, W, 2) uint8; pos: (N, 2) int32 -> logits (N, num_skills)."""
        if self.mapping == "f_counts":
            h = jax.vmap(goal_mappings.f_counts)(grid, pos).astype(jnp.float32)  # (N, 156)
        else:
            H, W = grid.shape[1:3]
            plane = (jax.nn.one_hot(pos[:, 0], H)[:, :, None] * jax.nn.one_hot(pos[:, 1], W)[:, None, :])[..., None]
            h = jnp.concatenate([plane, networks.TileEmbedding(self.embed_dim)(grid)], axis=-1)
            for feat, k, pad in (
                (64, 1, "SAME"),
                (32, 2, "VALID"),
                (32, 2, "VALID"),
                (64, 2, "VALID"),
                (16, 1, "SAME"),
            ):
                h = nn.relu(networks.Conv(feat, (k, k), padding=pad)(h))
            h = jnp.concatenate([h.reshape(h.shape[0], -1), pos.astype(jnp.float32)], axis=-1)
        for _ in range(2):
            h = nn.relu(networks.Dense(self.hidden)(h))
        fan_in = nn.initializers.variance_scaling(1.0, "fan_in", "uniform")
        return networks.Dense(self.num_skills, kernel_init=fan_in)(h)


def skill_reward(logits: jax.Array, skill: jax.Array, scale: float) -> jax.Array:
    """scale * (log q(z | s) + log Z): logits (..., Z), skill (...) -> (...). Zero for a uniform q."""
    Z = logits.shape[-1]
    logq = jnp.take_along_axis(jax.nn.log_softmax(logits), skill[..., None], axis=-1)[..., 0]
    return scale * (logq + jnp.log(float(Z)))


class DIAYNState(struct.PyTreeNode):
    """A DIAYN run between batches."""

    policy: AgentTrainState
    discriminator: TrainState
    rng: jax.Array  # (2,) uint32
    batch: jax.Array  # () int32


def discriminator_of(cfg: TrainConfig) -> Discriminator:
    return Discriminator(cfg.diayn.num_skills, cfg.goal_mapping, cfg.diayn.discriminator_hidden)


def init_state(cfg: TrainConfig, train_bench, eval_bench, key, pretrained=None) -> DIAYNState:
    """Fresh skill policy and discriminator (DIAYN pre-trains from scratch: pretrained must be None)."""
    if pretrained is not None:
        raise ValueError("DIAYN pre-training starts from scratch; it takes no pre-trained variables")
    k_pi, k_d, k_run = jax.random.split(key, 3)
    policy = learner_lib.policy_of(cfg)
    pi = ppo.create_train_state(policy, networks.init_params(cfg.network, k_pi), cfg.ppo)
    size = int(learner_lib.env_of(cfg).params.height)
    params = discriminator_of(cfg).init(k_d, jnp.zeros((1, size, size, 2), jnp.uint8), jnp.zeros((1, 2), jnp.int32))
    disc = TrainState.create(apply_fn=None, params=params["params"], tx=optim.adam(cfg.diayn.discriminator_lr)).replace(
        step=jnp.zeros((), jnp.int32)
    )
    return DIAYNState(policy=pi, discriminator=disc, rng=jax.random.key_data(k_run), batch=jnp.zeros((), jnp.int32))


def train_discriminator(cfg: TrainConfig, disc: TrainState, grid, pos, skill, key):
    """Cross-entropy epochs over a window's (state, skill) pairs. grid (N, H, W, 2), pos (N, 2), skill (N,)."""
    model = discriminator_of(cfg)
    n = skill.shape[0]
    mb = n // cfg.diayn.discriminator_minibatches

    def loss_fn(params, idx):
        logits = model.apply({"params": params}, grid[idx], pos[idx])
        return optax.softmax_cross_entropy_with_integer_labels(logits, skill[idx]).mean()

    def step(st, idx):
        loss, g = jax.value_and_grad(loss_fn)(st.params, idx)
        return st.apply_gradients(grads=g), loss

    disc, losses = optim.shuffled_epochs(step, disc, key, n, mb, cfg.diayn.discriminator_epochs)
    return disc, losses.mean()


class DiscCarry(struct.PyTreeNode):
    disc: TrainState
    key: jax.Array
    loss: jax.Array  # () summed discriminator loss


def make_batch_fn(cfg: TrainConfig):
    """One batch: (state, train_bench) -> (state, metrics)."""
    model = discriminator_of(cfg)
    scale = cfg.diayn.reward_scale
    episodes = cfg.lifetime // cfg.episode_steps + 1

    def rewards(aux: DiscCarry, tr: rollout.Transition, _):
        T, B = tr.action.shape
        logits = model.apply(
            {"params": aux.disc.params}, tr.grid.reshape(T * B, *tr.grid.shape[2:]), tr.agent_pos.reshape(T * B, 2)
        )
        return aux, skill_reward(logits, tr.inputs.skill.reshape(-1), scale).reshape(T, B, 1)

    def observe(aux: DiscCarry, tr: rollout.Transition, _):
        T, B = tr.action.shape
        key, k = jax.random.split(aux.key)
        disc, loss = train_discriminator(
            cfg,
            aux.disc,
            tr.grid.reshape(T * B, *tr.grid.shape[2:]),
            tr.agent_pos.reshape(T * B, 2),
            tr.inputs.skill.reshape(-1),
            k,
        )
        return DiscCarry(disc=disc, key=key, loss=aux.loss + loss)

    def split(key):  # DIAYN's own order of the batch's keys (its checkpoints' streams)
        k, k_rs, k_reset, k_skill, k_upd, k_disc = jax.random.split(key, 6)
        return extrinsic_ppo.BatchKeys(next=k, rulesets=k_rs, resets=k_reset, updates=k_upd, extra=(k_skill, k_disc))

    def begin(state: DIAYNState, carry, keys):
        k_skill, k_disc = keys.extra
        # a uniform skill per episode: drawn up front, followed by collect at every episode start
        sched = jax.random.randint(k_skill, (cfg.num_envs, episodes), 0, cfg.diayn.num_skills)
        carry = carry.replace(agent=carry.agent.replace(skill=sched[:, 0]))
        aux = DiscCarry(disc=state.discriminator, key=k_disc, loss=jnp.zeros(()))
        return carry, aux, rollout.Extras(skill_schedule=sched, record_states=True)

    def metrics(out):
        steps = cfg.updates_per_batch * cfg.steps_per_update * cfg.num_envs
        return dict(
            **learner_lib.loss_metrics(out.infos),
            skill_reward=out.stats.reward / steps,
            discriminator_loss=out.aux.loss / cfg.updates_per_batch,
            episodes_per_env=out.stats.episodes / cfg.num_envs,
            episode_return=out.stats.reward / jnp.maximum(out.stats.episodes, 1),
        )

    def end(state: DIAYNState, out, rng) -> DIAYNState:
        return DIAYNState(policy=out.state, discriminator=out.aux.disc, rng=rng, batch=state.batch + 1)

    hooks = extrinsic_ppo.Hooks(
        reward_fn=rewards, observe=observe, env_mode="no_goal", split=split, begin=begin, metrics=metrics, end=end
    )
    one_batch = extrinsic_ppo.make_batch_fn(cfg, hooks)
    return one_batch


# ---- evaluation (registry hook `skill_schedule`) ---------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ExploreThenBest:
    """A pre-trained DIAYN policy's evaluation (paper, "DIAYN skills"): 2 episodes per skill, the skills in a
    random order with each used once before any repeats, then (if the protocol asks for more episodes) the best
    of those skills per environment for the rest of the same lifetime."""

    num_skills: int
    """Skills the policy is conditioned on."""

    def lifetimes(self, run, key: jax.Array, skill_key: jax.Array, runs: int, episodes: int):
        S = self.num_skills
        explore = min(episodes, 2 * S)
        sched = episodes_lib.exploration_skills(skill_key, runs, S)[:, :explore]
        first = run(key, explore, skills=sched)
        if episodes == explore:
            return first
        best = episodes_lib.best_skill(sched, first.returns, S)
        # the best-skill phase continues the same lifetime: the same s0 keys (run's), from episode `explore` on
        # (the same s0 with fixed s0; the continuing per-episode sequence otherwise); memory is per-episode anyway
        rest = run(
            jax.random.fold_in(key, 1),
            episodes - explore,
            skills=np.repeat(best[:, None], episodes - explore, 1),
            first_episode=explore,
        )
        return episodes_lib.concat_episodes(first, rest)

    def one_lifetime(self, skill_key: jax.Array, env_index: int, episodes: int) -> np.ndarray:
        # an inspected lifetime runs every skill in turn, in a random order (as the exploration protocol)
        passes = math.ceil(episodes / self.num_skills)
        return episodes_lib.exploration_skills(skill_key, 1, self.num_skills, passes)[:, :episodes]


def skill_schedule(cfg: TrainConfig, state: DIAYNState) -> ExploreThenBest:
    """The registry's evaluation hook: how a pre-trained DIAYN checkpoint is evaluated."""
    return ExploreThenBest(cfg.network.num_skills)

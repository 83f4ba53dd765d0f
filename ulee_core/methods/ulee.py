"""ULEE: one batch of environments, top to bottom as Algorithm 1 of the paper.

    sample_environments      N environments from mu_unsup; one reset key each, shared by every phase (same s0)
    search_goals             Goal-search Policy (or random actions) for k episodes; every n-th state a candidate
    predict_difficulties     d_hat(g, xi_M) for every candidate (chunked)
    select_goals             bounded / uniform / Gaussian sampling
    live_lifetimes           the Pre-trained Policy lives `lifetime` steps under its goal, PPO every 256 steps,
                             recording the outcome of every completed episode
    empirical_difficulty     d_tilde: last K episodes (post-adaptation) or K memory-reset episodes (SED)
    train_difficulty_predictor   push (s_g, xi_M, d_tilde) into B_g, 2 epochs of Eq. 5
    train_goal_search        3 episodic PPO updates rewarded by the just-updated d_hat(f(s_t), xi_M) / 256

Every rollout goes through rollout.collect and every policy update through learner.run_updates.
Reported training steps count the Pre-trained Policy's lifetime steps only (5120 per environment and batch);
`TrainConfig.env_steps_per_batch` adds the goal search (512 + 768).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct
from flax.training.train_state import TrainState

from ulee_core import curriculum, goal_mappings, networks, ppo, rollout, sharding
from ulee_core import difficulty_predictor as difficulty_predictor
from ulee_core import envs as envs_lib
from ulee_core import learner as learner_lib
from ulee_core.config import NetworkConfig, TrainConfig
from ulee_core.curriculum import FullState
from ulee_core.difficulty_predictor import GoalBuffer
from ulee_core.envs import EnvBatch
from ulee_core.ppo import AgentTrainState


class ULEEState(struct.PyTreeNode):
    """Everything a ULEE run carries between batches (checkpointed after every chunk)."""

    policy: AgentTrainState
    """Pre-trained Policy pi (meta-learner, lifetime memory): the only component evaluated."""
    goal_search: AgentTrainState | None
    """Goal-search Policy pi_gs (episodic memory); None with random goal search."""
    predictor: TrainState
    """Difficulty Predictor d_hat_phi."""
    buffer: GoalBuffer
    """B_g: the last buffer_batches batches of (s_g, xi_M, d_tilde)."""
    rng: jax.Array  # (2,) uint32 raw key data
    batch: jax.Array  # () int32 batches completed


class LearningProgressState(ULEEState):
    """ULEE with learning-progress sampling (a separate class, so that the checkpoints of every other variant
    keep their layout): also the Difficulty Predictor's parameters of the last lp_window batches."""

    lp_history: object
    """Predictor parameters of batches tau - lp_window .. tau - 1, each leaf stacked on a leading (lp_window,)
    axis; batch t's parameters are in slot t % lp_window (every slot starts as the initial predictor)."""


def _with_history(state: ULEEState, lp_history) -> ULEEState:
    """state as a LearningProgressState holding lp_history (unchanged when lp_history is None)."""
    if lp_history is None:
        return state
    fields = {f.name: getattr(state, f.name) for f in dataclasses.fields(ULEEState)}
    return LearningProgressState(**fields, lp_history=lp_history)


# ---- the parts of a ULEE run ---------------------------------------------------------------------------------


def search_network(cfg: TrainConfig) -> NetworkConfig:
    """pi_gs: the standard (observation-only) encoder on the policy's architecture."""
    return dataclasses.replace(cfg.network, encoder="standard")


def pretrained_learner(cfg: TrainConfig) -> learner_lib.Learner:
    return learner_lib.Learner(rollout.Policy(cfg.network, "lifetime"), cfg.ppo, cfg.steps_per_update)


def search_learner(cfg: TrainConfig) -> learner_lib.Learner:
    # one update = one full episode from a reset (256 steps), GAE cut at the truncation
    return learner_lib.Learner(
        rollout.Policy(search_network(cfg), "episodic"),
        dataclasses.replace(cfg.ppo, ent_coef=cfg.ulee.search_ent_coef),
        cfg.episode_steps,
    )


def predictor_model(cfg: TrainConfig) -> difficulty_predictor.DifficultyPredictor:
    return difficulty_predictor.make_predictor(cfg.ulee.predictor_hidden, cfg.ulee.signed_difference)


def grid_size(cfg: TrainConfig) -> int:
    return int(learner_lib.env_of(cfg).params.height)


def init_state(cfg: TrainConfig, train_bench, eval_bench, key: jax.Array, pretrained=None) -> ULEEState:
    """Fresh Pre-trained Policy, Goal-search Policy, Difficulty Predictor and an empty goal buffer (ULEE
    pre-trains from scratch: pretrained must be None)."""
    if pretrained is not None:
        raise ValueError("ULEE pre-training starts from scratch; it takes no pre-trained variables")
    k_pi, k_gs, k_dp, k_run = jax.random.split(key, 4)
    pi = ppo.create_train_state(pretrained_learner(cfg).policy, networks.init_params(cfg.network, k_pi), cfg.ppo)
    gs = None
    if cfg.ulee.goal_search == "adversarial":
        sl = search_learner(cfg)
        gs = ppo.create_train_state(sl.policy, networks.init_params(sl.policy.net, k_gs), sl.ppo)
    size = grid_size(cfg)
    state = ULEEState(
        policy=pi,
        goal_search=gs,
        predictor=difficulty_predictor.create_state(predictor_model(cfg), k_dp, cfg.ulee.predictor_lr, size),
        buffer=difficulty_predictor.empty_buffer(cfg.ulee.buffer_batches * cfg.num_envs, size),
        rng=jax.random.key_data(k_run),
        batch=jnp.asarray(0, jnp.int32),
    )
    if cfg.ulee.sampling == "learning_progress":  # every slot of the window starts as the initial predictor
        window = cfg.ulee.lp_window
        state = _with_history(state, jax.tree.map(lambda p: jnp.stack([p] * window), state.predictor.params))
    return state


# ---- Algorithm 1, phase by phase --------------------------------------------------------------------------------


def sample_environments(cfg: TrainConfig, train_bench, key, num_envs: int | None = None) -> EnvBatch:
    """num_envs (default cfg.num_envs) environments from mu_unsup, each with the reset key of its s0."""
    n = cfg.num_envs if num_envs is None else num_envs
    k_rs, k_reset = jax.random.split(key)
    return EnvBatch(rulesets=envs_lib.sample_rulesets(train_bench, k_rs, n), reset_keys=jax.random.split(k_reset, n))


def initial_states(cfg: TrainConfig, envs: EnvBatch) -> FullState:
    """xi_M = s0 of each environment: (B, ...)."""
    s = jax.vmap(learner_lib.env_of(cfg, "no_goal").reset)(envs.rulesets, envs.reset_keys).timestep.state
    return FullState(grid=s.grid, pos=s.agent.position)


def search_goals(cfg: TrainConfig, goal_search: AgentTrainState | None, envs: EnvBatch, key) -> FullState:
    """Candidate goal states GC_M (B, C, ...): k no-goal episodes from s0 with fresh memory, every n-th
    pre-action state from t = 0 (C = 35 at paper size; candidate 0 is s0)."""
    env = learner_lib.env_of(cfg, "no_goal")
    learner = search_learner(cfg)
    start = learner_lib.new_lifetimes(learner.policy.net, env, envs)
    actor = rollout.Actor() if goal_search is None else rollout.Actor(learner.policy, goal_search.variables)
    steps = cfg.ulee.search_episodes * cfg.episode_steps
    extras = rollout.Extras(record_states=True, record_memory=False)
    _, _, tr = rollout.collect(actor, env, envs.rulesets, start.env, start.agent, key, steps, extras)
    return curriculum.subsample_candidates(tr.grid, tr.agent_pos, cfg.ulee.subsample)


def predict_difficulties(cfg: TrainConfig, predictor: TrainState, xi: FullState, states: FullState) -> jax.Array:
    """d_hat(f(s), xi_M) for states with leading (B, C) (or (T, B) transposed by the caller) against xi (B,):
    (B, C)."""
    B, C = states.pos.shape[:2]
    s0 = jax.tree.map(lambda x: jnp.repeat(x, C, axis=0), xi)  # pairs in (env, candidate) order
    flat = jax.tree.map(lambda x: x.reshape(B * C, *x.shape[2:]), states)
    d = difficulty_predictor.predict(predictor_model(cfg), predictor.params, s0, flat, cfg.ulee.predictor_chunk)
    return d.reshape(B, C)


class GoalSelection(struct.PyTreeNode):
    """Each environment's self-imposed goal, drawn from its candidates by the sampling scheme."""

    states: FullState  # (B, ...) goal states s_g
    goals: jax.Array  # (B, goal_dim) f(s_g)
    index: jax.Array  # (B,) int32 chosen candidate


def select_goals(cfg: TrainConfig, candidates: FullState, d_hat: jax.Array, key, lp=None) -> GoalSelection:
    """candidates: (B, C, ...); d_hat: (B, C) predicted difficulties; lp: (B, C) learning-progress scores."""
    idx = curriculum.sample_goals(cfg.ulee, d_hat, key, lp)
    chosen = curriculum.take(candidates, idx)
    f = jax.vmap(goal_mappings.get(cfg.goal_mapping))
    return GoalSelection(states=chosen, goals=f(chosen.grid, chosen.pos), index=idx)


def live_lifetimes(cfg: TrainConfig, policy: AgentTrainState, envs: EnvBatch, goals: jax.Array, key):
    """The Pre-trained Policy's lifetime under fixed goals, with a PPO update every steps_per_update steps.
    Returns learner.Updates; its aux is the SuccessRing of the last K completed episodes."""
    env = learner_lib.env_of(cfg, "self_goal")
    learner = pretrained_learner(cfg)
    carry = learner_lib.new_lifetimes(cfg.network, env, envs)
    ring = curriculum.empty_ring(cfg.num_envs, cfg.ulee.success_episodes)
    observe = lambda r, tr, _: curriculum.record_episodes(r, tr.done, tr.success)
    hooks = learner_lib.RewardHooks(observe=observe, aux=ring)
    return learner_lib.run_updates(
        learner, policy, carry, key, cfg.updates_per_batch, env, rollout.Extras(goals), hooks
    )


def single_episode_difficulty(cfg: TrainConfig, policy: AgentTrainState, envs: EnvBatch, goals: jax.Array, key):
    """ULEE (SED): K extra episodes per environment, each from s0 with fresh memory (as if a first episode),
    after the lifetime's updates. These steps are not counted as training steps. Returns d_tilde (B,)."""
    K, B = cfg.ulee.success_episodes, cfg.num_envs
    env = learner_lib.env_of(cfg, "self_goal")
    tile = lambda x: jnp.concatenate([x] * K, axis=0)  # (K * B, ...), copy j of env i at j * B + i
    rulesets, keys, g = jax.tree.map(tile, envs.rulesets), tile(envs.reset_keys), tile(goals)
    start = learner_lib.new_lifetimes(cfg.network, env, EnvBatch(rulesets=rulesets, reset_keys=keys))
    actor = rollout.Actor(pretrained_learner(cfg).policy, policy.variables)
    extras = rollout.Extras(goals=g, record_memory=False)
    _, _, tr = rollout.collect(actor, env, rulesets, start.env, start.agent, key, cfg.episode_steps, extras)
    succ = curriculum.first_episode_success(tr.done, tr.success).reshape(K, B)
    return 1.0 - succ.mean(axis=0)


class PredictorUpdate(struct.PyTreeNode):
    """The Difficulty Predictor and its goal buffer after a batch's triples were pushed and fitted."""

    predictor: TrainState
    buffer: GoalBuffer
    loss: jax.Array  # () mean minibatch loss of the fit


def train_difficulty_predictor(
    cfg: TrainConfig,
    predictor: TrainState,
    buffer: GoalBuffer,
    xi: FullState,
    goal_states: FullState,
    d_tilde: jax.Array,
    key,
):
    """Push this batch's triples into B_g and fit Eq. 5 on its rows outside the held-out slice."""
    u = cfg.ulee
    buffer = difficulty_predictor.push(buffer, xi, goal_states, d_tilde)
    holdout = holdout_rows(cfg, buffer)
    fit = difficulty_predictor.train(
        predictor_model(cfg), predictor, buffer, key, u.predictor_epochs, u.predictor_minibatch, holdout
    )
    return PredictorUpdate(predictor=fit.state, buffer=buffer, loss=fit.loss)


def holdout_rows(cfg: TrainConfig, buffer: GoalBuffer) -> jax.Array:
    """(capacity,) bool: B_g's held-out slice (ulee.predictor_holdout; all False when 0)."""
    return difficulty_predictor.holdout_rows(buffer.target.shape[0], cfg.num_envs, cfg.ulee.predictor_holdout)


def predictor_checks(cfg: TrainConfig, update: PredictorUpdate, prior: GoalBuffer, d_hat_goal, d_tilde) -> dict:
    """Is d_hat a predictor? The batch's new goals (predicted before the fit) against the buffer's mean before
    the push, inside and outside [LB, UB]; with a held-out slice, the fitted predictor on its training rows and
    on the slice against the training rows' mean. d_hat_goal, d_tilde: (B,)."""
    u = cfg.ulee
    filled_before = jnp.arange(prior.target.shape[0]) < prior.size
    constant = difficulty_predictor.masked_mean(
        prior.target, filled_before
    )  # NaN at batch 1: the buffer is still empty
    out = difficulty_predictor.band_errors(d_hat_goal, d_tilde, constant, u.lower_bound, u.upper_bound)
    if u.predictor_holdout:
        buf = update.buffer
        pred = difficulty_predictor.predict(
            predictor_model(cfg), update.predictor.params, buf.s0, buf.goal, u.predictor_chunk
        )
        filled = jnp.arange(buf.target.shape[0]) < buf.size
        out |= difficulty_predictor.slice_errors(
            pred, buf.target, filled, holdout_rows(cfg, buf), u.lower_bound, u.upper_bound
        )
    return out


def search_rewards(cfg: TrainConfig, predictor: TrainState, xi: FullState, tr: rollout.Transition) -> jax.Array:
    """r_gs_t = scale * d_hat(f(s_t), xi_M) for the recorded pre-action states of a window: (T, B)."""
    states = FullState(grid=jnp.swapaxes(tr.grid, 0, 1), pos=jnp.swapaxes(tr.agent_pos, 0, 1))  # (B, T, ...)
    return cfg.ulee.search_reward_scale * predict_difficulties(cfg, predictor, xi, states).T


def train_goal_search(
    cfg: TrainConfig, goal_search: AgentTrainState, predictor: TrainState, envs: EnvBatch, xi: FullState, key
):
    """search_updates episodic PPO updates of pi_gs, each transition rewarded with
    scale * d_hat(f(s_t), xi_M) of its pre-action state (Eq. 3). Returns learner.Updates."""
    env = learner_lib.env_of(cfg, "no_goal")
    learner = search_learner(cfg)
    carry = learner_lib.new_lifetimes(learner.policy.net, env, envs)
    reward_fn = lambda aux, tr, _: (aux, search_rewards(cfg, predictor, xi, tr)[..., None])
    extras, hooks = rollout.Extras(record_states=True), learner_lib.RewardHooks(reward_fn=reward_fn)
    return learner_lib.run_updates(learner, goal_search, carry, key, cfg.ulee.search_updates, env, extras, hooks)


def learning_progress(cfg: TrainConfig, state: ULEEState, xi: FullState, candidates: FullState, d_hat: jax.Array):
    """LP_post(g) = |d_hat_tau(g) - d_hat_(tau - dt)(g)| of every candidate (paper Appendix "Learning Progress"
    with a fixed window dt = ulee.lp_window). The Difficulty Predictor stands in for d_tilde: a choice of this
    project (the appendix names "e.g. an empirical estimate"; docs/deviations.md). d_hat: (B, C) the predictor
    of batch tau (before this batch's fit) on the candidates; before batch dt the old predictor is the initial
    one. Returns (lp (B, C), the window with batch tau's predictor in place of tau - dt's, score statistics);
    (None, None, {}) for the other sampling schemes."""
    if cfg.ulee.sampling != "learning_progress":
        return None, None, {}
    slot = state.batch % cfg.ulee.lp_window  # holds batch tau - dt (or the initial predictor while tau < dt)
    old_params = jax.tree.map(lambda h: h[slot], state.lp_history)
    old = predict_difficulties(cfg, state.predictor.replace(params=old_params), xi, candidates)
    lp = jnp.abs(d_hat - old)
    history = jax.tree.map(lambda h, p: h.at[slot].set(p), state.lp_history, state.predictor.params)
    window = jnp.minimum(state.batch, cfg.ulee.lp_window).astype(jnp.float32)  # batches between the two
    stats = dict(lp_mean=lp.mean(), lp_max=lp.max(), lp_window_batches=window)
    return lp, history, stats


# ---- the learning check's fixed probe ----------------------------------------------------------------------------


# ---- one batch ---------------------------------------------------------------------------


def _buffer_mean(buffer) -> jax.Array:
    """The mean target of the buffer's filled rows (0 while it is empty: batch 1's prior constant)."""
    filled = jnp.arange(buffer.target.shape[0]) < buffer.size
    return jnp.sum(buffer.target * filled) / jnp.maximum(buffer.size, 1)


def _goal_search_step(cfg: TrainConfig, goal_search, predictor, envs, xi, key):
    """The Goal-search Policy's PPO updates on predicted difficulty, and their metrics (none with random search)."""
    if goal_search is None:
        return None, {}
    gs = train_goal_search(cfg, goal_search, predictor, envs, xi, key)
    metrics = dict(
        search_reward=gs.stats.reward / (cfg.ulee.search_updates * cfg.episode_steps * cfg.num_envs),
        search_loss=gs.infos.total.mean(),
        search_entropy=gs.infos.entropy.mean(),
    )
    return gs.state, metrics


def _lifetime_metrics(cfg: TrainConfig, life, xi, goals, d_tilde) -> dict:
    """The batch's lifetimes: PPO diagnostics, return and success per episode, realised difficulty and how many
    goals were in the band or trivial."""
    stats = life.stats
    episodes = jnp.maximum(stats.episodes, 1)
    in_range = curriculum.valid_candidates(cfg.ulee, d_tilde)  # (B,) goals with LB <= d_tilde <= UB
    start_goals = jax.vmap(goal_mappings.get(cfg.goal_mapping))(xi.grid, xi.pos)  # f(s0)
    return dict(
        **learner_lib.loss_metrics(life.infos),
        episode_return=stats.reward / episodes,
        success_rate=stats.successes / episodes,
        episodes_per_env=stats.episodes / cfg.num_envs,
        difficulty_mean=d_tilde.mean(),
        frac_goals_in_bounds=in_range.mean(),
        **curriculum.nontrivial_goal_stats(goals, start_goals, d_tilde, in_range),
    )


def ulee_batch(cfg: TrainConfig, state: ULEEState, train_bench):
    """One iteration of Algorithm 1. Returns (state, metrics)."""
    u = cfg.ulee
    key = jax.random.wrap_key_data(state.rng)
    key, k_env, k_search, k_select, k_life, k_sed, k_dp, k_gs = jax.random.split(key, 8)

    # every per-environment array of the batch is split over the devices' env axis (identity on one device)
    envs = sharding.constrain_tree(sample_environments(cfg, train_bench, k_env))
    xi = sharding.constrain_tree(initial_states(cfg, envs))
    candidates = sharding.constrain_tree(search_goals(cfg, state.goal_search, envs, k_search))
    d_hat = sharding.constrain(predict_difficulties(cfg, state.predictor, xi, candidates))
    lp, lp_history, lp_metrics = learning_progress(cfg, state, xi, candidates, d_hat)
    chosen = select_goals(cfg, candidates, d_hat, k_select, lp)
    goal_states, goals, idx = chosen.states, chosen.goals, chosen.index
    if lp is not None:
        lp_metrics["lp_chosen_mean"] = jnp.take_along_axis(lp, idx[:, None], axis=1).mean()

    life = live_lifetimes(cfg, state.policy, envs, goals, k_life)
    policy = life.state
    if u.difficulty == "sed":  # d~ from one extra episode per goal (the ablation), else the lifetime's ring
        d_tilde = single_episode_difficulty(cfg, policy, envs, goals, k_sed)
    else:
        d_tilde = curriculum.ring_difficulty(life.aux)

    # held-out check: predictions made before the predictor saw these goals, against the best constant
    d_hat_goal = jnp.take_along_axis(d_hat, idx[:, None], axis=1)[:, 0]
    prior_mean = _buffer_mean(state.buffer)
    dp = train_difficulty_predictor(cfg, state.predictor, state.buffer, xi, goal_states, d_tilde, k_dp)
    predictor, buffer, dp_loss = dp.predictor, dp.buffer, dp.loss
    dp_metrics = predictor_checks(cfg, dp, state.buffer, d_hat_goal, d_tilde)

    goal_search, gs_metrics = _goal_search_step(cfg, state.goal_search, predictor, envs, xi, k_gs)

    metrics = dict(
        **_lifetime_metrics(cfg, life, xi, goals, d_tilde),
        frac_envs_with_valid_candidate=curriculum.valid_candidates(u, d_hat).any(axis=1).mean(),
        candidate_difficulty_mean=d_hat.mean(),
        dp_loss=dp_loss,
        dp_heldout_mse=jnp.mean((d_hat_goal - d_tilde) ** 2),
        dp_batch_constant_mse=jnp.var(d_tilde),
        dp_prior_constant_mse=jnp.mean((prior_mean - d_tilde) ** 2),
        **dp_metrics,
        **gs_metrics,
        **lp_metrics,
    )
    # the goal-difficulty distributions (registry's ULEE record: TensorBoard histograms, not metrics.parquet)
    metrics["curriculum/goal_difficulty"] = d_tilde  # (B,)
    metrics["curriculum/candidate_predicted_difficulty"] = d_hat  # (B, K)
    new = ULEEState(
        policy=policy,
        goal_search=goal_search,
        predictor=predictor,
        buffer=buffer,
        rng=jax.random.key_data(key),
        batch=state.batch + 1,
    )
    return _with_history(new, lp_history), metrics


def make_batch_fn(cfg: TrainConfig):
    """One batch: (state, train_bench) -> (state, metrics)."""
    return lambda state, train_bench: ulee_batch(cfg, state, train_bench)

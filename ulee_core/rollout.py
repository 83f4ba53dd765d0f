"""The one rollout mechanism: every method collects experience, and every evaluation runs, through `collect`.

Memory modes:
- `lifetime` (meta-learners: RL², ULEE's Pre-trained Policy): attention sees the last memory_len steps of the
  lifetime, across episode boundaries; the memory is reset only by starting a new lifetime.
- `episodic` (PPO, goal search, DIAYN, RND): a new episode sees only itself.
Both are one rule (networks.attention_mask): a key is visible if it lies in the window and in the query's
segment; the segment starts at the lifetime start, and additionally at each episode start in episodic mode.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from ulee_core import envs as envs_lib
from ulee_core import sharding
from ulee_core.config import NetworkConfig
from ulee_core.networks import ActorCritic, KVCache, PolicyInput, empty_cache
from ulee_core.registry import MEMORY_MODES


@dataclasses.dataclass(frozen=True)
class Policy:
    """A network plus how its memory is reset."""

    net: NetworkConfig
    """Architecture."""
    memory_mode: str = "lifetime"
    """"lifetime" or "episodic" (see module docstring)."""

    def __post_init__(self):
        if self.memory_mode not in MEMORY_MODES:
            raise ValueError(f"Policy.memory_mode={self.memory_mode!r}; allowed values: {list(MEMORY_MODES)}")

    @property
    def model(self) -> ActorCritic:
        return ActorCritic(self.net)


class AgentState(struct.PyTreeNode):
    """Policy-side state of B environments inside a lifetime."""

    cache: KVCache
    """Projected keys/values of the last memory_len steps."""
    t: jax.Array
    """() int32: lifetime step of the next input (all environments advance in lockstep)."""
    seg_start: jax.Array
    """(B,) int32: lifetime step at which each environment's attention segment began."""
    prev_action: jax.Array
    """(B,) int32: a_{t-1} (0 at lifetime start)."""
    prev_reward: jax.Array
    """(B,) float32: r_{t-1} (0 at lifetime start)."""
    new_episode: jax.Array
    """(B,) bool: d_t, the next observation starts a new episode (False at lifetime start)."""
    skill: jax.Array
    """(B,) int32: DIAYN skill (0 when unused)."""
    episode: jax.Array
    """(B,) int32: episodes completed in this lifetime (indexes a per-episode skill schedule)."""

    def map_env(self, on_env, on_shared=lambda x: x) -> AgentState:
        """Apply on_env to the per-environment arrays (B leading) and on_shared to the rest (sharding)."""
        per_env = ("seg_start", "prev_action", "prev_reward", "new_episode", "skill", "episode")
        return self.replace(
            cache=self.cache.map_env(on_env, on_shared),
            t=on_shared(self.t),
            **{name: on_env(getattr(self, name)) for name in per_env},
        )


class Transition(struct.PyTreeNode):
    """Experience of one step, stacked time-major: every field has leading (T, B) unless noted."""

    inputs: PolicyInput
    action: jax.Array  # (T, B) int32
    logp: jax.Array  # (T, B) behaviour log-probability
    value: jax.Array  # (T, B, C) behaviour values
    reward: jax.Array  # (T, B) environment reward of the step
    done: jax.Array  # (T, B) bool: the step ended an episode (success, failure or truncation)
    success: jax.Array  # (T, B) bool: the step achieved the goal
    seg_start: jax.Array  # (T, B) int32
    times: jax.Array  # (T,) int32 lifetime step
    memory_out: jax.Array  # (T, B, L, E) per-layer inputs (training recomputation); zeros for random policy
    grid: jax.Array  # (T, B, H, W, 2) pre-action state s_t (only with record_states, else (T, B, 0))
    agent_pos: jax.Array  # (T, B, 2) pre-action agent position (only with record_states, else (T, B, 0))
    agent_dir: jax.Array  # (T, B) pre-action agent direction (only with record_states, else (T, B, 0))


def init_agent(net: NetworkConfig, num_envs: int, skill: jax.Array | None = None) -> AgentState:
    """Fresh memory at the start of a lifetime."""
    return AgentState(
        cache=empty_cache(net, num_envs),
        t=jnp.asarray(0, jnp.int32),
        seg_start=jnp.zeros(num_envs, jnp.int32),
        prev_action=jnp.zeros(num_envs, jnp.int32),
        prev_reward=jnp.zeros(num_envs, jnp.float32),
        new_episode=jnp.zeros(num_envs, bool),
        skill=jnp.zeros(num_envs, jnp.int32) if skill is None else skill.astype(jnp.int32),
        episode=jnp.zeros(num_envs, jnp.int32),
    )


def policy_input(env_state: envs_lib.EnvState, agent: AgentState) -> PolicyInput:
    return PolicyInput(
        obs=env_state.timestep.observation,
        prev_action=agent.prev_action,
        prev_reward=agent.prev_reward,
        new_episode=agent.new_episode,
        skill=agent.skill,
    )


def _segment(policy: Policy, agent: AgentState):
    if policy.memory_mode == "episodic":
        return jnp.where(agent.new_episode, agent.t, agent.seg_start)
    return agent.seg_start


class StepOutput(struct.PyTreeNode):
    """The policy at one step of B environments."""

    logits: jax.Array  # (B, 6)
    values: jax.Array  # (B, C)
    memory: jax.Array  # (B, L, E) each layer's input (training recomputes from these)
    cache: KVCache  # the K/V ring with this step written in
    seg_start: jax.Array  # (B,) int32 the step's attention segment start


def forward(policy: Policy, variables, env_state, agent: AgentState, pos_table=None) -> StepOutput:
    """The policy at the current step without advancing. Used for acting and for the bootstrap value at the
    end of an update window."""
    if pos_table is None:
        pos_table = policy.model.apply(variables, method=ActorCritic.position_table)
    seg = _segment(policy, agent)
    logits, values, memory, cache = policy.model.apply(
        variables, policy_input(env_state, agent), agent.cache, pos_table, agent.t, seg, method=ActorCritic.step
    )
    return StepOutput(logits=logits, values=values, memory=memory, cache=cache, seg_start=seg)


class Actor(struct.PyTreeNode):
    """Who acts in a rollout: a network and its variables, or (policy None) the uniform random policy."""

    policy: Policy | None = struct.field(pytree_node=False, default=None)
    """The acting network and its memory mode; None acts uniformly at random (no network, no variables)."""
    variables: object = None
    """Its parameters (flax variables)."""


class Extras(struct.PyTreeNode):
    """What a method adds to a rollout beyond who acts and where: inputs per environment, and what the
    transitions keep. The defaults: nothing added, the per-layer memory inputs kept (training needs them)."""

    goals: jax.Array | None = None
    """(B, goal_dim) the self-imposed goals of self_goal environments (ULEE's Pre-trained Policy)."""
    skill_schedule: jax.Array | None = None
    """(B, E) int32 the skill of each episode (DIAYN); the agent's skill follows it at every episode start."""
    record_states: bool = struct.field(pytree_node=False, default=False)
    """Keep the pre-action full states (goal search, DIAYN's discriminator, inspection)."""
    record_memory: bool = struct.field(pytree_node=False, default=True)
    """Keep the per-layer inputs (B, L, E) per step that only training needs (False: evaluation; 1.6 GB for 512
    steps x 2048 envs at paper size)."""


def collect(
    actor: Actor,
    env: envs_lib.LifetimeEnv,
    rulesets,
    env_state: envs_lib.EnvState,
    agent: AgentState,
    key: jax.Array,
    num_steps: int,
    extras: Extras | None = None,
):
    """Run B environments for num_steps steps.

    rulesets: batched xminigrid RuleSet (B, ...), or None for MiniGrid. extras: goals, skills and what to keep
    (None: Extras(), nothing added).
    Returns (env_state, agent, Transition with leading (num_steps, B)).
    """
    extras = Extras() if extras is None else extras
    policy, variables = actor.policy, actor.variables
    goals, skill_schedule = extras.goals, extras.skill_schedule
    record_states, record_memory = extras.record_states, extras.record_memory
    num_envs = agent.prev_action.shape[0]
    pos_table = None if policy is None else policy.model.apply(variables, method=ActorCritic.position_table)
    step_env = jax.vmap(env.step, in_axes=(0 if rulesets is not None else None, 0, 0, 0 if goals is not None else None))

    # the environment axis is the one that devices split (identity on one device)
    shard = lambda es, ag: (sharding.constrain_tree(es), ag.map_env(sharding.constrain))
    env_state, agent = shard(env_state, agent)
    rulesets, goals, skill_schedule = sharding.constrain_tree((rulesets, goals, skill_schedule))

    def body(carry, k):
        env_state, agent = carry
        s = env_state.timestep.state
        act = _act(policy, variables, env_state, agent, pos_table, k)
        new_env = step_env(rulesets, env_state, act.action, goals)
        ts = new_env.timestep
        tr = Transition(
            inputs=policy_input(env_state, agent),
            action=act.action,
            logp=act.logp,
            value=act.value,
            reward=ts.reward,
            done=ts.last(),
            success=ts.reward > 0,
            seg_start=act.seg_start,
            times=agent.t,
            memory_out=act.memory if record_memory else jnp.zeros((num_envs, 0, 0)),
            grid=s.grid if record_states else jnp.zeros((num_envs, 0), jnp.uint8),
            agent_pos=s.agent.position if record_states else jnp.zeros((num_envs, 0), jnp.int32),
            agent_dir=s.agent.direction if record_states else jnp.zeros((num_envs, 0), jnp.int32),
        )
        return shard(new_env, _advance_agent(agent, act, ts, skill_schedule)), tr

    (env_state, agent), traj = jax.lax.scan(body, (env_state, agent), jax.random.split(key, num_steps))
    return env_state, agent, traj


class Act(struct.PyTreeNode):
    """One step's choice for B environments, and what the network computed on the way."""

    action: jax.Array  # (B,) int32
    logp: jax.Array  # (B,) log-probability of the action
    value: jax.Array  # (B, C) value heads (zeros for the random policy)
    memory: jax.Array  # (B, L, E) per-layer inputs kept for training ((B, 1, 1) zeros for the random policy)
    seg_start: jax.Array  # (B,) the memory segment's start after this step
    cache: KVCache  # the K/V cache after this step


def _act(policy: Policy | None, variables, env_state: envs_lib.EnvState, agent: AgentState, pos_table, key) -> Act:
    """The policy's action (uniform over the 6 actions with policy=None, no network)."""
    num_envs = agent.prev_action.shape[0]
    if policy is None:
        action = jax.random.randint(key, (num_envs,), 0, 6)
        logp = jnp.full((num_envs,), -jnp.log(6.0))
        zeros = jnp.zeros((num_envs, 1))
        return Act(action, logp, zeros, jnp.zeros((num_envs, 1, 1)), agent.seg_start, agent.cache)
    out = forward(policy, variables, env_state, agent, pos_table)
    action = jax.random.categorical(key, out.logits)
    logp = jnp.take_along_axis(jax.nn.log_softmax(out.logits), action[:, None], axis=1)[:, 0]
    return Act(action, logp, out.values, out.memory, out.seg_start, out.cache)


def _advance_agent(agent: AgentState, act: Act, ts, skill_schedule) -> AgentState:
    """The agent after a step: its cache, time, previous action and reward, episode count and (with a
    schedule) the skill of the episode it is in now."""
    episode = agent.episode + ts.last().astype(jnp.int32)
    skill = agent.skill
    if skill_schedule is not None:
        last = skill_schedule.shape[1] - 1
        skill = jnp.take_along_axis(skill_schedule, jnp.minimum(episode, last)[:, None], axis=1)[:, 0]
    return agent.replace(
        cache=act.cache,
        t=agent.t + 1,
        seg_start=act.seg_start,
        prev_action=act.action.astype(jnp.int32),
        prev_reward=ts.reward.astype(jnp.float32),
        new_episode=ts.last(),
        skill=skill.astype(jnp.int32),
        episode=episode,
    )


def refresh_cache(policy: Policy, variables, agent: AgentState, window: jax.Array) -> AgentState:
    """Re-project the K/V cache from the cached per-layer inputs with (new) parameters, after an update.

    window: (B, M, L, E) inputs of lifetime steps t-M .. t-1 (t = agent.t), oldest first, as next_window keeps
    them. Step tau lives in ring slot tau % (M+1); steps before the lifetime start stay empty (slot_time -1),
    and the ring's last slot (step t-M-1, out of every later query's window) is left as it is."""
    keys, values = policy.model.apply(variables, window, method=ActorCritic.project_memory)  # L x (B, H, M, D)
    M = window.shape[1]
    times = agent.t - M + jnp.arange(M)  # (M,) lifetime step of each window entry
    slots = times % (M + 1)
    cache = KVCache(
        keys=tuple(c.at[:, :, slots].set(k) for c, k in zip(agent.cache.keys, keys)),
        values=tuple(c.at[:, :, slots].set(v) for c, v in zip(agent.cache.values, values)),
        slot_time=agent.cache.slot_time.at[slots].set(jnp.where(times >= 0, times, -1)),
    )
    return agent.replace(cache=cache)


def bootstrap_value(policy: Policy, variables, env_state, agent: AgentState) -> jax.Array:
    """V of the next (not yet acted on) input: (B, C)."""
    return forward(policy, variables, env_state, agent).values


def next_window(window: jax.Array, traj_memory: jax.Array) -> jax.Array:
    """The memory_len per-layer inputs preceding the next update window.

    window: (B, M, L, E) inputs before the window just collected; traj_memory: (T, B, L, E)."""
    M = window.shape[1]
    full = jnp.concatenate([window, jnp.swapaxes(traj_memory, 0, 1)], axis=1)
    return full[:, -M:]


def empty_window(net: NetworkConfig, num_envs: int) -> jax.Array:
    return jnp.zeros((num_envs, net.memory_len, net.num_layers, net.hidden))

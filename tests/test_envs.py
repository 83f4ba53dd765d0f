"""Environments, reward modes, fixed-s0 auto-reset and goal mappings."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ulee_core import benchmarks, goal_mappings
from ulee_core import envs as envs_lib

R_STEP1 = 1.0 - 0.9 / 256


@pytest.fixture(scope="module")
def ruleset(small_benchmark):
    return small_benchmark.get_ruleset(11)


def _step(env):
    return jax.jit(env.step)


def test_goal_mappings_hand_computed():
    grid = jnp.zeros((2, 3, 2), jnp.uint8)
    grid = grid.at[0, 0].set(jnp.array([2, 6], jnp.uint8)).at[1, 2].set(jnp.array([3, 1], jnp.uint8))
    counts = goal_mappings.f_counts(grid, jnp.array([1, 1]))
    assert counts.shape == (156,) and int(counts.sum()) == 6
    assert int(counts[2 * 12 + 6]) == 1 and int(counts[3 * 12 + 1]) == 1 and int(counts[0]) == 4
    assert counts.dtype == jnp.int32
    seen = goal_mappings.histogram(grid[:, 1:])  # RND's counts of some cells: (0,1),(0,2),(1,1) empty, (1,2)
    assert seen.dtype == jnp.float32 and seen[0] == 3.0 and seen[3 * 12 + 1] == 1.0 and seen.sum() == 4.0
    full = goal_mappings.f_grid(grid, jnp.array([1, 2]))
    assert full.tolist() == [2, 6, 0, 0, 0, 0, 0, 0, 0, 0, 3, 1, 1, 2]
    assert goal_mappings.goal_dim("f_grid") == 340 and goal_mappings.goal_dim("f_counts") == 156
    with pytest.raises(ValueError, match="allowed values"):
        goal_mappings.get("f_pixels")


@pytest.mark.parametrize("mapping,action", [("f_grid", 1), ("f_grid", 2), ("f_counts", 1), ("f_counts", 2)])
def test_goal_of_s0_is_met_on_step_one(ruleset, mapping, action):
    env = envs_lib.LifetimeEnv.xland("4rooms-small", "self_goal", mapping)
    st = env.reset(ruleset, jax.random.key(0))
    s = st.timestep.state
    # a turn changes neither the grid nor the position (and triggers no rule): counts and grid are preserved
    out = env.step(ruleset, st, jnp.asarray(action), env.goal_of(st))
    assert float(out.timestep.reward) == pytest.approx(R_STEP1)
    assert bool(out.timestep.last()) and float(out.timestep.discount) == 0.0
    # the episode ended: the state is s0 again
    assert np.array_equal(out.timestep.state.grid, s.grid)
    assert int(out.timestep.state.step_num) == 0


def test_f_grid_is_not_met_by_moving(ruleset):
    env = envs_lib.LifetimeEnv.xland("4rooms-small", "self_goal", "f_grid")
    st = env.reset(ruleset, jax.random.key(0))
    goal = env.goal_of(st)
    # turn until facing a free cell, then a forward step changes the agent position -> not the s0 goal
    for _ in range(4):
        probe = env.step(ruleset, st, jnp.asarray(0), goal)
        if not np.array_equal(probe.timestep.state.agent.position, st.timestep.state.agent.position):
            assert float(probe.timestep.reward) == 0.0
            return
        st = st.replace(
            timestep=st.timestep.replace(
                state=st.timestep.state.replace(
                    agent=st.timestep.state.agent.replace(direction=(st.timestep.state.agent.direction + 1) % 4)
                )
            )
        )
    pytest.skip("agent boxed in")


def test_no_goal_episode_is_256_steps_and_restores_s0(ruleset):
    env = envs_lib.LifetimeEnv.xland("4rooms-small", "no_goal")
    st0 = env.reset(ruleset, jax.random.key(3))

    def body(s, a):
        s = env.step(ruleset, s, a)
        return s, (s.timestep.last(), s.timestep.reward)

    actions = jax.random.randint(jax.random.key(4), (512,), 0, 6)
    s, (last, rew) = jax.jit(lambda s, a: jax.lax.scan(body, s, a))(st0, actions)
    assert np.flatnonzero(np.asarray(last)).tolist() == [255, 511]
    assert float(jnp.abs(rew).sum()) == 0.0
    a, b = s.timestep.state, st0.timestep.state
    assert all(
        np.array_equal(x, y)
        for x, y in zip(jax.tree.leaves((a.grid, a.agent, a.step_num)), jax.tree.leaves((b.grid, b.agent, b.step_num)))
    )
    assert np.array_equal(s.timestep.observation, st0.timestep.observation)


def test_extrinsic_reward_formula_and_reset(small_benchmark):
    # random play on 64 rulesets: every reward is exactly 1 - 0.9 t / 256 at a successful episode end,
    # every other episode lasts 256 steps, and every end restores s0
    env = envs_lib.LifetimeEnv.xland("4rooms-small", "extrinsic")
    rulesets = envs_lib.sample_rulesets(small_benchmark, jax.random.key(0), 64)
    states = jax.vmap(env.reset)(rulesets, jax.random.split(jax.random.key(1), 64))

    def body(s, key):
        a = jax.random.randint(key, (64,), 0, 6)
        s = jax.vmap(env.step)(rulesets, s, a, None)
        return s, (s.timestep.reward, s.timestep.last(), s.timestep.state.step_num)

    _, (rew, last, stepnum) = jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.key(2), 512)))(states)
    rew, last = np.asarray(rew), np.asarray(last)
    assert np.all(rew[~last] == 0)
    assert np.all(np.asarray(stepnum)[last] == 0)  # every episode end restores s0 (step 0)
    # episode lengths -> reward formula
    for e in range(64):
        ends = np.flatnonzero(last[:, e])
        starts = np.concatenate([[-1], ends[:-1]])
        for s_, t_ in zip(starts, ends):
            length = t_ - s_
            if rew[t_, e] > 0:
                assert rew[t_, e] == pytest.approx(1 - 0.9 * length / 256, abs=1e-6)
            else:
                assert length == 256


@pytest.mark.parametrize("name", list(benchmarks.MINIGRID_ENVS))
def test_minigrid_envs(name):
    env = envs_lib.LifetimeEnv.minigrid(name)
    st = env.reset(None, jax.random.key(0))
    assert st.timestep.observation.shape == (5, 5, 2)
    assert env.max_steps == {"FourRooms": 100, "LockedRoom": 190, "MemoryS8": 320, "Empty-8x8": 256}.get(
        name, env.max_steps
    )
    assert envs_lib.LifetimeEnv.minigrid(name, horizon="authors").max_steps == 256


def test_bad_env_arguments():
    with pytest.raises(ValueError, match="allowed values"):
        envs_lib.LifetimeEnv.xland("8rooms-huge")
    with pytest.raises(ValueError, match="reward mode"):
        envs_lib.LifetimeEnv.xland("4rooms-small", "dense")
    with pytest.raises(ValueError, match="allowed values"):
        envs_lib.LifetimeEnv.minigrid("Empty-5x5")

"""episodes' bookkeeping against plain loops: each episode's first state, each environment's own first-episode
success (curriculum), two phases concatenated field by field, DIAYN's best skill."""

import jax.numpy as jnp
import numpy as np


def test_fold_episodes_records_each_episodes_first_state_against_a_plain_loop():
    import types

    from ulee_core import episodes as episodes_lib

    rng = np.random.default_rng(1)
    T, B, Ep, H = 40, 3, 4, 3
    done = rng.random((T, B)) < 0.2
    reward = np.where(done, 0.5, 0.0).astype(np.float32)
    grid = rng.integers(0, 9, (T, B, H, H, 2)).astype(np.uint8)
    pos, direction = rng.integers(0, H, (T, B, 2)).astype(np.int32), rng.integers(0, 4, (T, B)).astype(np.int32)
    log = episodes_lib.empty_log(B, Ep, grid_shape=(H, H))
    for lo, hi in ((0, 17), (17, T)):  # two windows, an episode spanning both
        tr = types.SimpleNamespace(
            grid=jnp.asarray(grid[lo:hi]), agent_pos=jnp.asarray(pos[lo:hi]), agent_dir=jnp.asarray(direction[lo:hi])
        )
        log = episodes_lib.fold_episodes(log, jnp.asarray(reward[lo:hi]), jnp.asarray(done[lo:hi]), tr)
    for b in range(B):
        first = [0]  # the first step of each episode: step 0, and the step after each done
        for t in range(T):
            if done[t, b]:
                first.append(t + 1)
        for e, t in enumerate(first[:Ep]):
            if t >= T:
                break
            np.testing.assert_array_equal(np.asarray(log.starts.grid[b, e]), grid[t, b])
            np.testing.assert_array_equal(np.asarray(log.starts.pos[b, e]), pos[t, b])
            assert int(log.starts.direction[b, e]) == direction[t, b]


def test_first_episode_success_counts_each_environments_own_episodes():
    from ulee_core import curriculum

    # both environments end an episode at step 0: env 0 failed it, env 1 succeeded (its first episode)
    done = jnp.array([[True, True], [False, False]])
    success = jnp.array([[False, True], [False, False]])
    np.testing.assert_array_equal(curriculum.first_episode_success(done, success), [False, True])


def test_concat_episodes_puts_the_second_phase_after_the_first_field_by_field():
    from ulee_core import episodes as episodes_lib

    def log(returns, starts):
        r = np.asarray(returns, np.float32)
        grid = np.full((*r.shape, 2, 2, 2), starts, np.uint8)
        return episodes_lib.EpisodeLog(
            returns=r,
            success=r > 0.5,
            lengths=(10 * r).astype(np.int32),
            count=np.full(r.shape[0], r.shape[1]),
            starts=episodes_lib.EpisodeStarts(
                grid=grid, pos=np.full((*r.shape, 2), starts), direction=np.full(r.shape, starts)
            ),
        )

    a, b = log([[0.2, 0.9]], 1), log([[0.7, 0.1, 0.6]], 2)
    both = episodes_lib.concat_episodes(a, b)
    np.testing.assert_allclose(both.returns, [[0.2, 0.9, 0.7, 0.1, 0.6]])
    np.testing.assert_array_equal(both.success, [[False, True, True, False, True]])
    np.testing.assert_array_equal(both.lengths, [[2, 9, 7, 1, 6]])
    assert both.count.tolist() == [5]
    assert both.starts.direction.tolist() == [[1, 1, 2, 2, 2]] and both.starts.grid.shape == (1, 5, 2, 2, 2)
    plain = episodes_lib.concat_episodes(a.replace(starts=None), b.replace(starts=None))
    assert plain.starts is None


def test_best_skill_is_the_highest_mean_return_of_the_skills_tried_against_a_plain_loop():
    from ulee_core import episodes as episodes_lib

    rng = np.random.default_rng(4)
    S, N, E = 5, 40, 7  # 7 episodes over 5 skills: unequal counts, and some skills never tried
    skills = rng.integers(0, S, (N, E))
    returns = np.round(rng.random((N, E)) * 4) / 4 - 0.5  # ties and negative means (a never-tried skill is not 0)
    got = episodes_lib.best_skill(skills, returns, S)
    for n in range(N):
        means = {s: returns[n][skills[n] == s].mean() for s in range(S) if (skills[n] == s).any()}
        best = max(means.values())
        assert got[n] == min(s for s, m in means.items() if m == best), (n, means)

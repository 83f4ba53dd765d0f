"""Inspecting a run (ulee_core.inspection, inspection_views, notebooks/inspect_run.py) on the tiny preset."""

import matplotlib.pyplot as plt
import numpy as np
import pytest

from ulee_core import calibration_results as calibration_results
from ulee_core import evaluate, inspection
from ulee_core import inspection_views as inspection_views
from ulee_core import runs as run_dirs

EPISODES = 3


@pytest.fixture(scope="module")
def random_record():
    return inspection.record_lifetime(evaluate.random_policy(0, "tiny"), "4rooms-trivial", env_index=1, episodes=3)


def test_a_lifetime_record_has_its_episodes_and_one_frame_per_step(random_record, tmp_path):
    rec = random_record
    assert rec.num_episodes == EPISODES and int(rec.done.sum()) == EPISODES and rec.done[-1]
    lengths = np.bincount(rec.episode)
    assert lengths.sum() == rec.num_steps and (lengths <= 16).all()  # tiny episodes end by 16 steps
    # the per-episode returns are the plain sums of each episode's rewards
    plain = [sum(r for r, e in zip(rec.reward, rec.episode) if e == k) for k in range(EPISODES)]
    np.testing.assert_allclose(rec.episode_returns(), plain, rtol=1e-6)
    # fixed s0 (the paper's XLand lifetimes): every episode starts from the lifetime's first state
    for t in rec.first_steps():
        np.testing.assert_array_equal(rec.grid[t], rec.grid[0])
        np.testing.assert_array_equal(rec.pos[t], rec.pos[0])
    # within an episode the agent moves at most one cell per step
    inside = ~np.r_[True, rec.done[:-1]]
    assert (np.abs(np.diff(rec.pos, axis=0)).sum(1)[inside[1:]] <= 1).all()
    frames = inspection_views.frame_images(rec, tile_size=8)
    assert len(frames) == rec.num_steps and len({f.shape for f in frames}) == 1
    path = inspection_views.write_animation(frames, tmp_path / "lifetime.gif", fps=20)
    import imageio.v3 as iio

    assert iio.imread(path, index=None).shape[0] == rec.num_steps  # every step a frame, none merged
    with pytest.raises(ValueError, match="allowed suffixes"):
        inspection_views.write_animation(frames, tmp_path / "lifetime.avi")
    assert not list(tmp_path.glob(".*.tmp"))
    # a shorter animation: evenly spread steps, each episode's ends kept, each frame as in the full one
    steps = inspection_views.frame_steps(rec, max_frames=5)
    assert set(rec.first_steps()) | set(rec.last_steps()) <= set(steps.tolist()) and len(steps) < rec.num_steps
    assert {0, rec.num_steps - 1} <= set(steps.tolist()) and list(steps) == sorted(set(steps.tolist()))
    few = inspection_views.frame_images(rec, tile_size=8, steps=steps)
    assert len(few) == len(steps) and all(np.array_equal(f, frames[t]) for f, t in zip(few, steps))
    np.testing.assert_array_equal(inspection_views.frame_steps(rec, None), np.arange(rec.num_steps))
    np.testing.assert_array_equal(inspection_views.frame_steps(rec, rec.num_steps), np.arange(rec.num_steps))
    with pytest.raises(ValueError, match="max_frames=0"):
        inspection_views.frame_steps(rec, 0)


def test_visitation_counts_match_a_plain_loop(random_record):
    rec = random_record
    counts = inspection.episode_visitation(rec)
    plain = np.zeros_like(counts)
    for (r, c), e in zip(rec.pos, rec.episode):
        plain[e, r, c] += 1
    np.testing.assert_array_equal(counts, plain)
    assert counts.sum() == rec.num_steps
    inspection_views.heatmaps(counts[[0, -1]], rec.grid[0], ["first", "last"])
    # the strip shows each episode's last step: its done step, the step before the next episode's first
    ends = rec.last_steps()
    assert len(ends) == EPISODES and rec.done[ends].all() and list(ends[:-1] + 1) == list(rec.first_steps()[1:])
    fig = inspection_views.episode_strip(rec)
    titles = [ax.get_title() for ax in fig.axes]
    assert len(titles) == EPISODES and all(("goal reached" in t) != ("out of steps" in t) for t in titles)


def test_goal_sentences_read_xminigrid_encodings():
    assert inspection.describe_goal(np.array([4, 11, 3, 3, 2])) == "put blue hexagon next to green ball"
    assert inspection.describe_goal(np.array([1, 7, 5, 0, 0])) == "hold yellow key"
    assert inspection.describe_goal(np.array([3, 5, 1, 0, 0])) == "go next to red pyramid"
    assert inspection.describe_goal(np.array([99, 0, 0])) == "goal [99, 0, 0]"


def test_the_goals_objects_are_found_on_the_grid_and_framed_on_every_heat_map():
    grid = np.zeros((5, 6, 2), np.uint8)
    grid[..., 0] = 1  # floor
    grid[1, 2] = (3, 1)  # red ball
    grid[3, 4] = (11, 3)  # blue hexagon
    grid[4, 0] = (3, 2)  # green ball: same tile, another colour
    grid[0, 5] = (11, 3)  # a second blue hexagon
    np.testing.assert_array_equal(inspection.goal_cells(np.array([3, 3, 1, 0, 0]), grid), [[1, 2]])
    both = inspection.goal_cells(np.array([4, 11, 3, 3, 1]), grid)  # put blue hexagon next to red ball
    np.testing.assert_array_equal(both, [[0, 5], [1, 2], [3, 4]])
    assert inspection.goal_cells(np.array([1, 7, 5, 0, 0]), grid).shape == (0, 2)  # no yellow key here
    assert inspection.goal_cells(np.array([0, 0, 0, 0, 0]), grid).shape == (0, 2)  # no goal
    fig = inspection_views.heatmaps(np.ones((2, 5, 6)), grid, ["a", "b"], marks=both)
    frames = [[(p.get_x(), p.get_y()) for p in ax.patches] for ax in fig.axes[:2]]
    assert frames == [[(5, 0), (2, 1), (4, 3)]] * 2  # (col, row) corners, in each panel
    plt.close(fig)


def test_the_counts_change_of_a_candidate_goal_is_read_off_the_two_grids():
    s0 = np.zeros((4, 4, 2), np.uint8)
    s0[..., 0] = 1  # floor
    s0[0, 0] = (2, 6)  # a grey wall: not an object
    s0[1, 1] = (3, 1)  # red ball
    s0[2, 2] = (3, 1)  # another red ball
    s0[3, 3] = (7, 3)  # blue key
    assert inspection.counts_change(s0, s0) == "none"
    moved = s0.copy()
    moved[3, 3], moved[0, 3] = (1, 0), (7, 3)  # the key put down elsewhere: the counts are s0's
    assert inspection.counts_change(s0, moved) == "none"
    picked = s0.copy()
    picked[1, 1] = picked[2, 2] = (1, 0)  # both balls picked up (floor where they were)
    picked[0, 1] = (12, 2)  # a green star made by a rule
    assert inspection.counts_change(s0, picked) == "-2 red ball, +green star"


def test_the_tile_legend_names_every_kind_of_tile_and_draws_each_as_the_grid_pictures_do():
    fig = inspection_views.tile_legend(tile_size=8)
    names = [ax.get_title() for ax in fig.axes]
    assert names[:3] == ["floor", "wall", "ball"] and "key" in names and len(set(names)) == len(names) == 12
    for ax, (_, tile) in zip(fig.axes, inspection_views.LEGEND_TILES):
        drawn = ax.get_images()[0].get_array()
        np.testing.assert_array_equal(drawn, inspection_views.grid_image(np.array([[tile]], np.uint8), tile_size=8))
    assert len({ax.get_images()[0].get_array().tobytes() for ax in fig.axes}) == 12  # no two tiles look alike
    plt.close(fig)


def test_calibration_bins_match_a_plain_loop():
    rng = np.random.default_rng(0)
    d_hat = np.r_[rng.uniform(0, 1, 200), 0.0, 1.0, 0.3]  # the edges: 0 in the first bin, 1 in the last
    d_tilde = rng.uniform(0, 1, d_hat.size)
    table = inspection.calibration_table(d_hat, d_tilde, bins=5)
    for i, row in table.iterrows():
        lo, hi = i / 5, (i + 1) / 5
        members = [j for j, d in enumerate(d_hat) if lo <= d < hi or (i == 4 and d == 1.0)]
        assert row.goals == len(members)
        assert row.mean_predicted == pytest.approx(np.mean(d_hat[members]))
        assert row.realised == pytest.approx(np.mean(d_tilde[members]))
    assert table.goals.sum() == d_hat.size
    np.testing.assert_allclose(table.lo, [0.0, 0.2, 0.4, 0.6, 0.8])
    np.testing.assert_allclose(table.hi, [0.2, 0.4, 0.6, 0.8, 1.0])
    assert len(inspection.calibration_table(d_hat, d_tilde)) == 10  # ten bins unless told
    one = inspection.calibration_table(d_hat, d_tilde, bins=1)  # a single bin holds every goal
    assert one.goals.tolist() == [d_hat.size] and one.realised[0] == pytest.approx(d_tilde.mean())
    empty = inspection.calibration_table(np.array([0.05]), np.array([1.0]), bins=2)
    assert empty.goals.tolist() == [1, 0] and np.isnan(empty.realised[1])
    with pytest.raises(ValueError, match="bins=0"):
        inspection.calibration_table(d_hat, d_tilde, bins=0)


def test_the_curriculum_and_calibration_of_a_ulee_checkpoint(pretrained):
    run = pretrained.run("ulee")
    ck = inspection.load_checkpoint(run)
    u = ck.config.ulee
    s = inspection.curriculum_sample(ck, num_envs=3, draws=64)
    B, C = s.d_hat.shape
    assert B == 3 and s.grid.shape[:2] == (B, C)
    np.testing.assert_array_equal(s.grid[:, 0], s.s0_grid)  # s0 is always candidate 0 (paper §3.2.1)
    np.testing.assert_array_equal(s.pos[:, 0], s.s0_pos)
    np.testing.assert_allclose(s.picks.sum(1), 1.0, rtol=1e-6)
    inside = (s.d_hat >= u.lower_bound) & (s.d_hat <= u.upper_bound)
    for b in range(B):  # bounded sampling never draws outside [LB, UB] while a candidate lies inside
        assert s.picks[b, s.chosen[b]] > 0
        if inside[b].any():
            assert s.picks[b][~inside[b]].sum() == 0
    inspection_views.curriculum_figure(s, 0)

    cal = inspection.calibration(ck, rounds=2, bins=4)
    n = 2 * ck.config.num_envs
    assert cal.d_hat.shape == cal.d_tilde.shape == (n,) and cal.table.goals.sum() == n
    assert ((cal.d_hat > 0) & (cal.d_hat < 1)).all()  # a sigmoid
    # d_tilde is 1 - (successes / episodes) over at most K episodes: a fraction with denominator <= K
    K = u.success_episodes
    assert all(any(abs(d * m - round(d * m)) < 1e-5 for m in range(1, K + 1)) for d in cal.d_tilde)
    assert cal.mean_abs_error == pytest.approx(np.abs(cal.d_hat - cal.d_tilde).mean())
    zero = inspection.load_checkpoint(run, 0)  # the tiny run keeps its last two checkpoints: a fresh state
    assert zero.step == 0 and int(zero.state.batch) == 0
    fig = inspection_views.calibration_figure({"batch 0": inspection.calibration(zero, rounds=1), "last": cal})
    written = sorted(int(t.get_text()) for t in fig.axes[0].texts)  # each bin's goals beside its point
    both = [inspection.calibration(zero, rounds=1).table, cal.table]
    assert written == sorted(int(g) for t in both for g in t.goals[t.goals > 0])
    with pytest.raises(ValueError, match="sampling='gaussian'"):
        inspection.calibration(ck, sampling="gaussian")


def test_calibrating_a_run_writes_each_checkpoint_once_as_calibration_results(pretrained, tmp_path):
    run = pretrained.run("ulee")
    kept = run_dirs.checkpoint_steps(run)
    said = []
    path = inspection.calibrate_run(run, [kept[-1]], tmp_path, rounds=1, log=said.append)
    df = calibration_results.read(path)
    cfg = run_dirs.load_config(run)
    assert path == tmp_path / calibration_results.file_name(**inspection.calibration_key(cfg))
    assert list(df.batch.unique()) == [kept[-1]] and len(df) == cfg.num_envs  # one goal per environment
    assert set(df.schedule) == {cfg.ulee.predictor_schedule} and set(df.train_steps) == {kept[-1] * cfg.steps_per_batch}
    # the rows are the protocol's own goals: the same key, the same environments, the same d_hat and d_tilde
    cal = inspection.calibration(inspection.load_checkpoint(run, kept[-1]), rounds=1)
    np.testing.assert_allclose(df.d_hat, cal.d_hat, rtol=1e-6)
    np.testing.assert_array_equal(df.d_tilde, cal.d_tilde.astype(np.float64))
    before = path.read_bytes()
    inspection.calibrate_run(run, [kept[-1]], tmp_path, rounds=1, log=said.append)  # measured already: kept
    assert path.read_bytes() == before and "measured already" in said[-1]
    with pytest.raises(ValueError, match="no checkpoint of batch"):
        inspection.calibrate_run(run, [999], tmp_path)
    with pytest.raises(ValueError, match="needs a ULEE run"):
        inspection.calibrate_run(pretrained.run("diayn"), [1], tmp_path)


def test_a_diayn_lifetime_runs_every_skill_and_counts_steps_per_skill(pretrained):
    who = evaluate.from_checkpoint(pretrained.run("diayn"))
    S = who.skills.num_skills
    rec = inspection.record_lifetime(who, episodes=S)
    first = rec.skill[rec.first_steps()]
    assert sorted(first.tolist()) == list(range(S))  # each skill once in the first S episodes
    per_skill = inspection.skill_visitation(rec, S)
    assert per_skill.sum() == rec.num_steps
    for k in range(S):
        assert per_skill[k].sum() == (rec.skill == k).sum()
    with pytest.raises(ValueError, match="the curriculum belongs to ULEE runs"):
        inspection.curriculum_sample(inspection.load_checkpoint(pretrained.run("diayn")))


def test_bad_inspection_arguments_name_the_field():
    who = evaluate.random_policy(0, "tiny")
    with pytest.raises(ValueError, match="benchmark=''"):
        inspection.record_lifetime(who)
    with pytest.raises(ValueError, match="episodes=0"):
        inspection.record_lifetime(who, "4rooms-trivial", episodes=0)


def test_the_inspect_run_notebook_shows_a_ulee_run(pretrained, tmp_path):
    import nbformat
    import papermill as pm

    from ulee_core import pipeline

    built = pipeline.build_notebook("inspect_run", tmp_path)
    out = tmp_path / "out.ipynb"
    params = dict(
        run_dir=str(pretrained.run("ulee")), episodes=2, calibration_rounds=1, curriculum_envs=1, more_lifetimes=1
    )
    pm.execute_notebook(
        built, out, parameters=params, kernel_name=pipeline.KERNEL, cwd=str(tmp_path), progress_bar=False
    )
    nb = nbformat.read(out, as_version=4)
    shown = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "display_data"]
    assert any("image/gif" in o["data"] for o in shown)  # the animation, inline
    assert sum("image/png" in o["data"] for o in shown) >= 5  # 2 strips, heat maps, curriculum, calibration
    tables = [o["data"].get("text/plain", "") for c in nb.cells for o in c.get("outputs", []) if "data" in o]
    assert any("episode_returns" in t and "goal_reached" in t for t in tables)  # the lifetimes' table
    assert (tmp_path / "inspect_lifetime.gif").exists()


def test_the_first_lifetime_with_a_success_is_found_by_the_stated_rule(monkeypatch):
    """record_first_success: the first environment in index order whose recorded lifetime reaches its goal;
    none in range gives environment 0's record and found False (the real tiny random policy reaches no goal
    in its first environments: that case runs for real, the rule itself on stand-in records)."""
    who = evaluate.random_policy(0, "tiny")
    i, rec, found = inspection.record_first_success(who, "4rooms-trivial", EPISODES, search=2)
    assert (i, found) == (0, False) and not rec.reached().any()
    np.testing.assert_array_equal(rec.pos, inspection.record_lifetime(who, "4rooms-trivial", 0, EPISODES).pos)

    class Stub:
        def __init__(self, index, hit):
            self.index, self.hit = index, hit

        def reached(self):
            return np.array([False, self.hit])

    tried = []
    hits = {3, 5}

    def fake(who_, benchmark, env_index, episodes):
        tried.append(env_index)
        return Stub(env_index, env_index in hits)

    monkeypatch.setattr(inspection, "record_lifetime", fake)
    i, rec, found = inspection.record_first_success(who, "4rooms-trivial", EPISODES, search=8)
    assert (i, rec.index, found) == (3, 3, True) and tried == [0, 1, 2, 3]  # in order, stopping at the first
    tried.clear()
    i, rec, found = inspection.record_first_success(who, "4rooms-trivial", EPISODES, search=3)
    assert (i, rec.index, found) == (0, 0, False) and tried == [0, 1, 2]
    with pytest.raises(ValueError, match="search=0"):
        inspection.record_first_success(who, "4rooms-trivial", EPISODES, search=0)

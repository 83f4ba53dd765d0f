"""Evaluation protocols and the results schema against hand-computed values, numpy, plain-Python loops and an
exact Markov-chain computation for a random walk in MiniGrid Empty-8x8."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from ulee_core import cli
from ulee_core import episodes as episodes_lib
from ulee_core import evaluate as evaluate
from ulee_core import results as results
from ulee_core import rollout as rollout
from ulee_core.config import TINY_NET

# ---- aggregations --------------------------------------------------------------------------------------------


def test_reached_curve_hand_made():
    success = np.array([[0, 0, 1, 0], [1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]], bool)
    # reached by episode j: env1 from 1, env0 from 3, env3 from 4, env2 never
    np.testing.assert_allclose(results.reached_curve(success), [0.25, 0.25, 0.5, 0.75])


def test_last_k_against_numpy():
    returns = np.arange(24, dtype=float).reshape(4, 6) / 10  # rows 0.0..0.5, 0.6..1.1, ...
    np.testing.assert_allclose(results.last_k_mean(returns, 2), [0.45, 1.05, 1.65, 2.25])
    np.testing.assert_allclose(results.last_k_mean(returns, 6), returns.mean(1))
    with pytest.raises(ValueError, match="k=7"):
        results.last_k_mean(returns, 7)


def test_fold_episodes_against_python_loop():
    rng = np.random.default_rng(0)
    T, B, Ep = 60, 5, 4
    done = rng.random((T, B)) < 0.15
    reward = np.where(done & (rng.random((T, B)) < 0.5), rng.random((T, B)), 0.0).astype(np.float32)
    log = episodes_lib.empty_log(B, Ep)
    log = episodes_lib.fold_episodes(log, jnp.asarray(reward[:25]), jnp.asarray(done[:25]))  # two windows = one
    log = episodes_lib.fold_episodes(log, jnp.asarray(reward[25:]), jnp.asarray(done[25:]))
    for b in range(B):
        ret, length, succ, ep = np.zeros(Ep), np.zeros(Ep, int), np.zeros(Ep, bool), 0
        for t in range(T):
            if ep >= Ep:
                break
            ret[ep] += reward[t, b]
            length[ep] += 1
            succ[ep] |= reward[t, b] > 0
            ep += int(done[t, b])
        np.testing.assert_allclose(log.returns[b], ret, rtol=1e-6)
        np.testing.assert_array_equal(log.lengths[b], length)
        np.testing.assert_array_equal(log.success[b], succ)
        assert int(log.count[b]) == ep


# ---- DIAYN schedules -------------------------------------------------------------------------------------------


def test_diayn_schedule_each_skill_once_before_any_repeat():
    S = 10
    a = episodes_lib.exploration_skills(jax.random.key(0), 16, S)
    b = episodes_lib.exploration_skills(jax.random.key(1), 16, S)
    assert a.shape == (16, 20)
    for row in a:
        assert sorted(row[:S]) == list(range(S)) and sorted(row[S:]) == list(range(S))
    assert len({tuple(r) for r in a}) > 1  # environments get different orders
    assert not np.array_equal(a, b)  # different keys, different orders
    assert not all(np.array_equal(r[:S], np.repeat(np.arange(5), 2)) for r in a)  # not the authors' fixed order


def test_best_skill_argmax_ties_lowest():
    skills = np.array([[2, 0, 1, 1, 0, 2], [0, 1, 2, 0, 1, 2]])
    returns = np.array([[0.5, 0.2, 0.0, 0.0, 0.2, 0.5], [0.3, 0.3, 0.0, 0.3, 0.3, 0.0]])
    np.testing.assert_array_equal(episodes_lib.best_skill(skills, returns, 3), [2, 0])


def test_collect_follows_skill_schedule():
    from tests.test_agent_core import ProbeEnv
    from ulee_core import networks as networks

    net = TINY_NET.__class__(**{**TINY_NET.__dict__, "encoder": "skill", "num_skills": 3})
    pol = rollout.Policy(net, "episodic")
    env = ProbeEnv()
    B, T = 4, 24
    sched = jnp.asarray([[0, 1, 2, 0, 1, 2, 0, 1]] * B)
    es = jax.vmap(env.reset, (None, 0))(None, jax.random.split(jax.random.key(0), B))
    ag = rollout.init_agent(net, B).replace(skill=sched[:, 0])
    actor = rollout.Actor(pol, networks.init_params(net, jax.random.key(1)))
    _, _, tr = rollout.collect(actor, env, None, es, ag, jax.random.key(2), T, rollout.Extras(skill_schedule=sched))
    done = np.asarray(tr.done)
    before = np.cumsum(done, 0) - done
    np.testing.assert_array_equal(np.asarray(tr.inputs.skill), np.asarray(sched)[0][np.minimum(before, 7)])


# ---- a random policy on MiniGrid Empty-8x8, against the exact Markov chain ------------------------------------------


def empty8x8_random_walk_expectation(max_steps=256):
    """Exact expected return and success probability of one uniform-random episode in Empty-8x8: interior
    cells 1..6, start (1, 1) facing right, goal (6, 6); forward / turn right / turn left each 1/6, the other
    three actions change nothing here. Success at step t pays 1 - 0.9 t / max_steps."""
    dirs = [(-1, 0), (0, 1), (1, 0), (0, -1)]
    p = np.zeros((8, 8, 4))
    p[1, 1, 1] = 1.0
    exp_return, p_success = 0.0, 0.0
    for t in range(1, max_steps + 1):
        q = np.zeros_like(p)
        q += 0.5 * p  # pick up / put down / toggle: no effect in an empty room
        for d in range(4):
            q[:, :, (d + 1) % 4] += p[:, :, d] / 6
            q[:, :, (d - 1) % 4] += p[:, :, d] / 6
        hit = 0.0
        for r, c, d in itertools.product(range(1, 7), range(1, 7), range(4)):
            mass = p[r, c, d] / 6
            nr, nc = r + dirs[d][0], c + dirs[d][1]
            if not (1 <= nr <= 6 and 1 <= nc <= 6):
                nr, nc = r, c  # walls
            if (nr, nc) == (6, 6):
                hit += mass  # success ends the episode: the mass leaves the chain
            else:
                q[nr, nc, d] += mass
        exp_return += hit * (1 - 0.9 * t / max_steps)
        p_success += hit
        p = q
    return exp_return, p_success


def test_random_policy_on_empty_8x8_matches_exact_markov_chain():
    exp_ret, p_succ = empty8x8_random_walk_expectation()
    what = episodes_lib.Lifetimes(evaluate.minigrid_env("Empty-8x8", "default"), None, num_envs=512, episodes=4)
    ep = episodes_lib.run_lifetimes(None, None, what, jax.random.key(0))
    n = ep.returns.size  # 2,048 episodes: the 4-standard-error bounds below are ~0.01 wide
    assert ep.returns.shape == (512, 4)
    se_ret = ep.returns.std() / np.sqrt(n)
    assert abs(ep.returns.mean() - exp_ret) < 4 * se_ret, (ep.returns.mean(), exp_ret)
    assert abs(ep.success.mean() - p_succ) < 4 * np.sqrt(p_succ * (1 - p_succ) / n)
    # per-episode invariants: success <=> positive return = 1 - 0.9 len/256; failures last 256 steps
    s, r, L = ep.success, ep.returns, ep.lengths
    np.testing.assert_allclose(r[s], 1 - 0.9 * L[s] / 256, rtol=1e-5)
    assert np.all(r[~s] == 0) and np.all(L[~s] == 256)


# ---- results schema ----------------------------------------------------------------------------------------------


def _frame(method="ulee"):
    ep = dict(
        returns=np.array([[0.0, 0.5], [1.0, 0.25]]),
        success=np.array([[0, 1], [1, 1]], bool),
        lengths=np.array([[256, 10], [1, 20]]),
    )
    return results.frame(
        ep,
        method=method,
        ablation="adversarial+bounded",
        benchmark="4rooms-small",
        goal_mapping="f_counts",
        seed=3,
        preset="tiny",
        train_steps=1024,
        protocol="adaptation",
        eval_benchmark="4rooms-small",
    )


def test_schema_round_trip(tmp_path):
    df = _frame()
    assert list(df.columns) == list(results.COLUMNS) and len(df) == 4
    path = tmp_path / results.key_of(df)
    assert path.relative_to(tmp_path).parts[:2] == ("tiny", "adaptation")
    results.write(df, path, code_version="abc", config={"x": 1}, wall_seconds=1.5)
    back = results.read(path)
    pd.testing.assert_frame_equal(back, df)
    meta = results.metadata(path)
    assert meta["code_version"] == "abc" and meta["config"] == {"x": 1} and meta["wall_seconds"] == 1.5
    # no temporary file left behind; the folder's digests beside the file
    assert sorted(p.name for p in path.parent.iterdir()) == sorted([path.name, "digests.json"])
    sel = results.load(tmp_path, protocol="adaptation", seed=3)
    assert len(sel) == 4 and results.load(tmp_path, seed=4).empty
    np.testing.assert_allclose(results.episodes_matrix(sel), [[0.0, 0.5], [1.0, 0.25]])
    with pytest.raises(ValueError, match="unknown selection.*allowed values"):
        results.load(tmp_path, colour="red")


def test_schema_violations_name_the_problem(tmp_path):
    df = _frame()
    with pytest.raises(results.SchemaError, match=r"missing column\(s\) \['length'\]"):
        results.validate(df.drop(columns="length"))
    with pytest.raises(results.SchemaError, match="column 'seed' has dtype float64, expected int64"):
        results.validate(df.astype({"seed": float}))
    with pytest.raises(results.SchemaError, match=r"unknown method value\(s\) \['dqn'\]; allowed values"):
        results.validate(df.assign(method="dqn"))
    with pytest.raises(results.SchemaError, match="unknown column"):
        results.validate(df.assign(extra=1))
    # a bad file on disk fails on read, naming the file and the column
    bad = tmp_path / "adaptation" / "bad.parquet"
    bad.parent.mkdir()
    df.drop(columns="success").to_parquet(bad)
    with pytest.raises(results.SchemaError, match=r"bad.parquet: missing column\(s\) \['success'\]"):
        results.read(bad)
    with pytest.raises(results.SchemaError):
        results.write(
            df.assign(protocol="zero-shot"), tmp_path / "x.parquet", code_version="a", config={}, wall_seconds=0
        )
    assert not (tmp_path / "x.parquet").exists()


def test_cli_minigrid_random_prints_one_line_per_env(tmp_path, capsys):
    out = tmp_path / "r.parquet"
    evaluate.main(
        [
            "minigrid",
            "--policy",
            "random",
            "--runs",
            "4",  # the tiny plan's MiniGrid size (plans.PLANS["tiny"]): the notebook test's programs
            "--episodes",
            "3",
            "--seed",
            "0",
            "--minigrid-envs",
            "Empty-8x8",
            "DoorKey-5x5",
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    text = capsys.readouterr().out
    assert "Empty-8x8" in text and "DoorKey-5x5" in text and "episodes/s" in text
    df = results.read(out)
    assert set(df.eval_benchmark) == {"Empty-8x8", "DoorKey-5x5"} and len(df) == 2 * 4 * 3
    assert (df.method == "random").all()
    with pytest.raises(cli.UserError, match="--runs"):  # one error line through cli.run, not a usage block
        evaluate.main(["minigrid", "--policy", "random", "--runs", "0", "--out", str(out)])


def test_eval_environments_paired_across_methods_independent_across_seeds(small_benchmark):
    at = lambda seed: evaluate.evaluation_environments("adaptation", "4rooms-small", seed, 16, num_rulesets=4000)
    first = at(0)
    a, b, c = first.rulesets, at(0).rulesets, at(1).rulesets
    assert first.reset_keys is None  # fresh environments: s0 comes from the evaluation key
    np.testing.assert_array_equal(a.goal, b.goal)
    assert not np.array_equal(a.goal, c.goal)


def test_episode_runner_compiles_once_per_configuration(small_benchmark):
    """The runner's compiled functions are keyed by the environment's configuration, not by a fresh object per
    call: repeated evaluations of one run (ULEE's probe, one evaluation per checkpoint) reuse one compile."""
    from ulee_core import config as config
    from ulee_core import envs as envs_lib
    from ulee_core import learner as learner_lib

    cfg = config.preset("ulee", "tiny")
    assert learner_lib.env_of(cfg, "self_goal") is learner_lib.env_of(config.preset("ulee", "tiny"), "self_goal")
    batch = envs_lib.EnvBatch(
        rulesets=envs_lib.sample_rulesets(small_benchmark, jax.random.key(0), 3),
        reset_keys=jax.random.split(jax.random.key(1), 3),
    )
    goals = jnp.zeros((3, 156), jnp.int32)

    def evaluate_once(cfg, key):  # a frozen random policy under given goals, from each environment's s0
        env = learner_lib.env_of(cfg, "self_goal")
        what = episodes_lib.Lifetimes(env, batch.rulesets, 3, 2, reset_keys=batch.reset_keys, goals=goals)
        return episodes_lib.run_lifetimes(None, None, what, key)

    evaluate_once(cfg, jax.random.key(2))
    size = episodes_lib.compiled_programs()
    for k in range(3):
        evaluate_once(config.preset("ulee", "tiny"), jax.random.key(3 + k))
    assert episodes_lib.compiled_programs() == size


def test_the_minigrid_episodes_evaluate_runs_start_as_minigrid_s0_says(monkeypatch):
    """The s0 mode is checked on the episodes' starting states in the environments evaluate ran, not on the
    metadata it writes (a run that ignored minigrid_s0 on its way to the episodes kept the metadata right)."""
    seen = {}
    real = evaluate.run_episodes

    def spy(who, where, *args, **kw):
        seen["env"] = where.env
        return real(who, where, *args, **kw)

    monkeypatch.setattr(evaluate, "run_episodes", spy)
    who = evaluate.random_policy(0, "tiny")

    def episode_starts(env, key):  # s0 of episode 1, and the state the env swapped in when episode 1 ended
        start = env.reset(None, key)

        state = lambda ts: np.concatenate([np.ravel(ts.state.grid), np.ravel(ts.state.agent.position)])

        def body(st, k):
            new = env.step(None, st, jax.random.randint(k, (), 0, 6))
            return new, (new.timestep.last(), new.timestep.state.grid, new.timestep.state.agent.position)

        _, (done, grids, pos) = jax.lax.scan(body, start, jax.random.split(key, env.max_steps + 1))
        assert np.asarray(done).any()  # the random policy's first episode ended (250 steps at most)
        i = int(np.argmax(done))
        return state(start.timestep), np.concatenate([np.ravel(grids[i]), np.ravel(pos[i])])

    starts = {}
    for mode in ("per_episode", "fixed"):
        df = evaluate.evaluate("minigrid", who, runs=2, episodes=2, progress=False, minigrid_envs=["DoorKey-5x5"],
                        minigrid_s0=mode, log=lambda *_: None)  # fmt: skip
        assert df.attrs["s0"] == mode
        starts[mode] = episode_starts(seen["env"], jax.random.key(3))
    first, second = starts["per_episode"]
    assert not np.array_equal(first, second)  # a fresh s0 every episode (xminigrid's default)
    np.testing.assert_array_equal(*starts["fixed"])  # one s0 for the whole lifetime
    np.testing.assert_array_equal(starts["fixed"][0], first)  # the same first s0 from the same key


def test_reordering_the_protocols_or_adding_one_in_front_keeps_every_protocols_environments(monkeypatch):
    """eval_key salts with each protocol's fixed salt, not its row's position: a toy protocol inserted first and
    the rows reversed leave every committed protocol's keys (and so its environments) as they were."""
    import jax

    from ulee_core import protocols

    def keys():
        return {
            (p, seed, st): np.asarray(jax.random.key_data(evaluate.eval_key(seed, p, st)))
            for p in ("exploration", "adaptation", "pretrain", "finetune", "meta_finetune", "minigrid")
            for seed in (0, 3)
            for st in (0, 2_621_440)
        }

    before = keys()
    assert [protocols.PROTOCOLS[p].salt for p in protocols.PROTOCOLS] == list(range(6))  # the committed salts
    toy = protocols.ProtocolSpec(5, 64, 2, "mu_eval", salt=99)
    moved = {"toy": toy, **dict(reversed(list(protocols.PROTOCOLS.items())))}
    monkeypatch.setattr(protocols, "PROTOCOLS", moved)
    after = keys()
    assert before.keys() == after.keys() and all(np.array_equal(before[k], after[k]) for k in before)
    assert not np.array_equal(
        np.asarray(jax.random.key_data(evaluate.eval_key(0, "toy"))), before[("exploration", 0, 0)]
    )  # the toy's own environments
    with pytest.raises(ValueError, match="salt 0 is 'exploration'"):
        twice = protocols.PROTOCOLS["exploration"]
        protocols.check_salts({"exploration": twice, "copy": twice})


def test_a_toy_protocol_added_as_one_row_is_planned_evaluated_validated_and_listed(monkeypatch, tmp_path):
    """One ProtocolSpec row, nothing else: the tiny plan evaluates it on every final checkpoint and on the random
    policy at its tiny size, --list counts its episodes, and evaluate runs it into a valid, saved results file."""
    from ulee_core import estimates, plans, protocols

    before = plans.tasks_for(plans.PLANS["tiny"])
    toy = protocols.ProtocolSpec(5, 64, 2, "mu_eval", salt=99, sizes={"tiny": (4, 3)})
    monkeypatch.setitem(protocols.PROTOCOLS, "toy", toy)
    plan = plans.PLANS["tiny"]
    tasks = plans.tasks_for(plan)
    evals = [t for t in tasks if t.notebook == "evaluate" and "lead" not in t.name]
    assert len(evals) == 5  # four pre-training runs' final checkpoints and the random policy
    assert all(t.params["protocols"][-1] == "toy" and t.params["sizes"]["toy"] == [4, 3] for t in evals)
    assert all(any(o.protocol == "toy" for o in t.outputs) for t in evals)
    random_task = next(t for t in evals if t.params["checkpoint"] == "random")
    assert next(o for o in random_task.outputs if o.protocol == "toy").key.benchmark == "4rooms-small"
    # listed: the random policy's evaluation grows by the toy's 4 x 3 episodes of the tiny 16-step horizon
    old = next(t for t in before if t.name == random_task.name)
    rate = estimates.RATES["tiny"]["eval:random"]
    grown = estimates.estimate_hours(random_task, plan) - estimates.estimate_hours(old, plan)
    assert grown == pytest.approx(4 * 3 * 16 / rate / 3600)
    assert random_task.name in "\n".join(estimates.listing(plan, tasks))
    # evaluated, validated and saved under its own name
    who = evaluate.random_policy(0, "tiny")
    sized = evaluate.EvalOptions("4rooms-small", *toy.size("tiny"), progress=False)
    df = evaluate.evaluate("toy", who, sized, log=lambda *_: None)
    assert df.shape[0] == 4 * 3 and set(df.protocol) == {"toy"}
    results.validate(df)
    path = evaluate.save(df, tmp_path, who, "toy", 0.0)
    back = results.read(path)
    assert path.parent.name == "toy" and len(back) == 4 * 3 and set(back.protocol) == {"toy"}  # its own folder


def test_evaluate_and_save_writes_where_results_path_says_and_keeps_an_existing_file(tmp_path):
    who = evaluate.random_policy(0, "tiny")
    kw = dict(benchmark="4rooms-small", runs=4, episodes=3, progress=False)
    path = evaluate.evaluate_and_save("exploration", who, tmp_path, dict(note="first"), log=lambda *_: None, **kw)
    assert path == evaluate.results_path(tmp_path, who, "exploration", "4rooms-small") and path.exists()
    assert len(results.read(path)) == 4 * 3
    before, said = path.read_bytes(), []
    assert evaluate.evaluate_and_save("exploration", who, tmp_path, dict(note="second"), log=said.append, **kw) is None
    assert path.read_bytes() == before and said == [f"{path} exists; not evaluated again"]


def test_eval_options_refuse_bad_fields_by_name_and_overrides_replace_only_what_they_name():
    """One record for every way an evaluation is sized: a bad value names its field and the allowed values, an
    unknown field name is refused with the allowed ones, and `evaluate(..., runs=4)` replaces that field only."""
    for field, bad in [("runs", 0), ("episodes", 4.7), ("env_chunk", True), ("devices", -1), ("num_rulesets", "9")]:
        with pytest.raises(ValueError, match=rf"EvalOptions\.{field}=.*integer >= 1"):
            evaluate.EvalOptions(**{field: bad})
    with pytest.raises(ValueError, match=r"EvalOptions\.benchmark='4rooms-smal'; allowed values: \[.*'4rooms-small'"):
        evaluate.EvalOptions(benchmark="4rooms-smal")
    with pytest.raises(ValueError, match=r"EvalOptions\.minigrid_s0='fresh'; allowed values"):
        evaluate.EvalOptions(minigrid_s0="fresh")
    with pytest.raises(ValueError, match=r"EvalOptions\.minigrid_horizon='long'; allowed values"):
        evaluate.EvalOptions(minigrid_horizon="long")
    with pytest.raises(TypeError, match=r"unknown evaluation option\(s\) \['run'\]; allowed: \['benchmark', 'runs'"):
        evaluate.EvalOptions.of(run=4)
    base = evaluate.EvalOptions(benchmark="4rooms-small", runs=3, minigrid_envs=["Empty-8x8"])
    assert base.minigrid_envs == ("Empty-8x8",)  # a command line's list, kept as a tuple (hashable, frozen)
    got = evaluate.EvalOptions.of(base, episodes=2)
    assert (got.benchmark, got.runs, got.episodes, got.minigrid_envs) == ("4rooms-small", 3, 2, ("Empty-8x8",))
    assert evaluate.EvalOptions.of() == evaluate.EvalOptions() and evaluate.EvalOptions.of(base) is base
    with pytest.raises(ValueError, match=r"EvalOptions\.runs=0"):  # an override is checked like a field
        evaluate.EvalOptions.of(base, runs=0)

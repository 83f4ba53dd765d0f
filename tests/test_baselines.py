"""Baselines and fine-tuning: DIAYN, RND, the fixed-task set and initialisation from a ULEE checkpoint."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from ulee_core import config as config
from ulee_core import driver, ppo, registry
from ulee_core import episodes as episodes_lib
from ulee_core import evaluate as evaluate
from ulee_core import learner as learner_lib
from ulee_core import runs as run_dirs
from ulee_core.methods import diayn, rnd

TINY = dict(total_steps=4 * 64 * 2)


@pytest.fixture(scope="module")
def runs(pretrained):
    """The session's tiny ULEE and DIAYN pre-training runs (conftest), and a run directory of a
    non-pre-training method beside them (only its config is read)."""
    pretrained.run("ulee"), pretrained.run("diayn")
    d = pretrained.root
    (d / "rl2-config-only").mkdir(exist_ok=True)
    (d / "rl2-config-only" / "config.json").write_text(json.dumps(config.preset("rl2", "tiny").to_dict()))
    return d


def test_skill_bias_is_constant_and_distinct_per_skill(runs):
    cfg = run_dirs.load_config(runs / "diayn")
    train_b, eval_b = run_dirs.load_splits(cfg)
    start = driver.initial_state(cfg, train_b, eval_b).policy
    trained = run_dirs.load_state(runs / "diayn").state.policy
    b0, b1 = np.asarray(start.constants["skill_bias"]), np.asarray(trained.constants["skill_bias"])
    np.testing.assert_array_equal(b0, b1)  # never trained
    assert b0.shape == (10, 6) and len({tuple(r) for r in b0.round(6)}) == 10
    assert np.abs(b0).max() > 1.0  # scaled by 8
    # the actor's own weights did change
    assert not np.array_equal(
        np.asarray(start.params["actor_out"]["kernel"]), np.asarray(trained.params["actor_out"]["kernel"])
    )


def test_discriminator_reward_is_log_q_plus_log_z():
    probs = np.array([[0.5, 0.25, 0.25], [0.1, 0.1, 0.8], [1 / 3, 1 / 3, 1 / 3]])
    skill = np.array([0, 2, 1])
    r = diayn.skill_reward(jnp.log(jnp.asarray(probs)), jnp.asarray(skill), scale=1.0)
    np.testing.assert_allclose(r, np.log(probs[np.arange(3), skill]) + np.log(3), rtol=1e-5)
    assert abs(float(r[2])) < 1e-6  # a uniform discriminator pays nothing
    # the authors divide the reward by 256 at every preset (the training batch passes cfg.diayn.reward_scale)
    assert {config.preset("diayn", p).diayn.reward_scale for p in ("tiny", "cpu", "paper")} == {1 / 256}
    np.testing.assert_allclose(
        diayn.skill_reward(jnp.log(jnp.asarray(probs)), jnp.asarray(skill), 1 / 256), np.asarray(r) / 256, rtol=1e-5
    )


def test_rnd_normaliser_matches_numpy_running_variance():
    rng = np.random.default_rng(0)
    B, gamma = 3, 0.99
    carry = rnd.RNDCarry(
        predictor=None,
        target_params=None,
        returns=jnp.zeros(B),
        rms=rnd.init_rms(),
        key=jax.random.key_data(jax.random.key(0)),
    )
    ret, seen = np.zeros(B), []
    for _ in range(4):
        bonus = rng.random((16, B)).astype(np.float32)
        carry, normed = rnd.normalise(carry, jnp.asarray(bonus), gamma)
        for t in range(16):  # plain running discounted returns, never reset
            ret = bonus[t] + gamma * ret
            seen.append(ret.copy())
        var = np.var(np.concatenate(seen))
        np.testing.assert_allclose(float(carry.rms.var), var, rtol=1e-3)
        np.testing.assert_allclose(normed, bonus / np.sqrt(var + 1e-8), rtol=1e-3)
    np.testing.assert_allclose(carry.returns, ret, rtol=1e-5)


def test_rnd_bonus_falls_where_the_predictor_trained():
    cfg = config.preset("rnd", "tiny")
    carry = rnd.init_rnd(cfg, jax.random.key(0), 4)
    obs = jnp.asarray(np.random.default_rng(0).integers(0, 10, (64, 5, 5, 2)), jnp.uint8)
    before = rnd.novelty(cfg, carry.predictor.params, carry.target_params, obs).mean()
    step = jax.jit(lambda c: rnd.train_predictor(cfg, c, obs))
    for _ in range(20):  # 40 Adam steps at lr 1e-4
        carry = step(carry)
    after = rnd.novelty(cfg, carry.predictor.params, carry.target_params, obs).mean()
    assert float(after) < 0.75 * float(before)


def test_fixed_task_set_shared_by_methods_and_from_mu_eval(small_benchmark):
    cfgs = [config.preset(m, "tiny", **TINY) for m in ("ppo", "rnd")]
    train_b, eval_b = run_dirs.load_splits(cfgs[0])
    states = [driver.initial_state(c, train_b, eval_b) for c in cfgs]
    fixed = evaluate.evaluation_environments("finetune", cfgs[0].benchmark, 0, 4, num_rulesets=4000, episode_steps=16)
    eval_rs, eval_keys = fixed.rulesets, fixed.reset_keys
    for st in states:
        np.testing.assert_array_equal(st.carry.rulesets.init_tiles, eval_rs.init_tiles)
        np.testing.assert_array_equal(
            st.carry.env.initial.state.grid,
            jax.vmap(learner_lib.env_of(cfgs[0]).reset)(eval_rs, eval_keys).initial.state.grid,
        )
    eval_rows = {bytes(r) for r in np.asarray(eval_b.init_tiles).reshape(eval_b.num_rulesets(), -1)}
    train_rows = {bytes(r) for r in np.asarray(train_b.init_tiles).reshape(train_b.num_rulesets(), -1)}
    tiles = np.asarray(eval_rs.init_tiles).reshape(4, -1)
    assert all(bytes(r) in eval_rows for r in tiles)
    assert not any(bytes(r) in train_rows - eval_rows for r in tiles)
    other = learner_lib.fixed_task_set(eval_b, 1, 4).rulesets
    assert not np.array_equal(np.asarray(other.init_tiles), np.asarray(eval_rs.init_tiles))


def test_ulee_checkpoint_initialises_rl2_and_evaluates_identically(runs):
    cfg = config.preset("rl2", "tiny", init_from=str(runs / "ulee"), **TINY)
    train_b, eval_b = run_dirs.load_splits(cfg)
    st = driver.initial_state(cfg, train_b, eval_b)
    ulee_policy = run_dirs.load_state(runs / "ulee").state.policy
    for a, b in zip(jax.tree.leaves(st.policy.params), jax.tree.leaves(ulee_policy.params)):
        np.testing.assert_array_equal(a, b)
    assert int(st.policy.step) == 0  # a fresh optimiser
    # the first evaluation of the meta fine-tuning run equals the checkpoint's own
    ulee_who = evaluate.from_checkpoint(runs / "ulee")
    rl2_who = evaluate.Evaluated(
        learner_lib.policy_of(cfg), st.policy.variables, dict(ulee_who.ident), episode_steps=16, num_rulesets=4000
    )
    kw = dict(runs=4, episodes=3, progress=False, log=lambda *_: None)
    a = evaluate.evaluate("meta_finetune", ulee_who, **kw)
    b = evaluate.evaluate("meta_finetune", rl2_who, **kw)
    np.testing.assert_array_equal(a["return"], b["return"])
    # a wrong source method or network is refused with the reason
    with pytest.raises(ValueError, match="holds a 'diayn' run"):
        driver.initial_state(config.preset("rl2", "tiny", init_from=str(runs / "diayn"), **TINY), train_b, eval_b)
    with pytest.raises(ValueError, match="init_from is required"):
        config.preset("finetune_meta", "tiny")


def test_finetune_runs_and_diayn_best_skill(runs, pretrained):
    fd = pretrained.run("finetune_diayn")  # from runs / "diayn"; shared with test_multidevice's 1-process reference
    assert run_dirs.load_config(fd).init_from == str(runs / "diayn")
    assert len(pd.read_parquet(fd / "metrics.parquet")) == 2
    who = evaluate.from_checkpoint(fd)
    assert who.ident["method"] == "diayn" and who.skills.per_task.shape == (4,)
    # the fine-tuned skill is the argmax of the selection episodes (recomputed here from the same rollouts)
    cfg = run_dirs.load_config(fd)
    train_b, eval_b = run_dirs.load_splits(cfg)
    k_aux = jax.random.split(jax.random.key(cfg.seed), 4)[1]
    carry = learner_lib.fixed_tasks(cfg, eval_b)
    src = ppo.create_train_state(learner_lib.policy_of(cfg), run_dirs.pretrained_variables(cfg), cfg.ppo)
    S, k = 10, cfg.diayn.skill_episodes
    sched = np.repeat(np.arange(S), k)[None].repeat(4, 0)
    what = episodes_lib.Lifetimes(learner_lib.env_of(cfg), carry.rulesets, 4, S * k, skills=sched, initial=carry.env)
    ep = episodes_lib.run_lifetimes(learner_lib.policy_of(cfg), src.variables, what, k_aux)
    per_skill = ep.returns.reshape(4, S, k).mean(-1)
    expect = np.array([int(np.flatnonzero(row == row.max())[0]) for row in per_skill])
    np.testing.assert_array_equal(who.skills.per_task, expect)
    fm = pretrained.run("finetune_meta")
    assert len(pd.read_parquet(fm / "metrics.parquet")) == 2 and evaluate.from_checkpoint(fm).ident["method"] == "ulee"


@pytest.mark.parametrize("method", ["rnd", "diayn"])
def test_baselines_run_at_tiny_with_f_grid(method, tmp_path):
    m = driver.train(
        config.preset(method, "tiny", goal_mapping="f_grid", **TINY),
        tmp_path / method,
        progress=False,
        log=lambda *_: None,
    )
    assert len(m) == 2 and np.isfinite(m["ppo/loss"]).all()


def test_pretraining_curve_is_evaluated_for_every_pretraining_method(runs, tmp_path):
    """Fig. 3c: DIAYN as well as ULEE, one results file per kept checkpoint, each point on its own environments."""
    from ulee_core import plans
    from ulee_core import results as results

    pre = {t.params["method"] for t in plans.tasks_for(plans.PLANS["paper"]) if t.notebook == "pretrain"}
    assert pre == {"ulee", "diayn"} and pre <= set(registry.pretraining_methods())
    for method in ("ulee", "diayn"):
        paths = evaluate.pretraining_curve(runs / method, tmp_path, runs=4, episodes=25, log=lambda *_: None)
        assert len(paths) == len(run_dirs.checkpoint_steps(runs / method)) >= 2
        df = results.load(tmp_path, protocol="pretrain", method=method)
        assert sorted(df.train_steps.unique()) == [b * 4 * 64 for b in run_dirs.checkpoint_steps(runs / method)]
        assert (df.groupby("train_steps").env_index.nunique() == 4).all() and df.episode.max() == 25
    with pytest.raises(ValueError, match="pre-training curve is for methods"):
        evaluate.pretraining_curve(runs / "rl2-config-only", tmp_path)


def test_finetuning_refuses_a_pretraining_run_with_another_split(runs):
    cfg = config.preset("finetune_meta", "tiny", init_from=str(runs / "ulee"), split_seed=7, **TINY)
    with pytest.raises(ValueError, match="split seed 100.*split seed 7"):
        run_dirs.pretrained_variables(cfg)
    same = config.preset("finetune_meta", "tiny", init_from=str(runs / "ulee"), split_seed=100, **TINY)
    assert run_dirs.pretrained_variables(same)["params"]  # the default split (seed + 100) is the same split


# ---- the shared ULEE run itself (its ablations: tests/test_ulee.py) ----------------------------------------------


def test_default_ulee_batch_through_the_driver(runs, check_tiny_ulee_run):
    cfg = config.preset("ulee", "tiny", **TINY)
    # the driver returns the finished run's stored metrics after checking that its config is this one
    check_tiny_ulee_run(cfg, runs / "ulee", driver.train(cfg, runs / "ulee", progress=False, log=lambda *_: None))


def test_ulee_resumes_from_checkpoint(runs, tmp_path):
    import shutil

    cfg = config.preset("ulee", "tiny", **TINY)
    ma = driver.train(cfg, runs / "ulee", progress=False, log=lambda *_: None)  # the uninterrupted run
    # a copy of that run crashed after batch 1: no last checkpoint, no done marker
    b = tmp_path / "b"
    shutil.copytree(runs / "ulee", b)
    shutil.rmtree(b / "checkpoints" / "2")
    (b / "done.json").unlink()
    mb = driver.train(cfg, b, progress=False, log=lambda *_: None)
    cols = list(driver.learning_metrics(ma).columns)
    pd.testing.assert_frame_equal(ma[cols], mb[cols])


def test_finetuning_starts_from_the_chosen_checkpoint_and_records_it(runs, pretrained):
    """init_step picks init_from's checkpoint (-1: the latest); the run's init.json records which one, and its
    evaluations carry it as init_steps (the key that keeps a 32- and a 96-batch start apart)."""
    kept = run_dirs.checkpoint_steps(runs / "ulee")
    assert len(kept) >= 2
    older = config.preset("finetune_meta", "tiny", init_from=str(runs / "ulee"), init_step=kept[0], **TINY)
    st = driver.initial_state(older, *run_dirs.load_splits(older))
    want = run_dirs.load_state(runs / "ulee", step=kept[0]).state.policy.params
    latest = run_dirs.load_state(runs / "ulee").state.policy.params
    for a, b in zip(jax.tree.leaves(st.policy.params), jax.tree.leaves(want)):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(latest)))
    fm = pretrained.run("finetune_meta")  # init_step -1: the latest checkpoint, recorded as such
    spb = run_dirs.load_config(runs / "ulee").steps_per_batch
    assert json.loads((fm / run_dirs.INIT_FILE).read_text()) == dict(
        init_from=str(runs / "ulee"), step=kept[-1], train_steps=kept[-1] * spb
    )
    assert evaluate.from_checkpoint(fm).ident["init_steps"] == kept[-1] * spb
    assert evaluate.from_checkpoint(runs / "ulee").ident["init_steps"] == 0  # trained from scratch
    (fm_legacy := pretrained.root / "legacy-finetune").mkdir(exist_ok=True)
    (fm_legacy / "config.json").write_text((fm / "config.json").read_text())
    assert run_dirs.init_steps(fm_legacy) == -1  # a run from before init.json: not recorded
    with pytest.raises(ValueError, match="init_step=3: a checkpoint batch"):
        config.preset("rl2", "tiny", init_step=3)
    with pytest.raises(ValueError, match="no checkpoint for batch 7"):
        run_dirs.pretrained_variables(config.preset("finetune_meta", "tiny", init_from=str(runs / "ulee"), init_step=7))


def test_rnd_on_f_grid_uses_the_appendix_settings():
    """Appendix "RND target and predictor": 256-d output and lr 1e-4 with f_counts, 64-d and 1e-5 with f_grid
    (an explicit setting wins)."""
    for preset in ("tiny", "cpu", "paper"):
        counts, grid = config.preset("rnd", preset), config.preset("rnd", preset, goal_mapping="f_grid")
        assert (counts.rnd.output_dim, counts.rnd.predictor_lr) == (256, 1e-4)
        assert (grid.rnd.output_dim, grid.rnd.predictor_lr) == (64, 1e-5)
    mine = config.preset("rnd", "paper", goal_mapping="f_grid", **{"rnd.output_dim": 32})
    assert (mine.rnd.output_dim, mine.rnd.predictor_lr) == (32, 1e-5)
    assert config.preset("diayn", "paper", goal_mapping="f_grid").rnd == config.RNDConfig()  # only RND's own runs


def test_a_ulee_run_draws_its_goal_difficulty_as_tensorboard_histograms(runs):
    """Step 21 §3: each batch's realised difficulty of its goals (one per environment) and d_hat of every
    candidate are histograms in the run's event files (registry's ULEE record), at the batch's training steps;
    their means are metrics.parquet's difficulty_mean and candidate_difficulty_mean of the same batch."""
    from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
    from tensorboard.compat.proto import event_pb2

    cfg = config.preset("ulee", "tiny", **TINY)
    driver.train(cfg, runs / "ulee", progress=False, log=lambda *_: None)
    metrics = pd.read_parquet(runs / "ulee" / "metrics.parquet")
    hist: dict = {}
    for f in sorted((runs / "ulee" / "tensorboard").glob("events.*")):
        for raw in RawEventFileLoader(str(f)).Load():  # as written (the plain loader turns histograms to tensors)
            event = event_pb2.Event.FromString(raw)
            for v in event.summary.value:
                if v.HasField("histo"):
                    hist.setdefault(v.tag, {})[event.step] = v.histo
    assert set(hist) == {"curriculum/goal_difficulty", "curriculum/candidate_predicted_difficulty"}
    for tag, mean, one_each in (
        ("curriculum/goal_difficulty", "curriculum/difficulty_mean", 1),
        ("curriculum/candidate_predicted_difficulty", "curriculum/candidate_difficulty_mean", None),
    ):
        assert sorted(hist[tag]) == metrics.train_steps.tolist()  # every batch, once
        for step, want in zip(metrics.train_steps, metrics[mean]):
            h = hist[tag][step]
            # one goal per environment; several candidates per environment
            assert h.num == cfg.num_envs if one_each else (h.num % cfg.num_envs == 0 and h.num > cfg.num_envs)
            assert h.sum / h.num == pytest.approx(want, abs=1e-5) and 0 <= h.min <= h.max <= 1
            assert list(h.bucket_limit)[-1] <= 1.0 + 1e-9 and sum(h.bucket) == h.num

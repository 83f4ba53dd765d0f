"""The driver: resume after SIGKILL gives the uninterrupted result; finished runs say so; errors are clear."""

import os
import signal
import subprocess
import sys

import jax
import numpy as np
import pandas as pd
import pytest

from ulee_core import config as config
from ulee_core import driver
from ulee_core import runs as run_dirs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# the CLI's run, in a process of its own that SIGKILLs itself after its first chunk is on disk
KILLED_RUN = """
import os, signal, sys
from ulee_core import config, driver
cfg = config.preset("rl2", "tiny", seed=3)
driver.train(cfg, sys.argv[1], progress=False, after_chunk=lambda done: os.kill(os.getpid(), signal.SIGKILL))
"""


def _killed_run(out):
    return subprocess.run([sys.executable, "-c", KILLED_RUN, str(out)], cwd=ROOT, capture_output=True, text=True)


@pytest.mark.slow
def test_sigkill_then_resume_equals_uninterrupted(tmp_path):
    a, b = tmp_path / "uninterrupted", tmp_path / "killed"
    # the reference run in this process (the CLI's own config: same programs, same results); the killed run is
    # a real process, killed by SIGKILL after its first chunk; the resume, here, has only what it left on disk
    cfg = config.preset("rl2", "tiny", seed=3)
    driver.train(cfg, a, progress=False, log=lambda *_: None)
    r = _killed_run(b)
    assert r.returncode == -signal.SIGKILL
    assert not (b / "done.json").exists() and len(pd.read_parquet(b / "metrics.parquet")) == 1
    resumed = []
    driver.train(cfg, b, progress=False, log=resumed.append)
    assert any("resum" in line for line in resumed), resumed
    ma, mb = (driver.learning_metrics(pd.read_parquet(p / "metrics.parquet")) for p in (a, b))
    pd.testing.assert_frame_equal(ma, mb)
    sa, sb = run_dirs.load_state(a).state.policy, run_dirs.load_state(b).state.policy
    for x, y in zip(jax.tree.leaves(sa.params), jax.tree.leaves(sb.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    said = []
    driver.train(config.preset("rl2", "tiny", seed=3), b, progress=False, log=said.append)
    assert "already finished" in said[0]


def test_config_errors_name_the_field(tmp_path):
    with pytest.raises(ValueError, match="unknown field 'lr'.*allowed values"):
        config.preset("rl2", "tiny", lr=1e-3)
    with pytest.raises(ValueError, match="unknown preset"):
        config.preset("rl2", "huge")
    with pytest.raises(ValueError, match="TrainConfig.method.*allowed values"):
        config.TrainConfig(method="dqn")
    with pytest.raises(ValueError, match="lifetime"):
        config.preset("rl2", "tiny", lifetime=50)
    assert config.preset("rl2", "tiny", **{"ppo.lr": "1e-3"}).ppo.lr == 1e-3


def test_paper_preset_values():
    cfg = config.preset("rl2", "paper")
    assert (cfg.num_envs, cfg.lifetime, cfg.steps_per_update, cfg.updates_per_batch) == (2048, 5120, 256, 20)
    assert cfg.num_batches == 477 and cfg.ppo.num_minibatches == 16 and cfg.ppo.ent_coef == 0.005
    assert cfg.network.memory_len == 128 and cfg.ppo.chunk_len == 64


def test_a_finished_run_continued_to_a_larger_budget_equals_one_trained_to_it(tmp_path):
    full, extended = tmp_path / "three", tmp_path / "two_then_three"
    cfg = config.preset("rl2", "tiny", seed=3)  # 3 batches
    driver.train(cfg, full, progress=False, log=lambda *_: None)
    driver.train(config.preset("rl2", "tiny", seed=3, total_steps=4 * 64 * 2), extended, progress=False, log=print)
    assert (extended / "done.json").exists()
    said = []
    driver.train(cfg, extended, progress=False, log=said.append)
    assert any("continuing its 2-batch run to 3 batches" in line for line in said), said
    ma, mb = (driver.learning_metrics(pd.read_parquet(p / "metrics.parquet")) for p in (full, extended))
    pd.testing.assert_frame_equal(ma, mb)  # the history of batches 1-2 kept, batch 3 as in the full run
    assert run_dirs.load_config(extended) == cfg
    with pytest.raises(ValueError, match=r"different config \(fields \['total_steps'\]\)"):
        driver.train(config.preset("rl2", "tiny", seed=3, total_steps=4 * 64), extended, progress=False)  # shorter: no
    # TensorBoard: the two sessions' event files hold every batch once, as metrics.parquet has it
    metrics = pd.read_parquet(extended / "metrics.parquet")
    events = _scalars(extended / "tensorboard")
    logged = {c for c in metrics.columns if c not in ("batch", "train_steps", "env_steps")}
    assert set(events) == logged
    files = sorted(f.name.rsplit(".", 1)[-1] for f in (extended / "tensorboard").glob("events.*"))
    assert files == ["from-batch1", "from-batch3"]  # one per training session; none for the finished one
    for tag in ("episodes/return", "ppo/entropy", "host/chunk_seconds"):
        steps, values = zip(*events[tag])
        assert list(steps) == metrics.train_steps.tolist()  # batches 1, 2 (first session) and 3 (second), once
        np.testing.assert_allclose(values, metrics[tag].to_numpy(), rtol=1e-6)  # float32 in the events


def _scalars(folder) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of a folder's event files, read with TensorBoard's own file loader, files in name order."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.util import tensor_util

    out: dict[str, list[tuple[int, float]]] = {}
    for f in sorted(folder.glob("events.*")):
        for event in EventFileLoader(str(f)).Load():  # the loader hands scalars over as tensors
            for v in event.summary.value:
                out.setdefault(v.tag, []).append((event.step, float(tensor_util.make_ndarray(v.tensor))))
    return out


def test_different_config_in_same_dir_is_refused(tmp_path):
    cfg = config.preset("rl2", "tiny")
    (tmp_path / "config.json").write_text('{"method": "ppo"}')
    with pytest.raises(ValueError, match="different config"):
        driver.train(cfg, tmp_path, progress=False)


def test_non_finite_loss_stops_and_keeps_checkpoint(tmp_path, monkeypatch):
    cfg = config.preset("rl2", "tiny", total_steps=4 * 64 * 2)
    real = driver.compiled_chunk

    def poisoned(cfg_, layout=None):
        fn = real(cfg_, layout)  # the compiled chunk itself (the same program as the other rl2 tiny runs)

        def chunk(state, bench):
            s, m = fn(state, bench)
            if int(state.batch) >= 1:  # the second batch "diverges"
                m = dict(m, loss=m["loss"] * np.nan)
            return s, m

        return chunk

    monkeypatch.setattr(driver, "compiled_chunk", poisoned)
    with pytest.raises(driver.NonFiniteLossError, match=r"the last checkpoint \(batch 1, checked"):
        driver.train(cfg, tmp_path, progress=False)
    assert (tmp_path / "checkpoints" / "1").exists() and not (tmp_path / "checkpoints" / "2").exists()


def test_ppo_from_scratch_runs_on_fixed_eval_tasks(tmp_path, small_benchmark):

    import shutil

    cfg = config.preset("ppo", "tiny", total_steps=4 * 64 * 2)
    metrics = driver.train(cfg, tmp_path / "a", progress=False)
    assert len(metrics) == 2 and metrics.train_steps.tolist() == [256, 512]
    # its carried environments come back from a checkpoint as they went in: the resumed run ends bit for bit
    # as the uninterrupted one, and both ran one compiled program (jit keys on weak types, which a checkpoint
    # does not keep: xminigrid's weakly typed scalars made a resumed run compile its chunk again)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    shutil.rmtree(tmp_path / "b" / "checkpoints" / "2")
    (tmp_path / "b" / "done.json").unlink()
    resumed = driver.train(cfg, tmp_path / "b", progress=False, log=lambda *_: None)
    cols = list(driver.learning_metrics(metrics).columns)
    pd.testing.assert_frame_equal(resumed[cols], metrics[cols])
    assert driver.compiled_chunk(cfg)._cache_size() == 1
    # the fixed tasks come from mu_eval of the run's split, identically for the same seed
    train_b, eval_b = run_dirs.load_splits(cfg)
    s1 = driver.initial_state(cfg, train_b, eval_b)
    s2 = driver.initial_state(cfg, train_b, eval_b)
    g1 = np.asarray(s1.carry.rulesets.goal)
    np.testing.assert_array_equal(g1, np.asarray(s2.carry.rulesets.goal))
    eval_rows = {bytes(r) for r in np.asarray(eval_b.init_tiles).reshape(eval_b.num_rulesets(), -1)}
    tiles = np.asarray(s1.carry.rulesets.init_tiles).reshape(cfg.fixed_tasks, -1)
    assert all(bytes(r) in eval_rows for r in tiles)


def test_the_cpu_presets_benchmark_is_the_cpu_plans():
    """`train --preset cpu` without --benchmark trains what the cpu plan trains (4Rooms-Trivial)."""
    from ulee_core import plans

    assert config.preset("ulee", "cpu").benchmark == "4rooms-trivial" == plans.PLANS["cpu"].benchmarks[0]
    assert config.preset("ulee", "paper").benchmark == "4rooms-small"  # the paper's default stays

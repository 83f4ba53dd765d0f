"""One run over several devices and processes: the environment axis split over 2 virtual CPU devices (one
process: ulee, diayn, ppo, rnd, ULEE's SED and learning-progress variants) and over 2
processes of one CPU device each (jax.distributed on 127.0.0.1, gloo collectives: rl2, and the fine-tuning runs
finetune_meta and finetune_diayn, which restore their source's checkpoint on each process) gives the one-device
run's metrics and parameters; a 2-device checkpoint resumes on 1 device; a 2-process run survives a lost process;
every evaluation protocol gives the same episodes on 1 and 2 devices.

The 2-device runs need their own processes (the device count is fixed when JAX starts): one subprocess trains
the one-process methods and variants on 2 virtual devices while two pairs of distributed processes train rl2
and the fine-tuning runs beside it (rl2's 2-device run is the 2-process one: each program compiled once)."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest
from conftest import TINY_STEPS, VARIANTS
from jax.sharding import PartitionSpec as P

from ulee_core import config as config
from ulee_core import driver, registry, sharding
from ulee_core import runs as run_dirs

ROOT = Path(__file__).resolve().parent.parent
METHODS = ("rl2", "ulee", "diayn", "ppo", "rnd")  # ppo, rnd: fixed-task runs, whose carried environments are split
# and the variants with phases of their own: SED's extra episodes (a tiled environment axis), learning-progress
# sampling (the predictor's history); the f_grid variants run ULEE's and DIAYN's code paths with other goal shapes
# only, which the 1-device tests cover (test_ulee, test_training_results): two fewer 2-device compiles
SPLIT_VARIANTS = ("ulee-sed", "ulee-learning_progress")
assert set(SPLIT_VARIANTS) <= set(VARIANTS)
ONE_PROCESS = METHODS[1:] + SPLIT_VARIANTS  # rl2 runs over 2 processes instead
FINETUNING = ("finetune_meta", "finetune_diayn")  # over 2 processes too, each from a checkpoint of one process
TOL = 1e-5  # sums over the split environment axis add in another order (measured: at most 4e-6)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(args, **env_extra) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), **env_extra)
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _two_processes(out, methods, **env_extra) -> list[subprocess.Popen]:
    """The 2 jax.distributed processes of tests/multiprocess_runs.py training `methods` into `out`;
    env_extra[i] (a dict) goes to process i only."""
    port = str(_free_port())
    script = str(ROOT / "tests" / "multiprocess_runs.py")
    return [
        _start([sys.executable, script, port, "2", str(i), str(out), *methods], **env_extra.get(f"p{i}", {}))
        for i in range(2)
    ]


def _finish(procs) -> list[str]:
    """Each process's output once it has ended, however long a busy machine makes that (no fixed wall-clock
    limit: the suite's own, pytest-timeout's, ends a hang); a test that fails kills the others."""
    outs = []
    try:
        for proc in procs:
            outs.append(proc.communicate()[0])
    except BaseException:
        for p in procs:
            p.kill()
        raise
    return outs


@pytest.fixture(scope="module")
def multidevice_runs(tmp_path_factory, pretrained):
    """{method: 2-device run dir} (rl2's and the fine-tuning runs' are 2-process runs) and the processes'
    outputs, all trained at once."""
    root = tmp_path_factory.mktemp("multidevice")
    worker = _start(
        [sys.executable, str(ROOT / "tests" / "multidevice_runs.py"), str(root / "two_devices"), *ONE_PROCESS]
    )
    port = _free_port()
    dist = [
        _start(
            [sys.executable, "-m", "ulee_core.train", "--method", "rl2", "--preset", "tiny", "--no-progress"]
            + ["--set", f"total_steps={TINY_STEPS}", "--out", str(root / "two_processes")]
            + ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)]
        )
        for i in range(2)
    ]
    # the fine-tuning runs start from this session's tiny ULEE and DIAYN runs (trained here while the others run)
    sources = [f"{m}={pretrained.run(registry.method(m).init_from[0])}" for m in FINETUNING]
    procs = [worker, *dist, *_two_processes(root / "finetuning", sources)]
    outs = _finish(procs)
    for proc, text in zip(procs, outs):
        assert proc.returncode == 0, text[-3000:]
    dirs = {"rl2": root / "two_processes", **{m: root / "two_devices" / m for m in ONE_PROCESS}}
    return dict(dirs, **{m: root / "finetuning" / m for m in FINETUNING}), outs


def _metrics(out) -> pd.DataFrame:
    return driver.learning_metrics(pd.read_parquet(Path(out) / "metrics.parquet"))


def _max_param_diff(a, b) -> float:
    diffs = jax.tree.map(lambda x, y: float(np.max(np.abs(np.asarray(x) - np.asarray(y)), initial=0.0)), a, b)
    return max(jax.tree.leaves(diffs))


@pytest.mark.parametrize("method", METHODS + SPLIT_VARIANTS + FINETUNING)
def test_two_devices_match_one(method, multidevice_runs, pretrained):
    two = multidevice_runs[0][method]
    one = pretrained.run(method)  # the same config on this process's one device
    m1, m2 = _metrics(one), _metrics(two)
    assert list(m1.columns) == list(m2.columns) and len(m1) == len(m2) == 2
    np.testing.assert_allclose(m2.to_numpy(), m1.to_numpy(), rtol=0, atol=TOL)
    assert not np.array_equal(m2.to_numpy(), np.zeros_like(m2.to_numpy()))
    p1, p2 = run_dirs.load_state(one).state.policy.params, run_dirs.load_state(two).state.policy.params
    assert _max_param_diff(p1, p2) < TOL
    assert json.loads((Path(two) / "done.json").read_text())["devices"] == 2
    assert (pd.read_parquet(Path(two) / "metrics.parquet")["host/devices"] == 2).all()  # each batch's device count


def test_only_process_zero_reports(multidevice_runs):
    """Of the 2 jax.distributed processes (rl2's 2-device run, compared with 1 device above) only process 0
    prints progress and writes the run's files."""
    devices, outs = multidevice_runs
    assert "batch 2/2" in outs[1] and "batch 2/2" not in outs[2]
    assert json.loads((devices["rl2"] / "done.json").read_text())["devices"] == 2


def test_two_device_checkpoint_resumes_on_one(multidevice_runs, pretrained, tmp_path):
    """A fixed-task run (its carried environments split over the 2 devices) interrupted after batch 1 resumes
    on this process's single device and ends as the 1-device run does."""
    src = multidevice_runs[0]["ppo"]
    run = tmp_path / "resumed"
    shutil.copytree(src, run)
    shutil.rmtree(run / "checkpoints" / "2")
    (run / "done.json").unlink()
    said = []
    cfg = config.preset("ppo", "tiny", total_steps=TINY_STEPS)
    m = driver.train(cfg, run, progress=False, log=said.append, devices=1)
    assert any("resuming" in s and "batch 1/2" in s for s in said), said
    assert m["host/devices"].tolist() == [2, 1]  # batch 1 ran on 2 devices, batch 2 on 1
    ref = pretrained.run("ppo")
    np.testing.assert_allclose(driver.learning_metrics(m).to_numpy(), _metrics(ref).to_numpy(), rtol=0, atol=TOL)
    assert (
        _max_param_diff(run_dirs.load_state(run).state.policy.params, run_dirs.load_state(ref).state.policy.params)
        < TOL
    )


def test_a_lost_process_resumes_from_the_last_checkpoint(multidevice_runs, pretrained, tmp_path):
    """Process 1 of a 2-process run is killed (SIGKILL) after batch 1 of 2; the survivor, stuck at its next
    collective or stopped by the runtime, is killed after 20 s (an operator restarting the job); both
    restarted, the run resumes from batch 1 and ends with the uninterrupted 2-process run's metrics and
    parameters (and the 1-device run's)."""
    out = tmp_path / "lost"
    first = _two_processes(out, ["rl2"], p1={"MULTIPROCESS_SIGKILL_AFTER_CHUNKS": "1"})
    lost = _finish(first[1:])
    assert first[1].returncode == -signal.SIGKILL, lost[0][-3000:]
    try:
        first[0].communicate(timeout=20)
    except subprocess.TimeoutExpired:
        first[0].kill()
        first[0].communicate()
    assert max(run_dirs.checkpoint_steps(out / "rl2")) == 1 and not (out / "rl2" / "done.json").exists()
    again = _two_processes(out, ["rl2"])
    said = _finish(again)
    assert [p.returncode for p in again] == [0, 0], said[0][-3000:] + said[1][-3000:]
    assert "resuming" in said[0] and "batch 1/2" in said[0], said[0][-3000:]
    m = _metrics(out / "rl2")
    for ref in (multidevice_runs[0]["rl2"], pretrained.run("rl2")):
        np.testing.assert_allclose(m.to_numpy(), _metrics(ref).to_numpy(), rtol=0, atol=TOL)
        p_ref = run_dirs.load_state(ref).state.policy.params
        assert _max_param_diff(run_dirs.load_state(out / "rl2").state.policy.params, p_ref) < TOL


# every evaluation protocol, on the runs it is used for (DIAYN: both phases of its adaptation protocol)
EVAL_JOBS = {
    "ulee": ("exploration", "adaptation", "pretrain", "meta_finetune", "minigrid"),
    "diayn": ("exploration", "adaptation", "minigrid"),
    "finetune_meta": ("finetune",),
    "finetune_diayn": ("finetune",),  # a fixed skill per task
}


@pytest.fixture(scope="module")
def two_device_evaluations(pretrained, tmp_path_factory):
    """The protocols at 1 and 2 virtual devices in one process, and the command line's --devices 2."""
    out = tmp_path_factory.mktemp("evaluations")
    jobs = [f"{pretrained.run(m)}:{','.join(p)}" for m, p in EVAL_JOBS.items()]
    cli = [sys.executable, "-m", "ulee_core.evaluate", "exploration", "--checkpoint", str(pretrained.run("ulee"))]
    cli += ["--runs", "4", "--episodes", "3", "--devices", "2", "--no-progress", "--out", str(out / "cli.parquet")]
    procs = [_start([sys.executable, str(ROOT / "tests" / "multidevice_eval.py"), str(out), *jobs]), _start(cli)]
    for proc, text in zip(procs, _finish(procs)):
        assert proc.returncode == 0, text[-3000:]
    return out


@pytest.mark.parametrize("method,protocol", [(m, p) for m, ps in EVAL_JOBS.items() for p in ps])
def test_evaluation_on_two_devices_equals_one(method, protocol, two_device_evaluations):
    one = pd.read_parquet(two_device_evaluations / f"{method}-{protocol}-1.parquet")
    two = pd.read_parquet(two_device_evaluations / f"{method}-{protocol}-2.parquet")
    assert one.env_index.nunique() == 4 and len(one) == 4 * one.episode.max()
    pd.testing.assert_frame_equal(two, one)  # environments never interact: the same episodes, bit for bit


def test_evaluation_devices_from_the_command_line(two_device_evaluations, pretrained):
    from ulee_core import results

    cli = results.read(two_device_evaluations / "cli.parquet")
    one = pd.read_parquet(two_device_evaluations / "ulee-exploration-1.parquet")
    cols = ["env_index", "episode", "return", "success", "length"]
    np.testing.assert_array_equal(cli[cols].to_numpy(), one[cols].to_numpy())
    assert results.metadata(two_device_evaluations / "cli.parquet")["config"]["devices"] == 2
    # DIAYN's best skill per task before fine-tuning: the same choice from its episodes on 2 devices
    one, two = (np.load(two_device_evaluations / f"skills-{d}.npy") for d in (1, 2))
    assert one.shape == (4,) and np.array_equal(one, two)
    fixed = run_dirs.load_state(pretrained.run("finetune_diayn")).state.carry.agent.skill  # the 1-device run's own
    assert np.array_equal(one, np.asarray(fixed))
    refused = (two_device_evaluations / "refused.txt").read_text()
    assert "runs=3" in refused and "devices=2" in refused


def test_layout_splits_only_per_environment_arrays(small_benchmark):
    """Per-environment arrays of a carried lifetime (env axis first) are split; parameters, optimiser state,
    rng, counters, the K/V ring's slot times and the lifetime step are replicated."""
    cfg = config.preset("ppo", "tiny")
    train, eval_ = run_dirs.load_splits(cfg)
    layout = driver.Layout(sharding.env_mesh(1), run_dirs.abstract_state(cfg, train, eval_))
    carry = layout.state.carry
    assert carry.window.spec == P("envs") and carry.agent.prev_action.spec == P("envs")
    assert all(s.spec == P("envs") for s in carry.agent.cache.keys)
    assert carry.agent.t.spec == P() and carry.agent.cache.slot_time.spec == P()
    assert all(s.spec == P("envs") for s in jax.tree.leaves(carry.env))
    assert all(s.spec == P() for s in jax.tree.leaves(layout.state.policy))
    assert layout.state.rng.spec == P() and layout.state.batch.spec == P()


def test_sizes_that_do_not_divide_are_refused():
    cfg = config.preset("rl2", "tiny")  # 4 environments, 2 minibatches
    with pytest.raises(ValueError, match=r"num_envs=4 .* devices x ppo.num_minibatches = 3 x 2 = 6"):
        driver.check_divisible(cfg, 3)
    with pytest.raises(ValueError, match=r"devices=5: this run sees 1 device"):
        sharding.env_mesh(5)

"""One run over several devices and processes: the environment axis split over 2 virtual CPU devices (one
process: ulee, diayn, ppo) and over 2 processes of one CPU device each (jax.distributed on 127.0.0.1, gloo
collectives: rl2) gives the one-device run's metrics and parameters; a 2-device checkpoint resumes on 1 device.

The 2-device runs need their own processes (the device count is fixed when JAX starts): one subprocess trains
ulee, diayn and ppo on 2 virtual devices while the two distributed processes train rl2 beside it (rl2's 2-device
run is the 2-process one: each program compiled once, the suite's costliest fixture kept short)."""

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest
from conftest import TINY_STEPS
from jax.sharding import PartitionSpec as P

from ulee_core import config as C
from ulee_core import driver, runs, sharding

ROOT = Path(__file__).resolve().parent.parent
METHODS = ("rl2", "ulee", "diayn", "ppo")  # ppo: a fixed-task run, whose carried environments are split
ONE_PROCESS = METHODS[1:]  # rl2 runs over 2 processes instead
TOL = 1e-5  # sums over the split environment axis add in another order (measured: at most 4e-6)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def multidevice_runs(tmp_path_factory):
    """{method: 2-device run dir} (rl2's is the 2-process run) and the processes' outputs, all trained at once."""
    root = tmp_path_factory.mktemp("multidevice")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    worker = subprocess.Popen(
        [sys.executable, str(ROOT / "tests" / "multidevice_runs.py"), str(root / "two_devices"), *ONE_PROCESS],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    port = _free_port()
    dist = [
        subprocess.Popen(
            [sys.executable, "-m", "ulee_core.train", "--method", "rl2", "--preset", "tiny", "--no-progress"]
            + ["--set", f"total_steps={TINY_STEPS}", "--out", str(root / "two_processes")]
            + ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    outs = []
    for proc in [worker, *dist]:
        try:
            outs.append(proc.communicate(timeout=900)[0])
        except subprocess.TimeoutExpired:
            for p in [worker, *dist]:
                p.kill()
            raise
    for proc, text in zip([worker, *dist], outs):
        assert proc.returncode == 0, text[-3000:]
    return {"rl2": root / "two_processes", **{m: root / "two_devices" / m for m in ONE_PROCESS}}, outs


def _metrics(out) -> pd.DataFrame:
    return pd.read_parquet(Path(out) / "metrics.parquet").drop(columns=["chunk_seconds"])


def _max_param_diff(a, b) -> float:
    diffs = jax.tree.map(lambda x, y: float(np.max(np.abs(np.asarray(x) - np.asarray(y)), initial=0.0)), a, b)
    return max(jax.tree.leaves(diffs))


@pytest.mark.parametrize("method", METHODS)
def test_two_devices_match_one(method, multidevice_runs, pretrained):
    two = multidevice_runs[0][method]
    one = pretrained.run(method)  # the same config on this process's one device
    m1, m2 = _metrics(one), _metrics(two)
    assert list(m1.columns) == list(m2.columns) and len(m1) == len(m2) == 2
    np.testing.assert_allclose(m2.to_numpy(), m1.to_numpy(), rtol=0, atol=TOL)
    assert not np.array_equal(m2.to_numpy(), np.zeros_like(m2.to_numpy()))
    p1, p2 = runs.load_state(one).state.policy.params, runs.load_state(two).state.policy.params
    assert _max_param_diff(p1, p2) < TOL
    assert json.loads((Path(two) / "done.json").read_text())["devices"] == 2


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
    cfg = C.preset("ppo", "tiny", total_steps=TINY_STEPS)
    m = driver.train(cfg, run, progress=False, log=said.append, devices=1)
    assert any("resuming" in s and "batch 1/2" in s for s in said), said
    ref = pretrained.run("ppo")
    np.testing.assert_allclose(m.drop(columns=["chunk_seconds"]).to_numpy(), _metrics(ref).to_numpy(), rtol=0, atol=TOL)
    assert _max_param_diff(runs.load_state(run).state.policy.params, runs.load_state(ref).state.policy.params) < TOL


def test_layout_splits_only_per_environment_arrays(small_benchmark):
    """Per-environment arrays of a carried lifetime (env axis first) are split; parameters, optimiser state,
    rng, counters, the K/V ring's slot times and the lifetime step are replicated."""
    cfg = C.preset("ppo", "tiny")
    train, eval_ = runs.load_splits(cfg)
    layout = driver.Layout(sharding.env_mesh(1), runs.abstract_state(cfg, train, eval_))
    carry = layout.state.carry
    assert carry.window.spec == P("envs") and carry.agent.prev_action.spec == P("envs")
    assert all(s.spec == P("envs") for s in carry.agent.cache.keys)
    assert carry.agent.t.spec == P() and carry.agent.cache.slot_time.spec == P()
    assert all(s.spec == P("envs") for s in jax.tree.leaves(carry.env))
    assert all(s.spec == P() for s in jax.tree.leaves(layout.state.policy))
    assert layout.state.rng.spec == P() and layout.state.batch.spec == P()


def test_sizes_that_do_not_divide_are_refused():
    cfg = C.preset("rl2", "tiny")  # 4 environments, 2 minibatches
    with pytest.raises(ValueError, match=r"num_envs=4 .* devices x ppo.num_minibatches = 3 x 2 = 6"):
        driver.check_divisible(cfg, 3)
    with pytest.raises(ValueError, match=r"devices=5: this run sees 1 device"):
        sharding.env_mesh(5)

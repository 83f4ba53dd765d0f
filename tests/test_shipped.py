"""Shipped checkpoints (parameters only): a tiny ULEE and DIAYN run shipped, then evaluated, fine-tuned from and
inspected like their run directories, with the same numbers bit for bit; what is left out, and a damaged file."""

import dataclasses
import json

import jax
import numpy as np
import pandas as pd
import pytest

from ulee_core import config
from ulee_core import evaluate as evaluate
from ulee_core import runs as run_dirs


@pytest.fixture(scope="module")
def shipped(pretrained, tmp_path_factory):
    out = tmp_path_factory.mktemp("shipped")
    from ulee_core import ship

    ulee, diayn = pretrained.run("ulee"), pretrained.run("diayn")
    run_dirs.ship(ulee, out / "ulee", log=lambda *_: None)
    ship.main([str(diayn), "--results", str(out / "results")])  # the command line: under <results>/<preset>/
    where = out / "results" / "tiny" / "checkpoints" / diayn.name
    return {"ulee": (ulee, out / "ulee"), "diayn": (diayn, where)}


def test_a_shipped_checkpoint_holds_every_parameter_and_no_optimiser_state(shipped):
    run, ship = shipped["ulee"]
    record = json.loads((ship / run_dirs.SHIPPED).read_text())
    src = run_dirs.load_state(run, log=lambda *_: None)
    assert record["batch"] == src.step and record["train_steps"] == src.step * src.config.steps_per_batch
    assert (
        record["sha256"][run_dirs.PARAMS]
        == __import__("hashlib").sha256((ship / run_dirs.PARAMS).read_bytes()).hexdigest()
    )
    params = lambda st: [v for p, v in jax.tree_util.tree_flatten_with_path(st)[0] if run_dirs._param_path(p)]
    moments = [
        p for p, _ in jax.tree_util.tree_flatten_with_path(src.state)[0] if "opt_state" in jax.tree_util.keystr(p)
    ]
    assert moments and record["leaves"] == len(params(src.state))  # every network: policy, goal search, predictor
    assert record["bytes"] == sum(np.asarray(v).nbytes for v in params(src.state))
    assert "optimiser state" in record["left_out"] and run_dirs.checkpoint_steps(ship) == [src.step]
    loaded = run_dirs.load_state(ship)
    for a, b in zip(params(src.state), params(loaded.state), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert loaded.config == src.config and loaded.step == src.step


@pytest.mark.parametrize("method", ["ulee", "diayn"])
def test_evaluating_a_shipped_checkpoint_gives_the_run_directorys_rows_bit_for_bit(shipped, method):
    run, ship = shipped[method]
    kw = dict(runs=4, episodes=3, progress=False, log=lambda *_: None)
    a = evaluate.evaluate("exploration", evaluate.from_checkpoint(run), **kw)
    b = evaluate.evaluate("exploration", evaluate.from_checkpoint(ship), **kw)
    pd.testing.assert_frame_equal(a, b)


def test_fine_tuning_from_a_shipped_checkpoint_starts_from_the_same_policy(shipped):
    run, ship = shipped["ulee"]
    base = config.preset("finetune_meta", "tiny", init_from=str(run))
    from_ship = dataclasses.replace(base, init_from=str(ship))
    a, b = run_dirs.pretrained_variables(base), run_dirs.pretrained_variables(from_ship)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_damaged_shipped_file_is_named_and_a_wrong_step_is_refused(shipped, tmp_path):
    import shutil

    _, ship = shipped["ulee"]
    copy = tmp_path / "copy"
    shutil.copytree(ship, copy)
    with pytest.raises(ValueError, match=r"a shipped checkpoint of batch \d+; allowed values"):
        run_dirs.load_state(copy, step=999)
    data = bytearray((copy / run_dirs.PARAMS).read_bytes())
    data[len(data) // 2] ^= 0x10
    (copy / run_dirs.PARAMS).write_bytes(bytes(data))
    with pytest.raises(run_dirs.CorruptCheckpointError, match=rf"{copy / run_dirs.PARAMS}: its bytes differ"):
        run_dirs.load_state(copy)

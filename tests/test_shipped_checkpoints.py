"""The trained agents in the box (step 21 §1): results/cpu/checkpoints/ holds the parameters of the cpu runs
behind the committed results (runs.ship: no optimiser state), and evaluating one reproduces its committed
results rows bit for bit: the exploration protocol's file of its 96-batch evaluation task and the pre-training
curve's point at that batch (both evaluated from the run's full checkpoint through the same evaluate()). A whole
protocol is hundreds of lifetimes of 25 episodes (minutes on 2 cores); the first episodes of every lifetime
are the same computation up to there (a lifetime's steps do not depend on how many episodes are
recorded), so they stand for the file."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ulee_core import evaluate, io, results
from ulee_core import runs as run_dirs

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "results" / "cpu" / results.SHIPPED_DIR
ULEE = "ulee-adversarial-bounded-f_counts-4rooms-trivial-seed0"  # registry.run_dir_name of the plan's run
BUDGET_MB = 30  # the size budget for every shipped checkpoint together


def _shipped() -> list[Path]:
    return sorted(p for p in SHIPPED.iterdir() if (p / results.SHIPPED_RECORD).exists())


def test_the_shipped_checkpoints_are_whole_within_budget_and_say_what_they_leave_out():
    shipped = _shipped()
    assert ULEE in {p.name for p in shipped}
    total = 0
    for where in shipped:
        record = run_dirs.read_json(where / results.SHIPPED_RECORD)
        for name, digest in record["sha256"].items():  # the bytes are those shipped
            assert io.sha256_file(where / name) == digest, where / name
        cfg = run_dirs.load_config(where)
        assert cfg.preset == "cpu" and record["source"] == where.name
        assert record["train_steps"] == record["batch"] * cfg.steps_per_batch
        assert "optimiser state" in record["left_out"]
        total += sum(f.stat().st_size for f in where.iterdir())
    assert total <= BUDGET_MB * 2**20, f"{total / 2**20:.1f} MB shipped"


# exploration: all 1024 lifetimes, their first episode; pretrain: 256 lifetimes, two episodes (the memory across an
# episode boundary); the suite's costliest single evaluation halved (1024 x 512 steps of the cpu network: ~110 s)
@pytest.mark.parametrize("protocol, lifetimes, episodes", [("exploration", 1024, 1), ("pretrain", 256, 2)])
def test_the_shipped_ulee_checkpoint_reproduces_its_committed_results_rows_bit_for_bit(protocol, lifetimes, episodes):
    """exploration: the 96-batch evaluation task's file (Fig. 2); pretrain: the curve's point at batch 96."""
    who = evaluate.from_checkpoint(SHIPPED / ULEE)
    committed_file = evaluate.results_path(ROOT / "results", who, protocol)
    committed = results.read(committed_file)  # its digest and key checked
    assert set(committed.train_steps) == {who.ident["train_steps"]} == {96 * 64 * 5120}
    runs = committed.env_index.nunique()
    got = evaluate.evaluate(protocol, who, runs=runs, episodes=episodes, progress=False, log=lambda *_: None)
    cols = ["env_index", "episode", "return", "success", "length"]
    want = committed[committed.episode <= episodes][cols].sort_values(["env_index", "episode"])
    have = got[cols].sort_values(["env_index", "episode"])
    assert runs == lifetimes and len(have) == runs * episodes
    pd.testing.assert_frame_equal(have.reset_index(drop=True), want.reset_index(drop=True))
    assert np.asarray(have.success).any()  # the comparison covers reached goals, not only failures
    assert {k: got[k].iloc[0] for k in ("method", "ablation", "seed", "preset")} == {
        k: committed[k].iloc[0] for k in ("method", "ablation", "seed", "preset")
    }


def test_a_shipped_checkpoint_refuses_another_batch_and_bytes_that_changed(tmp_path):
    import shutil

    record = run_dirs.read_json(SHIPPED / ULEE / results.SHIPPED_RECORD)
    with pytest.raises(ValueError, match=f"allowed values: \\[{record['batch']}\\]"):
        run_dirs.load_state(SHIPPED / ULEE, step=record["batch"] - 1)
    copy = shutil.copytree(SHIPPED / ULEE, tmp_path / ULEE)
    data = bytearray((copy / run_dirs.PARAMS).read_bytes())
    data[len(data) // 2] ^= 1
    (copy / run_dirs.PARAMS).write_bytes(bytes(data))
    with pytest.raises(run_dirs.CorruptCheckpointError, match="its bytes differ"):
        run_dirs.load_state(copy)

"""Run directories' integrity machinery on a hand-made checkpoint (a two-leaf pytree through orbax), no training:
each checkpoint's digest, its file, the fallback to the shared file of older runs, restoring the newest intact
checkpoint, and the run lock. The trained-run versions of these faults are in test_faults.py."""

import hashlib
import json
import os

import numpy as np
import orbax.checkpoint as ocp
import pytest

from ulee_core import runs as run_dirs


def _state(step: int) -> dict:
    return {"w": np.full((3,), float(step), np.float32), "b": np.arange(2, dtype=np.int32) + step}


def _run_with_checkpoints(out, steps=(1, 2, 3), digests=True):
    """A run directory whose checkpoints hold _state(step), each with its digest file (as the driver writes)."""
    mngr = run_dirs.manager(out, keep_every=1)  # keep every batch: the test decides which ones exist
    for s in steps:
        mngr.save(s, args=ocp.args.StandardSave(_state(s)))
        if digests:
            run_dirs.record_digest(out, s)
    mngr.wait_until_finished()
    return mngr


def _flip_a_byte(out, step: int) -> None:
    files = sorted(p for p in (out / "checkpoints" / str(step)).rglob("*") if p.is_file() and p.stat().st_size)
    biggest = max(files, key=lambda p: p.stat().st_size)
    data = bytearray(biggest.read_bytes())
    data[len(data) // 2] ^= 0x01
    biggest.write_bytes(bytes(data))


def test_a_checkpoints_digest_is_sha256_over_sorted_relative_paths_and_bytes(tmp_path):
    root = tmp_path / "checkpoints" / "7"
    (root / "b").mkdir(parents=True)
    (root / "z.bin").write_bytes(b"\x00\x01")
    (root / "b" / "c").write_bytes(b"xyz")
    (root / "a").write_bytes(b"")
    by_hand = hashlib.sha256(b"a\0" + b"b/c\0xyz" + b"z.bin\0\x00\x01").hexdigest()
    assert run_dirs.checkpoint_digest(tmp_path, 7) == by_hand
    os.rename(root / "a", root / "a2")  # a renamed file is another checkpoint
    assert run_dirs.checkpoint_digest(tmp_path, 7) != by_hand


def test_the_digest_file_wins_a_truncated_one_proves_nothing_and_old_runs_read_the_shared_file(tmp_path):
    out = tmp_path
    digest = "ab" * 32
    assert run_dirs.recorded_digest(out, 4) is None
    (out / run_dirs.DIGESTS).write_text(json.dumps({"4": "cd" * 32}))
    assert run_dirs.recorded_digest(out, 4) == "cd" * 32  # before step 19: the shared file
    assert run_dirs.recorded_digest(out, 5) is None
    run_dirs.digest_path(out, 4).parent.mkdir()
    run_dirs.digest_path(out, 4).write_text(digest + "\n")
    assert run_dirs.recorded_digest(out, 4) == digest  # its own file first
    run_dirs.digest_path(out, 4).write_text(digest[:63])
    assert run_dirs.recorded_digest(out, 4) is None  # truncated: unverified, no fallback to another proof
    (out / run_dirs.DIGESTS).write_text('{"5": "e')  # a damaged shared file: its batches are unverified
    assert run_dirs.recorded_digest(out, 5) is None
    (out / run_dirs.DIGESTS).write_text('["not", "a", "dict"]')
    assert run_dirs.recorded_digest(out, 5) is None


def test_record_digest_writes_the_checkpoints_digest_and_drops_those_of_removed_checkpoints(tmp_path):
    _run_with_checkpoints(tmp_path, steps=(1, 2))
    run_dirs.record_digest(str(tmp_path), 1)  # a str path works as a Path
    for s in (1, 2):
        assert run_dirs.digest_path(tmp_path, s).read_text() == run_dirs.checkpoint_digest(tmp_path, s) + "\n"
    assert run_dirs.checkpoint_digest(tmp_path, 1) != run_dirs.checkpoint_digest(tmp_path, 2)
    os.rename(tmp_path / "checkpoints" / "1", tmp_path / "elsewhere")  # as orbax removes an old checkpoint
    run_dirs.record_digest(tmp_path, 2)
    assert not run_dirs.digest_path(tmp_path, 1).exists() and run_dirs.digest_path(tmp_path, 2).exists()


def test_the_newest_intact_checkpoint_is_restored_and_each_bad_one_is_named_and_set_aside(tmp_path):
    _run_with_checkpoints(tmp_path)
    said = []
    _, step, state = run_dirs.restore_newest_good(tmp_path, _state(0), keep_every=1, log=said.append)
    assert step == 3 and not said
    np.testing.assert_array_equal(state["w"], _state(3)["w"])
    np.testing.assert_array_equal(state["b"], _state(3)["b"])

    _flip_a_byte(tmp_path, 3)  # corrupt
    run_dirs.digest_path(tmp_path, 2).unlink()  # unverified
    mngr, step, state = run_dirs.restore_newest_good(str(tmp_path), _state(0), keep_every=1, log=said.append)
    assert step == 1 and state["b"].tolist() == [1, 2]
    assert len(said) == 2 and "checkpoints/3" in said[0] and "differ" in said[0]
    assert "checkpoints/2" in said[1] and "unverified" in said[1]
    assert sorted(mngr.all_steps()) == [1]  # the manager handed back no longer lists the set-aside ones
    aside = sorted(p.name.split("-")[0] for p in (tmp_path / run_dirs.SET_ASIDE).iterdir())
    assert aside == ["2", "3"]


def test_without_setting_aside_the_bad_checkpoints_stay_and_no_intact_one_is_an_error(tmp_path):
    _run_with_checkpoints(tmp_path, steps=(1, 2))
    for s in (1, 2):
        _flip_a_byte(tmp_path, s)
    said = []
    with pytest.raises(run_dirs.CorruptCheckpointError, match=r"no intact checkpoint.*\[2, 1\]"):
        run_dirs.restore_newest_good(tmp_path, _state(0), keep_every=1, log=said.append, set_aside=False)
    assert len(said) == 2 and all("moved" not in s for s in said)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir() if p.is_dir()) == ["1", "2"]
    assert not (tmp_path / run_dirs.SET_ASIDE).exists()


def test_a_run_without_checkpoints_restores_nothing(tmp_path):
    mngr, step, state = run_dirs.restore_newest_good(str(tmp_path), _state(0), log=pytest.fail)  # a str path too
    assert step is None and state is None and mngr is not None


def test_the_manager_handed_back_keeps_the_last_two_unless_told_to_keep_every_nth(tmp_path):
    for keep_every, kept in ((0, [4, 5]), (2, [2, 4, 5])):
        out = tmp_path / str(keep_every)
        _run_with_checkpoints(out, steps=(1, 2))
        mngr, step, _ = run_dirs.restore_newest_good(str(out), _state(0), log=pytest.fail, **(
            {"keep_every": keep_every} if keep_every else {}))  # fmt: skip
        assert step == 2
        for s in (3, 4, 5):
            mngr.save(s, args=ocp.args.StandardSave(_state(s)))
        mngr.wait_until_finished()
        assert sorted(mngr.all_steps()) == kept


def test_a_checkpoint_that_does_not_restore_is_named_even_with_a_matching_digest(tmp_path):
    mngr = _run_with_checkpoints(tmp_path, steps=(1,))
    wrong_shape = {"w": np.zeros((5,), np.float32), "b": np.zeros((2,), np.int32)}
    # the files are intact, but they are not this state's: orbax refuses, restore names the checkpoint
    with pytest.raises(run_dirs.CorruptCheckpointError, match=r"checkpoints/1 does not restore"):
        run_dirs.restore(mngr, tmp_path, 1, {"w": wrong_shape["w"]})


def test_the_run_lock_refuses_a_second_holder_naming_the_first_and_is_free_after(tmp_path):
    with run_dirs.hold_run_dir(str(tmp_path / "new" / "run")):  # a run directory not made yet, as a str
        assert (tmp_path / "new" / "run" / run_dirs.LOCK).exists()
    with run_dirs.hold_run_dir(tmp_path):
        text = (tmp_path / run_dirs.LOCK).read_text()
        assert f"pid {os.getpid()}" in text and "host " in text
        with pytest.raises(run_dirs.RunDirInUse, match=rf"in use by host .* pid {os.getpid()}"):
            with run_dirs.hold_run_dir(tmp_path):
                pass
    (tmp_path / run_dirs.LOCK).write_text("host gone pid 1 (stale)\n")  # left by a dead holder: no flock on it
    with run_dirs.hold_run_dir(tmp_path):
        assert (tmp_path / run_dirs.LOCK).read_text().count("pid") == 1  # taken over, the old line replaced
        assert f"pid {os.getpid()}" in (tmp_path / run_dirs.LOCK).read_text()

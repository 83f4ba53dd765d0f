"""Faults, with real files and real processes: corrupt checkpoints are named and skipped, a lost history is
refused, two pipelines on one working directory are refused by Snakemake's lock and ours, a killed pipeline
continues where it stopped, failed writes leave nothing and say one line, and every
command line turns expected failures into `error: <what>: <why>` with exit status 2."""

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ulee_core import cli, driver, figures, io, plans
from ulee_core import config as config
from ulee_core import results as results
from ulee_core import runs as run_dirs

ROOT = Path(__file__).resolve().parent.parent
TWO = config.preset("rl2", "tiny", seed=3, total_steps=4 * 64 * 2)  # checkpoints of batches 1 and 2
THREE = config.preset("rl2", "tiny", seed=3)  # the same run continued to 3 batches


def _cli(module: str, *args, env=None, file_limit_kb: int = 0):
    """A command line in a real process (file_limit_kb: under `ulimit -f`, SIGXFSZ ignored so that a write
    past the limit fails as a full disk would); returns (exit status, stderr lines other than JAX's notices)."""
    cmd = [sys.executable, "-m", f"ulee_core.{module}", *map(str, args)]
    if file_limit_kb:
        cmd = ["bash", "-c", f'ulimit -f {file_limit_kb}; trap "" XFSZ; exec "$@"', "limited", *cmd]
    r = subprocess.run(cmd, cwd=ROOT, env={**os.environ, **(env or {})}, capture_output=True, text=True)
    lines = [x for x in r.stderr.splitlines() if x.strip() and not x.startswith(("WARNING:", "I0000", "W0000"))]
    return r.returncode, lines


def _one_error_line(rc, lines, *fragments):
    assert rc == 2, lines
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    for f in fragments:
        assert f in lines[0], (f, lines[0])


@pytest.fixture(scope="module")
def two_batches(tmp_path_factory):
    """A finished 2-batch tiny run (checkpoints 1 and 2 with their digests) and the reference 3-batch run."""
    base = tmp_path_factory.mktemp("runs")
    driver.train(TWO, base / "two", progress=False, log=lambda *_: None)
    ref = driver.train(THREE, base / "three", progress=False, log=lambda *_: None)
    return base / "two", driver.learning_metrics(ref)


def _copy(src: Path, tmp_path: Path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(src, out)
    return out


def _largest_file(ckpt: Path) -> Path:
    return max((p for p in ckpt.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def _truncate(ckpt):
    f = _largest_file(ckpt)
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def _delete(ckpt):
    _largest_file(ckpt).unlink()


def _flip(ckpt):  # same size, one byte changed: restores "fine" without the digest
    f = _largest_file(ckpt)
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))


# ---- checkpoints ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("damage", [_truncate, _delete, _flip], ids=["truncated", "deleted", "flipped"])
def test_a_corrupt_latest_checkpoint_is_named_and_skipped_and_the_run_resumes_from_the_one_before(
    two_batches, tmp_path, damage
):
    src, reference = two_batches
    out = _copy(src, tmp_path)
    digests = sorted(p.name for p in (out / run_dirs.DIGEST_DIR).iterdir())
    assert digests == ["1.sha256", "2.sha256"] and run_dirs.recorded_digest(out, 2) == run_dirs.checkpoint_digest(
        out, 2
    )
    damage(out / "checkpoints" / "2")
    said: list = []
    metrics = driver.train(THREE, out, progress=False, log=said.append)  # continue to 3 batches
    assert any(f"checkpoint {out / 'checkpoints' / '2'}" in s and "skipped" in s for s in said), said
    assert any("resuming" in s and "from batch 1/3" in s for s in said), said
    pd.testing.assert_frame_equal(driver.learning_metrics(metrics), reference)  # as if nothing happened
    assert len(list((out / run_dirs.SET_ASIDE).iterdir())) == 1  # kept for inspection, out of orbax's way
    assert run_dirs.checkpoint_steps(out) == [2, 3]


@pytest.mark.parametrize("lost", ["deleted", "truncated"])
def test_a_checkpoint_whose_digest_is_lost_is_unverified_and_the_run_resumes_from_the_one_before(
    two_batches, tmp_path, lost
):
    """Once one shared digest file: deleted, a flipped checkpoint resumed (ppo/loss off by 4e-8); truncated, the
    run stopped instead of falling back. Now each checkpoint has its own, and one without is never restored."""
    src, reference = two_batches
    out = _copy(src, tmp_path)
    _flip(out / "checkpoints" / "2")
    digest = run_dirs.digest_path(out, 2)
    digest.unlink() if lost == "deleted" else digest.write_text(digest.read_text()[:20])
    said: list = []
    metrics = driver.train(THREE, out, progress=False, log=said.append)
    assert any("unverified" in s and str(out / "checkpoints" / "2") in s for s in said), said
    assert any("from batch 1/3" in s for s in said), said
    pd.testing.assert_frame_equal(driver.learning_metrics(metrics), reference)


def test_a_run_directory_from_before_per_checkpoint_digests_still_verifies(two_batches, tmp_path):
    src, _ = two_batches
    out = _copy(src, tmp_path)
    legacy = {str(s): run_dirs.checkpoint_digest(out, s) for s in (1, 2)}
    shutil.rmtree(out / run_dirs.DIGEST_DIR)
    (out / run_dirs.DIGESTS).write_text(json.dumps(legacy))  # the layout of steps 14-18
    assert run_dirs.load_state(out).step == 2
    _flip(out / "checkpoints" / "2")
    with pytest.raises(run_dirs.CorruptCheckpointError, match="differ from the digest"):
        run_dirs.load_state(out, step=2)
    (out / run_dirs.DIGESTS).write_text(json.dumps(legacy)[:30])  # damaged: its batches are unverified
    with pytest.raises(run_dirs.CorruptCheckpointError, match="unverified"):
        run_dirs.load_state(out, step=1)


def test_evaluation_reads_the_newest_intact_checkpoint_and_refuses_a_corrupt_one_asked_by_step(two_batches, tmp_path):
    src, _ = two_batches
    out = _copy(src, tmp_path)
    _flip(out / "checkpoints" / "2")
    said: list = []
    assert run_dirs.load_state(out, log=said.append).step == 1 and "skipped" in said[0]
    assert (out / "checkpoints" / "2").exists()  # evaluation only reads: nothing moved
    with pytest.raises(run_dirs.CorruptCheckpointError, match="differ from the digest"):
        run_dirs.load_state(out, step=2)
    _truncate(out / "checkpoints" / "1")
    with pytest.raises(run_dirs.CorruptCheckpointError, match=r"no intact checkpoint .*failed: \[2, 1\]"):
        run_dirs.load_state(out, log=lambda *_: None)


def test_a_lost_or_shortened_history_is_refused_not_marked_done(two_batches, tmp_path):
    src, _ = two_batches
    out = _copy(src, tmp_path)
    short = pd.read_parquet(out / "metrics.parquet").iloc[:1]
    (out / "metrics.parquet").unlink()
    rc, lines = _cli("train", "--method", "rl2", "--preset", "tiny", "--seed", 3, "--out", out, "--no-progress")
    _one_error_line(rc, lines, str(out / "metrics.parquet"), "missing", "batch 2")
    assert not (out / "done.json").exists() or json.loads((out / "done.json").read_text())["batches"] == 2
    io.write_parquet(short, out / "metrics.parquet")  # only batch 1 of 2
    with pytest.raises(ValueError, match=r"holds 1 of the 2 batches .*missing \[2\]"):
        driver.train(THREE, out, progress=False, log=lambda *_: None)
    (out / "metrics.parquet").write_bytes(b"PAR1 truncated")
    with pytest.raises(ValueError, match="metrics.parquet: not a readable parquet file"):
        driver.train(THREE, out, progress=False, log=lambda *_: None)


def test_a_truncated_config_or_an_out_that_is_a_file_is_one_line(two_batches, tmp_path):
    src, _ = two_batches
    out = _copy(src, tmp_path)
    text = (out / "config.json").read_text()
    (out / "config.json").write_text(text[: len(text) // 2])
    rc, lines = _cli("evaluate", "exploration", "--checkpoint", out, "--out", tmp_path / "x.parquet")
    _one_error_line(rc, lines, str(out / "config.json"), "not valid JSON")
    rc, lines = _cli("train", "--method", "rl2", "--preset", "tiny", "--out", out / "config.json")
    _one_error_line(rc, lines, "is a file, not a run directory")


# ---- evaluation and results -----------------------------------------------------------------------------------


def test_evaluate_names_a_missing_step_a_missing_run_and_an_unwritable_out(two_batches, tmp_path):
    src, _ = two_batches
    rc, lines = _cli("evaluate", "exploration", "--checkpoint", src, "--step", 7, "--out", tmp_path / "x.parquet")
    _one_error_line(rc, lines, "no checkpoint for batch 7", "allowed values: [1, 2]")
    rc, lines = _cli("evaluate", "exploration", "--checkpoint", tmp_path / "nowhere", "--out", tmp_path / "x.parquet")
    _one_error_line(rc, lines, "is not a training run directory")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        args = ("exploration", "--policy", "random", "--preset", "tiny", "--benchmark", "4rooms-small", "--no-progress")
        rc, lines = _cli("evaluate", *args, "--runs", 2, "--episodes", 1, "--out", locked / "r.parquet")
        if os.geteuid() != 0:  # root writes anywhere: the read-only case needs an ordinary user
            _one_error_line(rc, lines, str(locked / "r.parquet"), "cannot write")
        rc, lines = _cli("evaluate", *args, "--runs", 2, "--episodes", 1, "--out", tmp_path)  # a folder
        _one_error_line(rc, lines, f"--out {tmp_path}: is a folder")
    finally:
        locked.chmod(0o700)
    assert not list(tmp_path.glob(".*.tmp"))  # nothing half-written


def test_a_truncated_results_file_is_one_line_naming_it(tmp_path):
    ep = dict(returns=np.zeros((2, 3)), success=np.zeros((2, 3), bool), lengths=np.full((2, 3), 16))
    df = results.frame(
        ep, method="random", seed=0, preset="cpu", protocol="exploration", eval_benchmark="4rooms-trivial"
    )
    path = results.write(df, tmp_path / results.key_of(df), code_version="t", config={}, wall_seconds=0.0)
    path.write_bytes(path.read_bytes()[:100])
    rc, lines = _cli("report", "--results", tmp_path)
    _one_error_line(rc, lines, str(path), "differ from the digest recorded when it was written")


def test_a_failed_write_is_one_line_naming_the_file_and_leaves_nothing(tmp_path):
    """A file-size limit (as a full disk) while the figures are written."""
    ep = dict(returns=np.zeros((2, 3)), success=np.zeros((2, 3), bool), lengths=np.full((2, 3), 16))
    df = results.frame(
        ep, method="random", seed=0, preset="cpu", protocol="exploration", eval_benchmark="4rooms-trivial"
    )
    results.write(df, tmp_path / "results" / results.key_of(df), code_version="t", config={}, wall_seconds=0.0)
    assert _cli("figures", "--results", tmp_path / "results", "--out", tmp_path / "warm")[0] == 0  # font cache
    out = tmp_path / "figs"
    rc, lines = _cli("figures", "--results", tmp_path / "results", "--out", out, file_limit_kb=10)
    first = figures.outputs(next(iter(figures.FIGURES)))[0]
    _one_error_line(rc, lines, str(out / first), "cannot write", "File too large")
    assert not out.exists() or not any(out.iterdir())  # nothing half-written
    assert not [p for p in tmp_path.iterdir() if "rendering" in p.name]  # nor a staging folder


def test_a_failed_checkpoint_write_is_one_line_naming_the_checkpoint(tmp_path):
    # the tiny benchmark from the tests' cache; no compilation cache (its own writes would meet the limit first)
    env = {"ULEE_DATA_DIR": str(ROOT / ".pytest_cache" / "data"), "JAX_ENABLE_COMPILATION_CACHE": "false"}
    run_dirs.load_splits(config.preset("rl2", "tiny"))  # its cache is written here first, without a limit
    out = tmp_path / "run"
    rc, lines = _cli(
        "train", "--method", "rl2", "--preset", "tiny", "--out", out, "--no-progress", env=env, file_limit_kb=40
    )
    _one_error_line(rc, lines, str(out / "checkpoints"), "cannot write checkpoint 1", "File too large")
    assert not (out / "done.json").exists() and run_dirs.checkpoint_steps(out) == []  # nothing half-written


def test_files_get_the_umask_mode_and_debug_keeps_the_traceback(tmp_path):
    umask = os.umask(0o022)
    os.umask(umask)
    path = io.write_json({"a": 1}, tmp_path / "x.json")
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask == io.FILE_MODE  # not mkstemp's 0600
    rc, lines = _cli("figures", "--results", tmp_path / "nowhere", "--debug")
    assert rc == 1 and lines[0].startswith("Traceback") and "NoResultsError" in lines[-1]


# ---- configuration ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", ["4.7", "1e400", "inf", "nan", "four"])
def test_an_integer_field_refuses_a_non_integer_or_non_finite_value(value):
    with pytest.raises(ValueError, match=rf"field 'num_envs' expects an integer, got '{value}'"):
        config.preset("rl2", "tiny", num_envs=value)


def test_integer_fields_written_as_numbers_still_parse():
    assert config.preset("rl2", "tiny", num_envs="8").num_envs == 8
    assert config.preset("rl2", "tiny", total_steps="1e6").total_steps == 1_000_000
    assert config.preset("rl2", "tiny", total_steps=2048.0).total_steps == 2048
    with pytest.raises(ValueError, match="expects an integer, got '4.5'"):
        config.preset("rl2", "tiny", num_envs=4.5)
    with pytest.raises(ValueError, match="'ppo.lr'|field 'lr' expects a finite number"):
        config.preset("rl2", "tiny", **{"ppo.lr": "inf"})


def test_train_and_pipeline_refuse_bad_values_in_one_line():
    rc, lines = _cli("train", "--method", "rl2", "--preset", "tiny", "--out", "unused", "--set", "num_envs=4.7")
    _one_error_line(rc, lines, "field 'num_envs' expects an integer, got '4.7'")
    rc, lines = _cli("pipeline", "--preset", "cpu", "--devices", 3, "--dry-run")
    _one_error_line(rc, lines, "--devices 3", "[1, 2, 4, 8, 16]")


def test_the_pipelines_device_rule_is_the_configs():
    for preset in config.PRESETS:
        envs = plans.minibatch_envs(preset)
        per_minibatch = set()
        for method in ("rl2", "ulee", "diayn", "ppo", "rnd", "finetune_meta", "finetune_diayn"):
            cfg = config.preset(method, preset, **({"init_from": "a-run"} if method.startswith("finetune") else {}))
            per_minibatch.add(cfg.batch_envs // cfg.ppo.num_minibatches)
        assert np.gcd.reduce(sorted(per_minibatch)) == envs, (preset, per_minibatch)


# ---- pipelines on Snakemake, as real processes ----------------------------------------------------------------

FAKE = str(Path(__file__).parent / "fake_notebooks.py") + ":record"
PIPELINE = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from ulee_core import cli, pipeline

    cwd, only, action = Path(sys.argv[1]), [t for t in sys.argv[2].split(",") if t], sys.argv[3]
    log = lambda *a: print(*a, flush=True)
    sys.exit(cli.run(lambda argv: pipeline.run("tiny", cwd=cwd, only=only or None, log=log, action=action) and 0))
    """
)


def _pipeline(cwd: Path, only=(), action: str = FAKE) -> subprocess.Popen:
    """A pipeline in a process (and session: a terminal's job) of its own."""
    cmd = [sys.executable, "-u", "-c", PIPELINE, str(cwd), ",".join(only), action]
    return subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )  # fmt: skip


def _ran(cwd: Path) -> list[str]:
    calls = cwd / "calls.jsonl"
    return [json.loads(line)["task"] for line in calls.read_text().splitlines()] if calls.exists() else []


def _wait_for(cond, proc: subprocess.Popen):
    """Until cond() holds, however slow the machine: fails only if `proc` ended without making it true."""
    while not cond():
        assert proc.poll() is None or cond(), proc.communicate()
        time.sleep(0.05)


def _kill_all(proc: subprocess.Popen) -> None:
    """SIGKILL to a process and every process under it (a lost machine), its own-session kernels included."""
    import psutil

    for p in [psutil.Process(proc.pid), *psutil.Process(proc.pid).children(recursive=True)]:
        with contextlib.suppress(psutil.Error):
            p.kill()
    proc.communicate()


def _snakemake_locked(cwd: Path) -> bool:
    return any((cwd / ".snakemake" / "locks").glob("*"))


def test_a_second_pipeline_or_snakemake_on_one_working_directory_is_refused_and_the_first_runs_on(tmp_path):
    held = "pretrain-ulee-f_counts-seed0"
    (tmp_path / "hold").write_text(held)
    first = _pipeline(tmp_path, [held, "evaluate-ulee-f_counts-seed0"])
    _wait_for(lambda: (tmp_path / "holding").exists(), first)
    # our lock: a second pipeline says so at once
    with pytest.raises(cli.UserError, match="another `python -m ulee_core.pipeline` is running in"):
        from ulee_core import pipeline

        pipeline.run("tiny", cwd=tmp_path, only=["evaluate-random-seed0"], action=FAKE, log=lambda *_: None)
    # Snakemake's: a plain snakemake on the same directory is refused by it
    plain = subprocess.run(
        [sys.executable, "-m", "snakemake", "-s", str(ROOT / "workflow" / "Snakefile"), "-d", str(tmp_path)]
        + ["--cores", "2", "--config", "preset=tiny", f"action={FAKE}"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
    assert plain.returncode != 0 and "LockException" in plain.stdout + plain.stderr, plain.stderr[-2000:]
    (tmp_path / "release").write_text("")
    out, err = first.communicate()
    assert first.returncode == 0, err[-3000:]
    assert _ran(tmp_path) == [held, "evaluate-ulee-f_counts-seed0"]  # each once, nothing from the refused ones
    assert not _snakemake_locked(tmp_path) and not (tmp_path / ".snakemake" / "ulee-pipeline.owner").exists()


def test_a_killed_pipeline_leaves_its_lock_and_a_rerun_clears_it_and_runs_only_what_is_left(tmp_path):
    """SIGKILL to every process of a pipeline (a lost machine): Snakemake's lock stays behind with our owner
    file; the next pipeline releases it (nobody holds our flock) and runs the unfinished task again, and only
    what is left."""
    held = "evaluate-ulee-f_counts-seed0"
    (tmp_path / "hold").write_text(held)
    first = _pipeline(tmp_path, [held])
    _wait_for(lambda: (tmp_path / "holding").exists(), first)
    _kill_all(first)
    assert _snakemake_locked(tmp_path) and (tmp_path / ".snakemake" / "ulee-pipeline.owner").exists()
    records = tmp_path / "results" / "records" / "tiny"
    assert not (records / f"{held}.done.json").exists()
    (tmp_path / "hold").unlink()
    again = _pipeline(tmp_path, [held])
    out, err = again.communicate()
    assert again.returncode == 0, err[-3000:]
    assert _ran(tmp_path) == ["pretrain-ulee-f_counts-seed0", held]  # the held task once it was let run
    assert (records / f"{held}.done.json").exists() and not _snakemake_locked(tmp_path)


def test_cli_describes_an_os_error_by_its_file():
    def boom(argv):
        raise FileNotFoundError(2, "No such file or directory", "/x/y.parquet")

    assert cli.describe(FileNotFoundError(2, "No such file or directory", "/x/y.parquet")).startswith("/x/y.parquet")
    assert cli.run(boom, []) == 2


def test_a_results_file_in_the_wrong_place_is_an_error_naming_the_field(tmp_path):
    """A tiny exploration file copied under a cpu file's name once read as the cpu run (report: 'per seed inf')."""
    ep = dict(returns=np.zeros((2, 3)), success=np.zeros((2, 3), bool), lengths=np.full((2, 3), 16))
    key = dict(method="ulee", ablation="adversarial+bounded", benchmark="4rooms-trivial", goal_mapping="f_counts")
    tiny = results.frame(ep, **key, seed=0, preset="tiny", protocol="exploration", train_steps=768,
                    eval_benchmark="4rooms-trivial")  # fmt: skip
    cpu = tiny.assign(preset="cpu", train_steps=np.int64(31457280))
    place = tmp_path / results.key_of(cpu)
    cases = {  # what was copied there -> the field the error must name
        "preset": tiny,
        "seed": cpu.assign(seed=np.int64(1)),
        "train_steps (the budget)": cpu.assign(train_steps=np.int64(10485760)),
        "method/ablation": cpu.assign(ablation="adversarial+uniform"),
        "protocol": cpu.assign(protocol="adaptation"),
    }
    for field, df in cases.items():
        results.write(df, place, code_version="t", config={}, wall_seconds=0.0)
        with pytest.raises(results.SchemaError, match=re.escape(f"does not hold the results its place names: {field}")):
            results.read(place)
    results.write(cpu, place, code_version="t", config={}, wall_seconds=0.0)
    assert len(results.read(place)) == 6  # in its own place it reads
    elsewhere = results.write(
        tiny, tmp_path / "quick" / "random.parquet", code_version="t", config={}, wall_seconds=0.0
    )
    assert len(results.read(elsewhere)) == 6  # an --out outside the keyed layout has no place to disagree with
    results.write(tiny, place, code_version="t", config={}, wall_seconds=0.0)
    rc, lines = _cli("report", "--results", tmp_path, "--preset", "cpu")
    _one_error_line(rc, lines, str(place), "preset")


def test_a_training_or_calibration_file_in_the_wrong_place_is_an_error(tmp_path):
    from ulee_core import calibration_results as calibration_results
    from ulee_core import training_results as training_results

    rows = pd.DataFrame(dict(batch=[1, 2], train_steps=[10, 20], env_steps=[12, 24], loss=[0.5, 0.4]))
    ident = dict(method="ulee", ablation="adversarial+bounded", benchmark="4rooms-trivial", goal_mapping="f_counts")
    one = training_results.frame(rows, **ident, seed=1, preset="cpu")
    path = training_results.write(one, tmp_path, code_version="t", config={}, run_dir="r")
    wrong = path.with_name(path.name.replace("seed1", "seed0"))
    shutil.copy(path, wrong)
    with pytest.raises(results.SchemaError, match="no digest"):  # copied in by hand: unverified
        training_results.read(wrong)
    io.record_digest(wrong)  # even with a digest, its rows are another run's
    with pytest.raises(results.SchemaError, match="does not hold the run its place names: seed"):
        training_results.read(wrong)
    cal = calibration_results.frame([0.5], [0.4], batch=8, train_steps=80, lower_bound=0.1, upper_bound=0.9,
                                    **ident, seed=0, preset="cpu", schedule="buffer10-epochs4-mb8")  # fmt: skip
    cpath = calibration_results.write(cal, tmp_path, code_version="t", config={}, run_dir="r")
    other = cpath.with_name(cpath.name.replace("buffer10-epochs4-mb8", "buffer5-epochs2-mb8"))
    shutil.copy(cpath, other)
    io.record_digest(other)
    with pytest.raises(results.SchemaError, match="does not hold the run its place names: schedule"):
        calibration_results.read(other)


def test_every_flipped_bit_of_a_results_file_is_an_error_naming_it(tmp_path):
    """Parquet's own checks let a third of single-bit flips read back as other data; the digest catches all."""
    rng = np.random.default_rng(0)
    ep = dict(returns=rng.uniform(0, 1, (16, 20)), success=rng.uniform(0, 1, (16, 20)) > 0.5,
              lengths=rng.integers(1, 256, (16, 20)))  # fmt: skip
    df = results.frame(
        ep, method="random", seed=0, preset="cpu", protocol="exploration", eval_benchmark="4rooms-trivial"
    )
    path = results.write(df, tmp_path / results.key_of(df), code_version="t", config={}, wall_seconds=0.0)
    good = path.read_bytes()
    want = results.read(path)
    positions = np.unique(np.linspace(0, len(good) * 8 - 1, 300).astype(int))  # spread over the whole file
    outcomes = {"error naming the file": 0, "data unchanged": 0}
    for bit in positions:
        bad = bytearray(good)
        bad[bit // 8] ^= 1 << (bit % 8)
        path.write_bytes(bytes(bad))
        try:
            got = results.read(path)
        except results.SchemaError as e:
            assert str(path) in str(e)
            outcomes["error naming the file"] += 1
            continue
        pd.testing.assert_frame_equal(got, want)  # never other data
        outcomes["data unchanged"] += 1
    assert outcomes["error naming the file"] == len(positions)  # a whole-file digest: no flip goes unnoticed
    path.write_bytes(good)
    (path.parent / "digests.json").unlink()  # without its digest the file is unverified: named, not read
    with pytest.raises(results.SchemaError, match="no digest"):
        results.read(path)
    results.record_digests(tmp_path, "cpu", log=lambda *_: None)  # what the committed files got once
    pd.testing.assert_frame_equal(results.read(path), want)


def test_every_command_line_error_is_one_line_argparse_included(tmp_path):
    """`evaluate --runs 0` once printed argparse's usage block; `report --results resluts` named a benchmark."""
    for module, args, fragment in (
        ("evaluate", ["exploration", "--policy", "random", "--runs", "0", "--out", tmp_path / "x.parquet"], "--runs"),
        ("evaluate", ["exploration", "--policy", "random", "--episodes", "-1", "--out", tmp_path / "x.parquet"],
         "--episodes"),
        ("figures", ["--preset", "gpu"], "--preset"),
        ("report", ["--results", tmp_path / "resluts"], f"--results {tmp_path / 'resluts'}: no such directory"),
        ("report", ["--results", tmp_path, "--preset", "paper"], "no results of preset 'paper'"),
    ):  # fmt: skip
        rc, lines = _cli(module, *args)
        _one_error_line(rc, lines, fragment)
        assert not any("usage:" in x for x in lines)


def test_a_report_section_that_fails_ends_the_report_with_exit_2(tmp_path):
    """An unreadable adaptation file was printed inside the Fig. 3a section, and the report exited 0."""
    ep = dict(returns=np.zeros((2, 3)), success=np.zeros((2, 3), bool), lengths=np.full((2, 3), 16))
    for protocol in ("exploration", "adaptation"):
        df = results.frame(
            ep, method="random", seed=0, preset="cpu", protocol=protocol, eval_benchmark="4rooms-trivial"
        )
        path = results.write(df, tmp_path / results.key_of(df), code_version="t", config={}, wall_seconds=0.0)
    path.write_bytes(path.read_bytes()[:-10])  # the adaptation file
    rc, lines = _cli("report", "--results", tmp_path)
    _one_error_line(rc, lines, str(path))
    r = subprocess.run([sys.executable, "-m", "ulee_core.report", "--results", str(tmp_path)], cwd=ROOT,
                       capture_output=True, text=True)  # fmt: skip
    assert "Fast adaptation" not in r.stdout  # the failing section printed nothing of its own
    path.unlink()  # a protocol with no results at all is said inside the report, which goes on
    r = subprocess.run([sys.executable, "-m", "ulee_core.report", "--results", str(tmp_path)], cwd=ROOT,
                       capture_output=True, text=True)  # fmt: skip
    assert r.returncode == 0 and "no adaptation results" in r.stdout


def test_a_read_only_file_system_is_said_as_such(tmp_path, monkeypatch):
    import errno as E

    class Flags:
        def __init__(self, flag):
            self.f_flag = flag

    for flag, code, said in ((os.ST_RDONLY, E.EROFS, "read-only file system"), (0, E.EACCES, "permission denied")):
        monkeypatch.setattr(os, "statvfs", lambda _p, f=flag: Flags(f))
        with pytest.raises(OSError) as err:
            io.refuse_unwritable(tmp_path / "x.parquet")
        assert err.value.errno == code and said in cli.describe(err.value) and "x.parquet" in cli.describe(err.value)
    monkeypatch.undo()
    ro = tmp_path / "ro"
    ro.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "ro", "tmpfs", str(ro)], capture_output=True).returncode:
        pytest.skip("no read-only mount on this machine: the branch above is the check")
    try:
        rc, lines = _cli("evaluate", "exploration", "--policy", "random", "--runs", "2", "--out", ro / "x.parquet")
        _one_error_line(rc, lines, str(ro / "x.parquet"), "read-only file system")
    finally:
        subprocess.run(["umount", str(ro)], capture_output=True)


INTERRUPTED_PIPELINE = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from ulee_core import cli, pipeline

    cwd, task = Path(sys.argv[1]), sys.argv[2]
    log = lambda *a: print(*a, flush=True)
    sys.exit(cli.run(lambda argv: pipeline.run("tiny", cwd=cwd, only=[task], log=log) and 0))
    """
)


def test_ctrl_c_or_sigkill_stop_the_running_notebook_and_the_pipeline_and_a_rerun_resumes(tmp_path):
    """SIGINT to the process group once let the task finish, mark it done and start the next: jupyter starts
    each kernel in a session of its own, so the terminal's Ctrl-C never reached it. Then a rerun killed by
    SIGKILL (nothing of it can clean up: Snakemake's lock and incomplete marks stay), and the run after it
    resumes the training from the checkpoint the first one left."""
    import psutil

    task = "finetune-ppo-ft1-seed0"
    run_dir = tmp_path / "runs" / "tiny"
    cmd = [sys.executable, "-u", "-c", INTERRUPTED_PIPELINE, str(tmp_path), task]
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )  # fmt: skip  (its own process group, as a terminal's job)
    # until the notebook's kernel has started training (its first checkpoint is there), or the run ended
    ckpt = lambda: any(run_dir.glob("*/checkpoint-digests/0.sha256"))
    while not ckpt() and proc.poll() is None:
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()
    kernels = psutil.Process(proc.pid).children(recursive=True)
    assert kernels  # the notebook's kernel
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal sends
    out, err = proc.communicate()
    assert proc.returncode == 130 and "error: interrupted" in err, (out, err)
    assert not any(k.is_running() and k.status() != psutil.STATUS_ZOMBIE for k in kernels)  # no kernel left behind
    records = tmp_path / "results" / "records" / "tiny"
    assert not (records / f"{task}.done.json").exists()  # the unfinished task has no marker
    assert not any((tmp_path / ".snakemake" / "locks").glob("*"))  # Snakemake's lock released on the way out
    # the rerun killed outright (SIGKILL to every process, the kernel included) once its kernel runs
    killed = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    kernel = lambda: any("ipykernel" in " ".join(p.cmdline()) for p in psutil.Process(killed.pid).children(True))
    _wait_for(kernel, killed)
    _kill_all(killed)
    assert not (records / f"{task}.done.json").exists() and any((tmp_path / ".snakemake" / "locks").glob("*"))
    rerun = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    assert (records / f"{task}.done.json").exists()
    assert "resuming" in (records / f"{task}.ipynb").read_text()  # from the checkpoint the interrupted run left


def test_a_second_process_on_a_run_directory_refuses_at_once_naming_the_holder(tmp_path):
    """Two `train` processes on one --out both started, then both failed at checkpoint 1 with orbax errors."""
    out = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from ulee_core import runs\n"
         "with runs.hold_run_dir(sys.argv[1]):\n    print('held', flush=True); time.sleep(600)", str(out)],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        rc, lines = _cli("train", "--method", "rl2", "--preset", "tiny", "--seed", 3, "--out", out, "--no-progress")
        _one_error_line(rc, lines, f"{out}: in use by host", f"pid {holder.pid}")
        assert not (out / "config.json").exists()  # refused before it touched the run
    finally:
        holder.kill()
        holder.wait()
    with run_dirs.hold_run_dir(out):  # its holder died: the lock is free again, taken over without a word
        assert f"pid {os.getpid()}" in (out / run_dirs.LOCK).read_text()
    with run_dirs.hold_run_dir(out), pytest.raises(run_dirs.RunDirInUse, match=f"pid {os.getpid()}"):
        with run_dirs.hold_run_dir(out):  # flock: another open file description is refused, even in-process
            pass


def test_the_progress_bar_says_compiling_for_the_first_chunk_not_its_speed(two_batches, tmp_path, capsys):
    driver.train(THREE, tmp_path / "run", progress=True, log=lambda *_: None)  # 3 chunks, compiled already
    bar = capsys.readouterr().err
    shown = re.findall(r"sps=([^,\]]+)", bar)
    updates = [v for i, v in enumerate(shown) if i == 0 or v != shown[i - 1]]  # tqdm may print one twice
    assert updates[0] == "compiling" and "compiling" not in updates[1:], shown  # "sps=1" before
    assert all(re.fullmatch(r"[\d,]+", v) for v in updates[1:]) and len(updates) >= 2, shown

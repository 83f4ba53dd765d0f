"""The progress lines a training task streams under the pipeline: their text by hand, the ETA, and the follower
that streams a growing file (partial lines held back, only this run's lines)."""

import threading

from ulee_core import progress as progress_lib


def test_clock_and_eta_by_hand():
    assert progress_lib.clock(0) == "0:00:00"
    assert progress_lib.clock(3725.9) == "1:02:05"
    assert progress_lib.clock(-3) == "0:00:00"
    assert progress_lib.eta_seconds(4, 32, 0, 0.0) is None  # only the compiling chunk so far
    assert progress_lib.eta_seconds(4, 32, 2, 10.0) == 140.0  # 28 left at 5 s each
    assert progress_lib.eta_seconds(32, 32, 30, 150.0) == 0.0


def test_a_batch_line_names_task_batch_speed_eta_and_the_finite_headline_metrics():
    line = progress_lib.batch_line("t", 3, 32, None, None, {"episodes/return": 0.41234, "x": float("nan")})
    assert line == "t: batch 3/32 sps compiling eta ? episodes/return 0.412"
    line = progress_lib.batch_line("t", 8, 32, 12345.6, 3725.0, {"a/b": 1.5e-4, "c": 2.0})
    assert line == "t: batch 8/32 sps 12,346 eta 1:02:05 a/b 0.00015 c 2"
    assert progress_lib.batch_line("t", 1, 2, 10.0, 0.0, {}) == "t: batch 1/2 sps 10 eta 0:00:00"


def test_use_log_points_this_process_at_the_file_named_by_the_task(tmp_path, monkeypatch):
    monkeypatch.delenv(progress_lib.LOG_ENV, raising=False)
    monkeypatch.delenv(progress_lib.TASK_ENV, raising=False)
    assert progress_lib.log_path() is None
    progress_lib.append("nowhere")  # no log: nothing written, no error
    progress_lib.use_log(tmp_path / "pretrain-ulee-seed0.log")
    assert progress_lib.log_path() == tmp_path / "pretrain-ulee-seed0.log"
    assert __import__("os").environ[progress_lib.TASK_ENV] == "pretrain-ulee-seed0"
    progress_lib.append("one\n")
    progress_lib.append("two")
    assert (tmp_path / "pretrain-ulee-seed0.log").read_text() == "one\ntwo\n"
    progress_lib.use_log("")
    assert progress_lib.log_path() is None


def test_the_follower_streams_whole_lines_of_this_run_only_and_the_rest_at_its_end(tmp_path):
    path = tmp_path / "task.log"
    path.write_text("an earlier run's line\n")
    got, seen = [], threading.Event()

    def write(line):
        got.append(line)
        seen.set()

    with progress_lib.Follow(path, write, poll=0.01):
        with open(path, "a") as f:
            f.write("first\nsec")  # a line half written is held back
            f.flush()
            seen.wait()  # the follower polls every 10 ms (a hang is the suite-wide timeout's to catch)
            assert got == ["first"]
            f.write("ond\n")
            f.write("last, never polled\n")
    assert got == ["first", "second", "last, never polled"]  # the end reads what is left


def test_the_follower_of_a_file_that_appears_later_reads_it_from_the_start(tmp_path):
    path = tmp_path / "late.log"
    got = []
    with progress_lib.Follow(path, got.append, poll=0.01):
        path.write_text("a\nb\n")
    assert got == ["a", "b"]

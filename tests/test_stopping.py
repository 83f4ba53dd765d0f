"""The pipeline's claims and its stopping, on plain processes (no notebook, no JAX): who holds a task, which claim
is taken over, that Ctrl-C / SIGTERM stop every child (one that ignores SIGTERM included) and leave the handlers
as they were. The notebook-level versions are in test_faults.py."""

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

from ulee_core import pipeline, schedule

# a child that notes each SIGTERM in a file, then exits (polite) or goes on (stubborn: only SIGKILL ends it);
# its exit status is not ours to read (psutil reaps the children it stops)
CHILD = """
import signal, sys, time
def noted(signum, frame):
    open(sys.argv[1], "a").write("term\\n")
    if sys.argv[2] == "polite":
        sys.exit(0)
signal.signal(signal.SIGTERM, noted)
print("ready", flush=True)
time.sleep(600)
"""


def _child(note, how: str = "polite") -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(note), how], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"  # its handler is in place
    return p


def _gone(pid: int) -> bool:
    import psutil

    return not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE


def test_a_claim_is_this_workers_once_and_a_live_one_is_respected(tmp_path):
    old = os.umask(0o027)
    try:
        assert schedule.claim(tmp_path / "records", "a")  # the folder is created
    finally:
        os.umask(old)
    path = tmp_path / "records" / "a.claim"
    held = json.loads(path.read_text())
    assert held["host"] == socket.gethostname() and held["pid"] == os.getpid()
    assert abs(held["time"] - time.time()) < 3600
    assert path.stat().st_mode & 0o777 == 0o640  # 0o666 under the umask, like every other file
    assert not schedule.claim(tmp_path / "records", "a")  # held by a live process (this one)
    assert json.loads(path.read_text()) == held


def test_a_dead_workers_claim_or_a_silent_hosts_is_taken_over_a_fresh_one_elsewhere_is_not(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    here, records = socket.gethostname(), tmp_path
    (records / "dead.claim").write_text(json.dumps(dict(host=here, pid=dead.pid, time=0)))
    assert schedule.claim(records, "dead")
    assert json.loads((records / "dead.claim").read_text())["pid"] == os.getpid()

    (records / "far.claim").write_text(json.dumps(dict(host="elsewhere", pid=dead.pid, time=0)))
    assert not schedule.claim(records, "far")  # another host's pid says nothing here: fresh, so it holds
    assert not schedule.claim(records, "far", stale_after=30.0)
    old = time.time() - 60
    os.utime(records / "far.claim", (old, old))  # its heartbeat stopped a minute ago
    assert not schedule.claim(records, "far", stale_after=120.0)
    assert schedule.claim(records, "far", stale_after=30.0)

    (records / "garbled.claim").write_text("{not json")
    assert not schedule.claim(records, "garbled")  # unreadable: never taken on a guess
    (records / "empty.claim").write_text("")  # being written by its worker right now
    assert not schedule.claim(records, "empty")


def test_alive_knows_a_running_process_from_a_finished_one():
    assert schedule._alive(os.getpid())
    done = subprocess.Popen([sys.executable, "-c", "pass"])
    done.wait()
    assert not schedule._alive(done.pid)
    assert not schedule._alive(0) and not schedule._alive(-1)  # never a process group or "every process"


def test_alive_only_asks_and_counts_pid_1_and_another_users_process_as_alive(monkeypatch):
    # the child takes every signal's default action, SIGHUP too (a run under nohup would ignore it otherwise)
    code = "import signal as s, time; s.signal(s.SIGHUP, s.SIG_DFL); print('ready', flush=True); time.sleep(60)"
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "ready"
    try:
        assert schedule._alive(child.pid)
        time.sleep(0.2)
        assert child.poll() is None  # signal 0 only asks: the process was not signalled
    finally:
        child.kill()
        child.wait()
    assert schedule._alive(1)  # init: the lowest real pid
    monkeypatch.setattr(schedule.os, "kill", lambda pid, sig: (_ for _ in ()).throw(PermissionError()))
    assert schedule._alive(12345)  # exists, but belongs to another user: not ours to declare dead


def test_claims_in_a_new_nested_folder_a_pidless_claim_here_and_the_staleness_boundary(tmp_path, monkeypatch):
    assert schedule.claim(tmp_path / "a" / "b", "t")  # both folders created
    here = socket.gethostname()
    (tmp_path / "nopid.claim").write_text(json.dumps(dict(host=here)))  # no pid: no live worker here holds it
    assert schedule.claim(tmp_path, "nopid")
    now = 1_700_000_000.0
    (tmp_path / "edge.claim").write_text(json.dumps(dict(host="elsewhere", pid=1)))
    os.utime(tmp_path / "edge.claim", (now - 100.0, now - 100.0))
    monkeypatch.setattr(schedule.time, "time", lambda: now)
    assert not schedule.claim(tmp_path, "edge", stale_after=100.0)  # exactly stale_after old: still held
    assert schedule.claim(tmp_path, "edge", stale_after=99.5)


def test_a_claim_that_comes_back_after_each_take_over_is_never_ours(tmp_path, monkeypatch):
    # another worker re-claims the task between our take-over and our own claim, every time: we give up
    (tmp_path / "race.claim").write_text(json.dumps(dict(host="elsewhere", pid=1)))
    old = time.time() - 600
    os.utime(tmp_path / "race.claim", (old, old))
    monkeypatch.setattr(schedule.Path, "unlink", lambda self, missing_ok=False: None)  # it is back at once
    assert not schedule.claim(tmp_path, "race", stale_after=30.0)


def test_kill_children_stops_every_child_the_stubborn_one_by_sigkill(tmp_path):
    polite, stubborn = _child(tmp_path / "polite"), _child(tmp_path / "stubborn", "stubborn")
    pipeline.kill_children(grace=1.0)
    assert _gone(polite.pid) and _gone(stubborn.pid)
    assert (tmp_path / "polite").read_text() == "term\n"  # asked first
    assert (tmp_path / "stubborn").read_text() == "term\n"  # asked, refused, and still ended: killed


STOPPER = textwrap.dedent(
    """
    import os, signal, subprocess, sys, time
    from ulee_core import pipeline
    sig = getattr(signal, sys.argv[1])
    default_int = signal.getsignal(signal.SIGINT)
    default_term = signal.getsignal(signal.SIGTERM)
    import psutil
    child = subprocess.Popen([sys.executable, "-c", "import time; print('ready', flush=True); time.sleep(600)"],
                             stdout=subprocess.PIPE, text=True)
    child.stdout.readline()
    try:
        with pipeline.stop_on_signals():
            os.kill(os.getpid(), sig)
            time.sleep(600)
        print("not stopped")
    except KeyboardInterrupt as e:
        print("stopped", e.args[0], not psutil.pid_exists(child.pid), flush=True)
    print("restored", signal.getsignal(signal.SIGINT) is default_int, signal.getsignal(signal.SIGTERM) is default_term)
    """
)


def test_ctrl_c_and_sigterm_stop_the_block_and_its_children_and_the_handlers_come_back(tmp_path):
    for name in ("SIGINT", "SIGTERM"):
        out = subprocess.run(
            [sys.executable, "-c", STOPPER, name], capture_output=True, text=True, cwd=pipeline.ROOT, check=True
        ).stdout.split("\n")
        assert out[0] == f"stopped {name} True", out  # interrupted, the child gone with it
        assert out[1] == "restored True True", out


def test_outside_the_main_thread_stop_on_signals_changes_nothing():
    import threading

    seen = []

    def body():
        before = signal.getsignal(signal.SIGINT)
        with pipeline.stop_on_signals():
            seen.append(signal.getsignal(signal.SIGINT) is before)

    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert seen == [True]

"""The pipeline's stopping, on plain processes (no notebook, no JAX): Ctrl-C / SIGTERM stop every child (one that
ignores SIGTERM included) and leave the handlers as they were. The notebook-level versions, and two pipelines
on one working directory, are in test_faults.py."""

import signal
import subprocess
import sys
import textwrap

from ulee_core import pipeline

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


def test_kill_children_stops_every_child_the_stubborn_one_by_sigkill(tmp_path):
    polite, stubborn = _child(tmp_path / "polite"), _child(tmp_path / "stubborn", "stubborn")
    pipeline.kill_children(grace=1.0)
    assert _gone(polite.pid) and _gone(stubborn.pid)
    assert (tmp_path / "polite").read_text() == "term\n"  # asked first
    assert (tmp_path / "stubborn").read_text() == "term\n"  # asked, refused, and still ended: killed


# a child that starts a grandchild in a session of its own (as jupyter starts a notebook's kernel) and prints its pid
PARENT = """
import subprocess, sys, time
g = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"], start_new_session=True)
print(g.pid, flush=True)
time.sleep(600)
"""


def test_kill_children_stops_the_grandchildren_too_a_kernel_in_a_session_of_its_own(tmp_path):
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE, text=True)
    grandchild = int(parent.stdout.readline())
    pipeline.kill_children(grace=1.0)
    assert _gone(parent.pid) and _gone(grandchild)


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

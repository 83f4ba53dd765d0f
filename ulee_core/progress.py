"""Progress of a long task as plain lines: under the pipeline, a training notebook's kernel appends one line per
chunk to a log file the pipeline names (the notebook parameter progress_log, held in ULEE_PROGRESS_LOG for the
driver), and the pipeline streams that file to the terminal while the notebook runs (papermill shows nothing
until a notebook ends). Outside the pipeline nothing is written here: the notebook's own progress bar is the
display. No JAX.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

LOG_ENV = "ULEE_PROGRESS_LOG"  # the file a kernel appends its progress lines to (set by pipeline.execute)
TASK_ENV = "ULEE_TASK"  # the task name the lines start with


def bar(**kwargs):
    """A tqdm progress bar: the notebook widget where ipywidgets is installed, else the plain text bar (tqdm.auto
    without ipywidgets warns "IProgress not found" in every notebook, then falls back to the same text bar)."""
    try:
        import ipywidgets  # noqa: F401
        from tqdm.auto import tqdm
    except ImportError:
        from tqdm.std import tqdm
    return tqdm(**kwargs)


def use_log(path, task: str | None = None) -> None:
    """Make this process (a notebook's kernel) write its progress lines to `path` (the pipeline's parameter
    progress_log), each starting with `task` (default: the file's stem, the task name). "" = none."""
    if not path:
        os.environ.pop(LOG_ENV, None)
        return
    os.environ[LOG_ENV] = str(Path(path).absolute())
    os.environ[TASK_ENV] = task or Path(path).stem


def log_path() -> Path | None:
    """The progress log this process writes to, or None (not under the pipeline)."""
    path = os.environ.get(LOG_ENV)
    return Path(path) if path else None


def clock(seconds: float) -> str:
    """Seconds as h:mm:ss (rounded down), e.g. 3725.9 -> "1:02:05"."""
    s = max(int(seconds), 0)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def eta_seconds(done: int, total: int, timed_batches: int, timed_seconds: float) -> float | None:
    """Seconds left at the rate of the batches timed so far (the first chunk, which compiles, is not timed);
    None before any batch is timed."""
    if timed_batches <= 0:
        return None
    return (total - done) * timed_seconds / timed_batches


def batch_line(task: str, done: int, total: int, sps: float | None, eta: float | None, metrics: dict) -> str:
    """One line: task, batch/total, steps/s ("compiling" while the first chunk compiles), ETA and the method's
    headline metrics (those present and finite, 3 significant digits)."""
    speed = "compiling" if sps is None else f"{sps:,.0f}"
    when = "?" if eta is None else clock(eta)
    shown = " ".join(f"{k} {v:.3g}" for k, v in metrics.items() if v == v and v is not None)
    return f"{task}: batch {done}/{total} sps {speed} eta {when}" + (f" {shown}" if shown else "")


def append(line: str, path: Path | None = None) -> None:
    """Append one line to the progress log (no-op when there is none); a line is written whole or not at all
    as far as a reader polling the file can tell (one write of a short line)."""
    path = log_path() if path is None else path
    if path is None:
        return
    with open(path, "a") as f:
        f.write(line.rstrip("\n") + "\n")


class Follow:
    """Streams the lines appended to `path` to `write` from a thread, until stopped (then the rest is read)."""

    def __init__(self, path: Path, write, poll: float = 1.0):
        self.path, self.write, self.poll = Path(path), write, poll
        self._stop = threading.Event()
        self._offset = 0
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _drain(self) -> None:
        if not self.path.exists():
            return
        with open(self.path, "rb") as f:
            f.seek(self._offset)
            while True:
                line = f.readline()
                if not line.endswith(b"\n"):  # a line still being written: read it next time
                    break
                self._offset += len(line)
                self.write(line.decode(errors="replace").rstrip("\n"))

    def _run(self) -> None:
        while not self._stop.wait(self.poll):
            self._drain()

    def __enter__(self):
        self._offset = self.path.stat().st_size if self.path.exists() else 0  # only this run's lines
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self._drain()
        return False

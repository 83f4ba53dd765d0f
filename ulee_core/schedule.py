"""Who runs which task when: one worker's pass over its pending tasks (plan order, dependencies first, `--jobs`
at once) and the claims that let many workers share one plan (an exclusive-create claim file beside each
task's marker, refreshed while the task runs, taken over when its worker died)."""

from __future__ import annotations

import concurrent.futures as cf
import json
import os
import socket
import sys
import time
from pathlib import Path

from ulee_core import progress as progress_lib
from ulee_core.plans import Task

STALE_CLAIM_SECONDS = 3600.0  # a claim its worker has not refreshed for this long is taken over (a dead host)


def claim(records: Path, name: str, stale_after: float = STALE_CLAIM_SECONDS) -> bool:
    """Atomically claim a task for this worker (O_CREAT | O_EXCL on a shared file system). A claim left by a
    dead process of this host, or one not refreshed (heartbeat) for stale_after seconds, is taken over; a live
    one is respected."""
    path = records / f"{name}.claim"
    records.mkdir(parents=True, exist_ok=True)
    me = dict(host=socket.gethostname(), pid=os.getpid(), time=time.time())
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)  # the umask applies, as open()
        except FileExistsError:
            try:
                other = json.loads(path.read_text() or "{}")
                age = time.time() - path.stat().st_mtime
            except (OSError, json.JSONDecodeError):
                return False
            dead_here = other.get("host") == me["host"] and not _alive(int(other.get("pid", -1)))
            if dead_here or age > stale_after:
                path.unlink(missing_ok=True)  # its worker died (or its host went silent): take it over
                continue
            return False
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        return True
    return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return pid > 0


class Schedule:
    """One worker's pass over its pending tasks: in plan order, each once its dependencies are done here,
    claimed before it runs, skipped when another worker's marker appears, waited for while another worker
    holds it."""

    def __init__(self, pending: list[Task], every: list[str], records: Path, force: bool, sharded: bool, log):
        self.pending, self.every, self.records = pending, every, records
        self.force, self.sharded, self.log = force, sharded, log
        self.names = {t.name for t in pending}
        self.done: set[str] = set()
        self.skipped: set[str] = set()
        self.held: set[str] = set()  # claimed by another worker: waited for (its marker, or its claim taken over)
        self.rerun = {t.name for t in pending if self.is_done(t.name)}  # --force, a lost run, the figures
        self.bar = None

    def is_done(self, name: str) -> bool:
        return (self.records / f"{name}.done.json").exists()

    def blocked(self, t: Task) -> bool:
        """A dependency that cannot run here."""
        return any(d in self.skipped for d in t.after)

    def ready_to_run(self, t: Task) -> bool:
        if t.notebook == "figures" and self.sharded:  # every share's results first
            return all(self.is_done(n) for n in self.every if n != t.name)
        return all(d not in self.names or d in self.done for d in t.after)

    def finished_elsewhere(self, name: str) -> bool:
        """Another worker ran it since this worker listed its tasks: its marker is there (never with --force)."""
        if self.force or name in self.rerun or not self.is_done(name):
            return False
        self.done.add(name)
        self.held.discard(name)
        self.bar.update(1)
        self.log(f"  {name}: done by another worker")
        return True

    def run(self, jobs: int, execute_task, claim_poll: float, stale_claim: float, label: str) -> list[dict]:
        markers: list[dict] = []
        self.bar = progress_lib.bar(total=len(self.pending), unit="task", desc=f"reproduce ({label})", file=sys.stderr)
        pool = cf.ThreadPoolExecutor(max_workers=jobs)
        running: dict = {}
        try:
            while len(self.done) + len(self.skipped) < len(self.pending):
                self._start_ready(pool, running, jobs, execute_task, stale_claim)
                if not running:
                    if self.held:  # only other workers' tasks (or their dependents) are left: look again later
                        time.sleep(claim_poll)
                    continue
                finished, _ = cf.wait(running.values(), timeout=claim_poll, return_when=cf.FIRST_COMPLETED)
                for name in running:  # heartbeat: a claim refreshed while its task runs is never taken as stale
                    try:
                        os.utime(self.records / f"{name}.claim")
                    except OSError:
                        pass
                for name, fut in list(running.items()):
                    if fut in finished:
                        try:
                            marker = fut.result()  # a failed notebook raises here: its record shows the cell
                        finally:
                            (self.records / f"{name}.claim").unlink(missing_ok=True)
                        markers.append(marker)
                        self.done.add(name)
                        del running[name]
                        self.bar.update(1)
                        self.log(f"  {name}: {marker['seconds']:.0f}s")
        except KeyboardInterrupt:  # stop_on_signals killed the kernels: release the claims, start nothing new
            for name in running:
                (self.records / f"{name}.claim").unlink(missing_ok=True)
            pool.shutdown(wait=False, cancel_futures=True)
            self.bar.close()
            raise
        except BaseException:  # a failed notebook: the others running finish first, as they always did
            pool.shutdown()
            self.bar.close()
            raise
        pool.shutdown()
        self.bar.close()
        return markers

    def _start_ready(self, pool, running: dict, jobs: int, execute_task, stale_claim: float) -> None:
        """Submit every task that may start now, in plan order, while fewer than `jobs` run."""
        for t in self.pending:
            if t.name in self.done or t.name in self.skipped or t.name in running or self.finished_elsewhere(t.name):
                continue
            last = t.notebook == "figures" and self.sharded
            settled = lambda o: o is t or o.name in self.done or o.name in self.skipped
            if last and not all(settled(o) for o in self.pending):
                continue  # decided once this share's own tasks are through
            if self.blocked(t) or (last and not self.ready_to_run(t)):
                self.skipped.add(t.name)
                why = "a dependency runs elsewhere" if self.blocked(t) else "other shares' tasks are not done yet"
                self.log(f"  {t.name}: not run here ({why}); run `--only {t.name}` once they are")
                continue
            if len(running) < jobs and self.ready_to_run(t):
                if not claim(self.records, t.name, stale_claim):
                    if t.name not in self.held:
                        self.log(
                            f"  {t.name}: claimed by another worker ({self.records / (t.name + '.claim')}); waiting"
                        )
                    self.held.add(t.name)
                    continue
                if self.finished_elsewhere(t.name):  # it ended between the marker check and the claim
                    (self.records / f"{t.name}.claim").unlink(missing_ok=True)
                    continue
                self.held.discard(t.name)
                running[t.name] = pool.submit(execute_task, t)

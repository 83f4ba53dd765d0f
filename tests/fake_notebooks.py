"""Job actions for tests of the pipeline on Snakemake (the config's `action`, loaded by file path in each job's
process): a fake notebook that notes its call in <cwd>/calls.jsonl, leaves what a finished task leaves (its
marker; a pre-training's run directory with the checkpoint its readers read) and, when told by a file in cwd,
crashes once (crash_once: a task name) or waits (hold: a task name, until a file `release` appears; it says
so in a file `holding`)."""

import json
import os
import time
from pathlib import Path

from ulee_core import io, plans, workflow


def _leave_run_dir(task, cwd: Path) -> None:
    """What a finished pre-training leaves besides its marker: the run directory its readers read, with the
    digest of the checkpoint of its stage."""
    if task.notebook != "pretrain":
        return
    preset = task.params["preset"]
    for t in plans.tasks_for(plans.PLANS[preset]):
        read = workflow.reads(t)
        if task.name in t.after and read:
            digest = Path(cwd) / read[1] / workflow.DIGEST_DIR / f"{workflow.stage_batches(task, preset)}.sha256"
            digest.parent.mkdir(parents=True, exist_ok=True)
            digest.write_text("fake")
            (Path(cwd) / read[1] / "done.json").write_text("{}")


def record(task, records: Path, cwd: Path, devices: int) -> dict:
    cwd = Path(cwd)
    hold = cwd / "hold"
    if hold.exists() and hold.read_text().strip() == task.name:
        io.write_text(cwd / "holding", task.name)
        while not (cwd / "release").exists():  # no deadline: a busy machine only makes it slower
            time.sleep(0.05)
    call = dict(task=task.name, devices=devices, params=dict(task.params), tf=os.environ.get("TF_CPP_MIN_LOG_LEVEL"))
    with open(cwd / "calls.jsonl", "a") as f:
        f.write(json.dumps(call) + "\n")
    crash = cwd / "crash_once"
    if crash.exists() and crash.read_text().strip() == task.name:
        crash.unlink()
        raise RuntimeError("simulated crash")
    _leave_run_dir(task, cwd)
    marker = dict(task=task.name, seconds=0.0, params=dict(task.params))
    io.write_json(marker, Path(records) / f"{task.name}.done.json")
    return marker

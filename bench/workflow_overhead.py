"""Step 22 §4: what Snakemake costs against the home-made scheduler it replaced, in one window on one machine.

Both run the tiny plan (18 tasks) from scratch in a fresh folder, with the notebooks replaced by the same fake
(tests/fake_notebooks.py: it writes the marker and the run directory a pre-training leaves), so the time is the
scheduling alone: the notebooks themselves are the same papermill runs under both. The old pipeline is
checked out at OLD (default 60c9360, the last commit before the move) into a temporary git worktree; runs
alternate old/new, REPEATS times each (run-to-run noise on these machines is ~20 %).

    .venv/bin/python bench/workflow_overhead.py [--old 60c9360] [--repeats 3] [--out FILE.json]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FAKE = str(ROOT / "tests" / "fake_notebooks.py")

# the old pipeline with its own test fake (tests/test_pipeline.py at OLD: the marker and the run directories)
OLD_RUN = """
import json, sys
from pathlib import Path
from ulee_core import pipeline, plans

def execute(task, records, built, cwd, devices=0):
    with open(Path(cwd) / "calls.jsonl", "a") as f:
        f.write(json.dumps(dict(task=task.name)) + "\\n")
    for t in plans.tasks_for(plans.PLANS["tiny"]):
        path = t.params.get("checkpoint") or t.params.get("init_from") or t.params.get("run_dir")
        if task.name in t.after and path and path != "random":
            (Path(cwd) / path).mkdir(parents=True, exist_ok=True)
            (Path(cwd) / path / "done.json").write_text("{}")
    (records / f"{task.name}.done.json").write_text(json.dumps(dict(task=task.name, seconds=0.0)))
    return dict(task=task.name, seconds=0.0)

pipeline.execute = execute
pipeline.build_notebook = lambda stem, out: None
pipeline.run("tiny", cwd=Path(sys.argv[1]), log=lambda *a: None)
"""
NEW_RUN = """
import sys
from pathlib import Path
from ulee_core import pipeline
pipeline.run("tiny", cwd=Path(sys.argv[1]), action=sys.argv[2] + ":record", log=lambda *a: None)
"""


def timed(code: str, code_root: Path) -> float:
    with tempfile.TemporaryDirectory() as work:
        env = dict(os.environ, PYTHONPATH=str(code_root))
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-c", code, work, FAKE], cwd=code_root, env=env, check=True, capture_output=True
        )
        seconds = time.perf_counter() - t0
        ran = len((Path(work) / "calls.jsonl").read_text().splitlines())
    if ran != 18:
        raise RuntimeError(f"{ran} tasks ran, expected the tiny plan's 18")
    return seconds


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--old", default="60c9360")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "results" / "bench" / "workflow_overhead.json"))
    args = ap.parse_args()
    old_root = Path(tempfile.mkdtemp()) / "old"
    subprocess.run(["git", "worktree", "add", "--detach", str(old_root), args.old], cwd=ROOT, check=True)
    times = {"old": [], "snakemake": []}
    try:
        for i in range(args.repeats):
            times["old"].append(timed(OLD_RUN, old_root))
            times["snakemake"].append(timed(NEW_RUN, ROOT))
            print(f"round {i + 1}: old {times['old'][-1]:.1f} s, snakemake {times['snakemake'][-1]:.1f} s", flush=True)
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(old_root)], cwd=ROOT, check=False)
    med = {k: sorted(v)[len(v) // 2] for k, v in times.items()}
    out = dict(
        what="the tiny plan (18 tasks) with fake notebooks: scheduling alone, seconds per whole plan",
        old_commit=args.old,
        machine=f"{os.cpu_count()} cores; the same window, alternated",
        seconds=times,
        median=med,
        snakemake_over_old=med["snakemake"] / med["old"],
        per_task_overhead_s=(med["snakemake"] - med["old"]) / 18,
    )
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

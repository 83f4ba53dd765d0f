"""A stand-in for SLURM's commands (sbatch, srun, sacct, squeue, sinfo, scancel) for tests of the SLURM
executor without a cluster: `python fake_slurm.py <command> ARGS`, put on PATH by a shell wrapper per name.
sbatch notes each submission (its arguments) in $FAKE_SLURM/submitted.jsonl, runs the job's script at once,
locally (with SLURM_JOB_ID set, its output in --output), and keeps its state for sacct (COMPLETED / FAILED)."""

import json
import os
import subprocess
import sys
from pathlib import Path

STATE = Path(os.environ["FAKE_SLURM"])


def sbatch(args: list[str]) -> int:
    ids = sorted(int(p.stem) for p in STATE.glob("*.state"))
    job = (ids[-1] + 1) if ids else 1001
    opts, script, i = {}, None, 0
    while i < len(args):
        a = args[i]
        if a.startswith("--wrap="):
            script = a[len("--wrap=") :]
        elif a.startswith("-") and "=" in a:
            k, v = a.split("=", 1)
            opts[k] = v
        elif a.startswith("-") and i + 1 < len(args) and not args[i + 1].startswith("-"):
            opts[a] = args[i + 1]
            i += 1
        elif a.startswith("-"):
            opts[a] = True
        elif a == "/dev/stdin":
            script = sys.stdin.read()
        i += 1
    with open(STATE / "submitted.jsonl", "a") as f:
        f.write(json.dumps(dict(job=job, args=args, opts=opts)) + "\n")
    (STATE / f"{job}.state").write_text("RUNNING")
    out = str(opts.get("--output", f"slurm-{job}.log")).replace("%j", str(job))
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, SLURM_JOB_ID=str(job), SLURM_JOB_NAME=str(opts.get("--job-name", "")))
    with open(out, "w") as log:
        rc = subprocess.run(["sh", "-c", script], cwd=opts.get("-D"), env=env, stdout=log, stderr=log).returncode
    (STATE / f"{job}.state").write_text("COMPLETED" if rc == 0 else "FAILED")
    print(job)
    return 0


def srun(args: list[str]) -> int:
    """Drop srun's own options (all of the form -x / --x=v here) and run the command."""
    while args and args[0].startswith("-"):
        args = args[1:]
    return subprocess.run(args).returncode


def sacct(args: list[str]) -> int:
    """Job states (`--format=JobIdRaw,State`); nothing for other questions (a default account: none here)."""
    if not any("JobIdRaw" in a for a in args):
        return 0
    for p in sorted(STATE.glob("*.state")):
        print(f"{p.stem}|{p.read_text()}")
    return 0


def main() -> int:
    name, args = sys.argv[1], sys.argv[2:]
    with open(STATE / "calls.log", "a") as f:
        f.write(f"{name} {' '.join(args)[:200]}\n")
    if name == "sbatch":
        return sbatch(args)
    if name == "srun":
        return srun(args)
    if name in ("sacct", "squeue"):
        return sacct(args)
    if name == "sinfo":
        print("gpu*")
        return 0
    return 0  # scancel, scontrol: nothing to do


if __name__ == "__main__":
    sys.exit(main())

"""Batch reproduction: every run a preset names, executed as papermill notebooks, then the figures.

    python -m ulee_core.pipeline --preset cpu [--jobs 1] [--force] [--only TASK ...] [--dry-run]

Each task executes one notebook of notebooks/ (built from its jupytext py:percent source) with papermill; the
executed notebook is kept as the run's record under <results>/records/<preset>/<task>.ipynb (papermill records
the parameters in its metadata), and a marker <task>.done.json is written when it succeeds. Tasks with a
marker are skipped unless --force, so an interrupted reproduction continues where it stopped (a training run
itself also resumes from its last checkpoint). Independent tasks run in parallel with --jobs N.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import os
import sys
import time
from pathlib import Path

from ulee_core import io, registry

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = ROOT / "notebooks"
KERNEL = "python3"


@dataclasses.dataclass(frozen=True)
class Task:
    """One notebook execution."""

    name: str
    """Unique id (file names of the record and marker)."""
    notebook: str
    """Notebook stem in notebooks/."""
    params: dict
    """papermill parameters (literals only)."""
    after: tuple[str, ...] = ()
    """Tasks that must finish first (their checkpoints are inputs)."""


@dataclasses.dataclass(frozen=True)
class Plan:
    """What a preset reproduces, and at which sizes."""

    preset: str
    benchmark: str
    seeds: tuple[int, ...]
    pretrain_steps: int  # per pre-training run (0: the preset's budget)
    finetune_steps: int  # per fine-tuning run
    fixed_tasks: int  # Fig. 4 task-set size
    sizes: dict  # protocol -> [runs, episodes]
    minigrid_envs: tuple[str, ...] = ()  # () = all 14
    meta_steps: int = 0  # per meta fine-tuning run (0: = finetune_steps)
    diayn_mappings: tuple[str, ...] = ("f_counts", "f_grid")  # DIAYN pre-training runs (table columns)
    keep_every: int = 1  # evaluation points: every n-th batch's checkpoint (and batch 0)


PLANS = {
    # seconds per task: the notebook tests and a smoke run of the whole pipeline
    "tiny": Plan(
        "tiny",
        "4rooms-small",
        (0,),
        4 * 64 * 2,
        4 * 64,
        4,
        {
            "exploration": [8, 20],
            "adaptation": [8, 30],
            "minigrid": [4, 3],
            "pretrain": [8, 25],
            "finetune": [4, 30],
            "meta_finetune": [8, 25],
        },
        ("Empty-8x8", "DoorKey-5x5"),
    ),
    # every figure and the table at a reduced budget on a 2-core CPU (README states the measured time)
    "cpu": Plan(
        "cpu",
        "4rooms-small",
        (0,),
        64 * 5120,
        64 * 5120,
        64,
        {
            "exploration": [64, 20],
            "adaptation": [64, 30],
            "minigrid": [8, 6],
            "pretrain": [32, 25],
            "finetune": [64, 30],
            "meta_finetune": [32, 25],
        },
        # DIAYN (f_grid)'s discriminator CNN over 32,768 full states per update took > 28 min for one
        # batch on 2 cores (measured, interrupted): left to the paper preset; its table column says "–"
        diayn_mappings=("f_counts",),
    ),
    # the paper's configuration unchanged (one GPU)
    "paper": Plan(
        "paper",
        "4rooms-small",
        (0, 1, 2, 3),
        0,
        1_000_000_000,
        2048,
        {
            "exploration": [16_384, 20],
            "adaptation": [16_384, 30],
            "minigrid": [2048, 30],
            "pretrain": [1024, 25],
            "finetune": [2048, 30],
            "meta_finetune": [1024, 25],
        },
        meta_steps=5_000_000_000,
        keep_every=10,
    ),
}


def run_dir_of(plan: Plan, runs_dir: str, method: str, mapping: str, seed: int) -> str:
    """The pre-training notebook's run directory (registry.run_dir_name; ULEE runs are its main variant)."""
    abl = "adversarial+bounded" if method == "ulee" else ""
    return str(Path(runs_dir) / plan.preset / registry.run_dir_name(method, abl, mapping, plan.benchmark, seed))


def tasks_for(plan: Plan, runs_dir="runs", results_dir="results") -> list[Task]:
    common = dict(
        preset=plan.preset, benchmark=plan.benchmark, runs_dir=runs_dir, results_dir=results_dir, progress=False
    )
    tasks: list[Task] = []
    mg = list(plan.minigrid_envs)
    for seed in plan.seeds:
        s = f"seed{seed}"
        pre = {}
        for method in ("ulee", "diayn"):
            for mapping in ("f_counts", "f_grid") if method == "ulee" else plan.diayn_mappings:
                name = f"pretrain-{method}-{mapping}-{s}"
                runs, eps = plan.sizes["pretrain"]
                tasks.append(
                    Task(
                        name,
                        "pretrain",
                        dict(
                            common,
                            method=method,
                            goal_mapping=mapping,
                            seed=seed,
                            total_steps=plan.pretrain_steps,
                            keep_every=plan.keep_every,
                            curve_runs=runs,
                            curve_episodes=eps,
                        ),
                    )
                )
                pre[(method, mapping)] = (name, run_dir_of(plan, runs_dir, method, mapping, seed))
        ev = dict(
            results_dir=results_dir,
            benchmark=plan.benchmark,
            sizes=plan.sizes,
            minigrid_envs=mg,
            progress=False,
            seed=seed,
            preset=plan.preset,
        )
        tasks.append(
            Task(
                f"evaluate-random-{s}",
                "evaluate",
                dict(ev, checkpoint="random", protocols=["exploration", "adaptation", "minigrid"]),
            )
        )
        for (method, mapping), (dep, rd) in pre.items():
            tasks.append(
                Task(
                    f"evaluate-{method}-{mapping}-{s}",
                    "evaluate",
                    dict(ev, checkpoint=rd, protocols=["exploration", "adaptation", "minigrid"]),
                    (dep,),
                )
            )
        runs, eps = plan.sizes["finetune"]
        ft = dict(
            common,
            kind="fixed",
            seed=seed,
            total_steps=plan.finetune_steps,
            keep_every=plan.keep_every,
            eval_runs=runs,
            eval_episodes=eps,
        )
        for method, src in (("ppo", None), ("rnd", None), ("finetune_meta", "ulee"), ("finetune_diayn", "diayn")):
            dep, rd = pre[(src, "f_counts")] if src else (None, "")
            tasks.append(
                Task(f"finetune-{method}-{s}", "finetune", dict(ft, method=method, init_from=rd), (dep,) if dep else ())
            )
        runs, eps = plan.sizes["meta_finetune"]
        mf = dict(
            common,
            kind="meta",
            method="rl2",
            seed=seed,
            total_steps=plan.meta_steps or plan.finetune_steps,
            keep_every=plan.keep_every,
            eval_runs=runs,
            eval_episodes=eps,
        )
        dep, rd = pre[("ulee", "f_counts")]
        tasks.append(Task(f"meta-rl2-scratch-{s}", "finetune", dict(mf, init_from="")))
        tasks.append(Task(f"meta-rl2-ulee-{s}", "finetune", dict(mf, init_from=rd), (dep,)))
    tasks.append(
        Task("figures", "figures", dict(results_dir=results_dir, figures_dir="figures"), tuple(t.name for t in tasks))
    )
    return tasks


def build_notebook(stem: str, out_dir: Path) -> Path:
    """notebooks/<stem>.py (jupytext py:percent) -> an .ipynb with the project kernel, for papermill."""
    import jupytext

    nb = jupytext.read(NOTEBOOKS / f"{stem}.py")
    nb.metadata["kernelspec"] = {"name": KERNEL, "display_name": "Python 3", "language": "python"}
    path = out_dir / f"{stem}.ipynb"
    text = jupytext.writes(nb, fmt="ipynb")
    io.write_text(path, text)
    return path


def relativize_record(path: Path, cwd: Path) -> None:
    """Rewrite absolute machine paths in a record (papermill's input/output paths, warnings' file paths) as
    paths relative to the run's working directory (the repository), so records carry no machine paths."""
    text = Path(path).read_text()
    for prefix in sorted({str(Path(cwd).resolve()), str(ROOT)}, key=len, reverse=True):
        text = text.replace(prefix + "/", "").replace(prefix, ".")
    io.write_text(path, text)


def execute(task: Task, records: Path, built: Path, cwd: Path) -> dict:
    """Run one task's notebook; returns its marker (raises on failure, leaving no marker)."""
    import papermill as pm

    records.mkdir(parents=True, exist_ok=True)
    out = records / f"{task.name}.ipynb"
    t0 = time.perf_counter()
    pm.execute_notebook(
        built / f"{task.notebook}.ipynb",
        out,
        parameters=task.params,
        kernel_name=KERNEL,
        cwd=str(cwd),
        progress_bar=False,
        log_output=False,
    )
    relativize_record(out, cwd)
    marker = dict(
        task=task.name,
        notebook=task.notebook,
        params=task.params,
        seconds=time.perf_counter() - t0,
        record=str(out.resolve().relative_to(Path(cwd).resolve()))
        if out.resolve().is_relative_to(Path(cwd).resolve())
        else out.name,
    )
    io.write_json(marker, records / f"{task.name}.done.json")
    return marker


def run(
    preset: str = "cpu",
    jobs: int = 1,
    force: bool = False,
    only=None,
    dry_run: bool = False,
    results_dir: str = "results",
    runs_dir: str = "runs",
    cwd: Path = ROOT,
    log=print,
) -> list[dict]:
    """Execute the preset's plan; returns the markers of the tasks run now."""
    if preset not in PLANS:
        raise ValueError(f"unknown preset {preset!r}; allowed values: {list(PLANS)}")
    plan = PLANS[preset]
    tasks = tasks_for(plan, runs_dir, results_dir)
    if only:
        unknown = sorted(set(only) - {t.name for t in tasks})
        if unknown:
            raise ValueError(f"unknown task(s) {unknown}; allowed values: {[t.name for t in tasks]}")
        tasks = [t for t in tasks if t.name in only]
    records = Path(cwd) / results_dir / "records" / preset
    pending = [t for t in tasks if force or not (records / f"{t.name}.done.json").exists()]
    log(f"{preset}: {len(tasks)} tasks, {len(tasks) - len(pending)} already done, {len(pending)} to run")
    if dry_run:
        for t in pending:
            log(f"  would run {t.name} ({t.notebook}.ipynb)")
        return []
    built = Path(cwd) / results_dir / "records" / ".notebooks"
    for stem in sorted({t.notebook for t in pending}):
        build_notebook(stem, built)
    env_defaults = {
        "JAX_COMPILATION_CACHE_DIR": str(Path.home() / ".cache" / "ulee-repro" / "jax"),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "2",
    }
    for k, v in env_defaults.items():  # kernels inherit the environment: one compile cache across notebooks
        os.environ.setdefault(k, v)
    names = {t.name for t in pending}
    done, markers, t_all = set(), [], time.perf_counter()
    from tqdm.auto import tqdm

    bar = tqdm(total=len(pending), unit="task", desc=f"reproduce ({preset})", file=sys.stderr)
    with cf.ThreadPoolExecutor(max_workers=jobs) as pool:
        running: dict = {}
        while len(done) < len(pending):
            ready = [
                t
                for t in pending
                if t.name not in done and t.name not in running and all(d not in names or d in done for d in t.after)
            ]
            for t in ready[: max(0, jobs - len(running))]:
                running[t.name] = pool.submit(execute, t, records, built, Path(cwd))
            finished, _ = cf.wait(running.values(), return_when=cf.FIRST_COMPLETED)
            for name, fut in list(running.items()):
                if fut in finished:
                    marker = fut.result()  # a failed notebook raises here: its record shows the cell
                    markers.append(marker)
                    done.add(name)
                    del running[name]
                    bar.update(1)
                    log(f"  {name}: {marker['seconds']:.0f}s")
    bar.close()
    total = time.perf_counter() - t_all
    io.write_json(
        dict(preset=preset, tasks=len(markers), seconds=total, per_task={m["task"]: m["seconds"] for m in markers}),
        Path(cwd) / results_dir / "records" / preset / "last_run.json",
    )
    log(f"{preset}: ran {len(markers)} tasks in {total / 60:.1f} min")
    return markers


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m ulee_core.pipeline", description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="cpu", choices=list(PLANS))
    ap.add_argument("--jobs", type=int, default=1, help="independent notebooks run in parallel")
    ap.add_argument("--force", action="store_true", help="rerun tasks that already finished")
    ap.add_argument("--only", nargs="*", default=None, help="run only these tasks")
    ap.add_argument("--dry-run", action="store_true", help="list the tasks that would run")
    ap.add_argument("--results", default="results")
    ap.add_argument("--runs", default="runs")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        ap.error(f"--jobs must be >= 1, got {args.jobs}")
    run(args.preset, args.jobs, args.force, args.only, args.dry_run, args.results, args.runs)


if __name__ == "__main__":
    main()

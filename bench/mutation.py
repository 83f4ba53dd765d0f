"""Mutation testing of the modules whose arithmetic is the paper: plant one small bug at a time in a scratch copy
of the repository and run that module's targeted tests; a mutant the tests do not fail "survives".

    .venv/bin/python bench/mutation.py                      # every module of TARGETS (about an hour on 2 cores)
    .venv/bin/python bench/mutation.py --modules ppo results --jobs 2
    .venv/bin/python bench/mutation.py --list               # the mutants, without running anything
    .venv/bin/python bench/mutation.py --modules pipeline --out R.json --recheck   # R.json's survivors, again

Operators (one change per mutant, only inside the listed functions): arithmetic (+ -, * /, // /, **), comparison
(< <=, > >=, == !=, in / not in), boolean (and / or, `not` dropped), sign (unary minus dropped), numbers (0 -> 1,
1 -> 0, n -> n + 1, x -> 2x), True / False, the reductions of numpy / jax (mean / sum, max / min, any / all,
maximum / minimum, argmax / argmin), two adjacent arguments of a call swapped (positional, or keyword values),
and a reassignment that reads its own target (`x = (x - m) / s`) dropped. Each mutant's module is written back
with ast.unparse; the unmutated module unparsed the same way must pass its tests first (the baseline).

Writes a JSON report (--out) with the score per module and every survivor (line, operator, before -> after);
docs/testing.md lists the survivors judged equivalent, with the reason.
"""

from __future__ import annotations

import argparse
import ast
import concurrent.futures as cf
import copy
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# module -> (functions to mutate (None: every function), the fast tests that own its arithmetic)
U, E, P = "tests/test_ulee.py", "tests/test_evaluate.py", "tests/test_pipeline.py"
FD, RP, RES = "tests/test_figure_data.py", "tests/test_report.py", "tests/test_results.py"
F = "tests/test_faults.py"
CURRICULUM_TESTS = "bounded or uniform_and or learning_progress_sampling or take or ring or first_episode or nontrivial"
TARGETS: dict[str, tuple[tuple[str, ...] | None, tuple[str, ...]]] = {
    "ppo": (
        ("gae", "ppo_loss"),
        (
            "tests/test_agent_core.py -k 'gae or ppo_loss'",
            "tests/test_ppo.py",
        ),
    ),
    "learner": (("run_updates",), ("tests/test_learner.py",)),
    "curriculum": (
        (
            "valid_candidates",
            "learning_progress_weights",
            "sample_goals",
            "take",
            "record_episodes",
            "ring_difficulty",
            "first_episode_success",
            "nontrivial",
            "nontrivial_goal_stats",
        ),
        (f"{U} -k '{CURRICULUM_TESTS}'", "tests/test_episodes.py -k own_episodes"),
    ),
    "inspection": (
        ("calibration_table", "visitation", "calibration_key", "calibration_frame", "goal_cells", "counts_change"),
        (
            "tests/test_inspection.py -k 'calibration_bins or visitation_counts or calibrating_a_run or goals_objects"
            " or counts_change'",
        ),
    ),
    "training_results": (
        ("namespaced", "frame"),
        ("tests/test_training_results.py -k 'one_table or frame_fills or (every_methods and rl2)'",),
    ),
    "methods/ulee": (("learning_progress",), (f"{U} -k 'window_ago or learning_progress_sampling'",)),
    "difficulty_predictor": (
        ("difference", "push", "masked_loss", "holdout_rows", "masked_mean", "band_errors", "slice_errors"),
        (f"{U} -k 'difference_channel or buffer_fifo or masked_loss or held_out_rows or band_errors or slice_errors'",),
    ),
    "calibration_results": (
        ("validate", "file_name", "key_of", "stats", "summary", "reliability"),
        (
            "tests/test_calibration.py -k 'by_hand or plain_loop or refuses'",
            f"{F} -k 'training_or_calibration_file'",
        ),
    ),
    # step 19: the trust machinery (digests, locks, claims, signals) and the protocol plumbing of evaluation
    "io": (
        ("atomic", "refuse_unwritable", "_digests", "record_digest", "forget_digest", "check_digest"),
        ("tests/test_io.py", f"{F} -k 'flipped_bit or failed_write or umask or read_only or wrong_place'"),
    ),
    "runs": (
        (
            "checkpoint_digest",
            "digest_path",
            "recorded_digest",
            "record_digest",
            "restore",
            "restore_newest_good",
            "hold_run_dir",
        ),
        ("tests/test_runs.py",),
    ),
    "pipeline": (
        ("relativize_record", "kill_children", "stop_on_signals", "snakemake_command", "checked_devices", "selected"),
        ("tests/test_stopping.py", f"{P} -k 'relativize or options_map'"),
    ),
    # step 22: the makespan simulation and the critical path (shares and claims went with the old scheduler)
    "estimates": (("critical_path", "makespan"), (f"{P} -k 'critical_path or list_prints'",)),
    "evaluate": (
        ("eval_key", "evaluation_environments", "protocol_environments", "_mu_eval", "results_path", "run_ident"),
        (
            f"{E} -k 'paired_across or minigrid_s0 or schema'",
            "tests/test_fidelity.py -k 'fresh_environments or split_seed or lifetimes_s0 or continues_the_minigrid'",
        ),
    ),
    "goal_mappings": (("f_counts", "f_grid", "histogram"), ("tests/test_envs.py -k goal_mappings_hand_computed",)),
    "results": (
        (
            "reached_curve",
            "last_k_mean",
            "per_env_last_k",
            "episodes_matrix",
            "file_name",
            "key_of",
            "hierarchical_ratio_ci",
        ),
        (
            RES,
            f"{FD} -k plotted",
            f"{E} -k 'reached_curve or last_k or schema'",
            f"{P} -k 'results_key or migrates'",
        ),
    ),
    "report": (
        (
            "reached_by",
            "exploration_table",
            "ratio_ci",
            "paired_units",
            "adaptation_table",
            "pretraining_table",
            "at_checkpoint",
            "curve_table",
            "minigrid_table",
            "above",
            "lead_table",
            "later_checkpoints",
        ),
        (RP, f"{FD} -k lead_figure", f"{RES} -k by_hand", f"{P} -k report"),
    ),
    "episodes": (
        ("best_skill", "exploration_skills", "concat_episodes", "fold_episodes"),
        (
            f"{E} -k 'fold_episodes or diayn_schedule or best_skill'",
            "tests/test_episodes.py -k 'first_state or concat or best_skill'",
        ),
    ),
    # the figures' data (the package ulee_core/figures/: selection, seed sets, budgets, grids, the table's bold)
    "figures/data": (
        (
            "select_rows",
            "one_budget",
            "equal_budget",
            "longer_budgets",
            "common_seeds",
            "evaluation_grid",
            "last_k",
            "exploration_curves",
            "adaptation_curves",
            "percentile_curves",
            "first_nonzero",
            "training_curves",
            "random_level",
            "minigrid_stats",
            "minigrid_best",
        ),
        (
            "tests/test_figure_rules.py -k 'common_seeds or bold or grid or band_is'",
            f"{FD} -k 'plotted or non_curve or shared_budget or lead_figure'",
            f"{RP} -k minigrid_table",
            f"{P} -k 'paper_plan_writes'",
        ),
    ),
    "figures/records": (("needs",), (f"{FD} -k needs_by_hand", f"{P} -k 'paper_plan_writes or papers_lines'")),
}

SWAP_BIN = {
    ast.Add: ast.Sub,
    ast.Sub: ast.Add,
    ast.Mult: ast.Div,
    ast.Div: ast.Mult,
    ast.FloorDiv: ast.Div,
    ast.Pow: ast.Mult,
    ast.Mod: ast.FloorDiv,
}
SWAP_CMP = {
    ast.Lt: ast.LtE,
    ast.LtE: ast.Lt,
    ast.Gt: ast.GtE,
    ast.GtE: ast.Gt,
    ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq,
    ast.In: ast.NotIn,
    ast.NotIn: ast.In,
    ast.Is: ast.IsNot,
    ast.IsNot: ast.Is,
}
COMMUTATIVE = {"minimum", "maximum", "min", "max", "add", "multiply", "logical_and", "logical_or", "isclose"}
SWAP_NAME = {
    "mean": "sum",
    "sum": "mean",
    "max": "min",
    "min": "max",
    "any": "all",
    "all": "any",
    "maximum": "minimum",
    "minimum": "maximum",
    "argmax": "argmin",
    "argmin": "argmax",
}


@dataclasses.dataclass
class Mutant:
    module: str
    index: int
    line: int
    operator: str
    before: str
    after: str
    status: str = ""  # killed | survived | timeout | error
    seconds: float = 0.0


def mutations(node: ast.AST):
    """(operator, transformed copy of node) for one node."""
    out = []
    if isinstance(node, ast.BinOp) and type(node.op) in SWAP_BIN:
        out.append(("arithmetic", ast.BinOp(node.left, SWAP_BIN[type(node.op)](), node.right)))
    elif isinstance(node, ast.AugAssign) and type(node.op) in SWAP_BIN:
        out.append(("arithmetic", ast.AugAssign(node.target, SWAP_BIN[type(node.op)](), node.value)))
    elif isinstance(node, ast.Compare) and len(node.ops) == 1 and type(node.ops[0]) in SWAP_CMP:
        out.append(("comparison", ast.Compare(node.left, [SWAP_CMP[type(node.ops[0])]()], node.comparators)))
    elif isinstance(node, ast.BoolOp):
        out.append(("boolean", ast.BoolOp(ast.Or() if isinstance(node.op, ast.And) else ast.And(), node.values)))
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.Not, ast.USub, ast.Invert)):
        out.append(("unary dropped", node.operand))
    elif isinstance(node, ast.Constant) and type(node.value) in (int, float) and not isinstance(node.value, bool):
        v = node.value
        new = {0: 1, 1: 0}.get(v, v + 1 if isinstance(v, int) else v * 2)
        out.append(("number", ast.Constant(new)))
    elif isinstance(node, ast.Constant) and isinstance(node.value, bool):
        out.append(("boolean constant", ast.Constant(not node.value)))
    elif isinstance(node, ast.Attribute) and node.attr in SWAP_NAME:
        out.append(("reduction", ast.Attribute(node.value, SWAP_NAME[node.attr], node.ctx)))
    elif isinstance(node, ast.Call):
        name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
        commutative = name in COMMUTATIVE  # swapping their arguments changes nothing: no mutant
        for i in range(len(node.args) - 1 if not commutative else 0):
            a, b = node.args[i], node.args[i + 1]
            if not isinstance(a, ast.Starred) and not isinstance(b, ast.Starred) and ast.dump(a) != ast.dump(b):
                args = list(node.args)
                args[i], args[i + 1] = b, a
                out.append(("arguments swapped", ast.Call(node.func, args, node.keywords)))
        kws = [k for k in node.keywords if k.arg]
        for i in range(len(kws) - 1):
            a, b = kws[i], kws[i + 1]
            if ast.dump(a.value) != ast.dump(b.value):
                new_kws = [copy.copy(k) for k in node.keywords]
                ia, ib = node.keywords.index(a), node.keywords.index(b)
                new_kws[ia] = ast.keyword(a.arg, b.value)
                new_kws[ib] = ast.keyword(b.arg, a.value)
                out.append(("keyword values swapped", ast.Call(node.func, node.args, new_kws)))
    elif isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
        name = node.targets[0].id
        if any(isinstance(n, ast.Name) and n.id == name for n in ast.walk(node.value)):
            out.append(("reassignment dropped", ast.Pass()))
    return out


def enumerate_mutants(module: str, functions) -> tuple[str, list[tuple[Mutant, str]]]:
    """(the baseline source, [(mutant, its source)]) of ulee_core/<module>.py."""
    path = ROOT / "ulee_core" / f"{module}.py"
    tree = ast.parse(path.read_text())
    baseline = ast.unparse(tree)
    targets = []  # (node, operator, replacement)
    for fn in ast.walk(tree):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        if functions is not None and fn.name not in functions:
            continue
        for node in ast.walk(fn):
            if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
                continue  # docstrings
            for op, new in mutations(node):
                targets.append((node, op, new))
    out = []
    seen = set()
    for node, op, new in targets:
        ast.copy_location(new, node)
        before, after = ast.unparse(node), ast.unparse(new)
        swapped = _replace(tree, node, new)
        try:
            src = ast.unparse(ast.fix_missing_locations(swapped))
        except Exception:  # noqa: BLE001 - an unparseable replacement is no mutant
            continue
        if src == baseline or src in seen:
            continue
        seen.add(src)
        out.append((Mutant(module, len(out), getattr(node, "lineno", 0), op, before[:80], after[:80]), src))
    return baseline, out


def _replace(tree, old, new):
    """A copy of tree with node `old` replaced by `new` (by identity)."""

    # NodeTransformer mutates in place: work on a deep copy where `old` keeps its identity via a marker
    marker = "__mutation_target__"
    setattr(old, marker, True)
    twin = copy.deepcopy(tree)
    delattr(old, marker)
    target = next(n for n in ast.walk(twin) if getattr(n, marker, False))
    delattr(target, marker)

    class R2(ast.NodeTransformer):
        def visit(self, node):
            if node is target:
                return copy.deepcopy(new)
            return super().visit(node)

    return R2().visit(twin)


def scratch_copy(where: Path) -> Path:
    """The tracked and untracked-not-ignored files of the repository (code, tests, notebooks, the Snakefile and
    the profiles) under `where`."""
    files = subprocess.run(
        [
            "git",
            "ls-files",
            "--cached",
            "--others",
            "--exclude-standard",
            "ulee_core",
            "tests",
            "notebooks",
            "workflow",
            "profiles",
            "pyproject.toml",
            "jupytext.toml",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    for rel in files:
        if (ROOT / rel).is_file():
            (where / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / rel, where / rel)
    return where


def run_tests(copy_root: Path, tests: tuple[str, ...], timeout: float) -> tuple[str, float]:
    """'killed' if any test command fails, 'survived' if all pass, 'timeout'."""
    env = {
        **os.environ,
        "PYTHONPATH": str(copy_root),
        "JAX_COMPILATION_CACHE_DIR": str(ROOT / ".pytest_cache" / "jax"),
        "ULEE_DATA_DIR": str(ROOT / ".pytest_cache" / "data"),
    }
    t0 = time.perf_counter()
    for spec in tests:
        cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-p", "no:randomly", *_split(spec)]
        try:
            r = subprocess.run(cmd, cwd=copy_root, env=env, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return "timeout", time.perf_counter() - t0
        if r.returncode == 5:
            return "error: no test selected by " + spec, time.perf_counter() - t0
        if r.returncode != 0:
            return "killed", time.perf_counter() - t0
    return "survived", time.perf_counter() - t0


def _split(spec: str) -> list[str]:
    import shlex

    return shlex.split(spec)


def summary(reports: list[dict]) -> str:
    """A markdown table of modules, mutants, killed and score, and the survivors by module."""
    merged = {m: r for rep in reports for m, r in rep.items()}
    lines = ["| module | mutants | killed | score | measured |", "|---|---|---|---|---|"]
    total = killed = 0
    for m in TARGETS:
        if m in merged and "mutants" in merged[m]:
            r = merged[m]
            total, killed = total + r["mutants"], killed + r["killed"]
            lines.append(f"| {m} | {r['mutants']} | {r['killed']} | {100 * r['score']:.0f} % | {r['when']} |")
    lines.append(f"| all | {total} | {killed} | {100 * killed / max(1, total):.1f} % | |")
    for m in TARGETS:
        for sv in merged.get(m, {}).get("survivors", []):
            lines.append(f"- {m}:{sv['line']} {sv['operator']}: `{sv['before']}` -> `{sv['after']}` ({sv['status']})")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--modules", nargs="*", default=list(TARGETS), choices=list(TARGETS))
    ap.add_argument("--jobs", type=int, default=1, help="mutants tested at once (each in its own scratch copy)")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per mutant's tests (beyond: killed)")
    ap.add_argument("--out", default=str(ROOT / "results" / "bench" / "mutation.json"))
    ap.add_argument("--list", action="store_true", help="print the mutants and exit")
    ap.add_argument("--summary", nargs="*", metavar="REPORT", help="print the score table of these reports and exit")
    ap.add_argument(
        "--recheck",
        action="store_true",
        help="test again only the survivors of --out's report (after tests were added for them); the result goes "
        "under the module's 'recheck' key, the first run's score stays",
    )
    args = ap.parse_args(argv)
    if args.summary is not None:
        print(summary([json.loads(Path(f).read_text()) for f in args.summary or [args.out]]))
        return 0
    report = json.loads(Path(args.out).read_text()) if Path(args.out).exists() else {}
    for module in args.modules:
        functions, tests = TARGETS[module]
        baseline, mutants = enumerate_mutants(module, functions)
        if args.recheck:  # the same source enumerates the same mutants: each survivor by its index, checked
            first = {s["index"]: s for s in report[module]["survivors"]}
            mutants = [(m, src) for m, src in mutants if m.index in first]
            for m, _ in mutants:
                if (m.before, m.after) != (first[m.index]["before"], first[m.index]["after"]):
                    raise SystemExit(f"{module} #{m.index}: the module changed since the report; run it whole")
        print(f"== {module}: {len(mutants)} mutants; tests: {' ; '.join(tests)}", flush=True)
        if args.list:
            for m, _ in mutants:
                print(f"  #{m.index} line {m.line} {m.operator}: {m.before} -> {m.after}")
            continue
        work = Path(tempfile.mkdtemp(prefix=f"mutation-{module.replace('/', '-')}-"))
        copies = [scratch_copy(work / f"w{i}") for i in range(args.jobs)]
        for c in copies:
            (c / "ulee_core" / f"{module}.py").write_text(baseline)
        status, secs = run_tests(copies[0], tests, args.timeout)
        if status != "survived":
            print(f"  baseline (unmutated, unparsed) does not pass: {status}; skipped", flush=True)
            report[module] = dict(error=f"baseline {status}")
            continue
        print(f"  baseline passes in {secs:.0f}s", flush=True)
        free = list(copies)

        def one(item):
            m, src = item
            c = free.pop()
            try:
                (c / "ulee_core" / f"{module}.py").write_text(src)
                m.status, m.seconds = run_tests(c, tests, args.timeout)
                (c / "ulee_core" / f"{module}.py").write_text(baseline)
            finally:
                free.append(c)
            print(
                f"  #{m.index} line {m.line} {m.operator}: {m.before} -> {m.after}: {m.status} ({m.seconds:.0f}s)",
                flush=True,
            )
            return m

        with cf.ThreadPoolExecutor(args.jobs) as pool:
            done = list(pool.map(one, mutants))
        shutil.rmtree(work, ignore_errors=True)
        killed = sum(m.status in ("killed", "timeout") for m in done)
        if args.recheck:
            report[module]["recheck"] = dict(
                mutants=len(done),
                killed=killed,
                tests=list(tests),
                when=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                survivors=[dataclasses.asdict(m) for m in done if m.status not in ("killed", "timeout")],
            )
            print(f"  {module} recheck: {killed}/{len(done)} of the survivors killed", flush=True)
            Path(args.out).write_text(json.dumps(report, indent=1))
            continue
        report[module] = dict(
            mutants=len(done),
            killed=killed,
            score=killed / max(1, len(done)),
            tests=list(tests),
            functions=list(functions) if functions else "all",
            when=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            survivors=[dataclasses.asdict(m) for m in done if m.status not in ("killed", "timeout")],
        )
        print(f"  {module}: {killed}/{len(done)} killed ({100 * killed / max(1, len(done)):.0f} %)", flush=True)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

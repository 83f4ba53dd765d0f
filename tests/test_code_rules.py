"""Rules of the code base that a reader relies on (docs/architecture.md), read off the source with ast: each
ulee_core module has one name wherever it is imported, no function of ulee_core is over 60 lines, and the
pipeline only runs a plan (its rates, estimates and scheduling live in their own modules)."""

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SOURCES = sorted(p for d in ("ulee_core", "tests", "bench", "notebooks") for p in (ROOT / d).rglob("*.py"))
MAX_FUNCTION_LINES = 60


def _names_by_module() -> dict[str, dict[str, list[str]]]:
    """ulee_core module -> the name it is bound to -> the files that bind it so."""
    out: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    for path in SOURCES:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module == "ulee_core":
                for a in node.names:
                    out[a.name][a.asname or a.name].append(str(path.relative_to(ROOT)))
    return out


def test_each_module_is_imported_under_one_name_everywhere():
    names = _names_by_module()
    assert {"config", "results", "runs"} <= set(names)  # the scan sees the imports at all
    mixed = {m: {n: files[:2] for n, files in by.items()} for m, by in names.items() if len(by) > 1}
    assert mixed == {}


def _long_functions(tree: ast.AST, limit: int) -> list[tuple[str, int]]:
    return [
        (n.name, n.end_lineno - n.lineno + 1)
        for n in ast.walk(tree)
        if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef) and n.end_lineno - n.lineno + 1 > limit
    ]


def test_the_long_function_scan_counts_lines_by_hand():
    body = "\n".join(f"    x{i} = {i}" for i in range(60))
    assert _long_functions(ast.parse(f"def f():\n{body}\n"), MAX_FUNCTION_LINES) == [("f", 61)]
    assert _long_functions(ast.parse(f"def f():\n{body}\n"), 61) == []


def test_no_function_of_ulee_core_is_over_60_lines():
    long = [
        f"{p.relative_to(ROOT)}:{name} ({n} lines)"
        for p in SOURCES
        if p.is_relative_to(ROOT / "ulee_core")
        for name, n in _long_functions(ast.parse(p.read_text()), MAX_FUNCTION_LINES)
    ]
    assert long == []


def test_the_pipeline_module_only_runs_a_plan_and_snakemake_schedules_it():
    assert len((ROOT / "ulee_core" / "pipeline.py").read_text().splitlines()) <= 450
    defined = {n.name for n in ast.parse((ROOT / "ulee_core" / "pipeline.py").read_text()).body if hasattr(n, "name")}
    assert not defined & {"estimate_hours", "listing", "critical_path", "jobs"}
    # step 22 §3: no home-made scheduler left anywhere (shares, claims, heartbeats, take-overs)
    everywhere = {
        n.name
        for p in (ROOT / "ulee_core").rglob("*.py")
        for n in ast.walk(ast.parse(p.read_text()))
        if isinstance(n, ast.FunctionDef | ast.ClassDef)
    }
    assert not everywhere & {"claim", "Schedule", "shares", "groups", "parse_shard", "heartbeat"}
    assert not (ROOT / "ulee_core" / "schedule.py").exists()
    assert "O_EXCL" not in (ROOT / "ulee_core" / "pipeline.py").read_text()


# The shared machinery every method goes through: none of it may branch on a method or an encoder name; what
# differs by method comes from the method's module (registry interface: prepare, skill_schedule, ...).
GENERIC = ("driver.py", "runs.py", "evaluate.py", "episodes.py", "learner.py", "rollout.py")
SPECIAL_ATTRS = ("encoder", "num_skills", "fixed_skills")


def _method_special_cases(tree: ast.AST, names: set[str]) -> list[str]:
    """Comparisons with a method or encoder name, and reads of a policy's encoder or skill count."""
    found = []
    for n in ast.walk(tree):
        if isinstance(n, ast.Compare):
            found += [f"line {n.lineno}: {c.value!r}" for c in (n.left, *n.comparators) if _is_name(c, names)]
        if isinstance(n, ast.Attribute) and n.attr in SPECIAL_ATTRS:
            found.append(f"line {n.lineno}: .{n.attr}")
    return found


def _is_name(node: ast.AST, names: set[str]) -> bool:
    return isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in names


def _dispatch_names() -> set[str]:
    from ulee_core import registry

    return set(registry.METHODS) | set(registry.ENCODERS)


def test_the_special_case_scan_finds_the_old_diayn_branch_by_hand():
    old = 'if cfg.fixed_task_run and cfg.network.encoder == "skill":\n    fixed = state.carry.agent.skill\n'
    assert _method_special_cases(ast.parse(old), _dispatch_names()) == ["line 1: 'skill'", "line 1: .encoder"]
    assert _method_special_cases(ast.parse('if cfg.method != "diayn": pass'), _dispatch_names()) == ["line 1: 'diayn'"]
    assert _method_special_cases(ast.parse('if who.skills is None: x = "skill"'), _dispatch_names()) == []


def test_the_shared_machinery_and_a_lifetimes_inspection_name_no_method():
    found = {
        f: _method_special_cases(ast.parse((ROOT / "ulee_core" / f).read_text()), _dispatch_names()) for f in GENERIC
    }
    inspection = ast.parse((ROOT / "ulee_core" / "inspection.py").read_text())
    record = next(n for n in ast.walk(inspection) if isinstance(n, ast.FunctionDef) and n.name == "record_lifetime")
    found["inspection.py:record_lifetime"] = _method_special_cases(record, _dispatch_names())
    assert {f: hits for f, hits in found.items() if hits} == {}

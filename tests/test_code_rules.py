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


def test_the_pipeline_module_only_runs_a_plan():
    assert len((ROOT / "ulee_core" / "pipeline.py").read_text().splitlines()) <= 450
    defined = {n.name for n in ast.parse((ROOT / "ulee_core" / "pipeline.py").read_text()).body if hasattr(n, "name")}
    assert not defined & {"estimate_hours", "shares", "groups", "listing", "claim", "Schedule"}

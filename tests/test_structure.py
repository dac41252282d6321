"""The package layout stays navigable: imports go downwards and the calibration stays small.

Reads the source with ``ast`` (nothing is imported). The import graph of ``core`` and ``app``
must have no circle except the one still being untangled (estimators <-> smoother); every
function of ``core/calibration/`` stays within 80 lines and every module within 350.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: import circles not yet broken (strongly connected groups of modules)
KNOWN_CIRCLES = [{"core.estimators", "core.smoother"}]


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in ("core", "app"):
        for p in (ROOT / pkg).rglob("*.py"):
            name = ".".join(p.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = p
    return mods


def _import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                parts = m.split(".")
                if node.level:
                    keep = len(parts) - node.level + (p.name == "__init__.py")
                    base = ".".join(parts[:keep] + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for t in targets:
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                # a package's own __init__ is not an edge for the modules inside it
                if t and t != m and not (mods[t].name == "__init__.py" and m.startswith(t + ".")):
                    graph[m].add(t)
    return graph


def _circles(graph: dict[str, set[str]]) -> list[set[str]]:
    """Strongly connected groups of more than one module (reachability, small graphs only)."""
    reach = {}
    for m in graph:
        seen, todo = set(), [m]
        while todo:
            for n in graph[todo.pop()]:
                if n not in seen:
                    seen.add(n)
                    todo.append(n)
        reach[m] = seen
    groups: list[set[str]] = []
    for m in graph:
        group = {m} | {n for n in reach[m] if m in reach[n]}
        if len(group) > 1 and group not in groups:
            groups.append(group)
    return groups


def test_no_import_circles_beyond_the_known_one():
    circles = _circles(_import_graph(_modules()))
    assert [c for c in circles if c not in KNOWN_CIRCLES] == []


def test_calibration_modules_and_functions_stay_small():
    for p in sorted((ROOT / "core" / "calibration").glob("*.py")):
        src = p.read_text()
        assert src.count("\n") <= 350, p.name
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = (node.end_lineno or node.lineno) - node.lineno + 1
                assert length <= 80, f"{p.name}:{node.name} has {length} lines"

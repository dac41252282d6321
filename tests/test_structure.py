"""The package layout stays navigable: imports go downwards and the calibration stays small.

Reads the source with ``ast`` (nothing is imported). The import graph of ``core`` and ``app``
must have no circle; no
function in ``core`` or ``app`` is over 80 lines and no module over 700, except the few listed
below that other work is still splitting; the split packages (``core/calibration/``,
``core/synthetic/``, ``core/io/``, ``core/safe_pickle/``) keep every module within 350 lines.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: import circles not yet broken (strongly connected groups of modules)
KNOWN_CIRCLES: list[set[str]] = []
#: functions over 80 lines not yet split (path:name); may only shrink
KNOWN_LONG_FUNCTIONS = {
    # the numba kernel writes a sample's band rows in one pass; split into helpers with arrays
    # passed in it ran 20 -> 30-35 ms per step even with inlining (docs/estimation.md)
    "core/smoother_jit.py:assemble",
    "core/vision/calib.py:estimate_calibration",
    "core/vision/fusion.py:fuse_frame_rotations",
}
#: modules over 700 lines not yet split; may only shrink
KNOWN_LARGE_MODULES: set[str] = set()
#: packages whose modules stay within 350 lines
SPLIT_PACKAGES = ("core/calibration", "core/synthetic", "core/io", "core/safe_pickle")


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


def _function_lengths(path: Path) -> dict[str, int]:
    lengths = {}
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            length = (node.end_lineno or node.lineno) - node.lineno + 1
            lengths[node.name] = max(length, lengths.get(node.name, 0))
    return lengths


def test_no_function_over_80_lines_beyond_the_known_ones():
    long = set()
    for p in _modules().values():
        rel = p.relative_to(ROOT).as_posix()
        long |= {f"{rel}:{name}" for name, n in _function_lengths(p).items() if n > 80}
    assert sorted(long - KNOWN_LONG_FUNCTIONS) == []


def test_no_module_over_700_lines_beyond_the_known_ones():
    large = {p.relative_to(ROOT).as_posix() for p in _modules().values()
             if p.read_text().count("\n") > 700}
    assert sorted(large - KNOWN_LARGE_MODULES) == []


def test_split_packages_keep_their_modules_small():
    for pkg in SPLIT_PACKAGES:
        files = sorted((ROOT / pkg).glob("*.py"))
        assert len(files) > 2, pkg
        for p in files:
            assert p.read_text().count("\n") <= 350, f"{pkg}/{p.name}"

"""Copy the generated benchmark tables into README.md (between ``<!-- NAME:start -->`` and
``<!-- NAME:end -->`` markers), so the README never holds a hand-typed result.

Sources: ``docs/benchmarks.md`` (written by ``benchmarks/bench_compare.py``): the "mean over"
table of each data source. Run after the benchmark::

    python scripts/update_readme_tables.py
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def mean_table(markdown: str, heading_prefix: str) -> str:
    """The markdown table that follows the ``### <heading_prefix>...`` heading."""
    lines = markdown.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("### ") and line[4:].startswith(heading_prefix):
            table = []
            for row in lines[i + 1:]:
                if row.startswith("|"):
                    table.append(row)
                elif table:
                    break
            if table:
                return "\n".join(table)
    raise SystemExit(f"docs/benchmarks.md: no table under a heading starting {heading_prefix!r}")


def replace_block(text: str, name: str, body: str) -> str:
    pattern = re.compile(rf"(<!-- {name}:start -->\n).*?(<!-- {name}:end -->)", re.S)
    if not pattern.search(text):
        raise SystemExit(f"README.md: markers for {name!r} are missing")
    return pattern.sub(lambda m: m.group(1) + body + "\n" + m.group(2), text)


def main() -> int:
    bench = (ROOT / "docs" / "benchmarks.md").read_text()
    readme_path = ROOT / "README.md"
    readme = readme_path.read_text()
    readme = replace_block(readme, "compare-ece276a", mean_table(bench, "ece276a: mean"))
    readme = replace_block(readme, "compare-broad", mean_table(bench, "broad: mean"))
    readme_path.write_text(readme)
    print("README.md: benchmark tables updated from docs/benchmarks.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Every subcommand's ``--help`` states each option's default once, and none where there is none."""

from __future__ import annotations

import argparse
import re

import pytest

from app.cli.help_format import DefaultsHelpFormatter
from app.cli.main import SUBCOMMANDS, build_parser, main

#: How a help text announces a default ("(default: X)", "(default X", "; default: X").
_DEFAULT_MARK = re.compile(r"\(default\b|;\s*default\b|\bdefault:", re.IGNORECASE)


def _option_blocks(text: str) -> dict[str, str]:
    """``--option`` -> its help block with whitespace normalised (wrapped lines joined)."""
    blocks: dict[str, list[str]] = {}
    current: list[str] | None = None
    for line in text.splitlines():
        m = re.match(r"^  (-{1,2}[\w-]+)", line)
        if m:
            current = blocks.setdefault(m.group(1), [])
            current.append(line)
        elif line.startswith("    ") and current is not None:
            current.append(line)
        else:
            current = None
    return {k: " ".join(" ".join(v).split()) for k, v in blocks.items()}


def _subparser(name: str) -> argparse.ArgumentParser:
    parser = build_parser(name)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_help_states_each_default_once_and_none_where_there_is_none(name, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    with pytest.raises(SystemExit) as exit_info:
        main([name, "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert "(default: None)" not in " ".join(text.split())
    assert "(default: False)" not in " ".join(text.split())
    blocks = _option_blocks(text)
    for option, block in blocks.items():
        assert len(_DEFAULT_MARK.findall(block)) <= 1, f"{name} {option}: {block}"
    # every option with a real default shows it (once, by the check above)
    for action in _subparser(name)._actions:
        if not action.option_strings or action.nargs == 0 or action.default in (None, [], ()):
            continue
        block = next(blocks[o] for o in action.option_strings if o in blocks)
        assert _DEFAULT_MARK.search(block), f"{name} {action.option_strings[0]}: {block}"


def test_formatter_appends_the_default_only_when_useful():
    p = argparse.ArgumentParser(prog="x", formatter_class=DefaultsHelpFormatter)
    p.add_argument("--width", type=int, default=1920, help="width in pixels")
    p.add_argument("--base", default=None, help="base file")
    p.add_argument("--files", action="append", default=[], help="a file (repeat)")
    p.add_argument("--force", action="store_true", help="overwrite")
    p.add_argument("--mode", default="fast", help="mode (default: fast, the quick one)")
    blocks = _option_blocks(p.format_help())
    assert blocks["--width"].endswith("width in pixels (default: 1920)")
    assert blocks["--base"].endswith("base file")
    assert blocks["--files"].endswith("a file (repeat)")
    assert blocks["--force"].endswith("overwrite")
    assert blocks["--mode"].endswith("mode (default: fast, the quick one)")

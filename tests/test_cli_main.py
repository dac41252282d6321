"""The ``imu-panorama`` dispatcher: help, unknown commands, user errors -> exit 2."""

from __future__ import annotations

import subprocess
import sys

import pytest

from app.cli import main as cli_main


def test_help_lists_every_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main.main([]) == 0
    out = capsys.readouterr().out
    for name in cli_main.SUBCOMMANDS:
        assert name in out


def test_unknown_command_is_a_usage_error() -> None:
    with pytest.raises(SystemExit) as exc:
        cli_main.main(["no-such-command"])
    assert exc.value.code == 2


def test_user_error_prints_one_line_and_exits_2(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from core.errors import DataError

    def failing(args: object) -> int:
        raise DataError("some/file.p", "truncated pickle")

    parser = cli_main.build_parser()
    monkeypatch.setattr(cli_main, "build_parser", lambda only=None: parser)
    parser._subparsers._group_actions[0].choices["synth"].set_defaults(func=failing)  # noqa: SLF001
    assert cli_main.main(["synth"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["imu-panorama synth: error: some/file.p: truncated pickle"]


def test_console_script_module_runs() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli.main", "--help"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0
    assert "estimate" in proc.stdout

"""The CLI: tables, JSON, --help on every command, one-line errors with exit code 2."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import pytest

from pldt_bench.cli import build_parser, main


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "pldt_bench.cli", *args], capture_output=True, text=True
    )


def test_tasks_table_lists_every_task(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    assert "hopper-medium-expert" in out and "maze2d-large-dense" in out and "72 tasks" in out
    assert "D4RL d4rl/infos.py" in out and ("placeholder" in out or "measured" in out)


def test_tasks_json_round_trips(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["tasks", "--family", "atari", "--json"]) == 0
    records = json.loads(capsys.readouterr().out)
    assert [r["id"] for r in records] == [
        "breakout-mixed",
        "qbert-mixed",
        "pong-mixed",
        "seaquest-mixed",
    ]
    assert records[2]["reference"] == {
        "min": -20.7, "max": 14.6, "status": "published",
        "source": records[2]["reference"]["source"],
    }  # fmt: skip
    assert main(["tasks", "show", "hopper-medium", "--json"]) == 0
    one = json.loads(capsys.readouterr().out)
    assert one["gym_id"] == "pldt_bench/hopper-medium" and one["paper_scores"]["PLDT"] == 69.4


def test_unknown_task_is_one_line_exit_2() -> None:
    proc = run_cli("tasks", "show", "hoper-medium")
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip().splitlines() == [
        "pldt-bench: error: unknown task 'hoper-medium'; did you mean 'hopper-medium' or "
        "'hopper-medium-replay' or 'hopper-medium-expert'? `pldt-bench tasks` lists them."
    ]


def test_unknown_family_is_one_line_exit_2() -> None:
    proc = run_cli("tasks", "--family", "mujocoo")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "unknown family 'mujocoo'; did you mean 'mujoco'?" in proc.stderr


def _all_parsers(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):  # type: ignore[no-untyped-def]
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _all_parsers(sub, (*path, name))


def test_every_command_has_help(capsys: pytest.CaptureFixture[str]) -> None:
    paths = [p for p, _ in _all_parsers(build_parser())]
    assert ("tasks",) in paths and ("tasks", "show") in paths
    for path in paths:
        with pytest.raises(SystemExit) as info:
            main([*path, "--help"])
        assert info.value.code == 0
        assert "usage: pldt-bench" in capsys.readouterr().out


def test_console_script_entry_point_declared() -> None:
    from importlib.metadata import entry_points

    (ep,) = [e for e in entry_points(group="console_scripts") if e.name == "pldt-bench"]
    assert ep.value == "pldt_bench.cli:main"

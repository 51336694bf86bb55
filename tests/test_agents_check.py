"""`pldt-bench agents check` (issue 16 §4): the shipped example passes every check; an agent
that builds a layer outside `seeded()` is caught (same seed, different weights) and the report
names the cause; a card that does not load is one line, exit code 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from pldt_bench.cli import main

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "my_agent"


def test_the_example_agent_passes(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["agents", "check", str(EXAMPLE / "my_agent.toml"), "--steps", "5"]) == 0
    out = capsys.readouterr().out
    assert "12 checks, 0 failed" in out and "FAIL" not in out
    assert "same seed: weights and actions after 5 updates: identical" in out


def test_layers_built_outside_seeded_are_caught(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The example with its network built outside `with seeded(seed):`.
    src = (EXAMPLE / "my_agent.py").read_text()
    unseeded = src.replace("with seeded(seed):", "if True:")
    assert unseeded != src
    # Its own module name: the example's `my_agent` may already be imported by another test.
    (tmp_path / "my_unseeded.py").write_text(unseeded)
    card = (
        (EXAMPLE / "my_agent.toml").read_text().replace("my_agent:MyAgent", "my_unseeded:MyAgent")
    )
    (tmp_path / "card.toml").write_text(card)
    assert main(["agents", "check", str(tmp_path / "card.toml"), "--steps", "5"]) == 1
    out = capsys.readouterr().out
    assert "FAIL  same seed: initial weights: two agents built with seed 0 differ" in out
    assert "build every layer inside `with seeded(seed):`" in out
    assert "FAIL  same seed: weights and actions after 5 updates" in out


def test_bad_card_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["agents", "check", str(tmp_path / "nope.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pldt-bench: error:") and len(err.splitlines()) == 1
    assert main(["agents", "check", str(EXAMPLE / "my_agent.toml"), "--task", "pong-mixed"]) == 2
    assert "pong-mixed" in capsys.readouterr().err

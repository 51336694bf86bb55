"""Where results go (issue 16 §1): a user's suite never writes into the checkout's committed
`results/` unless asked (`--results`); `run --dry-run` says where they will go; `report` and
`leaderboard SUITE` read them back from there, and the committed store stays readable."""

from __future__ import annotations

from pathlib import Path

import pytest

from pldt_bench.cli import main
from pldt_bench.cli.run import read_root
from pldt_bench.paths import home
from pldt_bench.runner.driver import default_results_root, repo_root


def test_default_is_home_not_the_checkout(monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    monkeypatch.delenv("PLDT_BENCH_RESULTS", raising=False)
    assert default_results_root() == home() / "results"
    repo = repo_root()
    if repo is not None:
        assert default_results_root() != repo / "results"
    assert main(["run", "quick", "--dry-run"]) == 0
    assert f"suite quick: results in {home() / 'results' / 'quick'}" in capsys.readouterr().err
    monkeypatch.setenv("PLDT_BENCH_RESULTS", "/tmp/elsewhere")
    assert default_results_root() == Path("/tmp/elsewhere")


def test_reading_finds_the_users_results_then_the_committed_ones(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("PLDT_BENCH_RESULTS", raising=False)
    assert read_root("x", "given") == Path("given")
    repo = repo_root()
    if repo is None:
        pytest.skip("an installed package has no committed results/")
    committed = repo / "results"
    assert read_root(None, None) == committed  # the whole board: the committed store
    assert read_root("cpu-leaderboard", None) == committed  # stored only there
    assert read_root("never-run", None) == home() / "results"
    run = home() / "results" / "cpu-leaderboard" / "pldt" / "hopper-medium" / "seed0.jsonl"
    run.parent.mkdir(parents=True)
    run.write_text("{}\n")
    assert read_root("cpu-leaderboard", None) == home() / "results"  # the user's own run wins

"""Shared test fixtures."""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("MPLBACKEND", "Agg")

# One torch thread for the whole suite: on this project's 2-core machines the default thread
# pool oversubscribes (the trainer tests took 73 s with it, 16 s without).
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _one_thread() -> object:
    """Every test starts on one torch thread, whatever an earlier one set (the runner's
    in-process runs call torch.set_num_threads), and leaves the count as it found it."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(autouse=True)
def _isolated_home(
    tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No test touches the user's real cache: PLDT_BENCH_HOME points at a fresh temp dir."""
    if "PLDT_BENCH_HOME_KEEP" not in os.environ:
        monkeypatch.setenv("PLDT_BENCH_HOME", str(tmp_path_factory.mktemp("pldt-home")))


# ---------------------------------------------------------------------------- fuzzing (issue 14)
def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--fuzz-long",
        action="store_true",
        help="run the long fuzz profile (1,000 mutated inputs per parser/loader, 11,000 in "
        "all; minutes) instead of CI's bounded one",
    )


@pytest.fixture(scope="session")
def fuzz_cases(request: pytest.FixtureRequest) -> int:
    """Mutated inputs per parser/loader: CI's bounded profile, or --fuzz-long's."""
    env = os.environ.get("PLDT_FUZZ_CASES")
    if env:
        return int(env)
    return 1000 if request.config.getoption("--fuzz-long") else 40

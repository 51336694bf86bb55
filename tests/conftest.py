"""Shared test fixtures."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(autouse=True)
def _isolated_home(
    tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No test touches the user's real cache: PLDT_BENCH_HOME points at a fresh temp dir."""
    if "PLDT_BENCH_HOME_KEEP" not in os.environ:
        monkeypatch.setenv("PLDT_BENCH_HOME", str(tmp_path_factory.mktemp("pldt-home")))

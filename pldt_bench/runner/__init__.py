"""Suites → run grid → backend (this process, a local process pool, Ray) → results store.

Names are resolved lazily (PEP 562) so that building the CLI (`pldt-bench --help`, `tasks`)
does not import torch through the trainer."""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "SuiteOutcome": "pldt_bench.runner.driver",
    "default_results_root": "pldt_bench.runner.driver",
    "run_queue": "pldt_bench.runner.driver",
    "run_suite": "pldt_bench.runner.driver",
    "RunSpec": "pldt_bench.runner.runs",
    "Suite": "pldt_bench.catalog.suites",
    "expand": "pldt_bench.runner.runs",
    "list_suites": "pldt_bench.catalog.suites",
    "load_suite": "pldt_bench.runner.runs",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'pldt_bench.runner' has no attribute {name!r}")

"""Where catalogues and the local cache live.

Catalogues (envs/, agents/, datasets/, suites/) are read from the installed package data
(``pldt_bench/_catalog``, written by setup.py) or, in a source checkout, from the repository's
top level. ``PLDT_BENCH_HOME`` (default: the user's cache dir) holds built datasets and runs.
"""

from __future__ import annotations

import os
from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent


def catalog_dir(name: str) -> Path:
    """The folder of catalogue `name` ('envs', 'agents', 'datasets' or 'suites').

    ``$PLDT_BENCH_CATALOG`` replaces the shipped catalogues with a folder of the user's own
    (holding envs/, datasets/, ...), e.g. to add tasks without editing the package."""
    override = os.environ.get("PLDT_BENCH_CATALOG")
    if override:
        return Path(override).expanduser() / name
    installed = _PACKAGE / "_catalog" / name
    if installed.is_dir():
        return installed
    return _PACKAGE.parent / name


def home() -> Path:
    """Root of the local cache: ``$PLDT_BENCH_HOME`` or ``~/.cache/pldt-bench``."""
    env = os.environ.get("PLDT_BENCH_HOME")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "pldt-bench"

"""User-facing errors.

Every mistake a user can make (unknown id, malformed catalogue, bad data, impossible budget)
raises a :class:`BenchError` whose message is one line that names the fix. The CLI prints that
line and exits with code 2; library callers can catch the class.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class BenchError(Exception):
    """An error caused by the user's input; its message is one line that says how to fix it."""


class CatalogError(BenchError):
    """A catalogue file (TOML) is malformed or inconsistent."""


class DataError(BenchError):
    """A dataset or policy file is missing, corrupt or does not match its task."""


class UnknownIdError(BenchError, KeyError):
    """An id (task, dataset, agent, suite, policy) that no catalogue defines."""

    def __init__(self, kind: str, name: str, known: Iterable[str], hint: str = "") -> None:
        known = sorted(known)
        close = difflib.get_close_matches(name, known, n=3, cutoff=0.6)
        msg = f"unknown {kind} {name!r}"
        if close:
            msg += "; did you mean " + " or ".join(repr(c) for c in close) + "?"
        if hint:
            # "unknown task 'x'; `pldt-bench tasks` lists them." / "… (in envs/mujoco.toml …)"
            msg += f" {hint}" if close or hint.startswith("(") else f"; {hint}"
        super().__init__(msg)
        self.kind, self.name, self.close = kind, name, close

    def __str__(self) -> str:  # KeyError would otherwise quote the message
        return str(self.args[0])

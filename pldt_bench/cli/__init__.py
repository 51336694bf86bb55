"""The ``pldt-bench`` command line: the top floor, a thin layer that parses arguments and calls
the library.

One module per command group (``tasks``, ``datasets``, ``zoo``, ``train``/``evaluate``/``agents``,
``run``/``report``, ``bench``), each exposing ``register(subparsers)``; this module assembles
them. Every user mistake surfaces as one line on stderr and exit code 2 (no traceback, see
:mod:`pldt_bench.cli.common`); ``--json`` gives machine-readable output where a command lists
things. The command modules import the library inside their handlers, so that ``--help`` and
``pldt-bench tasks`` start without importing torch (~1 s instead of ~4-7 s): the one place in the
package where imports of its own modules sit inside functions on purpose.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from pldt_bench import __version__
from pldt_bench.cli import bench, datasets, run, tasks, train, zoo
from pldt_bench.cli.common import OneLineParser, dispatch, render_table

__all__ = ["build_parser", "dispatch", "main", "render_table"]

# Command groups in the order `--help` shows them.
GROUPS = (tasks, datasets, zoo, train, run, bench)


def build_parser() -> argparse.ArgumentParser:
    """The whole command tree (also used by tests to check every command has --help)."""
    parser = OneLineParser(
        prog="pldt-bench",
        description="Offline-RL benchmark suite centred on PLDT: tasks, datasets, agents, "
        "leaderboards.",
    )
    parser.add_argument("--version", action="version", version=f"pldt-bench {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    for group in GROUPS:
        group.register(sub)
    _progress_flag_everywhere(parser)
    return parser


def _progress_flag_everywhere(parser: argparse.ArgumentParser) -> None:
    """Every command accepts ``--no-progress`` (scripts pass it to all of them); where a
    command shows no progress display it changes nothing, and its help says so."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _progress_flag_everywhere(child)
    if "--no-progress" not in parser._option_string_actions:
        parser.add_argument("--no-progress", action="store_true",
                            help="accepted by every command; this one shows no progress display")  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    return dispatch(build_parser().parse_args(argv))

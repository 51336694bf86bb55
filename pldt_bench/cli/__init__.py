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

__all__ = ["build_parser", "dispatch", "main", "parse_args", "render_table"]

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


def _progress_flag_everywhere(parser: argparse.ArgumentParser, top: bool = True) -> None:
    """Every command accepts ``--no-progress`` (scripts pass it to all of them), before the
    command (``pldt-bench --no-progress run …``) or after it; where a command shows no progress
    display it changes nothing, and its help says so.

    A subcommand's copy defaults to ``SUPPRESS``: argparse copies a subparser's defaults over
    the parent's values, so a plain ``False`` there undid the flag given before the command. A
    command whose flag is stored under another name (``datasets build --quiet``) records that
    name, and :func:`parse_args` sets it too."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _progress_flag_everywhere(child, top=False)
    flag = parser._option_string_actions.get("--no-progress")
    if flag is None:
        help_ = ("no progress display (also accepted after the command)" if top else
                 "accepted by every command; this one shows no progress display")  # fmt: skip
        flag = parser.add_argument("--no-progress", action="store_true", help=help_)
    if top:
        return
    if flag.dest == "no_progress":
        flag.default = argparse.SUPPRESS
    else:
        parser.set_defaults(no_progress_dest=flag.dest)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The parsed command line; ``--no-progress`` before the command also sets a command's own
    name for it (``quiet``)."""
    args = build_parser().parse_args(argv)
    dest = getattr(args, "no_progress_dest", None)
    if args.no_progress and dest:
        setattr(args, dest, True)
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    return dispatch(parse_args(argv))

"""What every command shares: the one-line argument errors, and running a parsed command so
that a user's mistake is one line on stderr with exit code 2 (no traceback)."""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn

from pldt_bench.errors import BenchError
from pldt_bench.io import disk_error
from pldt_bench.text import render_table

__all__ = ["OneLineParser", "dispatch", "one_line", "render_table"]


class OneLineParser(argparse.ArgumentParser):
    """Argument errors (``--seed abc``, a missing argument) as one line naming the fix, exit
    code 2, instead of argparse's usage dump; ``--help`` still prints the full usage."""

    def error(self, message: str) -> NoReturn:  # argparse's hook
        print(f"{self.prog}: error: {message}; `{self.prog} --help` lists the options",
              file=sys.stderr)  # fmt: skip
        sys.exit(2)


def one_line(exc: BaseException) -> str:
    """An error's message as the one line the CLI prints (a stray newline never splits it)."""
    return " ".join(str(exc).split("\n")).strip()


def dispatch(args: argparse.Namespace) -> int:
    """Run a parsed command: a user's mistake is one line on stderr and exit code 2."""
    try:
        return int(args.func(args) or 0)
    except BenchError as exc:
        print(f"pldt-bench: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full or read-only disk, no permission, a name too long
        err = disk_error(exc)
        if err is None:
            raise
        print(f"pldt-bench: error: {one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pldt-bench: interrupted", file=sys.stderr)
        return 130

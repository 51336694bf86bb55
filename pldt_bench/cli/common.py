"""What every command shares: the one-line argument errors, the argument types that refuse
nonsense at parse time (before a dataset loads or a run starts), JSON output that never holds
NaN, and running a parsed command so that a user's mistake is one line on stderr with exit code
2 (no traceback)."""

from __future__ import annotations

import argparse
import json
import math
import os
import stat
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from pldt_bench.catalog.suite_fields import TRAINING_SEEDS
from pldt_bench.catalog.tasks import MAX_COUNT
from pldt_bench.errors import BenchError
from pldt_bench.io import check_writable, disk_error, file_in_the_way
from pldt_bench.text import render_table

__all__ = [
    "ANY_SEED", "MAX_COUNT", "MAX_PARALLEL", "MAX_REPS", "TRAINING_SEED", "TRAINING_SEEDS",
    "OneLineParser", "check_file_target", "check_folder", "count", "dispatch", "finite", "folder", "json_text",
    "one_line", "print_json", "render_table", "seed_below",
]  # fmt: skip

MAX_PARALLEL = 1024
"""Most ``--workers`` / ``--threads``: more is a typo, not a plan (torch.set_num_threads(2**31 -
1) passes, then libgomp fails asking for 463 GB at the first matmul)."""
MAX_REPS = 1_000_000
"""Most bootstrap resamples (``--reps``): 500 × the default 2000 (more is a typo, not a plan)."""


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


# ---------------------------------------------------------------------------- argument types
# Each returns an argparse ``type``: a bad value is `argument --opt: <why>` on one line (exit 2)
# at parse time. Integer types keep argparse's "invalid int value: 'abc'" for what is no integer.
def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid int value: {text!r}") from None


def count(low: int = 1, high: int = MAX_COUNT) -> Callable[[str], int]:
    """An integer option in [low, high] (steps, episodes, workers): the suites' budget rule,
    worded as they word it (``catalog.suite_fields.check_budget``)."""

    def parse(text: str) -> int:
        value = _int(text)
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(
                f"must be an integer >= {low} and <= {high}, got {text.strip()}"
            )
        return value

    parse.__name__ = "int"
    return parse


def seed_below(limit: int) -> Callable[[str], int]:
    """A seed option in [0, limit), worded as a suite's ``seeds``."""

    def parse(text: str) -> int:
        value = _int(text)
        if not 0 <= value < limit:
            raise argparse.ArgumentTypeError(
                f"must be an integer in [0, {limit}), got {text.strip()}"
            )
        return value

    parse.__name__ = "int"
    return parse


TRAINING_SEED = seed_below(TRAINING_SEEDS)
"""A training seed (``train --seed``, ``run --only-seed``, ``policies train --seed``)."""
ANY_SEED = seed_below(MAX_COUNT + 1)
"""An episode or sampling seed (``evaluate --seed``: the trainer's own start at 1 000 000; a
dataset card's seed is at most MAX_COUNT)."""


def finite(low: float = -math.inf, high: float = math.inf) -> Callable[[str], float]:
    """A float option that is a finite number in [low, high] (never nan or inf)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid float value: {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text.strip()}")
        if not low <= value <= high:
            within = f">= {low:g}" if high == math.inf else f"in [{low:g}, {high:g}]"
            raise argparse.ArgumentTypeError(f"must be a number {within}, got {text.strip()}")
        return value

    parse.__name__ = "float"
    return parse


def _kind(path: Path) -> str:
    return "a file" if path.is_file() else "a device or pipe"


def _not_a_folder(text: str) -> str | None:
    """Why ``text`` cannot be an output folder (None: it is one, or can be made)."""
    if not text:
        return "is empty; give a folder"
    path = Path(text)
    blocker = file_in_the_way(path)
    if blocker is None:
        return None
    kind = _kind(blocker)
    what = f"is {kind}" if blocker == path else f"is inside {blocker}, which is {kind}"
    return f"{text} {what}, not a folder; give a folder (it is created if missing)"


def folder(text: str) -> str:
    """A folder option's type (outputs, results roots): a folder, or a path not there yet;
    an existing file there (or above it) is refused before any work."""
    why = _not_a_folder(text)
    if why is not None:
        raise argparse.ArgumentTypeError(why)
    return text


def check_folder(option: str, text: str) -> str:
    """:func:`folder` for an option that is a folder only in some uses (``leaderboard --out``)."""
    why = _not_a_folder(text)
    if why is not None:
        raise BenchError(f"{option} {why}")
    return text


def check_file_target(option: str, path: Path, devices: bool = False) -> None:
    """Refuse an output file that cannot be written, before the work that makes it: a folder
    at the path, a file above it, a device that refuses a write (/dev/full: the disk is full),
    and, unless ``devices`` (output written in place, not renamed over), any device or pipe:
    an atomic write would replace the device node itself."""
    where = f"{option} {path}"
    if path.is_dir():
        raise BenchError(f"{where} is a folder; give a file path")
    blocker = file_in_the_way(path.parent)
    if blocker is not None:
        raise BenchError(
            f"{where}: {blocker} is {_kind(blocker)}, not a folder; give a path in a folder"
        )
    try:
        mode = path.stat().st_mode
    except OSError:
        mode = None  # not there yet
    if mode is None or stat.S_ISREG(mode):  # a file there or to come: its folder must take it
        check_writable(path.parent, option, keep=False, option=option)
        return
    try:  # a zero-byte write: /dev/full refuses it, nothing is written anywhere
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_NONBLOCK)
        try:
            os.write(fd, b"")
        finally:
            os.close(fd)
    except OSError as exc:  # a pipe nobody reads (ENXIO), a device with no driver
        err = disk_error(exc, path, option)
        if err is not None:
            raise err from None
        raise BenchError(f"cannot write {where} ({exc.strerror}); give a file path") from None
    if not devices:
        raise BenchError(f"{where} is not a regular file (a device or pipe); give a file path")


# ---------------------------------------------------------------------------- JSON output
def _finite_json(obj: Any) -> Any:
    """``obj`` with every nan / inf float as null: strict JSON (RFC 8259 has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite_json(v) for v in obj]
    return obj


def json_text(obj: Any, indent: int | None = 2, default: Callable[[Any], Any] | None = None) -> str:
    """What a ``--json`` prints: valid JSON, a non-finite number as null, never NaN."""
    if default is not None:  # objects json cannot write (paths): through ``default`` first
        obj = json.loads(json.dumps(obj, default=default))
    return json.dumps(_finite_json(obj), indent=indent, allow_nan=False)


def print_json(
    obj: Any, indent: int | None = 2, default: Callable[[Any], Any] | None = None
) -> None:
    """Print :func:`json_text` of ``obj`` on stdout."""
    print(json_text(obj, indent=indent, default=default))


def _stdout_reader_gone() -> bool:
    """Whether stdout is a pipe whose reader has closed it (poll reports POLLERR on its write
    end): a BrokenPipeError is stdout's, and not another pipe's, only then."""
    import select

    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & select.POLLERR for _, ev in poller.poll(0))
    except (OSError, ValueError, AttributeError):  # no real stdout (a test's capture)
        return False


def _reader_gone() -> int:
    """Exit status when stdout's reader closed the pipe: 141 (128 + SIGPIPE, what `yes | head`
    gives), with stdout pointed at /dev/null so that the interpreter's last flush at exit does
    not fail again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # no real stdout (a test's capture)
        pass
    return 141


def dispatch(args: argparse.Namespace) -> int:
    """Run a parsed command: a user's mistake is one line on stderr and exit code 2."""
    try:
        return int(args.func(args) or 0)
    except BenchError as exc:
        print(f"pldt-bench: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (`pldt-bench tasks | head -1`): stop quietly
        if not _stdout_reader_gone():
            raise  # another pipe's (a FIFO given as an output file, a worker's)
        return _reader_gone()
    except OSError as exc:  # a full or read-only disk, no permission, a name too long
        err = disk_error(exc)
        if err is None:
            raise
        print(f"pldt-bench: error: {one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pldt-bench: interrupted", file=sys.stderr)
        return 130

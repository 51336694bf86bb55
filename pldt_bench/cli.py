"""The ``pldt-bench`` command line: a thin layer that parses arguments and calls the library.

Each command group lives next to the code it drives and exposes ``register(subparsers)``;
this module only assembles them. Every user mistake surfaces as one line on stderr and exit
code 2 (no traceback); ``--json`` gives machine-readable output where a command lists things.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from collections.abc import Sequence
from dataclasses import fields
from typing import Any, NoReturn

from pldt_bench import __version__
from pldt_bench.errors import BenchError

# Command groups registered from other modules, in the order `--help` shows them.
_GROUPS = (
    "pldt_bench.data.datasets_cli",
    "pldt_bench.zoo.commands",
    "pldt_bench.algos.cli",
    "pldt_bench.runner.cli",
    "pldt_bench.bench",
)


def _short_source(source: str) -> str:
    """The citation's head, for a table cell ('D4RL d4rl/infos.py (…)' → 'D4RL d4rl/infos.py')."""
    for stop in (" (", ";", ","):
        source = source.split(stop)[0]
    return source if len(source) <= 40 else source[:39] + "…"


def _reference_cell(ref: Any) -> str:
    return _short_source(ref.source) if ref.status == "published" else ref.status


def _fmt(x: float | None) -> str:
    return "—" if x is None else f"{x:.6g}"


def task_record(spec: Any) -> dict[str, Any]:
    """A task as plain JSON-able data (what `tasks --json` and `tasks show --json` print)."""
    record: dict[str, Any] = {f.name: getattr(spec, f.name) for f in fields(spec)}
    record["gym_id"] = spec.gym_id
    record["env_kwargs"] = dict(spec.env_kwargs)
    record["paper_scores"] = dict(spec.paper_scores)
    record["wrappers"] = [{"name": w.name, **dict(w.kwargs)} for w in spec.wrappers]
    record["reference"] = {f.name: getattr(spec.reference, f.name) for f in fields(spec.reference)}
    record["rtg_targets"] = list(spec.rtg_targets)
    record["directions"] = list(spec.directions)
    return record


def render_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A plain-text table with columns padded to their widest cell."""
    widths = [
        max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)
    ]
    lines = ["  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)).rstrip()]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    return "\n".join(lines)


def _cmd_tasks(args: argparse.Namespace) -> int:
    from pldt_bench.catalog import registry

    reg = registry()
    if args.action == "show":
        spec = reg[args.id]
        if args.json:
            print(json.dumps(task_record(spec), indent=2))
            return 0
        ref = spec.reference
        print(f"{spec.id}  ({spec.family})  gymnasium id: {spec.gym_id}")
        print(f"  {spec.description}")
        print(f"  environment      {spec.env_id} {dict(spec.env_kwargs) or ''}".rstrip())
        wrappers = ", ".join(w.name for w in spec.wrappers) or "none"
        print(f"  wrappers         {wrappers}")
        print(f"  max steps        {spec.max_episode_steps}")
        print(f"  dataset          {spec.dataset_id} (quality: {spec.quality})")
        targets = ", ".join(f"{t:g}" for t in spec.rtg_targets)
        print(f"  rtg targets      {targets} (scale {spec.rtg_scale:g})")
        print(
            f"  score            {spec.score_kind}: min {_fmt(ref.min)}, "
            f"max {_fmt(ref.max)} [{ref.status}]"
        )
        print(f"  reference source {ref.source}")
        if spec.variant:
            print(f"  variant          {spec.variant} of {spec.parent}")
        if spec.paper_scores:
            scores = ", ".join(f"{k} {v:g}" for k, v in spec.paper_scores.items())
            print(f"  paper scores     {scores}")
            print(f"  paper source     {spec.paper_source}")
        return 0

    specs = reg.family(args.family) if args.family else list(reg)
    if args.json:
        print(json.dumps([task_record(s) for s in specs], indent=2))
        return 0
    rows = [
        [s.id, s.family, s.env_id, s.dataset_id, _fmt(s.reference.min), _fmt(s.reference.max),
         _reference_cell(s.reference)]
        for s in specs
    ]  # fmt: skip
    print(
        render_table(
            ["task", "family", "environment", "dataset", "ref min", "ref max", "reference"], rows
        )
    )
    print(f"\n{len(specs)} tasks. `pldt-bench tasks show ID` gives one in full.")
    return 0


class OneLineParser(argparse.ArgumentParser):
    """Argument errors (``--seed abc``, a missing argument) as one line naming the fix, exit
    code 2, instead of argparse's usage dump; ``--help`` still prints the full usage."""

    def error(self, message: str) -> NoReturn:  # argparse's hook
        print(f"{self.prog}: error: {message}; `{self.prog} --help` lists the options",
              file=sys.stderr)  # fmt: skip
        sys.exit(2)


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

    tasks = sub.add_parser("tasks", help="list the tasks of the registry, or show one")
    tasks.add_argument(
        "--family", help="only this family (mujoco, cheetah_dir, maze2d, adroit, atari)"
    )
    tasks.add_argument("--json", action="store_true", help="print JSON instead of a table")
    tasks.set_defaults(func=_cmd_tasks, action="list")
    tasks_sub = tasks.add_subparsers(dest="action", metavar="ACTION")
    show = tasks_sub.add_parser("show", help="show one task in full")
    show.add_argument("id", help="task id, e.g. hopper-medium")
    show.add_argument("--json", action="store_true", help="print JSON")
    show.set_defaults(func=_cmd_tasks, action="show")

    for module in _GROUPS:
        importlib.import_module(module).register(sub)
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


def _one_line(exc: BaseException) -> str:
    """An error's message as the one line the CLI prints (a stray newline never splits it)."""
    return " ".join(str(exc).split("\n")).strip()


def dispatch(args: argparse.Namespace) -> int:
    """Run a parsed command: a user's mistake is one line on stderr and exit code 2."""
    from pldt_bench.io import disk_error

    try:
        return int(args.func(args) or 0)
    except BenchError as exc:
        print(f"pldt-bench: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full or read-only disk, no permission, a name too long
        err = disk_error(exc)
        if err is None:
            raise
        print(f"pldt-bench: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pldt-bench: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

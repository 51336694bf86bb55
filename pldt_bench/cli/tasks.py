"""``pldt-bench tasks``: the task registry as a table, JSON, or one task in full."""

from __future__ import annotations

import argparse
from dataclasses import fields
from typing import Any

from pldt_bench.catalog import registry
from pldt_bench.cli.common import print_json
from pldt_bench.text import render_table


def register(sub: argparse._SubParsersAction) -> None:
    """Add `tasks` (and `tasks show ID`) to the main CLI."""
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


def _cmd_tasks(args: argparse.Namespace) -> int:
    reg = registry()
    if args.action == "show":
        spec = reg[args.id]
        if args.json:
            print_json(task_record(spec))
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
        print_json([task_record(s) for s in specs])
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

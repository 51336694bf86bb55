"""``pldt-bench bench``: this machine's GEMM peak and every agent's cost against it
(:mod:`pldt_bench.bench` measures; this module only parses and prints)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pldt_bench.cli.common import check_file_target, count, json_text
from pldt_bench.errors import BenchError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `bench` to the main CLI."""
    b = subparsers.add_parser(
        "bench",
        help="time every agent on this machine against its GEMM peak (one table, JSON out)",
        description="Measure this CPU's one-thread fp32 GEMM peak (bf16 only where native), then "
        "each agent's update (ms, FLOPs, GFLOP/s, fraction of peak, sampling share) at the "
        "cards' and the suites' settings, and its evaluation policy at 10 and 50 envs. "
        "Example: pldt-bench bench --suite cpu-leaderboard --json bench.json --save",
    )
    b.add_argument("--task", default="hopper-medium", help="task whose shapes the data take")
    b.add_argument("--suite", action="append", default=None, metavar="SUITE",
                   help="also time each agent at this suite's settings (repeatable; default "
                   "cpu-leaderboard)")  # fmt: skip
    b.add_argument("--no-cards", action="store_true", help="skip the cards' own settings")
    b.add_argument("--agent", action="append", default=[], metavar="ID",
                   help="only this agent id (repeatable)")  # fmt: skip
    b.add_argument("--steps", type=count(1), default=8, help="timed updates per row (default 8)")
    b.add_argument("--quick", action="store_true",
                   help="a few seconds per agent: small GEMMs, 2 steps, 10 envs (a smoke test; "
                   "never saved)")  # fmt: skip
    b.add_argument("--json", metavar="PATH", help="also write the figures as JSON here")
    b.add_argument("--save", action="store_true",
                   help="store the figures for this machine; `run --dry-run` then estimates "
                   "costs from them")  # fmt: skip
    b.set_defaults(func=_cmd)


def _cmd(args: argparse.Namespace) -> int:
    out = Path(args.json) if args.json else None
    if out is not None:  # before minutes of timing: written in place, so /dev/stdout works
        if not out.parent.is_dir():
            raise BenchError(f"--json {out}: folder {out.parent} does not exist")
        check_file_target("--json", out, devices=True)
    if args.save and args.quick:
        raise BenchError("--quick figures are not saved (too few steps): drop --save or --quick")
    from pldt_bench.bench import render, run_bench, save

    suites = ["cpu-leaderboard"] if args.suite is None else args.suite
    result = run_bench(args.task, suites, not args.no_cards, args.agent, args.steps, args.quick)
    print(render(result))
    if out is not None:
        out.write_text(json_text(result, default=str) + "\n", encoding="utf-8")
        print(f"wrote {out}", file=sys.stderr)
    if args.save:
        print(f"saved {save(result)}", file=sys.stderr)
    return 0

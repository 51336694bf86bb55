"""`pldt-bench run | report | leaderboard | quickstart`: suites in, tables out.

pldt-bench run quick                                  # every agent, one task, tiny budget
pldt-bench run cpu-leaderboard --workers 2            # resumable: repeat after any crash
pldt-bench run cpu-leaderboard --agent my_agent.toml  # add your agent to the board
pldt-bench run paper-table2 --backend ray --address auto
pldt-bench run delayed --only-agent dt --only-task hopper-medium --dry-run
pldt-bench report cpu-leaderboard --format md,csv,latex --out reports/cpu
pldt-bench leaderboard                                # rebuild leaderboard.md
pldt-bench quickstart                                 # ≤ 5 minutes on 2 idle CPU cores
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from pldt_bench.cli.common import (
    MAX_PARALLEL,
    MAX_REPS,
    TRAINING_SEED,
    check_file_target,
    check_folder,
    count,
    folder,
)
from pldt_bench.errors import BenchError

WORKERS = count(1, MAX_PARALLEL)
"""``--workers`` of ``run`` and ``quickstart``."""
REPS = count(1, MAX_REPS)
"""``--reps`` of ``report`` and ``leaderboard``."""


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `run`, `report`, `leaderboard` and `quickstart` to the main CLI."""
    r = subparsers.add_parser(
        "run",
        help="run a suite (agents × tasks × seeds), resuming whatever is already done",
        description="Expand a suite into runs, skip the ones whose results are stored, resume "
        "interrupted ones from their checkpoints, and store every evaluation; runs go seed by "
        "seed. Several suites run as one queue. Examples: pldt-bench run cpu-leaderboard "
        "--workers 2; pldt-bench run delayed prompt-quality cpu-leaderboard --workers 2",
    )
    r.add_argument(
        "suite", nargs="*", metavar="SUITE",
        help="suite name (`pldt-bench run --list`) or a suite .toml; several run as one queue, "
        "in order, in one pool of workers (a run they share runs once)",
    )  # fmt: skip
    r.add_argument("--list", action="store_true", help="list the shipped suites and exit")
    r.add_argument("--workers", type=WORKERS, default=1, help="runs at once (default 1)")
    r.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local process pool (default) or Ray (pip install -e .[ray])")  # fmt: skip
    r.add_argument("--address", help="Ray cluster address (default: start a local Ray)")
    r.add_argument("--agent", action="append", default=[], metavar="CARD",
                   help="add an agent card (name or .toml path) to the suite; repeatable")  # fmt: skip
    r.add_argument(
        "--only-agent",
        action="append",
        default=[],
        metavar="ID",
        help="only this agent id (repeatable)",
    )
    r.add_argument(
        "--only-task",
        action="append",
        default=[],
        metavar="TASK",
        help="only this task id (repeatable)",
    )
    r.add_argument(
        "--only-seed", action="append", default=[], type=TRAINING_SEED, metavar="SEED",
        help="only this seed (repeatable)",
    )  # fmt: skip
    r.add_argument(
        "--dry-run",
        action="store_true",
        help="show the runs, their state and the estimated cost; run nothing",
    )
    r.add_argument(
        "--results",
        type=folder,
        help="results root (default: $PLDT_BENCH_RESULTS, else $PLDT_BENCH_HOME/results; the "
        "checkout's committed store only when named: --results results)",
    )
    r.add_argument(
        "--runs-dir",
        type=folder,
        help="where run dirs / checkpoints go (default $PLDT_BENCH_HOME/runs/suites)",
    )
    r.add_argument("--threads", type=count(1, MAX_PARALLEL), default=1,
                   help="torch CPU threads per run (default 1)")  # fmt: skip
    r.add_argument("--no-progress", action="store_true", help="no progress display")
    r.set_defaults(func=_run)

    p = subparsers.add_parser(
        "report",
        help="comparison tables, statistics and plots of a suite's stored results",
        description="Write report.md (+ summary.csv, evaluations.csv, report.tex) and PNG plots "
        "from the results store. Example: pldt-bench report quick --format md,csv --out out/quick",
    )
    p.add_argument("suite", help="suite name or .toml")
    p.add_argument(
        "--format", default="md,csv,latex", help="comma list of md, csv, latex (default all)"
    )
    p.add_argument(
        "--out", type=folder, help="output folder (default: $PLDT_BENCH_HOME/reports/<suite>)"
    )
    p.add_argument("--results", type=folder, help=_READ_HELP)
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--reps", type=REPS, default=2000, help="bootstrap resamples (default 2000)")
    p.add_argument("--print", action="store_true", help="also print the Markdown report")
    p.set_defaults(func=_report)

    lb = subparsers.add_parser(
        "leaderboard",
        help="a suite's leaderboard (Markdown, HTML site), or rebuild leaderboard.md",
        description="Without SUITE: rebuild leaderboard.md (next to the results root: the "
        "checkout's committed results/) from every shipped suite's results. With SUITE (a name "
        "or your .toml): that suite's board, leaderboard.md and its figures in --out DIR. "
        "--html DIR writes a self-contained static site (no server, no CDN). Examples: "
        "pldt-bench leaderboard; pldt-bench leaderboard my_suite.toml --html site/",
    )
    lb.add_argument("suite", nargs="?", help="suite name or .toml (default: the whole board)")
    lb.add_argument("--results", type=folder, help=_READ_HELP)
    lb.add_argument(
        "--out",
        help="without SUITE: the file to write (default: leaderboard.md next to the results "
        "root); with SUITE: a folder (default $PLDT_BENCH_HOME/leaderboards/<suite>)",
    )
    lb.add_argument(
        "--html", metavar="DIR", type=folder, help="also write the static web leaderboard here"
    )
    lb.add_argument("--reps", type=REPS, default=2000, help="bootstrap resamples (default 2000)")
    lb.add_argument(
        "--no-plots", action="store_true", help="skip the figures (docs/leaderboard/*.png)"
    )
    lb.set_defaults(func=_leaderboard)

    q = subparsers.add_parser(
        "quickstart",
        help="build a dataset, train every agent briefly, print the comparison (≤ 5 min on 2 idle CPUs)",
        description="Runs the `quickstart` suite into $PLDT_BENCH_HOME/quickstart and prints "
        "its table and statistics. Tiny budget: it shows the pipeline, not which agent is best.",
    )
    q.add_argument("--workers", type=WORKERS, default=2, help="runs at once (default 2)")
    q.add_argument(
        "--fresh", action="store_true", help="discard a previous quickstart's results first"
    )
    q.add_argument("--suite", default="quickstart", help="suite to run (default quickstart)")
    q.add_argument("--no-progress", action="store_true", help="no progress display")
    q.set_defaults(func=_quickstart)


_READ_HELP = (
    "results root to read (default: $PLDT_BENCH_RESULTS, else $PLDT_BENCH_HOME/results when it "
    "holds the suite, else the checkout's committed results/)"
)


def read_root(suite_name: str | None, given: str | None) -> Path:
    """Where ``report`` / ``leaderboard`` read a suite's results: ``--results``, else where
    ``run`` writes by default when it holds the suite, else the checkout's committed store."""
    from pldt_bench.results import ResultsStore
    from pldt_bench.runner.driver import default_results_root, repo_root

    if given:
        return Path(given)
    default = default_results_root()
    repo = repo_root()
    committed = repo / "results" if repo is not None else None
    if committed is None or os.environ.get("PLDT_BENCH_RESULTS"):
        return default
    if suite_name is None:
        return committed
    if ResultsStore(default).runs(suite_name) or not ResultsStore(committed).runs(suite_name):
        return default
    return committed


# ---------------------------------------------------------------------------- run
def _suite(args: argparse.Namespace, name: str | None = None) -> Any:
    """The suite ``name`` (default ``args.suite``) with the command's --agent / --only-*."""
    from pldt_bench.catalog.suites import agent_entry
    from pldt_bench.runner.runs import load_suite

    suite = load_suite(name if name is not None else args.suite)
    if getattr(args, "agent", None):
        suite = suite.with_agents([agent_entry(a) for a in args.agent])
    if any(getattr(args, k, None) for k in ("only_agent", "only_task", "only_seed")):
        suite = suite.filtered(args.only_agent, args.only_task, args.only_seed)
    return suite


@contextmanager
def _sigterm_interrupts() -> Iterator[None]:
    """SIGTERM (``kill``, a scheduler's stop) ends a suite like Ctrl-C: the workers are stopped
    with the driver, what they stored stays, and the same command resumes. The previous handler
    is put back afterwards; off the main thread (an embedding app) nothing changes."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _run(args: argparse.Namespace) -> int:
    from pldt_bench.catalog.suites import list_suites
    from pldt_bench.runner.driver import (
        check_queue,
        default_results_root,
        default_runs_root,
        run_queue,
    )
    from pldt_bench.runner.runs import expand, load_suite

    if args.list or not args.suite:
        from pldt_bench.cli.common import render_table

        rows = []
        for name in list_suites():
            s = load_suite(name)
            n = len(expand(s))
            rows.append([name, str(n), s.description])
        print(render_table(["suite", "runs", "description"], rows))
        if not args.list:
            print("\ngive a suite: pldt-bench run SUITE", file=sys.stderr)
            return 2
        return 0
    if args.address is not None and args.backend != "ray":
        raise BenchError(f"--address {args.address} is a Ray cluster's: add --backend ray")
    suites = [_suite(args, name) for name in args.suite]  # every suite checked before any run
    check_queue(suites)
    # Checked (a folder, or not there yet) for the defaults too: --results / --runs-dir fix it.
    results = Path(check_folder("--results", str(args.results or default_results_root())))
    runs_dir = Path(check_folder("--runs-dir", str(args.runs_dir or default_runs_root())))
    for suite in suites:
        print(f"suite {suite.name}: results in {results / suite.name}", file=sys.stderr)
    if args.dry_run:
        from pldt_bench.runner.progress import fmt_seconds

        todo: dict[tuple[str, str], float | None] = {}
        for i, suite in enumerate(suites):
            if len(suites) > 1:
                print(("\n" if i else "") + f"== suite {suite.name} ({i + 1} of {len(suites)})")
            todo.update(_dry_run(suite, results, runs_dir, args.workers))
        if len(suites) > 1:  # each run once, a shared one in whichever suite holds it
            costs = list(todo.values())
            total = "not stated for every agent" if None in costs else (
                f"{sum(c or 0.0 for c in costs) / 3600:.1f} CPU-hours, about "
                f"{fmt_seconds(sum(c or 0.0 for c in costs) / max(args.workers, 1))} wall time "
                f"with --workers {args.workers}")  # fmt: skip
            print(f"\n== queue: {len(todo)} runs to do over {len(suites)} suites; cost: {total}")
        return 0
    with _sigterm_interrupts():
        out = run_queue(
            suites, backend=args.backend, workers=args.workers, address=args.address,
            results_root=results, runs_root=runs_dir, progress=not args.no_progress,
            threads=args.threads,
        )  # fmt: skip
    names = ", ".join(s.name for s in suites)
    print(
        f"suite{'s' * (len(suites) > 1)} {names}: {out.already_complete + len(out.done)}/"
        f"{out.total} runs complete ({out.already_complete} before, {len(out.done)} now), "
        f"{len(out.failed)} failed; {out.evals_after} evaluations stored ({out.written} new from "
        "this process)"
    )
    for key, err in out.failed.items():
        print(f"  failed {key}: {err}")
    for note in out.busy.values():  # another process holds these runs: one writer per run
        print(f"  {note}")
    for note in out.superseded:  # trained on data the cards no longer pin: redone
        print(f"  stale, redone: {note}")
    if not out.failed:
        where = f" --results {args.results}" if args.results else ""
        for name in args.suite:
            print(f"next: pldt-bench report {name}{where}; "
                  f"pldt-bench leaderboard {name}{where} --html SITE_DIR")  # fmt: skip
    return 1 if out.failed else 0


def _state_text(s: Any, suite_name: str) -> str:
    """A run's state in the dry run's table (a RunState)."""
    if s.stale:
        state = (
            f"stale: its data {s.stale.split(':')[-1][:12]} is not what the card pins now; reruns"
        )
    elif s.complete:
        state = "complete"
    elif s.evals_stored or s.checkpoint_step:
        state = f"partial: {s.evals_stored} evals, checkpoint at {s.checkpoint_step or 0}"
    else:
        state = "pending"
    return state + (f" (stored in {s.spec.suite})" if s.spec.suite != suite_name else "")


def _dry_run(
    suite: Any, results: Path, runs_dir: Path, workers: int
) -> dict[tuple[str, str], float | None]:
    """Print the suite's runs, their state, the datasets and the estimated cost; returns each
    run still to do, as (home suite, key), with its estimated seconds (None: not stated)."""
    from pldt_bench.cli.common import one_line, render_table
    from pldt_bench.data.cache import entry_info, is_built, resolve
    from pldt_bench.results import ResultsStore
    from pldt_bench.runner.driver import datasets_needed, plan
    from pldt_bench.runner.progress import fmt_seconds
    from pldt_bench.runner.runs import estimate_seconds, expand

    runs = expand(suite)
    states = plan(runs, ResultsStore(results), runs_dir)
    rows = []
    for s in states:
        t = s.spec.train
        rows.append([s.spec.key, str(t.steps), f"{t.eval_every or t.steps}×{t.eval_episodes}",
                     _state_text(s, suite.name)])  # fmt: skip
    print(render_table(["run", "steps", "eval", "state"], rows))
    todo = [s.spec for s in states if not s.complete]
    print(f"\n{len(runs)} runs, {len(runs) - len(todo)} complete, {len(todo)} to do")
    need = datasets_needed(todo)
    if need:
        parts = []
        for ident in need:
            try:
                spec, _ = resolve(ident)
            except BenchError:
                parts.append(f"{ident} (unknown)")
                continue
            if not is_built(spec.id):
                parts.append(f"{spec.id} (to build)")
                continue
            try:  # its header only: a damaged entry is named now, not by each run
                entry_info(spec.id)
                parts.append(f"{spec.id} (built)")
            except BenchError as exc:
                parts.append(f"{spec.id} (unreadable: {one_line(exc)})")
        print("datasets: " + ", ".join(parts))
    # Per-agent costs: this machine's stored `pldt-bench bench` of this suite where there is
    # one, else what the suite states (measured wherever its author measured them).
    from dataclasses import replace

    from pldt_bench.bench import suite_estimates

    n_eval = todo[0].train.eval_episodes if todo else 10
    measured, bench_source = suite_estimates(suite, n_eval)
    agents = tuple(
        replace(a, ms_per_step=measured[a.id][0], eval_s=measured[a.id][1])
        if a.id in measured else a
        for a in suite.agents
    )  # fmt: skip
    for a in agents:
        home = a.runs_from.name if a.runs_from is not None else suite.name
        where = bench_source if a.id in measured else f"stated in suite {home}"
        cost = "not stated" if a.ms_per_step is None else (
            f"{a.ms_per_step:.1f} ms/step, {a.eval_s or 0.0:.1f} s/evaluation"
        )  # fmt: skip
        print(f"estimate for {a.id}: {cost} ({where})")
    if not measured:
        print("(`pldt-bench bench --suite SUITE --save` measures them on this machine)")
    own = [s for s in todo if s.suite == suite.name]
    est = estimate_seconds(replace(suite, agents=agents), own)
    if est is None:
        print("cost: not stated for every agent (ms_per_step / eval_s in the suite)")
    else:
        print(f"estimated cost: {est / 3600:.1f} CPU-hours (from the per-agent estimates above); "
              f"with --workers {workers}: about {fmt_seconds(est / max(workers, 1))} wall time")  # fmt: skip
    shared = [s for s in todo if s.suite != suite.name]
    if shared:
        homes = sorted({s.suite for s in shared})
        theirs = estimate_seconds(replace(suite, agents=agents), shared)
        print(f"plus {len(shared)} runs of shared arms still to do in {', '.join(homes)}"
              + ("" if theirs is None else f" ({theirs / 3600:.1f} CPU-hours)")
              + ": they count in that suite's cost, and run here too if not done there first")  # fmt: skip
    priced = replace(suite, agents=agents)
    return {(r.suite, r.key): estimate_seconds(priced, [r]) for r in todo}


# ---------------------------------------------------------------------------- report
def _report(args: argparse.Namespace) -> int:
    from pldt_bench.paths import home
    from pldt_bench.report import write_report
    from pldt_bench.results import ResultsStore
    from pldt_bench.runner.runs import expand, stored_runs

    suite = _suite(args)
    out = Path(check_folder("--out", str(args.out or home() / "reports" / suite.name)))
    results = read_root(suite.name, args.results)
    store = ResultsStore(results)
    if not stored_runs(store, suite.name, expand(suite)):
        raise BenchError(
            f"no results for suite {suite.name!r} under {results}; run `pldt-bench run {args.suite}` "
            "first (or pass --results DIR)"
        )
    formats = [f.strip() for f in args.format.split(",") if f.strip()]
    written = write_report(suite, store, out, formats, plots=not args.no_plots, reps=args.reps)
    if args.print and "md" in written:
        print(written["md"].read_text(encoding="utf-8"))
    for kind, path in written.items():
        print(f"{kind:20s} {path}")
    return 0


def _results_label(results: Path) -> str:
    """How a board names its results root: ``results/`` for the checkout's committed store
    (the committed boards' wording), the full path otherwise."""
    from pldt_bench.runner.driver import repo_root

    repo = repo_root()
    if repo is not None and results.resolve() == (repo / "results").resolve():
        return "results/"
    return f"{results.resolve()}/"


def _leaderboard(args: argparse.Namespace) -> int:
    from pldt_bench.paths import home
    from pldt_bench.report.leaderboard import write_leaderboard, write_suite_leaderboard
    from pldt_bench.results import ResultsStore
    from pldt_bench.runner.runs import expand, stored_runs

    suite = _suite(args) if args.suite else None
    results = read_root(suite.name if suite else None, args.results)
    # Where the board goes, checked before anything is computed or written: without SUITE a
    # file (a folder or a name without suffix holds leaderboard.md), with SUITE a folder.
    if suite is None:
        out = Path(args.out) if args.out else results.resolve().parent / "leaderboard.md"
        if out.is_dir() or (not out.suffix and not out.exists()):
            out = out / "leaderboard.md"
        check_file_target("--out", out)
    else:
        out = Path(check_folder("--out", args.out)) if args.out else (
            home() / "leaderboards" / suite.name)  # fmt: skip
    store = ResultsStore(results)
    # The whole board keeps naming its root by folder name (`results/`, also for a copy of the
    # committed store); a suite's board names where its results really are.
    label = f"{results.name}/" if suite is None else _results_label(results)
    if suite is not None and not stored_runs(store, suite.name, expand(suite)):
        raise BenchError(
            f"no results for suite {suite.name!r} under {results}; run `pldt-bench run "
            f"{args.suite}` first (or pass --results DIR)"
        )
    if suite is None:
        path = write_leaderboard(store, out, reps=args.reps, results_label=label,
                                 plots=not args.no_plots)  # fmt: skip
    else:
        path = write_suite_leaderboard(
            suite, store, out, reps=args.reps, results_label=label, plots=not args.no_plots,
            command=f"pldt-bench leaderboard {args.suite}",
        )  # fmt: skip
    print(f"wrote {path}")
    if args.html:
        from pldt_bench.report.site import write_site

        suites = [suite] if suite is not None else None
        index = write_site(store, args.html, suites=suites, reps=args.reps, results_label=label)
        print(f"wrote {index} (open it in a browser; no server needed)")
    return 0


# ---------------------------------------------------------------------------- quickstart
QUICKSTART_BANNER = "\n".join([
    "=" * 78,
    "TINY-BUDGET NUMBERS: every agent trained for a few hundred updates on one small task.",
    "They show that data, training, evaluation, storage and statistics work end to end;",
    "they do not say which agent is better (2 seeds: every comparison below says \"too few",
    "runs to compare\"). For that: pldt-bench run cpu-leaderboard.",
    "=" * 78,
])  # fmt: skip
"""What the quickstart prints above its tables; its verdicts agree (``verdict`` never says
"beats" below 3 runs per task)."""


def quickstart_text(store: Any, suite: Any) -> str:
    """What the quickstart prints after its runs: the banner, then the suite's report (1000
    bootstrap resamples, seeded: the same store gives the same text)."""
    from pldt_bench.report import render_markdown
    from pldt_bench.report.summary import aggregates, collect

    res = collect(suite, store)
    return QUICKSTART_BANNER + "\n\n" + render_markdown(res, aggregates(res, reps=1000))


def readme_excerpt(output: str) -> str:
    """The README's excerpt of a quickstart's output: the banner, the final-evaluation table,
    the verdicts and the closing line (tests/test_quickstart_readme.py keeps them in step)."""
    lines = output.splitlines()
    banner = QUICKSTART_BANNER.splitlines()[1:-1]
    start = lines.index(next(x for x in lines if x.startswith("## Final evaluation"))) + 2
    table = []
    for x in lines[start:]:
        if not x.startswith("|"):
            break
        table.append(x)
    head = next(i for i, x in enumerate(lines) if x.startswith("## Probability of improvement"))
    verdicts = [x for x in lines[head:] if x.startswith("- ")]
    verdicts = verdicts[: next((i for i, x in enumerate(verdicts) if "P(" not in x), len(verdicts))]
    took = next(x for x in lines if x.startswith("quickstart took"))
    return "\n".join([*banner, "...", *table, "...", *verdicts, "...", took])


def _quickstart(args: argparse.Namespace) -> int:
    import time

    from pldt_bench.paths import home
    from pldt_bench.results import ResultsStore
    from pldt_bench.runner.driver import run_suite
    from pldt_bench.runner.runs import load_suite

    t0 = time.perf_counter()
    suite = load_suite(args.suite)
    root = home() / "quickstart"
    if args.fresh:
        shutil.rmtree(root, ignore_errors=True)
    results, runs = root / "results", root / "runs"
    tasks = ", ".join(t.id for t in suite.tasks)
    print(f"pldt-bench quickstart: {len(suite.agents)} agents × {tasks} × {len(suite.seeds)} seeds "
          f"at a tiny budget, {args.workers} workers; everything under {root}", flush=True)  # fmt: skip
    out = run_suite(suite, workers=args.workers, results_root=results, runs_root=runs,
                    progress=not args.no_progress)  # fmt: skip
    print()
    print(quickstart_text(ResultsStore(results), suite))
    print(f"quickstart took {time.perf_counter() - t0:.0f} s; full report: "
          f"pldt-bench report {args.suite} --results {results}")  # fmt: skip
    for key, err in out.failed.items():
        print(f"failed {key}: {err}", file=sys.stderr)
    return 1 if out.failed else 0

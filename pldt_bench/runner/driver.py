"""Run a suite: expand the grid, skip what the store already holds, build the datasets the
remaining runs need, hand the runs to a backend, and show progress.

Resume is the default and the only mode: a run whose final evaluation is stored is skipped; a
run that was interrupted resumes from its trainer checkpoint (``execute.run_dir``) and the
store keeps each (run, step) once, so the same command can be repeated after any crash.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pldt_bench.algos.registry import agent_class, config_for
from pldt_bench.catalog import get_task
from pldt_bench.catalog.agents import load_card
from pldt_bench.catalog.suites import Suite
from pldt_bench.data.cache import cache_root, is_built, load_dataset, resolve
from pldt_bench.data.training_set import load_training_set
from pldt_bench.errors import BenchError
from pldt_bench.io import check_writable, file_in_the_way
from pldt_bench.paths import home
from pldt_bench.results import ResultsStore, RunRecords
from pldt_bench.runner.backends import (
    BACKENDS,
    import_ray,
    init_worker,
    run_local,
    run_ray,
    stop_workers,
)
from pldt_bench.runner.currency import stale_data
from pldt_bench.runner.execute import check_store, run_dir
from pldt_bench.runner.progress import Board
from pldt_bench.runner.runs import RunSpec, expand, stored_runs
from pldt_bench.training.trainer import check_device, check_memory_before_data


def default_results_root() -> Path:
    """Where a suite's results are written unless ``--results`` says otherwise:
    ``$PLDT_BENCH_RESULTS``, else ``$PLDT_BENCH_HOME/results`` — never the checkout's
    committed ``results/`` by default (an editable install's user suite must not write into
    it); the committed store is written only when named (``--results results``)."""
    import os

    env = os.environ.get("PLDT_BENCH_RESULTS")
    if env:
        return Path(env).expanduser()
    return home() / "results"


def repo_root() -> Path | None:
    """The source checkout the package runs from, or None for an installed package."""
    root = Path(__file__).resolve().parents[2]
    return root if (root / "pyproject.toml").is_file() and (root / "suites").is_dir() else None


def default_runs_root() -> Path:
    """Where the trainer's run dirs (checkpoints) go: ``$PLDT_BENCH_HOME/runs/suites``."""
    return home() / "runs" / "suites"


@dataclass(frozen=True)
class RunState:
    """A run of the grid and what the store holds of it."""

    spec: RunSpec
    evals_stored: int
    """Evaluations already in the store."""
    complete: bool
    """The final evaluation is stored."""
    checkpoint_step: int | None
    """Step of the run dir's last checkpoint (a crashed run resumes there), if any."""
    stale: str = ""
    """The checksum of the data the stored results were made from (before any reward move),
    when the task trains on other data now (the card re-pinned: the data was rebuilt): the run
    is redone (see :func:`supersede`). Empty: current."""


def plan(runs: Sequence[RunSpec], store: ResultsStore, runs_root: str | Path) -> list[RunState]:
    """The state of every run; a results file of another configuration is refused. A run
    whose stored results were trained on data other than what its card pins now is *stale*:
    it counts as not done, whatever the store holds."""
    import json

    out = []
    for spec in runs:
        steps = check_store(store.run_file(spec.suite, spec.key), spec)
        stale = stale_checksum(store, spec) if steps else ""
        pointer = run_dir(runs_root, spec) / "checkpoints" / "latest.json"
        ckpt = None
        if pointer.exists() and not stale:
            try:
                ckpt = int(json.loads(pointer.read_text())["step"])
            except (ValueError, KeyError, TypeError, OSError):
                ckpt = None
        if stale:
            out.append(RunState(spec, 0, False, None, stale))
        else:
            out.append(RunState(spec, len(steps), spec.train.steps in steps, ckpt))
    return out


def is_complete(store: ResultsStore, spec: RunSpec) -> bool:
    """Whether the store holds the run's final evaluation at its configuration, trained on the
    data its card pins now: what :func:`plan` counts complete, read without refusing a file
    of another configuration (that run is simply not complete)."""
    path = store.run_path(spec.suite, spec.key)
    if not path.is_file():
        return False
    records = store.run_file(spec.suite, spec.key).read()  # as check_store reads it
    if records.config_hash not in (None, spec.config_hash):
        return False
    return spec.train.steps in records.steps_done and not stale_checksum(store, spec, records)


def stale_checksum(store: ResultsStore, spec: RunSpec, records: RunRecords | None = None) -> str:
    """:func:`~pldt_bench.runner.currency.stale_data` of a stored run ('' for a suite's own
    data file, whose pin is the suite's business). ``records``: the run's records when the
    caller has read them already."""
    if spec.dataset_file is not None:
        return ""
    records = records if records is not None else store.read(spec.suite, spec.key)
    return stale_data(spec.task_id, spec.reward_interval, records)


SUPERSEDED = ".superseded"
"""Folder under a results root where stale results files are kept (never read as a suite)."""


def supersede(store: ResultsStore, state: RunState, runs_root: str | Path) -> Path:
    """Move a stale run's results file out of the suite (into ``<root>/.superseded/<suite>/``,
    named with the old checksum, so nothing is lost) and drop its run dir, whose checkpoints
    were trained on the old data. Returns where the file went."""
    import os
    import shutil

    spec = state.spec
    src = store.run_path(spec.suite, spec.key)
    old = state.stale.split(":")[-1][:12]
    dest = store.root / SUPERSEDED / spec.suite / f"{spec.key}.{old}.jsonl"
    dest.parent.mkdir(parents=True, exist_ok=True)
    os.replace(src, dest)
    shutil.rmtree(run_dir(runs_root, spec), ignore_errors=True)
    return dest


def datasets_needed(specs: Sequence[RunSpec]) -> dict[str, list[RunSpec]]:
    """Dataset ids to build before the runs start → the runs that need each (a delayed task
    shares its dense parent's dataset; PLDT's ``prompt_dataset`` is one more)."""

    need: dict[str, list[RunSpec]] = {}
    for s in specs:
        idents = [] if s.dataset_file is not None else [s.task_id]
        prompt = s.config.get("prompt_dataset") if s.config.get("use_prompt", True) else None
        if prompt:
            idents.append(str(prompt))
        for ident in idents:
            try:
                ident = resolve(ident)[0].id
            except BenchError:
                pass  # reported by prepare_datasets
            need.setdefault(ident, []).append(s)
    return need


def prepare_datasets(
    specs: Sequence[RunSpec], progress: bool = True, label: Callable[[RunSpec], str] | None = None,
    *, build: bool = True, workers: int = 1,
) -> dict[str, str]:  # fmt: skip
    """Build (or open) every dataset the runs need before they start: with ``workers`` > 1 and
    more than one missing, up to ``workers`` of them at once, each in its own process (under
    the cache's lock; a dataset that needs another waits for it there); then each is opened
    here, and what the pool left unbuilt is built here, one at a time. With ``build=False``
    only check that each id resolves (nothing is built). Returns {run label (default its
    key): error} for runs whose data cannot be had (they are not started)."""

    label = label or (lambda r: r.key)
    failed: dict[str, str] = {}
    needed = datasets_needed(specs)
    resolved: dict[str, str] = {}  # ident -> its dataset id
    for ident, runs in needed.items():
        try:
            resolved[ident] = resolve(ident)[0].id
        except BenchError as exc:
            for r in runs:
                failed.setdefault(label(r), f"dataset {ident}: {exc}")
    if not build:
        return failed
    missing = [i for i, d in resolved.items() if not is_built(d)]
    errors = _build_in_processes(missing, workers) if workers > 1 and len(missing) > 1 else {}
    for ident, dataset_id in resolved.items():
        try:
            if ident in errors:
                raise BenchError(errors[ident])
            if not is_built(dataset_id):
                print(f"building dataset {dataset_id} (once; cached under {home()})", flush=True)
            load_dataset(ident, progress=progress)
        except BenchError as exc:
            for r in needed[ident]:
                failed.setdefault(label(r), f"dataset {ident}: {exc}")
    return failed


def _build_one(ident: str) -> str | None:
    """Build one dataset in a worker of :func:`_build_in_processes`: None when built, else
    the one-line error of a user-facing failure (a BenchError), or RETRY_HERE for any other
    exception (the driver builds it again in its own process, where it surfaces as it would
    have without the pool)."""
    try:
        load_dataset(ident, progress=False)
    except BenchError as exc:
        return str(exc)
    except Exception:
        return RETRY_HERE
    return None


RETRY_HERE = "\x00retry here"
"""What a build worker returns for a failure that is not the user's to fix."""


def _build_in_processes(idents: Sequence[str], workers: int) -> dict[str, str]:
    """Build datasets in a spawn pool of up to ``workers`` processes (one thread each, as the
    training workers, and no progress bars: two would garble each other): {ident: error} of
    those that failed with a one-line error. A build whose process died (the memory killer), or
    that raised anything else, is left unbuilt for the caller to build in its own process.
    Ctrl-C or SIGTERM stops the builders at once; a build cut short leaves only its staging
    folder, which the next build sweeps."""
    import multiprocessing as mp
    import os
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    n = min(workers, len(idents))
    print(f"building {len(idents)} datasets in {n} processes (once; cached under {home()}): "
          + ", ".join(idents), flush=True)  # fmt: skip
    errors: dict[str, str] = {}
    pool = ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn"),
                               initializer=init_worker, initargs=(None, 1, os.getpid()))  # fmt: skip
    try:
        futures = {pool.submit(_build_one, i): i for i in idents}
        for f in as_completed(futures):
            try:
                err = f.result()
            except BrokenProcessPool:  # a worker died: every build in flight is lost with it
                continue
            if err is not None and err != RETRY_HERE:
                errors[futures[f]] = err
    except BaseException:
        stop_workers(pool)
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    return errors


def _prepare_first_suite(
    todo: Sequence[RunSpec], order: Mapping[tuple[str, str], tuple[int, ...]],
    label: Callable[[RunSpec], str], progress: bool, workers: int = 1,
) -> dict[str, str]:  # fmt: skip
    """The first suite's data built before its runs (up to ``workers`` builds at once); a later
    suite's by the worker that first needs it (under the cache's build lock), so that in a
    queue the other worker keeps training meanwhile. Every id is resolved now (an unknown one
    fails here). ``todo`` is in queue order. Builds done here show progress bars only on a
    terminal (in a log they are thousands of lines); builds in the pool show none."""
    if not todo:
        return {}
    lead = order[todo[0].suite, todo[0].key][0]
    first = [r for r in todo if order[r.suite, r.key][0] == lead]
    failed = prepare_datasets(
        first, progress=progress and sys.stderr.isatty(), label=label, workers=workers
    )
    failed.update(prepare_datasets(todo[len(first) :], label=label, build=False))
    return failed


@dataclass
class SuiteOutcome:
    """What one `pldt-bench run` did."""

    total: int
    """Runs in the grid (of every suite of a queue, a shared run once)."""
    already_complete: int
    """Runs complete before this session (skipped)."""
    done: list[str] = field(default_factory=list)
    """Runs completed in this session, by label: the run key, or in a queue whose suites have
    runs of the same key, 'suite:key'."""
    failed: dict[str, str] = field(default_factory=dict)
    """Run label → one-line error."""
    evals_before: int = 0
    """Evaluations in the store for the suite (the queue's suites) before the session."""
    evals_after: int = 0
    """... and after."""
    seconds: float = 0.0
    """Wall time of the session."""
    busy: dict[str, str] = field(default_factory=dict)
    """Run label → one line: runs another process was running (left alone here)."""
    written: int = 0
    """Evaluations this session wrote (another process's, meanwhile, are not counted)."""
    superseded: list[str] = field(default_factory=list)
    """One line per stale run whose results were moved aside to be redone on the current data."""


def preflight_runs(todo: Sequence[RunSpec], results_root: Path, runs_root: Path) -> None:
    """The cheap checks of a suite session, before any dataset is built: every output folder
    takes files (no file where a run's folder goes), every run's device exists, every agent
    handles its task's action space, and its model and a batch fit in the machine's memory."""

    suites = {s.suite for s in todo}
    for name in sorted(suites):
        check_writable(results_root / name, "results")
        check_writable(runs_root / name, "runs")
    store = ResultsStore(results_root)
    for s in todo:  # a file where a run's folder goes failed each such run (NotADirectoryError)
        for path, kind in ((store.run_path(s.suite, s.key).parent, "results"),
                           (run_dir(runs_root, s), "trainer")):  # fmt: skip
            blocker = file_in_the_way(path)
            if blocker is not None:
                raise BenchError(
                    f"{blocker} is a file where run {s.key}'s {kind} folder {path} goes; move "
                    "it away"
                )

    def unbuilt(s: RunSpec) -> bool:
        try:
            return s.dataset_file is None and not is_built(resolve(s.task_id)[0].id)
        except BenchError:
            return False  # reported by prepare_datasets

    if any(unbuilt(s) for s in todo):
        check_writable(cache_root(), "dataset cache")
    seen: set[tuple[str, str, str, str]] = set()
    for s in todo:
        what = (s.card, s.task_id, s.train.device, repr(sorted(s.overrides.items())))
        if what in seen:  # seeds differ in nothing these checks read
            continue
        seen.add(what)
        check_device(s.train.device)
        card = load_card(s.card)
        cls = agent_class(card)
        discrete = s.task().discrete_actions
        if discrete and not getattr(cls, "supports_discrete", False):
            raise BenchError(
                f"run {s.key}: agent {cls.name!r} has no discrete-action variant and task "
                f"{s.task_id!r} has discrete actions; drop the pair from the suite"
            )
        if not discrete and not getattr(cls, "supports_continuous", True):
            raise BenchError(
                f"run {s.key}: agent {cls.name!r} only handles discrete actions and task "
                f"{s.task_id!r} is continuous; drop the pair from the suite"
            )
        try:  # the model and a batch against the machine's memory, nothing allocated
            config = config_for(card, s.task(), s.overrides)
            check_memory_before_data(cls, s.task(), config, s.seed, s.train.device)
        except BenchError as exc:
            raise BenchError(f"run {s.key}: {exc}") from None


def check_dataset_files(todo: Sequence[RunSpec]) -> None:
    """Each suite ``dataset_file`` the runs train on, read in full and checked against its task
    as `train --dataset-file` checks it, once, before any run starts (a damaged one failed each
    run with numpy's text). Only where the workers read this machine's files."""
    files = {(s.dataset_file, s.task_id): s for s in todo if s.dataset_file is not None}
    for (file, task_id), s in files.items():
        try:
            load_training_set(get_task(task_id), file, progress=False)
        except BenchError as exc:
            raise BenchError(f"run {s.key}: its dataset_file: {exc}") from None


def run_order(grids: Mapping[str, Sequence[RunSpec]]) -> dict[tuple[str, str], tuple[int, ...]]:
    """(home suite, key) → its place in the queue: suite by suite, and within a suite seed by
    seed — every agent on every task with its first seed, then the second, … — so that a board
    stopped halfway has every cell at about the same number of seeds, not some agents done and
    others not started (the grid's own order, agent by agent, stays the tables' order)."""
    order: dict[tuple[str, str], tuple[int, ...]] = {}
    for si, g in enumerate(grids.values()):
        seen: dict[tuple[str, str], int] = {}
        for i, r in enumerate(g):
            cell = (r.agent_id, r.task_label)
            rank = seen[cell] = seen.get(cell, -1) + 1  # the run's seed is its cell's rank-th
            order.setdefault((r.suite, r.key), (si, rank, i))
    return order


def run_suite(
    suite: Suite,
    *,
    backend: str = "local",
    workers: int = 1,
    address: str | None = None,
    results_root: str | Path | None = None,
    runs_root: str | Path | None = None,
    progress: bool = True,
    threads: int | None = 1,
    runs: Sequence[RunSpec] | None = None,
) -> SuiteOutcome:
    """Run every incomplete run of ``suite`` (or of ``runs``, a subset of its grid)."""
    grid = list(runs) if runs is not None else expand(suite)
    return _run_grids(
        {suite.name: grid}, backend=backend, workers=workers, address=address,
        results_root=results_root, runs_root=runs_root, progress=progress, threads=threads,
    )  # fmt: skip


def check_queue(suites: Sequence[Suite]) -> None:
    """A queue names each suite once (by name or file: a suite is its name)."""
    names = [s.name for s in suites]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise BenchError(f"suite {dup!r} is named twice in the queue; name each suite once")


def run_queue(
    suites: Sequence[Suite],
    *,
    backend: str = "local",
    workers: int = 1,
    address: str | None = None,
    results_root: str | Path | None = None,
    runs_root: str | Path | None = None,
    progress: bool = True,
    threads: int | None = 1,
) -> SuiteOutcome:
    """Run several suites as one queue: their incomplete runs in the suites' order, in one pool,
    so the workers stay busy across a suite's end (``--workers 2`` does not wait for a suite's
    last run before starting the next). A run two suites share (``runs_from``) runs once."""
    check_queue(suites)
    return _run_grids(
        {s.name: expand(s) for s in suites}, backend=backend, workers=workers, address=address,
        results_root=results_root, runs_root=runs_root, progress=progress, threads=threads,
    )  # fmt: skip


def check_backend(backend: str, workers: int) -> None:
    """A known backend (Ray importable) and a positive number of workers, before anything
    is built."""
    if backend not in BACKENDS:
        raise BenchError(f"unknown backend {backend!r}; use one of {', '.join(BACKENDS)}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise BenchError(f"--workers must be a positive integer, got {workers!r}")
    if backend == "ray":
        import_ray()


def _unique_runs(
    grids: Mapping[str, Sequence[RunSpec]],
) -> tuple[list[RunSpec], Callable[[RunSpec | Mapping[str, Any]], str]]:
    """The queue's runs, each (home suite, key) once (two suites configuring a shared run
    differently are refused), and how outcomes name them: by run key, or, where two suites of
    the queue have runs of the same key (each its own), 'suite:key'."""
    unique: dict[tuple[str, str], RunSpec] = {}
    for g in grids.values():
        for r in g:
            first = unique.setdefault((r.suite, r.key), r)
            if first.config_hash != r.config_hash:
                raise BenchError(
                    f"run {r.key} of suite {r.suite!r} is configured one way in one suite of "
                    "the queue and another way in another; run those suites separately"
                )
    grid = list(unique.values())
    qualify = len({r.key for r in grid}) < len(grid)

    def label(r: RunSpec | Mapping[str, Any]) -> str:
        key, suite = (r.key, r.suite) if isinstance(r, RunSpec) else (r["key"], r.get("suite"))
        return f"{suite}:{key}" if qualify else key

    return grid, label


def _count_evals(store: ResultsStore, grids: Mapping[str, Sequence[RunSpec]]) -> int:
    """Evaluations stored for the suites (their folders and their shared arms'), a run two of
    them share counted once."""
    seen: dict[tuple[str, str], int] = {}
    for name, g in grids.items():
        homes = {r.key: r.suite for r in g}
        for key, rec in stored_runs(store, name, g).items():
            seen[(homes.get(key, name), key)] = len(rec.evals)
    return sum(seen.values())


def _run_grids(
    grids: Mapping[str, Sequence[RunSpec]],
    *,
    backend: str,
    workers: int,
    address: str | None,
    results_root: str | Path | None,
    runs_root: str | Path | None,
    progress: bool,
    threads: int | None,
) -> SuiteOutcome:
    """Suite name → its runs: every incomplete one, in order, each (home suite, key) once."""
    check_backend(backend, workers)
    results_root = Path(results_root) if results_root is not None else default_results_root()
    runs_root = Path(runs_root) if runs_root is not None else default_runs_root()
    store = ResultsStore(results_root)
    t0 = time.perf_counter()
    grid, label = _unique_runs(grids)

    states = plan(grid, store, runs_root)
    order = run_order(grids)
    todo = sorted((s.spec for s in states if not s.complete), key=lambda r: order[r.suite, r.key])
    out = SuiteOutcome(total=len(grid), already_complete=len(grid) - len(todo))

    def count() -> int:
        return _count_evals(store, grids)

    out.evals_before = out.evals_after = count()
    if not todo:
        out.seconds = time.perf_counter() - t0
        return out
    preflight_runs(todo, results_root, runs_root)  # seconds; before any dataset build
    local = backend == "local" or address is None  # workers share this machine's files and cache
    if local:
        check_dataset_files(todo)
    for state in states:
        if state.stale:
            dest = supersede(store, state, runs_root)
            out.superseded.append(f"{label(state.spec)}: trained on {state.stale}; kept as {dest}")
    if out.superseded:
        out.evals_before = out.evals_after = count()
    if local:
        out.failed.update(_prepare_first_suite(todo, order, label, progress, workers))
    todo = [s for s in todo if label(s) not in out.failed]

    board = Board(len(grid), out.already_complete, enabled=progress)
    for key, err in out.failed.items():
        board.write(f"failed {key}: {err}")
        board.failed += 1

    def on_outcome(o: dict[str, Any]) -> None:
        out.written += int(o.get("written") or 0)
        name = label(o)
        if o["status"] == "busy":
            out.busy[name] = o.get("note") or f"run {name} is busy elsewhere"
            board.write(out.busy[name])
        elif o["status"] == "done":
            out.done.append(name)
        elif o["status"] == "failed":
            out.failed[name] = o["error"]
            board.write(f"failed {name}: {o['error']}")
        elif o["status"] == "skipped":
            board.handle(("end", o["key"], "done", 0.0))

    try:
        if backend == "ray":
            run_ray(todo, workers, str(results_root), str(runs_root), board.handle, on_outcome,
                    address=address, threads=threads)  # fmt: skip
        else:
            run_local(todo, workers, str(results_root), str(runs_root), board.handle, on_outcome,
                      threads=threads)  # fmt: skip
    finally:
        board.close()
        out.evals_after = count()
        out.seconds = time.perf_counter() - t0
    return out

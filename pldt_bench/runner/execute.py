"""One run of a suite, start to finish, in whatever process a backend gives it.

:func:`run_one` loads the run's data, builds its agent from the card, trains it with the one
trainer (resuming from the run's last checkpoint) and writes every evaluation into the results
store the moment it is done. It returns a plain-data outcome (so process pools and Ray can ship
it back) and reports progress as plain tuples into an event sink (anything with ``put``: a
multiprocessing queue, a Ray queue, a local callback).

Where a run lives::

    <runs root>/<suite>/<agent id>/<task label>/seed<k>-<config hash>/   the trainer's run dir
    <results root>/<suite>/<agent id>/<task label>/seed<k>.jsonl          its results

The config hash in the run dir's name means a changed suite setting starts a fresh run
instead of tripping over the old checkpoint; the results file refuses the mix (one line
naming the fix).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import time
import traceback
from collections.abc import Callable
from datetime import datetime, timezone
from functools import cache
from pathlib import Path
from typing import Any

from pldt_bench import provenance
from pldt_bench.algos.registry import make_agent
from pldt_bench.catalog import get_task
from pldt_bench.catalog.agents import load_card
from pldt_bench.data.training_set import load_training_set
from pldt_bench.data.transforms import interval_rewards
from pldt_bench.errors import BenchError
from pldt_bench.evaluation import EvalResult
from pldt_bench.io import LockHeld, disk_error, file_lock
from pldt_bench.results import ResultsStore, RunFile, eval_record, read_run
from pldt_bench.runner.currency import moves_rewards
from pldt_bench.runner.runs import RunSpec
from pldt_bench.training.trainer import TrainProgress, train

# Event tuples put into the sink: ("start", key, steps), ("step", key, step, steps, loss),
# ("eval", key, step, score_or_return), ("end", key, status, seconds).
Event = tuple[Any, ...]


class CallbackSink:
    """An event sink that calls a function (in-process runs)."""

    def __init__(self, fn: Callable[[Event], None]) -> None:
        self.fn = fn

    def put(self, event: Event) -> None:
        self.fn(event)


@cache
def versions() -> dict[str, str]:
    """Versions of the packages that decide the numbers (the dataset cache's list), once per
    process."""
    return provenance.versions()


@cache
def git_revision() -> str | None:
    """The checkout's HEAD (with '-dirty'), or None for an installed package, once per process."""
    return provenance.git_revision()


def now() -> str:
    return datetime.now(timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def run_dir(runs_root: str | Path, spec: RunSpec) -> Path:
    """The trainer's folder for a run (checkpoints, logs)."""
    base = Path(runs_root) / spec.suite / spec.agent_id / spec.task_label
    return base / f"seed{spec.seed}-{spec.config_hash.split(':')[-1][:8]}"


def check_store(run_file: RunFile, spec: RunSpec) -> set[int]:
    """Steps already stored for the run; refuses a file written with another configuration."""
    records = run_file.read()
    stored = records.config_hash
    if stored is not None and stored != spec.config_hash:
        raise BenchError(
            f"{run_file.path} holds results of another configuration ({stored} vs "
            f"{spec.config_hash} now); restore the suite's settings, or delete that file to "
            "run again with the new ones"
        )
    return records.steps_done


def load_episodes(spec: RunSpec, progress: bool = False) -> Any:
    """The run's training set: the task's cached dataset (built on first use) or the suite's
    ``dataset_file``, with the interval-reward transform of an interval variant."""

    episodes = load_training_set(get_task(spec.task_id), spec.dataset_file, progress=progress)
    if spec.reward_interval is not None:
        episodes = interval_rewards(episodes, spec.reward_interval)
    return episodes


def header(
    spec: RunSpec, card_name: str, dataset_id: str, checksum: str, source_checksum: str = ""
) -> dict[str, Any]:
    """The results file's first line. ``checksum``: the training set's; ``source_checksum``:
    the data it was made from where the rewards were moved (else the same)."""
    return {
        "suite": spec.suite, "run": spec.key, "agent": spec.agent_id, "card": card_name,
        "card_ref": spec.card, "agent_class": spec.agent_class, "config": spec.config,
        "overrides": spec.overrides, "task": spec.task_id, "reward_interval": spec.reward_interval,
        "seed": spec.seed, "train": dataclasses.asdict(spec.train), "dataset": dataset_id,
        "dataset_file": None if spec.dataset_file is None else Path(spec.dataset_file).name,
        "dataset_checksum": checksum, "source_checksum": source_checksum or checksum,
        "config_hash": spec.config_hash, "versions": versions(),
        "git_revision": git_revision(), "time": now(),
    }  # fmt: skip


def _backfill(run_file: RunFile, spec: RunSpec, rdir: Path, base: dict[str, Any]) -> int:
    """Store evaluations the run dir holds but the results file lacks (the results were
    deleted, or the run finished in another store); returns how many were added."""

    jsonl = rdir / "evals.jsonl"
    if not jsonl.exists():
        return 0
    walls: dict[int, float] = {}
    if (rdir / "evals.csv").exists():
        text = (rdir / "evals.csv").read_bytes().decode("utf-8", "replace").replace("\0", "")
        try:
            for row in csv.DictReader(io.StringIO(text)):
                try:
                    walls[int(row["step"])] = float(row["wall_time"])
                except (KeyError, TypeError, ValueError):
                    continue
        except csv.Error:
            pass  # a corrupt log only loses the wall times
    have = run_file.read().steps_done
    added = 0
    for line in jsonl.read_bytes().decode("utf-8", "replace").splitlines():
        try:
            data = json.loads(line)
            step = data["step"]
            if isinstance(step, bool) or not isinstance(step, int):
                continue
            result = EvalResult.from_json(data)
        except (ValueError, KeyError, TypeError, AttributeError):
            continue
        if step in have or step > spec.train.steps:
            continue
        run_file.write_eval(
            eval_record(**base, step=step, result=result, train_wall_time=walls.get(step))
        )
        have.add(step)
        added += 1
    return added


def run_one(
    spec: RunSpec,
    results_root: str,
    runs_root: str,
    events: Any = None,
    threads: int | None = 1,
) -> dict[str, Any]:
    """Train and evaluate one run, resuming it; every evaluation goes into the store at once.

    Returns ``{"key", "status": "done" | "skipped" | "busy" | "failed", "seconds", "written",
    "records", "error"}``: ``records`` are the evaluation lines this call wrote (a driver on
    another machine merges them into its own store), ``error`` one line when the run failed (the
    traceback is in the run dir's ``error.txt``). One process at a time runs a run: its run dir
    is locked (``fcntl.flock``, pid and host recorded; a killed holder's lock is free at once),
    and a run another process holds comes back ``"busy"`` with a one-line ``note``."""
    rdir = run_dir(runs_root, spec)
    lock = rdir.parent / f".{rdir.name}.lock"
    try:
        with file_lock(lock, f"run {spec.key}"):
            return _run_one(spec, results_root, rdir, events, threads)
    except LockHeld as exc:
        # Another process (a second `pldt-bench run` of the suite) trains this run: one writer
        # per run, so this process leaves it alone and says so.
        note = f"run {spec.key} is being run by {exc.owner}; skipped here"
        return {"key": spec.key, "status": "busy", "seconds": 0.0, "written": 0, "records": [],
                "error": None, "note": note}  # fmt: skip
    except OSError as exc:  # the runs folder itself cannot take the lock file
        err = disk_error(exc, rdir.parent)
        message = str(err) if err is not None else f"{type(exc).__name__}: {exc}"
        return {"key": spec.key, "status": "failed", "seconds": 0.0, "written": 0,
                "records": [], "error": message}  # fmt: skip


def _run_one(
    spec: RunSpec, results_root: str, rdir: Path, events: Any, threads: int | None
) -> dict[str, Any]:
    t0 = time.perf_counter()
    key = spec.key
    put = events.put if events is not None else (lambda e: None)
    written: list[dict[str, Any]] = []
    try:
        if threads:
            import torch

            torch.set_num_threads(threads)
        store = ResultsStore(results_root)
        run_file = store.run_file(spec.suite, key)
        if spec.train.steps in check_store(run_file, spec):
            return {
                "key": key,
                "status": "skipped",
                "seconds": 0.0,
                "written": 0,
                "records": [],
                "error": None,
            }
        put(("start", key, spec.train.steps))
        task = spec.task()
        episodes = load_episodes(spec)
        card = load_card(spec.card)
        agent = make_agent(
            card, task, episodes, spec.seed, spec.overrides, device=spec.train.device
        )
        if dataclasses.asdict(agent.config) != spec.config:
            raise BenchError(
                f"run {key}: the card {spec.card!r} changed since the suite was expanded; run again"
            )
        checksum = str(episodes.checksum())
        moved = moves_rewards(spec.task_id, spec.reward_interval)
        source = str((moved and episodes.metadata.get("source_checksum")) or checksum)
        dataset_id = Path(spec.dataset_file).name if spec.dataset_file else task.dataset_id
        head = header(spec, card.name, dataset_id, checksum, source)
        have = check_store(run_file, spec)  # before the header: a file of another run is refused
        run_file.write_header(head)
        base: dict[str, Any] = dict(
            suite=spec.suite, key=key, agent=spec.agent_id, task=spec.task_id,
            reward_interval=spec.reward_interval, seed=spec.seed, steps=spec.train.steps,
            dataset_checksum=checksum, source_checksum=source, config_hash=spec.config_hash,
            versions=versions(), git_revision=git_revision(),
        )  # fmt: skip
        last_put = [0.0]

        def on_progress(p: TrainProgress) -> None:
            if p.eval is not None:
                if p.step not in have:
                    rec = eval_record(
                        **base, step=p.step, result=p.eval, train_wall_time=p.wall_time, time=now()
                    )
                    if run_file.write_eval(rec):
                        written.append(rec)
                    have.add(p.step)
                score = p.eval.score if p.eval.score is not None else p.eval.mean
                put(("eval", key, p.step, score))
            elif p.metrics is not None:
                t = time.perf_counter()
                if t - last_put[0] >= 0.5 or p.step == p.steps:
                    last_put[0] = t
                    put(("step", key, p.step, p.steps, p.metrics.get("loss")))

        train(
            agent, episodes, task, spec.train, rdir, resume=True, progress=False,
            run_info={"card": spec.card, "overrides": spec.overrides, "suite": spec.suite,
                      "run": key, "config_hash": spec.config_hash,
                      "reward_interval": spec.reward_interval, "dataset_file": spec.dataset_file},
            on_progress=on_progress,
        )  # fmt: skip
        _backfill(run_file, spec, rdir, {**base, "time": now()})
        if spec.train.steps not in run_file.read().steps_done:
            raise BenchError(
                f"run {key} finished without its final evaluation; run the suite again"
            )
        seconds = time.perf_counter() - t0
        put(("end", key, "done", seconds))
        return {"key": key, "status": "done", "seconds": seconds, "written": len(written),
                "records": written, "header": head, "error": None}  # fmt: skip
    except Exception as exc:  # a run's failure is its outcome; Ctrl-C still stops the pool
        message = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        err = disk_error(exc) if isinstance(exc, OSError) else None
        if err is not None:
            message = str(err)
        elif not isinstance(exc, BenchError):
            message = f"{type(exc).__name__}: {message}"
        try:
            rdir.mkdir(parents=True, exist_ok=True)
            (rdir / "error.txt").write_text(traceback.format_exc(), encoding="utf-8")
        except OSError:
            pass
        seconds = time.perf_counter() - t0
        put(("end", key, "failed", seconds))
        return {
            "key": key,
            "status": "failed",
            "seconds": seconds,
            "written": len(written),
            "records": written,
            "error": message,
        }


def merge_records(results_root: str | Path, suite: str, outcome: dict[str, Any]) -> int:
    """Write a remote worker's evaluation lines into this machine's store (dedupe by step)."""
    store = ResultsStore(results_root)
    added = 0
    if outcome.get("header") is not None:
        head = {
            k: v
            for k, v in outcome["header"].items()
            if k not in ("format", "format_version", "kind")
        }
        store.run_file(suite, outcome["key"]).write_header(head)
    for rec in outcome.get("records", []):
        rf = store.run_file(suite, rec["run"])
        body = {k: v for k, v in rec.items() if k not in ("format", "format_version", "kind")}
        added += rf.write_eval(body)
    return added


__all__ = ["CallbackSink", "check_store", "load_episodes", "merge_records", "read_run", "run_one"]

"""The plain fields of a suite file: its tasks and their ``[task.<id>]`` tables, seeds, reward
intervals and budgets, each read and checked on its own (:mod:`pldt_bench.catalog.suites` reads
the agents, claims and the rest, and documents the format)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pldt_bench.catalog.tasks import MAX_COUNT, TaskRegistry, is_finite_number
from pldt_bench.errors import CatalogError, UnknownIdError

TASK_FIELDS = {"dataset_file", "target_return", "seeds"}
TRAINING_SEEDS = 1000
"""Training seeds are in [0, TRAINING_SEEDS) (a suite's ``seeds``, ``train --seed``): evaluation
seeds start at 1 000 000 + 1000 × seed, so a larger one would reuse another seed's episodes."""
BUDGET_INT_FIELDS = {
    # name: minimum
    "steps": 1, "eval_every": 0, "eval_episodes": 1, "eval_max_episode_steps": 1,
    "eval_n_envs": 1, "checkpoint_every": 0, "log_every": 1,
}  # fmt: skip
BUDGET_FIELDS = {*BUDGET_INT_FIELDS, "checkpoint_every_s"}


@dataclass(frozen=True)
class TaskEntry:
    """One task of a suite with its run-time settings."""

    id: str
    """Task id of the registry."""
    dataset_file: str | None = None
    """Absolute path of an EpisodeSet .npz to train on instead of the task's dataset."""
    target_return: float | None = None
    """Conditioning return at evaluation (None: the task's first rtg target)."""
    seeds: tuple[int, ...] | None = None
    """This task's training seeds, instead of the suite's (None: the suite's ``seeds``): more
    seeds where a one-task experiment shares this task's runs and needs them for a verdict."""


# ---------------------------------------------------------------------------- readers
def bad_field(where: str, name: str, want: str, got: Any) -> CatalogError:
    return CatalogError(f"{where}: field {name!r} must be {want}, got {got!r}")


def check_budget(table: Any, where: str, name: str) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise bad_field(where, name, "a table", table)
    for k, v in table.items():
        if k not in BUDGET_FIELDS:
            raise CatalogError(
                f"{where}: [{name}] field {k!r} unknown; allowed: {', '.join(sorted(BUDGET_FIELDS))}"
            )
        if k == "checkpoint_every_s":
            if not is_finite_number(v) or v < 0:
                raise bad_field(where, f"{name}.{k}", "a number of seconds >= 0", v)
            continue
        low = BUDGET_INT_FIELDS[k]
        if isinstance(v, bool) or not isinstance(v, int) or v < low or v > MAX_COUNT:
            raise CatalogError(
                f"{where}: [{name}] {k} = {v!r} is impossible; it must be an integer >= {low} "
                f"and <= {MAX_COUNT}"
            )
    return dict(table)


def read_tasks(doc: Mapping[str, Any], where: str, base: Path | None, reg: Any) -> list[TaskEntry]:
    """``tasks`` (registry ids, each once) and their optional ``[task.<id>]`` tables."""
    tasks_raw = doc.get("tasks")
    if (
        not isinstance(tasks_raw, list)
        or not tasks_raw
        or not all(isinstance(t, str) for t in tasks_raw)
    ):
        raise bad_field(where, "tasks", "a non-empty list of task ids", tasks_raw)
    if len(set(tasks_raw)) != len(tasks_raw):
        raise CatalogError(f"{where}: field 'tasks' lists a task twice; list each once")
    for t in tasks_raw:
        if t not in reg:
            raise UnknownIdError(
                "task", t, reg.tasks, hint=f"(in {where}; `pldt-bench tasks` lists them)"
            )
    per_task = doc.get("task", {})
    if not isinstance(per_task, dict):
        raise bad_field(where, "task", "tables [task.<id>]", per_task)
    for tid in per_task:
        if tid not in tasks_raw:
            raise CatalogError(
                f"{where}: [task.{tid}] names a task not in `tasks`; add it there or remove the table"
            )
    return [_task_entry(tid, per_task.get(tid, {}), where, base) for tid in tasks_raw]


def _task_entry(tid: str, t: Any, where: str, base: Path | None) -> TaskEntry:
    if not isinstance(t, dict):
        raise bad_field(where, f"task.{tid}", "a table", t)
    bad = sorted(set(t) - TASK_FIELDS)
    if bad:
        raise CatalogError(
            f"{where}: [task.{tid}] field {bad[0]!r} unknown; allowed: {', '.join(sorted(TASK_FIELDS))}"
        )
    dataset_file = t.get("dataset_file")
    if dataset_file is not None:
        if not isinstance(dataset_file, str):
            raise bad_field(where, f"task.{tid}.dataset_file", "a path", dataset_file)
        p = Path(dataset_file).expanduser()
        p = p if p.is_absolute() or base is None else base / p
        if not p.is_file():
            raise CatalogError(
                f"{where}: [task.{tid}] dataset_file {dataset_file!r} does not exist (paths are relative to the suite file)"
            )
        dataset_file = str(p.resolve())
    target = t.get("target_return")
    if target is not None and not is_finite_number(target):
        raise bad_field(where, f"task.{tid}.target_return", "a finite number", target)
    seeds = tuple(read_seeds(t, f"{where} [task.{tid}]")) if "seeds" in t else None
    return TaskEntry(tid, dataset_file, None if target is None else float(target), seeds)


def read_seeds(doc: Mapping[str, Any], where: str) -> list[int]:
    seeds = doc.get("seeds", [0])
    if (
        not isinstance(seeds, list) or not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < TRAINING_SEEDS for s in seeds)
    ):  # fmt: skip
        raise bad_field(
            where, "seeds", f"a non-empty list of integers in [0, {TRAINING_SEEDS})", seeds
        )
    if len(set(seeds)) != len(seeds):
        raise CatalogError(f"{where}: field 'seeds' lists a seed twice")
    return seeds


def read_intervals(
    doc: Mapping[str, Any], where: str, task_ids: Sequence[str], reg: TaskRegistry
) -> tuple[int | None, ...]:
    """``reward_intervals`` (None: the tasks as registered); only dense tasks take them.
    Interval 1 releases every reward where it is: it is the dense task itself (None here), so
    its runs are the dense task's (and, for a shared arm, the defining suite's). Sorted densest
    first."""
    intervals_raw = doc.get("reward_intervals")
    if intervals_raw is None:
        return (None,)
    if (
        not isinstance(intervals_raw, list) or not intervals_raw
        or not all(isinstance(k, int) and not isinstance(k, bool) and k >= 1 for k in intervals_raw)
    ):  # fmt: skip
        raise bad_field(
            where, "reward_intervals", "a non-empty list of integers >= 1 (steps)", intervals_raw
        )
    if len(set(intervals_raw)) != len(intervals_raw):
        raise CatalogError(f"{where}: field 'reward_intervals' lists an interval twice")
    if set(intervals_raw) == {1}:
        raise CatalogError(
            f"{where}: reward_intervals = [1] is the dense task alone, no variant; drop the field"
        )
    for tid in task_ids:
        if reg[tid].reward_transform is not None:
            raise CatalogError(
                f"{where}: task {tid!r} already transforms its rewards; reward_intervals needs dense tasks (use {reg[tid].parent!r})"
            )
    # Densest first (the tables' first column, which the others are compared with).
    return tuple(None if k == 1 else k for k in sorted(intervals_raw))

"""The results store: every evaluation of every suite run, as append-only JSON lines.

Layout, under a results root (``results/`` of the repository for the committed suites)::

    <suite>/<agent id>/<task label>/seed<k>.jsonl

One file per run (the run key ``<agent id>/<task label>/seed<k>`` is its path). Its first line
is the run's header (``"kind": "run"``: card, agent class and resolved Config, budget, dataset,
config hash); every further line is one evaluation (``"kind": "eval"``: step, per-episode
returns and normalised scores, wall times, dataset checksum, config hash, package versions, git
revision, UTC time). Lines are plain JSON with a fixed key order, so a diff shows which
evaluations a commit added.

Why it is crash-safe: a line is written with a single ``write`` on a file opened for
appending, then flushed and fsynced before the run goes on, so a killed run loses at most the
evaluation it was doing. A kill in the middle of a write leaves a torn last line: readers skip
it, and the next writer cuts it off before appending. The same (run, step) is never written
twice (a resumed run re-does the evaluations after its last checkpoint; the store keeps the
first copy, which is identical: training and evaluation are seeded). One process writes a run
file at a time (the runner hands each run to one worker).
"""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pldt_bench.errors import DataError
from pldt_bench.io import atomic_write_text

RESULT_FORMAT = 1
SUFFIX = ".jsonl"
CSV_FIELDS = (
    "suite", "run", "agent", "task", "reward_interval", "seed", "step", "steps", "final",
    "return_mean", "return_std", "score", "score_std", "n_episodes", "returns",
    "train_wall_time", "eval_wall_time", "dataset_checksum", "config_hash", "git_revision", "time",
)  # fmt: skip


@dataclass(frozen=True)
class RunRecords:
    """What the store holds for one run."""

    key: str
    """Run key ('dt/hopper-medium/seed0')."""
    header: Mapping[str, Any] | None
    """The run's header line, or None when the file holds evaluations only."""
    evals: tuple[Mapping[str, Any], ...]
    """Evaluation lines in step order, one per step."""
    path: Path
    """The file."""

    @property
    def steps_done(self) -> set[int]:
        return {int(e["step"]) for e in self.evals}

    @property
    def config_hash(self) -> str | None:
        if self.header is not None:
            return self.header.get("config_hash")
        return self.evals[-1].get("config_hash") if self.evals else None

    def final(self) -> Mapping[str, Any] | None:
        """The evaluation at the run's last step (its budget), if the run got there."""
        for e in self.evals:
            if e.get("step") == e.get("steps"):
                return e
        return None


def _read_lines(path: Path) -> tuple[list[dict[str, Any]], bool]:
    """Parsed lines of a run file and whether its last line was torn (and skipped)."""
    data = path.read_bytes()
    out: list[dict[str, Any]] = []
    torn = False
    lines = data.split(b"\n")
    for i, raw in enumerate(lines):
        if not raw.strip():
            continue
        last = i == len(lines) - 1  # no newline after it: the write may not have finished
        try:
            obj = json.loads(raw)
            if not isinstance(obj, dict):
                raise ValueError("not an object")
        except ValueError:
            if last:
                torn = True
                continue
            raise DataError(
                f"{path}: line {i + 1} is not valid JSON (edited by hand?); restore it from git "
                "or delete the line"
            ) from None
        out.append(obj)
    return out, torn


def read_run(path: str | Path, key: str = "") -> RunRecords:
    """One run file, tolerating a torn last line; duplicate steps keep their first line."""
    path = Path(path)
    lines, _ = _read_lines(path) if path.exists() else ([], False)
    header = None
    evals: dict[int, dict[str, Any]] = {}
    for obj in lines:
        if obj.get("format") != "pldt-bench-result":
            raise DataError(f"{path} is not a pldt-bench results file (no format field)")
        if obj.get("format_version", 0) > RESULT_FORMAT:
            raise DataError(f"{path} was written by a newer pldt-bench; upgrade the package")
        if obj.get("kind") == "run":
            header = header or obj
        elif obj.get("kind") == "eval":
            evals.setdefault(int(obj["step"]), obj)
    return RunRecords(key, header, tuple(evals[s] for s in sorted(evals)), path)


class RunFile:
    """Appends to one run's file: header once, evaluations once per step."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._repaired = False

    def read(self) -> RunRecords:
        return read_run(self.path)

    def _repair(self) -> None:
        """Cut off a torn last line (a write killed half-way), so the next line starts clean."""
        if self._repaired or not self.path.exists():
            self._repaired = True
            return
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            os.truncate(self.path, data.rfind(b"\n") + 1)
        self._repaired = True

    def _append(self, obj: Mapping[str, Any]) -> None:
        line = (json.dumps(obj, separators=(", ", ": ")) + "\n").encode("utf-8")
        new = not self.path.exists()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._repair()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line)  # one write: a reader sees all of the line or a torn tail
            os.fsync(fd)
        finally:
            os.close(fd)
        if new:  # make the new directory entry durable too
            dfd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)

    def write_header(self, header: Mapping[str, Any]) -> bool:
        """Write the run header unless the file has one; False when it had."""
        if self.read().header is not None:
            return False
        self._append({"format": "pldt-bench-result", "format_version": RESULT_FORMAT,
                      "kind": "run", **header})  # fmt: skip
        return True

    def write_eval(self, record: Mapping[str, Any]) -> bool:
        """Append one evaluation unless its step is already stored; False when it was."""
        if int(record["step"]) in self.read().steps_done:
            return False
        self._append({"format": "pldt-bench-result", "format_version": RESULT_FORMAT,
                      "kind": "eval", **record})  # fmt: skip
        return True


class ResultsStore:
    """All suites' results under one root folder."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def run_path(self, suite: str, key: str) -> Path:
        return self.root / suite / f"{key}{SUFFIX}"

    def run_file(self, suite: str, key: str) -> RunFile:
        return RunFile(self.run_path(suite, key))

    def read(self, suite: str, key: str) -> RunRecords:
        return read_run(self.run_path(suite, key), key)

    def suites(self) -> list[str]:
        """Suites with at least one run file."""
        if not self.root.is_dir():
            return []
        return sorted(
            p.name for p in self.root.iterdir() if p.is_dir() and any(p.rglob(f"*{SUFFIX}"))
        )

    def runs(self, suite: str) -> dict[str, RunRecords]:
        """Every run file of a suite, by run key."""
        base = self.root / suite
        out = {}
        for path in sorted(base.rglob(f"*{SUFFIX}")) if base.is_dir() else []:
            key = path.relative_to(base).with_suffix("").as_posix()
            out[key] = read_run(path, key)
        return out

    def count(self, suite: str) -> int:
        """Evaluations stored for a suite."""
        return sum(len(r.evals) for r in self.runs(suite).values())

    def iter_evals(self, suite: str) -> Iterator[Mapping[str, Any]]:
        for records in self.runs(suite).values():
            yield from records.evals

    def export_csv(self, suite: str, path: str | Path | None = None) -> str:
        """Every evaluation of a suite as CSV (one row each); written to ``path`` if given."""
        out = io.StringIO()
        w = csv.DictWriter(out, CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        for e in self.iter_evals(suite):
            w.writerow(csv_row(e))
        text = out.getvalue()
        if path is not None:
            atomic_write_text(path, text)
        return text


def csv_row(e: Mapping[str, Any]) -> dict[str, Any]:
    """One evaluation line as a flat CSV row (returns space-separated)."""
    row = {k: e.get(k) for k in CSV_FIELDS}
    row["final"] = e.get("step") == e.get("steps")
    row["returns"] = " ".join(repr(float(x)) for x in e.get("returns", []))
    row["n_episodes"] = len(e.get("returns", []))
    return {k: "" if v is None else v for k, v in row.items()}


def eval_record(
    *, suite: str, key: str, agent: str, task: str, reward_interval: int | None, seed: int,
    step: int, steps: int, result: Any, train_wall_time: float | None, dataset_checksum: str,
    config_hash: str, versions: Mapping[str, str], git_revision: str | None, time: str,
) -> dict[str, Any]:  # fmt: skip
    """The evaluation line for one ``EvalResult`` (fixed key order)."""
    r = result.to_json()
    return {
        "suite": suite, "run": key, "agent": agent, "task": task,
        "reward_interval": reward_interval, "seed": seed, "step": step, "steps": steps,
        "returns": r["returns"], "lengths": r["lengths"], "normalized": r["normalized"],
        "return_mean": r["mean"], "return_std": r["std"], "score": r["score"],
        "score_std": r["score_std"], "eval_seed": r["seed"], "target_return": r["target_return"],
        "env_steps": r["env_steps"], "eval_wall_time": round(r["wall_time"], 3),
        "train_wall_time": train_wall_time, "dataset_checksum": dataset_checksum,
        "config_hash": config_hash, "versions": dict(versions), "git_revision": git_revision,
        "time": time,
    }  # fmt: skip


def content(records: Sequence[Mapping[str, Any]]) -> list[tuple[Any, ...]]:
    """What two stores must agree on for the same runs (wall times, dates and revisions aside):
    (run, step, returns, lengths, normalised scores), sorted."""
    return sorted(
        (e["run"], e["step"], tuple(e["returns"]), tuple(e["lengths"]),
         None if e["normalized"] is None else tuple(e["normalized"]))
        for e in records
    )  # fmt: skip

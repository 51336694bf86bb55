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
first copy, which is identical: training and evaluation are seeded). A second line for a stored
(run, step) with *different* results is an error naming both lines; a malformed line is
reported with file and line and skipped, and only files at a run's place are read (a stray copy
is reported, never counted). One process writes a run file at a time (the runner hands each run
to one worker and locks its run dir).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import sys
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
    problems: tuple[str, ...] = ()
    """Malformed lines that were skipped, each as 'file:line: what' (the rest still counts)."""

    @property
    def steps_done(self) -> set[int]:
        return {int(e["step"]) for e in self.evals}

    @property
    def config_hash(self) -> str | None:
        """The run's configuration: its header's, else its first evaluation's that names one
        (read_run keeps no evaluation of another)."""
        if self.header is not None:
            return self.header.get("config_hash")
        return next((h for e in self.evals if (h := e.get("config_hash"))), None)

    @property
    def dataset_checksums(self) -> set[str]:
        """Checksums of the data the run says it trained on (its header and evaluations)."""
        lines = (self.header or {}, *self.evals)
        return {str(x["dataset_checksum"]) for x in lines if x.get("dataset_checksum")}

    def final(self) -> Mapping[str, Any] | None:
        """The evaluation at the run's last step (its budget), if the run got there."""
        for e in self.evals:
            if e.get("step") == e.get("steps"):
                return e
        return None


# What two lines of the same (run, step) must agree on to be the same evaluation (a resumed
# run re-does the evaluations after its checkpoint: seeded, so equal; wall times and dates
# differ and do not count).
_SAME_EVAL_KEYS = ("returns", "lengths", "normalized", "score", "config_hash", "dataset_checksum")
RUN_NAME = re.compile(r"^seed\d+$")


def _finite(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _eval_problem(obj: Mapping[str, Any]) -> str | None:
    """Why an evaluation line cannot be counted, or None when it is well formed."""
    step = obj.get("step")
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        return f"its 'step' is {step!r}, not an integer >= 0"
    returns = obj.get("returns")
    if not isinstance(returns, list) or not returns or not all(_finite(r) for r in returns):
        return "its 'returns' is not a non-empty list of finite numbers"
    for name in ("score", "return_mean"):
        value = obj.get(name)
        if value is not None and not _finite(value):
            return f"its {name!r} is {value!r}, not a finite number"
    normalized = obj.get("normalized")
    if normalized is not None and (
        not isinstance(normalized, list) or not all(_finite(r) for r in normalized)
    ):
        return "its 'normalized' is not a list of finite numbers"
    if normalized is not None and len(normalized) != len(returns):
        return f"it has {len(returns)} 'returns' but {len(normalized)} 'normalized' scores"
    return None


def _read_lines(path: Path) -> tuple[list[tuple[int, dict[str, Any]]], list[str]]:
    """(line number, parsed line) of a run file, and the problems of the lines skipped. A torn
    last line (no newline after it: a write killed half-way) is skipped silently."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{path} cannot be read ({exc.strerror or exc}); check the file") from None
    out: list[tuple[int, dict[str, Any]]] = []
    problems: list[str] = []
    lines = data.split(b"\n")
    for i, raw in enumerate(lines):
        if not raw.strip():
            continue
        last = i == len(lines) - 1  # no newline after it: the write may not have finished
        try:
            obj = json.loads(raw.decode("utf-8"))
            if not isinstance(obj, dict):
                raise ValueError("not an object")
        except (ValueError, RecursionError):
            if not last or b"\0" in raw:  # a torn write holds no NUL bytes; a disk fault may
                problems.append(
                    f"{path}:{i + 1}: not valid JSON (edited by hand?); restore it from git or "
                    "delete the line"
                )
            continue
        out.append((i + 1, obj))
    return out, problems


def _run_config_hash(lines: list[tuple[int, dict[str, Any]]], key: str, suite: str) -> str | None:
    """The configuration a run file is of: its first header's config_hash wherever the header
    sits (a failed remote run's evaluations may be written before it), else the first
    evaluation's that names one; lines of another run or suite do not count."""
    ours = [
        obj for _, obj in lines
        if obj.get("format") == "pldt-bench-result" and obj.get("config_hash")
        and (not key or obj.get("run") in (None, key))
        and (not suite or obj.get("suite") in (None, suite))
    ]  # fmt: skip
    for kind in ("run", "eval"):
        found = next((str(o["config_hash"]) for o in ours if o.get("kind") == kind), None)
        if found is not None:
            return found
    return None


def read_run(path: str | Path, key: str = "", suite: str = "") -> RunRecords:
    """One run file, tolerating a torn last line. Malformed lines, lines of another run or
    suite (given ``key``, ``suite``), a second header and evaluations of another configuration
    (config_hash: the header's, else the first evaluation's) are skipped and listed in
    ``problems`` (file:line); an identical duplicate of a (run, step) is dropped;
    a second line for a stored step with *different* content is a DataError naming both lines;
    a broken or looping symlink is a DataError."""
    path = Path(path)
    if path.is_symlink() and not path.exists():
        raise DataError(f"{path} is a broken or looping symlink; delete it (or point it at a file)")
    lines, problems = _read_lines(path) if path.exists() else ([], [])
    run_hash = _run_config_hash(lines, key, suite)
    header = None
    evals: dict[int, tuple[int, dict[str, Any]]] = {}
    for lineno, obj in lines:
        where = f"{path}:{lineno}"
        if obj.get("format") != "pldt-bench-result":
            problems.append(f"{where}: not a pldt-bench results line (no format field)")
            continue
        version = obj.get("format_version", 0)
        if not isinstance(version, int) or isinstance(version, bool):
            problems.append(f"{where}: its format_version is {version!r}, not an integer")
            continue
        if version > RESULT_FORMAT:
            raise DataError(f"{where} was written by a newer pldt-bench; upgrade the package")
        if key and obj.get("run") not in (None, key):
            problems.append(f"{where}: a line of run {obj.get('run')!r}, not {key!r} (a copy?)")
            continue
        if suite and obj.get("suite") not in (None, suite):
            problems.append(
                f"{where}: a line of suite {obj.get('suite')!r}, not {suite!r} (a copy?); "
                "not counted"
            )
            continue
        if obj.get("kind") == "run":
            if header is not None and obj.get("config_hash") != header.get("config_hash"):
                problems.append(
                    f"{where}: a second run header, of another configuration (config_hash "
                    f"{obj.get('config_hash')!r}, the first {header.get('config_hash')!r}); "
                    "delete the lines that are not this run's"
                )
            header = header or obj
        elif obj.get("kind") == "eval":
            bad = _eval_problem(obj)
            if bad is not None:
                problems.append(f"{where}: {bad}; fix or delete the line")
                continue
            if run_hash and obj.get("config_hash") and obj["config_hash"] != run_hash:
                problems.append(
                    f"{where}: an evaluation of another configuration (config_hash "
                    f"{obj['config_hash']!r}, the run's {run_hash!r}); not counted: delete the "
                    "lines that are not this run's"
                )
                continue
            step = obj["step"]
            if step in evals:
                first_line, first = evals[step]
                if any(first.get(k) != obj.get(k) for k in _SAME_EVAL_KEYS):
                    raise DataError(
                        f"{path}: lines {first_line} and {lineno} both hold step {step} of the "
                        "run with different results; delete the wrong one (git log -p shows "
                        "which was added by hand)"
                    )
                continue
            evals[step] = (lineno, obj)
        else:
            problems.append(f"{where}: unknown kind {obj.get('kind')!r}")
    return RunRecords(key, header, tuple(evals[s][1] for s in sorted(evals)), path, tuple(problems))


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
        """Append one evaluation unless its step is already stored; False when it was. A
        record that the reader would refuse (non-finite numbers) is refused here."""
        bad = _eval_problem(record)
        if bad is not None:
            raise DataError(f"refusing to store an evaluation of {self.path}: {bad}")
        if int(record["step"]) in self.read().steps_done:
            return False
        self._append({"format": "pldt-bench-result", "format_version": RESULT_FORMAT,
                      "kind": "eval", **record})  # fmt: skip
        return True


class ResultsStore:
    """All suites' results under one root folder."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.problems: list[str] = []
        """Stray files and malformed lines met so far (each also printed once on stderr)."""
        self._reported: set[str] = set()

    def run_path(self, suite: str, key: str) -> Path:
        return self.root / suite / f"{key}{SUFFIX}"

    def run_file(self, suite: str, key: str) -> RunFile:
        return RunFile(self.run_path(suite, key))

    def read(self, suite: str, key: str) -> RunRecords:
        return read_run(self.run_path(suite, key), key, suite)

    def suites(self) -> list[str]:
        """Suites with at least one run file."""
        if not self.root.is_dir():
            return []
        return sorted(
            p.name
            for p in self.root.iterdir()
            if p.is_dir() and not p.name.startswith(".") and any(p.rglob(f"*{SUFFIX}"))
        )

    def runs(self, suite: str, *, report: bool = True) -> dict[str, RunRecords]:
        """Every run file of a suite, by run key.

        Only files at a run's place (``<agent>/<task>/seed<k>.jsonl``) are read: a stray copy
        (``seed0 copy.jsonl``, a backup folder) is reported and never counted. Malformed lines
        are reported with file and line (on stderr when `report`) and the rest is counted."""
        base = self.root / suite
        out = {}
        for path in sorted(base.rglob(f"*{SUFFIX}")) if base.is_dir() else []:
            rel = path.relative_to(base).with_suffix("")
            key = rel.as_posix()
            if len(rel.parts) != 3 or not RUN_NAME.match(rel.name):
                self._report(f"{path}: not a run file of suite {suite!r} (expected "
                             "<agent>/<task>/seed<k>.jsonl); not counted", report)  # fmt: skip
                continue
            records = read_run(path, key, suite)
            for problem in records.problems:
                self._report(problem, report)
            out[key] = records
        return out

    def _report(self, problem: str, report: bool) -> None:
        self.problems.append(problem)
        if report and problem not in self._reported:
            self._reported.add(problem)
            print(f"pldt-bench: warning: {problem}", file=sys.stderr)

    def count(self, suite: str) -> int:
        """Evaluations stored for a suite."""
        return sum(len(r.evals) for r in self.runs(suite).values())

    def iter_evals(self, suite: str) -> Iterator[Mapping[str, Any]]:
        for records in self.runs(suite).values():
            yield from records.evals

    def export_csv(
        self, suite: str, path: str | Path | None = None,
        runs: Mapping[str, RunRecords] | None = None,
    ) -> str:  # fmt: skip
        """Every evaluation of a suite as CSV (one row each); written to ``path`` if given.
        ``runs``: the suite's runs by key when not only its own folder's (shared arms)."""
        out = io.StringIO()
        w = csv.DictWriter(out, CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        evals = (e for r in runs.values() for e in r.evals) if runs is not None else None
        for e in evals if evals is not None else self.iter_evals(suite):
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
    source_checksum: str = "",
) -> dict[str, Any]:  # fmt: skip
    """The evaluation line for one ``EvalResult`` (fixed key order). ``source_checksum``: the
    data the training set was made from, where the run moved its rewards (else the same)."""
    r = result.to_json()
    return {
        "suite": suite, "run": key, "agent": agent, "task": task,
        "reward_interval": reward_interval, "seed": seed, "step": step, "steps": steps,
        "returns": r["returns"], "lengths": r["lengths"], "normalized": r["normalized"],
        "return_mean": r["mean"], "return_std": r["std"], "score": r["score"],
        "score_std": r["score_std"], "eval_seed": r["seed"], "target_return": r["target_return"],
        "env_steps": r["env_steps"], "eval_wall_time": round(r["wall_time"], 3),
        "train_wall_time": train_wall_time, "dataset_checksum": dataset_checksum,
        "source_checksum": source_checksum or dataset_checksum, "config_hash": config_hash, "versions": dict(versions), "git_revision": git_revision,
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

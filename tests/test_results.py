"""The results store: append-only JSON lines, one per evaluation; a torn last line is skipped
and cut off before the next append; the same step is never stored twice; CSV export."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest

from pldt_bench.evaluation import EvalResult
from pldt_bench.results import ResultsStore, RunFile, content, eval_record, read_run


def result(returns: list[float], seed: int = 0) -> EvalResult:
    r = np.asarray(returns, dtype=np.float64)
    return EvalResult(
        task_id="hopper-medium", returns=r, lengths=np.full(len(r), 100), normalized=r / 10,
        seed=seed, target_return=3600.0, wall_time=0.5, env_steps=100 * len(r),
    )  # fmt: skip


def record(
    step: int, returns: list[float], steps: int = 20, key: str = "dt/hopper-medium/seed0"
) -> dict:
    return eval_record(
        suite="s", key=key, agent="dt", task="hopper-medium", reward_interval=None, seed=0,
        step=step, steps=steps, result=result(returns), train_wall_time=1.5 * step,
        dataset_checksum="sha256:abc", config_hash="sha256:1234", versions={"torch": "x"},
        git_revision="deadbeef", time="2026-01-01T00:00:00Z",
    )  # fmt: skip


def test_round_trip_and_dedupe(tmp_path: Path) -> None:
    store = ResultsStore(tmp_path)
    rf = store.run_file("s", "dt/hopper-medium/seed0")
    assert rf.path == tmp_path / "s/dt/hopper-medium/seed0.jsonl"
    assert rf.write_header({"config_hash": "sha256:1234", "run": "dt/hopper-medium/seed0"})
    assert not rf.write_header({"config_hash": "sha256:1234"})  # once
    assert rf.write_eval(record(10, [100.0, 200.0]))
    assert rf.write_eval(record(20, [300.0, 500.0]))
    assert not rf.write_eval(record(10, [999.0, 999.0]))  # same (run, step): not again
    lines = rf.path.read_text().splitlines()
    assert len(lines) == 3 and all(json.loads(x)["format"] == "pldt-bench-result" for x in lines)
    recs = store.read("s", "dt/hopper-medium/seed0")
    assert recs.steps_done == {10, 20} and recs.config_hash == "sha256:1234"
    assert recs.evals[0]["returns"] == [100.0, 200.0]  # the first copy is kept
    final = recs.final()
    assert final is not None and final["step"] == 20 and final["score"] == pytest.approx(40.0)
    assert final["return_mean"] == 400.0 and final["score_std"] == pytest.approx(10.0)
    assert store.suites() == ["s"] and store.count("s") == 2
    assert list(store.runs("s")) == ["dt/hopper-medium/seed0"]


def test_torn_last_line_is_skipped_then_repaired(tmp_path: Path) -> None:
    rf = RunFile(tmp_path / "r.jsonl")
    rf.write_eval(record(10, [1.0]))
    good = rf.path.read_bytes()
    line = json.dumps({"format": "pldt-bench-result", "kind": "eval", **record(20, [2.0])})
    rf.path.write_bytes(good + line[: len(line) // 2].encode())  # a write killed half-way
    assert read_run(rf.path).steps_done == {10}
    fresh = RunFile(rf.path)  # the next session's writer
    assert fresh.write_eval(record(20, [2.0]))
    text = rf.path.read_text()
    assert text.endswith("\n") and len(text.splitlines()) == 2
    assert all(json.loads(x) for x in text.splitlines())  # the torn half is gone
    assert read_run(rf.path).steps_done == {10, 20}


def test_corrupt_middle_line_is_reported_with_file_and_line(tmp_path: Path) -> None:
    rf = RunFile(tmp_path / "r.jsonl")
    rf.write_eval(record(10, [1.0]))
    rf.path.write_text("{not json\n" + rf.path.read_text())
    records = read_run(rf.path)  # the rest of the file still counts (issue 14)
    assert records.steps_done == {10}
    assert len(records.problems) == 1 and f"{rf.path}:1: not valid JSON" in records.problems[0]


def test_csv_export(tmp_path: Path) -> None:
    store = ResultsStore(tmp_path)
    rf = store.run_file("s", "dt/hopper-medium/seed0")
    rf.write_eval(record(10, [100.0, 200.0]))
    rf.write_eval(record(20, [300.0, 500.0]))
    text = store.export_csv("s", tmp_path / "out.csv")
    rows = list(csv.DictReader(io.StringIO(text)))
    assert [r["step"] for r in rows] == ["10", "20"] and [r["final"] for r in rows] == [
        "False",
        "True",
    ]
    assert rows[1]["returns"] == "300.0 500.0" and rows[1]["n_episodes"] == "2"
    assert float(rows[1]["score"]) == pytest.approx(40.0) and rows[1]["git_revision"] == "deadbeef"
    assert (tmp_path / "out.csv").read_text() == text


def test_content_ignores_wall_times_and_dates() -> None:
    a, b = record(10, [1.0, 2.0]), record(10, [1.0, 2.0])
    b["eval_wall_time"], b["time"], b["git_revision"] = 99.0, "2030-01-01T00:00:00Z", "other"
    assert content([a]) == content([b])
    assert content([a]) != content([record(10, [1.0, 2.5])])


@pytest.mark.parametrize(
    ("field", "other"),
    [
        ("lengths", [100, 99]),
        ("normalized", [10.0, 20.5]),
        ("score", 15.5),
        ("dataset_checksum", "sha256:other"),
    ],  # another config_hash: a line of another run, reported (the test below)
)
def test_a_second_line_of_a_step_that_differs_beyond_returns_is_an_error(
    tmp_path: Path, field: str, other: object
) -> None:
    """The same (run, step) twice is one evaluation only if everything but wall times and dates
    agrees: the same returns under another configuration or other data is not the same."""
    from pldt_bench.errors import DataError

    rf = RunFile(tmp_path / "r.jsonl")
    rf.write_eval(record(10, [100.0, 200.0]))
    first = json.loads(rf.path.read_text())
    again = {**first, "eval_wall_time": 9.0, "time": "2030-01-01T00:00:00Z"}
    with open(rf.path, "a") as f:
        f.write(json.dumps(again) + "\n")  # a resume's identical copy: dropped
    assert read_run(rf.path).steps_done == {10} and len(read_run(rf.path).evals) == 1
    with open(rf.path, "a") as f:
        f.write(json.dumps({**first, field: other}) + "\n")
    with pytest.raises(DataError, match="lines 1 and 3 both hold step 10"):
        read_run(rf.path)


def test_a_boolean_step_is_reported_not_counted_as_step_1(tmp_path: Path) -> None:
    rf = RunFile(tmp_path / "r.jsonl")
    rf.write_eval(record(10, [1.0]))
    line = json.loads(rf.path.read_text())
    with open(rf.path, "a") as f:
        f.write(json.dumps({**line, "step": True}) + "\n")
    records = read_run(rf.path)
    assert records.steps_done == {10}
    assert records.problems == (f"{rf.path}:2: its 'step' is True, not an integer >= 0; fix or "
                                "delete the line",)  # fmt: skip


def test_an_evaluation_of_another_configuration_is_reported_not_counted(tmp_path: Path) -> None:
    """An evaluation line whose config_hash is not the run's (its header's, or without one its
    first evaluation's) belongs to another run — a file pasted into another, or a hand edit:
    it is listed with its line and kept out of the scores, at a new step or a stored one."""
    for header in (True, False):
        rf = RunFile(tmp_path / f"r{header}.jsonl")
        if header:
            rf.write_header({"config_hash": "sha256:1234", "run": "dt/hopper-medium/seed0"})
        rf.write_eval(record(10, [100.0, 200.0]))
        line = json.loads(rf.path.read_text().splitlines()[-1])
        with open(rf.path, "a") as f:
            for step in (10, 20):
                f.write(json.dumps({**line, "step": step, "config_hash": "sha256:other"}) + "\n")
        records = read_run(rf.path)
        assert records.steps_done == {10} and records.config_hash == "sha256:1234"
        first = 3 if header else 2
        assert [p.split(": ", 1)[0] for p in records.problems] == [
            f"{rf.path}:{first}", f"{rf.path}:{first + 1}"
        ]  # fmt: skip
        assert all("an evaluation of another configuration (config_hash 'sha256:other', the "
                   "run's 'sha256:1234'); not counted" in p for p in records.problems)  # fmt: skip


def test_the_runs_configuration_is_its_header_wherever_the_header_sits(tmp_path: Path) -> None:
    """A failed remote run's evaluations can be stored before its header: the header still
    decides. An evaluation line without a config_hash (an older format) is kept and does not
    switch the filter off for the lines after it."""
    rf = RunFile(tmp_path / "late-header.jsonl")
    rf.write_eval(record(10, [1.0]))
    line = json.loads(rf.path.read_text())
    with open(rf.path, "w") as f:
        for obj in (
            {**line, "config_hash": "sha256:other"},  # line 1: not this run's
            {"format": "pldt-bench-result", "format_version": 1, "kind": "run",
             "run": "dt/hopper-medium/seed0", "config_hash": "sha256:1234"},
            {**line, "step": 20},  # the header's configuration: counted
        ):  # fmt: skip
            f.write(json.dumps(obj) + "\n")
    records = read_run(rf.path)
    assert records.steps_done == {20} and records.config_hash == "sha256:1234"
    assert len(records.problems) == 1 and records.problems[0].startswith(f"{rf.path}:1: an eval")

    rf = RunFile(tmp_path / "old-first.jsonl")
    with open(rf.path, "w") as f:
        for obj in (
            {k: v for k, v in line.items() if k != "config_hash"},  # an older line: kept
            {**line, "step": 20},
            {**line, "step": 30, "config_hash": "sha256:other"},
        ):
            f.write(json.dumps(obj) + "\n")
    records = read_run(rf.path)
    assert records.steps_done == {10, 20} and records.config_hash == "sha256:1234"
    assert [p.split(": ", 1)[0] for p in records.problems] == [f"{rf.path}:3"]

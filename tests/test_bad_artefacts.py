"""Bad artefacts and full disks found by a QA pass (2026-12-22), each once a traceback, a silent
acceptance or a file left behind: a full disk mid-checkpoint, the write probe on a full disk,
data given by file whose actions leave the task's box, D4RL arrays of the wrong kind, results
lines that are not the run's, a looping symlink in place of a results file, an agent file with
NaN statistics, weights in a step folder that differ from its manifest, a garbage agent file."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import hopper_episodes
from test_cache import calls  # noqa: F401  (fake generation and spaces: no real build)
from test_faults import _d4rl, _line, one_line
from test_trainer import TASK, TINY

from pldt_bench import io as pio
from pldt_bench.algos.registry import make_agent
from pldt_bench.catalog import get_task
from pldt_bench.cli import main
from pldt_bench.data import cache
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.training_set import load_training_set
from pldt_bench.errors import BenchError, DataError
from pldt_bench.results import ResultsStore, read_run
from pldt_bench.training import TrainConfig, checkpoints, train


@pytest.fixture(scope="module")
def episodes() -> EpisodeSet:
    return hopper_episodes()


def _enospc(*_: object, **__: object) -> None:
    raise OSError(errno.ENOSPC, "No space left on device")


# ---------------------------------------------------------------------------- full disks
def test_a_full_disk_mid_checkpoint_leaves_the_previous_one_and_names_the_folder(
    episodes: EpisodeSet, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Before: "cannot write a folder: the disk is full" and an empty step_00000010/ left."""
    cfg = TrainConfig(steps=10, eval_every=0, eval_episodes=1, log_every=5, checkpoint_every=5,
                      eval_max_episode_steps=10, keep_checkpoints=3)  # fmt: skip
    run = tmp_path / "run"
    real = checkpoints.atomic_write_bytes

    def fill_at_ten(path: Path, data: bytes) -> Path:
        if "step_00000010" in str(path):
            _enospc()
        return real(path, data)

    monkeypatch.setattr(checkpoints, "atomic_write_bytes", fill_at_ten)
    with pytest.raises(BenchError, match="the disk is full") as info:
        train(make_agent("dt", TASK, episodes, 0, TINY), episodes, TASK, cfg, run, progress=False)
    assert "step_00000010" in one_line(info.value)
    ckpt = run / "checkpoints"
    assert sorted(p.name for p in ckpt.iterdir()) == ["latest.json", "step_00000005"]
    assert checkpoints.latest(run) == (5, ckpt / "step_00000005")
    monkeypatch.setattr(checkpoints, "atomic_write_bytes", real)  # room again: it resumes
    train(make_agent("dt", TASK, episodes, 0, TINY), episodes, TASK, cfg, run, progress=False)
    assert checkpoints.latest(run) == (10, ckpt / "step_00000010")


def test_the_write_probe_on_a_full_disk_leaves_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Before: a 0-byte .write-test-<pid> stayed behind (it was unlinked only on success)."""
    monkeypatch.setattr(os, "fsync", _enospc)
    with pytest.raises(BenchError, match="the disk is full"):
        pio.check_writable(tmp_path / "results", "results")
    assert list((tmp_path / "results").iterdir()) == []


def test_an_output_file_on_a_full_disk_is_refused_before_the_work_naming_its_option(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`bench --json` on a full or read-only disk: refused after the timing (seconds with
    --quick, minutes without), and the fix named --out, --results, --run-dir or --runs-dir."""
    import pldt_bench.bench as bench
    from pldt_bench.cli import main

    def never(*_: object, **__: object) -> None:
        raise AssertionError("timed before the output was checked")

    monkeypatch.setattr(bench, "run_bench", never)
    monkeypatch.setattr(os, "fsync", _enospc)
    assert main(["bench", "--quick", "--agent", "bc", "--json", str(tmp_path / "b.json")]) == 2
    err = capsys.readouterr().err
    assert (
        f"cannot write {tmp_path}: the disk is full: free space there or give --json a path" in err
    )
    assert err.count("\n") == 1 and not list(tmp_path.iterdir())


def test_a_full_disk_under_an_atomic_write_names_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A write or fsync that fails names no file: the error said "cannot write a folder" and
    pointed at PLDT_BENCH_HOME for a report's --out."""
    monkeypatch.setattr(os, "fsync", _enospc)
    with pytest.raises(OSError) as info:
        pio.atomic_write_text(tmp_path / "out" / "report.md", "x")
    err = pio.disk_error(info.value)
    assert err is not None and str(err).startswith(f"cannot write {tmp_path}/out/report.md: ")
    assert not list((tmp_path / "out").iterdir())


def test_the_write_probe_can_leave_no_folder_it_made(tmp_path: Path) -> None:
    """`train`'s preflight made the run dir; a check after it (the measured batch) failed and
    left the empty folder. keep=False removes the folders the probe made, not older ones."""
    (tmp_path / "old").mkdir()
    assert pio.check_writable(tmp_path / "old" / "a" / "b", "run", keep=False)
    assert list(tmp_path.iterdir()) == [tmp_path / "old"] and not any((tmp_path / "old").iterdir())
    pio.check_writable(tmp_path / "old" / "a" / "b", "run")  # the default keeps them
    assert (tmp_path / "old" / "a" / "b").is_dir()


# ---------------------------------------------------------------------------- data files
def test_a_users_damaged_dataset_file_is_not_theirs_to_delete(tmp_path: Path) -> None:
    """`--dataset-file` named a folder: "truncated or corrupt …; delete it and rebuild" (the
    user's folder); a missing one said "build it first". The cache's fix is not theirs."""
    task = get_task("hopper-medium")
    with pytest.raises(BenchError, match=f"^{tmp_path} is a folder, not an .npz episode file$"):
        load_training_set(task, str(tmp_path))
    with pytest.raises(BenchError, match=r"no dataset file at .*nope\.npz; check the path$"):
        load_training_set(task, str(tmp_path / "nope.npz"))
    (tmp_path / "cut.npz").write_bytes(b"PK\x03\x04 cut short")
    with pytest.raises(BenchError, match=r"cut.npz is truncated or corrupt \(.*\); write it again"):
        load_training_set(task, str(tmp_path / "cut.npz"))


def test_a_dataset_file_is_held_to_the_action_box_as_an_import_is(
    episodes: EpisodeSet, tmp_path: Path
) -> None:
    """Before: `train --dataset-file` and a suite's dataset_file trained on actions 5× outside
    the box, which `datasets import` refuses."""
    path = tmp_path / "mine.npz"
    episodes.save_npz(path)
    assert load_training_set(get_task("hopper-medium"), str(path)).n_steps == episodes.n_steps
    dataclasses.replace(episodes, actions=episodes.actions * 5.0).save_npz(tmp_path / "wide.npz")
    with pytest.raises(DataError, match="actions lie outside the task's action box") as info:
        load_training_set(get_task("hopper-medium"), str(tmp_path / "wide.npz"))
    one_line(info.value)


@pytest.mark.usefixtures("calls")
@pytest.mark.parametrize(
    ("over", "match"),
    [
        # Before: "actions has 900 rows but rewards has 300" (the integer actions were flattened).
        ({"actions": np.ones((100, 3), np.int64)}, r"integers of shape \(100, 3\): discrete"),
        # Before: a 3-line numpy RuntimeWarning, then "holds NaN or inf".
        ({"observations": np.full((100, 11), 1e300)}, "beyond float32's range"),
    ],
)
def test_d4rl_arrays_of_the_wrong_kind_say_what_is_wrong(
    tmp_path: Path, over: dict, match: str, recwarn: pytest.WarningsRecorder
) -> None:
    path = _d4rl(tmp_path / "f.hdf5", **over)
    with pytest.raises(DataError, match=match) as info:
        cache.import_dataset("hopper-medium", d4rl=path, progress=False)
    one_line(info.value)
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]
    assert h5py.is_hdf5(path)


# ---------------------------------------------------------------------------- results lines
def _eval(**kw: object) -> str:
    return json.dumps({"format": "pldt-bench-result", "format_version": 1, "kind": "eval",
                       **_line(10, [1.0]), **kw}) + "\n"  # fmt: skip


def test_results_lines_that_are_not_the_runs_are_reported_not_counted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before: another suite's lines, a second header of another configuration and 'returns'
    beside fewer 'normalized' were counted without a word; a file of NUL bytes was skipped
    silently."""
    store = ResultsStore(tmp_path)
    rf = store.run_file("s", "dt/hopper-medium/seed0")
    rf.write_header({"suite": "s", "run": "dt/hopper-medium/seed0", "config_hash": "sha256:x"})
    rf.write_eval(_line(10, [1.0]))
    with open(rf.path, "a") as f:
        f.write(_eval(step=20, suite="other"))
        f.write(_eval(step=30, returns=[1.0, 2.0, 3.0], normalized=[1.0]))
        f.write(json.dumps({"format": "pldt-bench-result", "format_version": 1, "kind": "run",
                            "run": "dt/hopper-medium/seed0", "config_hash": "sha256:z"}) + "\n")  # fmt: skip
    nul = store.run_path("s", "dt/hopper-medium/seed1")
    nul.write_bytes(b"\0" * 100)
    runs = store.runs("s")
    assert runs["dt/hopper-medium/seed0"].steps_done == {10}
    assert runs["dt/hopper-medium/seed0"].header["config_hash"] == "sha256:x"
    assert runs["dt/hopper-medium/seed1"].evals == ()
    err = capsys.readouterr().err
    assert f"{rf.path}:3: a line of suite 'other', not 's'" in err
    assert f"{rf.path}:4: it has 3 'returns' but 1 'normalized' scores" in err
    assert f"{rf.path}:5: a second run header, of another configuration" in err
    assert f"{nul}:1: not valid JSON" in err


def test_a_looping_symlink_in_place_of_a_results_file_is_one_line(tmp_path: Path) -> None:
    """Before: `run` failed on it with a bare OSError (rc 1) and `report` skipped it silently."""
    path = tmp_path / "s" / "dt" / "hopper-medium" / "seed0.jsonl"
    path.parent.mkdir(parents=True)
    path.symlink_to(path)
    with pytest.raises(DataError, match="broken or looping symlink; delete it") as info:
        read_run(path)
    one_line(info.value)
    with pytest.raises(DataError, match="looping symlink"):
        ResultsStore(tmp_path).runs("s")


# ---------------------------------------------------------------------------- agent files
@pytest.fixture(scope="module")
def trained_run(episodes: EpisodeSet, tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("run") / "dt"
    cfg = TrainConfig(steps=5, eval_every=0, eval_episodes=1, log_every=5, checkpoint_every=5,
                      eval_max_episode_steps=5)  # fmt: skip
    train(make_agent("dt", TASK, episodes, 0, TINY), episodes, TASK, cfg, run, progress=False)
    return run


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        # Before: evaluated, printing "return nan ± nan", exit 0.
        (lambda m: m["task"].update(obs_mean=[float("nan")] * 11), "obs_mean holds NaN"),
        (lambda m: m["task"].update(obs_std=[0.0] * 11), "obs_std has values <= 0"),
    ],
)
def test_an_agent_file_with_non_finite_statistics_is_refused(
    trained_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], edit, match: str
) -> None:
    folder = tmp_path / "mine"
    folder.mkdir()
    src = trained_run / "checkpoints" / "step_00000005"
    for name in ("agent.json", "agent.safetensors"):
        (folder / name).write_bytes((src / name).read_bytes())
    meta = json.loads((folder / "agent.json").read_text())
    edit(meta)
    (folder / "agent.json").write_text(json.dumps(meta))
    assert (
        main(["evaluate", str(folder / "agent"), "--episodes", "1", "--eval-max-steps", "5"]) == 2
    )
    err = capsys.readouterr().err
    assert match in err and err.count("\n") == 1, err


def test_evaluating_a_step_folder_checks_its_manifest_and_a_garbage_file_says_so(
    trained_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before: weights in a step folder were evaluated without their manifest's check, and a
    garbage agent.json read as "does not record its task; pass --task"."""
    step = shutil.copytree(trained_run / "checkpoints/step_00000005", tmp_path / "step_00000005")
    args = ["--episodes", "1", "--eval-max-steps", "5", "--task", "hopper-medium"]
    assert main(["evaluate", str(step), *args]) == 0
    capsys.readouterr()
    weights = step / "agent.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    assert main(["evaluate", str(step / "agent"), *args]) == 2
    err = capsys.readouterr().err
    assert "agent.safetensors differs from its sha256 in the manifest" in err, err
    (step / "manifest.json").unlink()
    (step / "agent.json").write_bytes(b"\xef\xbb\xbf{garbage")
    assert main(["evaluate", str(step / "agent"), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "agent.json is not valid JSON" in err and err.count("\n") == 1, err


@pytest.mark.parametrize(
    ("blocked", "what"), [("results/tiny/bc", "results"), ("runs/tiny/dt", "trainer")]
)
def test_a_file_where_a_runs_folder_goes_is_refused_before_any_run(
    blocked: str, what: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Each run under it failed with NotADirectoryError (a traceback in its error.txt, rc 1),
    after the others had trained."""
    from test_runner import tiny_suite

    from pldt_bench.cli import main

    suite = tiny_suite(tmp_path / "s")
    (tmp_path / blocked).parent.mkdir(parents=True)
    (tmp_path / blocked).write_text("not a folder")
    args = ["run", str(suite), "--results", str(tmp_path / "results"), "--runs-dir",
            str(tmp_path / "runs"), "--no-progress"]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("pldt-bench: error: ")]
    assert len(errors) == 1 and "Traceback" not in err, err
    agent = blocked.split("/")[-1]
    assert f"{tmp_path}/{blocked} is a file where run {agent}/hopper-medium/seed0's {what} " in err
    assert not list((tmp_path / "results").rglob("*.jsonl"))
    assert not list((tmp_path / "runs").rglob("run.json"))


def test_a_suites_damaged_dataset_file_is_refused_before_any_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """It passed `--dry-run` and the preflight; each run then failed (rc 1) with numpy's text."""
    from test_runner import tiny_suite

    from pldt_bench.cli import main

    suite = tiny_suite(tmp_path / "s")
    (tmp_path / "s" / "tiny.npz").write_bytes(b"garbage, not an npz")
    args = ["run", str(suite), "--results", str(tmp_path / "results"), "--runs-dir",
            str(tmp_path / "runs"), "--no-progress"]  # fmt: skip
    assert main(args) == 2
    errors = [x for x in capsys.readouterr().err.splitlines() if x.startswith("pldt-bench: error")]
    assert len(errors) == 1 and "its dataset_file: " in errors[0], errors
    assert "tiny.npz is truncated or corrupt" in errors[0], errors
    assert not list((tmp_path / "runs").rglob("run.json"))

"""The runner: a suite runs end to end into the store, a second run skips what is done, an
interrupted run resumes from its checkpoint to the same numbers (in-process and after a real
`kill -9`), interval-reward variants train on released rewards and score the true return,
failures stay one line and do not stop the other runs, and a changed setting is refused."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import hopper_episodes

from pldt_bench.cli import main
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import BenchError
from pldt_bench.evaluation import evaluate
from pldt_bench.results import ResultsStore, RunFile, content
from pldt_bench.runner import expand, load_suite, run_suite
from pldt_bench.runner.execute import load_episodes, run_dir

TINY_DT = "{ n_layer = 1, n_embd = 32, context = 5, batch_size = 8, warmup_steps = 4 }"
TINY_BC = "{ hidden_dim = 32, batch_size = 16 }"


def tiny_suite(folder: Path, name: str = "tiny", steps: int = 20, every: int = 10,
               seeds: str = "[0]", extra: str = "", bc_set: str = TINY_BC) -> Path:  # fmt: skip
    """A suite of DT and BC on hopper-medium with a tiny dataset file: seconds per run."""
    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / "tiny.npz").exists():
        hopper_episodes(n=6, steps=40).save_npz(folder / "tiny.npz")
    path = folder / f"{name}.toml"
    path.write_text(f"""
name = "{name}"
tasks = ["hopper-medium"]
seeds = {seeds}
{extra}
[budget]
steps = {steps}
eval_every = {every}
eval_episodes = 2
eval_max_episode_steps = 30
log_every = 5
checkpoint_every = {every}

[task.hopper-medium]
dataset_file = "tiny.npz"

[[agent]]
card = "dt"
set = {TINY_DT}

[[agent]]
card = "bc"
set = {bc_set}
""")
    return path


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The tiny suite run once, uninterrupted, through the CLI: (suite file, results root)."""
    root = tmp_path_factory.mktemp("finished")
    suite = tiny_suite(root / "suite")
    assert main(["run", str(suite), "--results", str(root / "results"), "--runs-dir",
                 str(root / "runs"), "--no-progress"]) == 0  # fmt: skip
    return suite, root / "results"


def test_a_suite_runs_into_the_store(
    finished: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    suite_path, results = finished
    store = ResultsStore(results)
    runs = store.runs("tiny")
    assert sorted(runs) == ["bc/hopper-medium/seed0", "dt/hopper-medium/seed0"]
    specs = {s.key: s for s in expand(load_suite(suite_path))}
    checksum = EpisodeSet.load_npz(suite_path.parent / "tiny.npz").checksum()
    for key, rec in runs.items():
        assert rec.header is not None and rec.header["config_hash"] == specs[key].config_hash
        assert [e["step"] for e in rec.evals] == [10, 20]
        for e in rec.evals:
            assert len(e["returns"]) == 2 and len(e["normalized"]) == 2 and e["score"] is not None
            assert e["dataset_checksum"] == checksum and e["train_wall_time"] > 0
            assert e["versions"]["torch"] and e["eval_seed"] == 1_000_000
    # Run it again: nothing to do, nothing written.
    before = (results / "tiny/dt/hopper-medium/seed0.jsonl").read_bytes()
    out = run_suite(load_suite(suite_path), results_root=results, runs_root=results.parent / "runs",
                    progress=False)  # fmt: skip
    assert out.already_complete == 2 and not out.done and out.evals_after == out.evals_before == 4
    assert (results / "tiny/dt/hopper-medium/seed0.jsonl").read_bytes() == before


def test_interrupted_run_resumes_to_the_same_numbers(
    finished: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    suite_path, ref = finished
    suite = load_suite(suite_path)
    real = RunFile.write_eval
    calls = {"n": 0}

    def crash_on_second(self: RunFile, record: dict) -> bool:
        calls["n"] += 1
        if calls["n"] == 2:  # dt's step-20 evaluation: the process "dies" before storing it
            raise RuntimeError("simulated crash")
        return real(self, record)

    monkeypatch.setattr(RunFile, "write_eval", crash_on_second)
    first = run_suite(
        suite, results_root=tmp_path / "r", runs_root=tmp_path / "runs", progress=False
    )
    assert (
        list(first.failed) == ["dt/hopper-medium/seed0"]
        and "simulated crash" in first.failed["dt/hopper-medium/seed0"]
    )
    assert first.done == ["bc/hopper-medium/seed0"]  # the other run still finished
    spec = next(s for s in expand(suite) if s.agent_id == "dt")
    assert (run_dir(tmp_path / "runs", spec) / "error.txt").exists()
    monkeypatch.setattr(RunFile, "write_eval", real)
    again = run_suite(
        suite, results_root=tmp_path / "r", runs_root=tmp_path / "runs", progress=False
    )
    assert again.done == ["dt/hopper-medium/seed0"] and again.evals_after == 4
    got = list(ResultsStore(tmp_path / "r").iter_evals("tiny"))
    assert content(got) == content(list(ResultsStore(ref).iter_evals("tiny")))


def test_interval_variant_trains_on_released_rewards_and_scores_the_true_return(
    tmp_path: Path,
) -> None:
    suite = load_suite(tiny_suite(tmp_path, extra="reward_intervals = [5]"))
    spec = expand(suite)[0]
    assert spec.key == "dt/hopper-medium@interval5/seed0"
    dense = EpisodeSet.load_npz(tmp_path / "tiny.npz")
    sparse = load_episodes(spec)
    np.testing.assert_allclose(sparse.returns, dense.returns, rtol=1e-5)  # nothing lost
    step_in_ep = np.arange(sparse.n_steps) - np.repeat(sparse.offsets[:-1], sparse.lengths)
    paid = (step_in_ep + 1) % 5 == 0
    paid[sparse.offsets[1:] - 1] = True
    assert np.all(sparse.rewards[~paid] == 0) and np.any(sparse.rewards[paid] != 0)

    class Constant:  # the same actions in both environments
        def reset(self, n: int, target: float) -> None:
            self.n = n

        def act(self, obs: np.ndarray, last_reward: np.ndarray | None) -> np.ndarray:
            return np.full((self.n, 3), 0.3, np.float32)

    a = evaluate(Constant(), spec.task(), 2, 0, max_episode_steps=30)
    b = evaluate(Constant(), "hopper-medium", 2, 0, max_episode_steps=30)
    np.testing.assert_array_equal(a.returns, b.returns)  # scored on info["dense_reward"]
    from pldt_bench.environments import make_task_env

    env = make_task_env(spec.task(), max_episode_steps=30)  # it really emits sparse rewards
    env.reset(seed=0)
    emitted, dense_rewards = [], []
    for _ in range(10):
        _, r, term, trunc, info = env.step(np.full(3, 0.3, np.float32))
        emitted.append(float(r))
        dense_rewards.append(float(info["dense_reward"]))
        assert not (term or trunc)
    env.close()
    # Nothing for 4 steps, then at step 5 (and 10) the 5 steps' dense rewards at once.
    assert emitted[:4] == emitted[5:9] == [0.0] * 4
    assert emitted[4] == pytest.approx(sum(dense_rewards[:5]), rel=1e-6) and emitted[4] != 0
    assert emitted[9] == pytest.approx(sum(dense_rewards[5:10]), rel=1e-6)


def test_runs_go_seed_by_seed(tmp_path: Path) -> None:
    # Every agent on every task with the first seed before any second seed: a board stopped
    # halfway is balanced, not one agent done and another not started.
    path = tiny_suite(tmp_path, seeds="[0, 1]", steps=10, every=10)
    grid = [s.key for s in expand(load_suite(path))]
    assert grid == ["dt/hopper-medium/seed0", "dt/hopper-medium/seed1",
                    "bc/hopper-medium/seed0", "bc/hopper-medium/seed1"]  # fmt: skip
    out = run_suite(load_suite(path), results_root=tmp_path / "r", runs_root=tmp_path / "runs",
                    progress=False)  # fmt: skip
    assert out.done == ["dt/hopper-medium/seed0", "bc/hopper-medium/seed0",
                        "dt/hopper-medium/seed1", "bc/hopper-medium/seed1"]  # fmt: skip


def test_a_run_on_moved_rewards_states_the_data_it_transformed(tmp_path: Path) -> None:
    # Every line says what its training set was made from: what the stale check compares.
    path = tiny_suite(tmp_path, extra="reward_intervals = [1, 5]", steps=10, every=10)
    out = run_suite(load_suite(path), results_root=tmp_path / "r", runs_root=tmp_path / "runs",
                    progress=False)  # fmt: skip
    assert not out.failed
    raw = EpisodeSet.load_npz(tmp_path / "tiny.npz").checksum()
    store = ResultsStore(tmp_path / "r")
    for interval in (1, 5):  # interval 1 is the dense task itself: key without a label
        tail = "" if interval == 1 else f"@interval{interval}"
        rec = store.read("tiny", f"bc/hopper-medium{tail}/seed0")
        lines = [rec.header, *rec.evals]
        assert {x["source_checksum"] for x in lines} == {raw}
        trained = {x["dataset_checksum"] for x in lines}
        assert trained == ({raw} if interval == 1 else trained - {raw}) and len(trained) == 1


def test_a_run_without_data_fails_alone_with_one_line(tmp_path: Path) -> None:
    path = tiny_suite(tmp_path, extra="")
    text = path.read_text().replace(
        'card = "dt"\nset = ' + TINY_DT,
        'card = "pldt"\nset = { n_layer = 1, n_embd = 32, context = 5, batch_size = 8, '
        'prompt_length = 3, prompt_dataset = "pen-human-v0" }',
    )
    path.write_text(text)
    out = run_suite(load_suite(path), results_root=tmp_path / "r", runs_root=tmp_path / "runs",
                    progress=False)  # fmt: skip
    assert list(out.failed) == ["pldt/hopper-medium/seed0"] and out.done == [
        "bc/hopper-medium/seed0"
    ]
    err = out.failed["pldt/hopper-medium/seed0"]
    assert "pen-human-v0" in err and "\n" not in err


def test_a_changed_setting_is_refused(finished: tuple[Path, Path], tmp_path: Path) -> None:
    results = finished[1]
    changed = tiny_suite(tmp_path, bc_set="{ hidden_dim = 32, batch_size = 16, lr = 1e-3 }")
    with pytest.raises(BenchError, match=r"another configuration.*delete that file") as info:
        run_suite(
            load_suite(changed), results_root=results, runs_root=tmp_path / "runs", progress=False
        )
    assert "bc/hopper-medium/seed0.jsonl" in str(info.value)


def _count(results: Path) -> tuple[int, int]:
    """(evaluation lines, distinct (run, step)) in a results folder, read raw."""
    import json

    lines, keys = 0, set()
    for f in results.rglob("*.jsonl"):
        for raw in f.read_text().splitlines():
            try:
                obj = json.loads(raw)
            except ValueError:
                continue  # a torn last line
            if obj.get("kind") == "eval":
                lines += 1
                keys.add((obj["run"], obj["step"]))
    return lines, len(keys)


@pytest.mark.slow
def test_kill_9_mid_suite_loses_and_duplicates_nothing(tmp_path: Path) -> None:
    suite = tiny_suite(tmp_path / "s", name="killme", steps=200, every=20)
    total = 2 * 10
    cmd = [sys.executable, "-m", "pldt_bench.cli", "run", str(suite), "--results",
           str(tmp_path / "results"), "--runs-dir", str(tmp_path / "runs"), "--no-progress"]  # fmt: skip
    env = {**os.environ, "PLDT_BENCH_HOME": str(tmp_path / "home")}
    proc = subprocess.Popen(cmd, env=env, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.time() + 120
    try:
        while _count(tmp_path / "results")[0] < 5:
            assert proc.poll() is None, "the run ended before it could be killed"
            assert time.time() < deadline, "no results within 120 s"
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    before, distinct_before = _count(tmp_path / "results")
    assert 5 <= before < total and distinct_before == before
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr[-2000:]
    after, distinct_after = _count(tmp_path / "results")
    assert after == distinct_after == total  # none lost, none twice
    print(f"kill -9: {before} evaluations stored before the kill, {after} after the rerun")
    # The same numbers as an uninterrupted run of the same suite.
    run_suite(load_suite(suite), results_root=tmp_path / "ref", runs_root=tmp_path / "ref-runs",
              progress=False)  # fmt: skip
    got = list(ResultsStore(tmp_path / "results").iter_evals("killme"))
    assert content(got) == content(list(ResultsStore(tmp_path / "ref").iter_evals("killme")))


def _pool_workers(pid: int) -> list[int]:
    """The driver's process-pool workers (its spawn children, not the resource tracker)."""
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        for child in (task / "children").read_text().split():
            try:
                cmd = Path(f"/proc/{child}/cmdline").read_bytes()
            except OSError:
                continue
            if b"spawn_main" in cmd:
                out.append(int(child))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads /proc (Linux)")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_stopped_driver_takes_its_workers_with_it(tmp_path: Path, sig: int) -> None:
    """SIGTERM stops the driver like Ctrl-C, workers included; after a SIGKILL of the driver
    alone the workers notice and exit. Either way nothing trains on unseen, so a rerun never
    trains a run twice, and what was stored stays."""
    # Four seeds: eight runs on two workers, so runs are still queued when the signal comes.
    suite = tiny_suite(tmp_path / "s", name="stopme", steps=4000, every=20, seeds="[0, 1, 2, 3]")
    cmd = [sys.executable, "-m", "pldt_bench.cli", "run", str(suite), "--workers", "2",
           "--results", str(tmp_path / "results"), "--runs-dir", str(tmp_path / "runs"),
           "--no-progress"]  # fmt: skip
    env = {**os.environ, "PLDT_BENCH_HOME": str(tmp_path / "home")}
    proc = subprocess.Popen(cmd, env=env, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    workers: list[int] = []
    try:
        deadline = time.time() + 120
        while _count(tmp_path / "results")[0] < 2 or len(_pool_workers(proc.pid)) < 2:
            assert proc.poll() is None, "the suite ended before it could be stopped"
            assert time.time() < deadline, "no results within 120 s"
            time.sleep(0.05)
        workers = _pool_workers(proc.pid)
        os.kill(proc.pid, sig)
        _, err = proc.communicate(timeout=30)
        if sig == signal.SIGTERM:  # a clean stop: one line, no traceback from the pool's thread
            assert "Traceback" not in err and "interrupted" in err, err
        deadline = time.time() + 15
        while any(_alive(w) for w in workers) and time.time() < deadline:
            time.sleep(0.1)
        assert not [w for w in workers if _alive(w)], "a worker outlived its driver"
        stored = _count(tmp_path / "results")
        time.sleep(1.0)
        assert _count(tmp_path / "results") == stored  # nobody trains on
        assert stored[0] == stored[1] >= 2
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        for w in workers:  # orphans of a failed check must not run on
            if _alive(w):
                os.kill(w, signal.SIGKILL)

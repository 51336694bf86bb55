"""One writer per run and per dataset (issue 14): locks that a second process respects and a
killed one's successor takes over; two `pldt-bench run` of one suite at once store what one
sequential run stores; a kill -9 during `datasets build --force` leaves no orphan."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from test_runner import tiny_suite

from pldt_bench.io import LockHeld, file_lock
from pldt_bench.results import ResultsStore, content
from pldt_bench.runner import load_suite, run_suite

ROOT = Path(__file__).resolve().parents[1]


def _holder(lock: Path) -> subprocess.Popen[bytes]:
    code = textwrap.dedent(f"""
        import time
        from pldt_bench.io import file_lock
        with file_lock({str(lock)!r}, "test"):
            print("held", flush=True)
            time.sleep(600)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    assert proc.stdout is not None and proc.stdout.readline().strip() == b"held"
    return proc


def test_a_held_lock_names_its_owner_and_a_killed_owner_is_taken_over(tmp_path: Path) -> None:
    lock = tmp_path / "run.lock"
    proc = _holder(lock)
    try:
        with pytest.raises(LockHeld) as info, file_lock(lock, "run x"):
            pass
        assert f"pid {proc.pid} on " in str(info.value) and "\n" not in str(info.value)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert lock.exists()  # a kill -9 leaves the file (naming the dead pid) ...
    t0 = time.perf_counter()
    with file_lock(lock, "run x"):  # ... and its lock is free at once
        assert f"pid {os.getpid()} " in lock.read_text()
    assert time.perf_counter() - t0 < 1 and not lock.exists()


def _run(suite: Path, root: Path) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "pldt_bench.cli", "run", str(suite), "--results",
           str(root / "results"), "--runs-dir", str(root / "runs"), "--no-progress"]  # fmt: skip
    env = {**os.environ, "PLDT_BENCH_HOME": str(root / "home")}
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)  # fmt: skip


@pytest.mark.slow
def test_two_concurrent_runs_of_one_suite_store_what_a_sequential_run_stores(
    tmp_path: Path,
) -> None:
    """Before: no lock; each process pruned the other's checkpoints, 3 of 6 failed with a
    misleading "trainer.pt is unreadable", and both claimed the same evaluations as new."""
    suite = tiny_suite(tmp_path / "s", name="twice", steps=20, every=10, seeds="[0, 1]")
    a, b = _run(suite, tmp_path), _run(suite, tmp_path)
    out_a, _ = a.communicate(timeout=600)
    out_b, _ = b.communicate(timeout=600)
    assert a.returncode == 0 and b.returncode == 0, out_a + out_b
    assert "failed" not in out_a.replace("0 failed", "") + out_b.replace("0 failed", "")
    new = [int(o.split(" new from this process")[0].rsplit("(", 1)[1]) for o in (out_a, out_b)]
    assert sum(new) == 8, (out_a, out_b)  # 4 runs x 2 evaluations, each claimed once
    busy = (out_a + out_b).count("is being run by")
    print(f"two concurrent runs: {new} evaluations written, {busy} runs left to the other")
    run_suite(load_suite(suite), results_root=tmp_path / "ref", runs_root=tmp_path / "ref-runs",
              progress=False)  # fmt: skip
    got = list(ResultsStore(tmp_path / "results").iter_evals("twice"))
    want = list(ResultsStore(tmp_path / "ref").iter_evals("twice"))
    assert len(got) == 8 and content(got) == content(want)
    leftovers = [p for p in (tmp_path / "runs").rglob("*.lock")]
    assert leftovers == []


_BUILD = textwrap.dedent("""
    import dataclasses, sys, time
    from types import MappingProxyType
    sys.path.insert(0, {tests!r})
    from test_cache import SPACES, fake_set
    from pldt_bench.data import cache, minari_io
    from pldt_bench.catalog.datasets import DatasetRegistry, dataset_registry
    from pldt_bench.cli import main

    small = {{cid: dataclasses.replace(c, n_steps=600, checksum=None)
             for cid, c in dataset_registry().cards.items()}}
    cache.dataset_registry = lambda: DatasetRegistry(MappingProxyType(small))
    cache.task_spaces = lambda task: SPACES.get(task.env_name) or SPACES[task.family]
    cache._generate = lambda spec, task, progress: fake_set(spec.n_steps, spec.seed)
    real = minari_io.write_minari
    def slow(*a, **k):
        out = real(*a, **k)
        if {slow}:
            print("staged", flush=True)
            time.sleep(600)  # killed here, mid-build
        return out
    minari_io.write_minari = slow
    sys.exit(main(["datasets", "build", "hopper-random-v0", "--quiet"] + {extra!r}))
""")


def _build(home: Path, *, slow: bool, force: bool) -> subprocess.Popen[str]:
    code = _BUILD.format(tests=str(ROOT / "tests"), slow=slow, extra=["--force"] if force else [])
    env = {**os.environ, "PLDT_BENCH_HOME": str(home)}
    return subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)  # fmt: skip


@pytest.mark.slow
def test_kill_9_during_build_force_then_rebuild_leaves_no_orphan(tmp_path: Path) -> None:
    """Before: a kill during `datasets build --force` left an ~11 MB `.tmp-…/replaced` orphan
    that was never swept, and a dataset without build.json."""
    home = tmp_path / "home"
    first = _build(home, slow=False, force=False)
    assert first.wait(timeout=300) == 0, first.communicate()[0]
    root = home / "datasets"
    assert (root / "hopper-random-v0" / "build.json").is_file()
    proc = _build(home, slow=True, force=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "staged"
    assert any(root.glob(".tmp-hopper-random-v0-*")) and (root / ".lock-hopper-random-v0").exists()
    # A second build waits for the first, saying so in one line; when the first is killed, its
    # lock is free at once and the second takes over (and sweeps the dead one's staging).
    waiter = _build(home, slow=False, force=True)
    assert waiter.stdout is not None
    line = waiter.stdout.readline()
    assert f"is being built by pid {proc.pid} on " in line and "waiting" in line, line
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    rest = waiter.communicate(timeout=300)[0]
    assert waiter.returncode == 0 and "hopper-random-v0: built" in rest, rest
    # An orphan of the rename step itself (killed between moving the old copy aside and
    # moving the new one in), as an earlier kill left it.
    orphan = root / ".tmp-hopper-random-v0-999999999-deadbeef" / "replaced"
    orphan.mkdir(parents=True)
    (orphan / "episodes.npz").write_bytes(b"x" * 1000)
    again = _build(home, slow=False, force=False)
    out = again.communicate(timeout=300)[0]
    assert again.returncode == 0 and "already in the cache" in out, out
    assert sorted(p.name for p in root.iterdir()) == ["hopper-random-v0"]
    assert (root / "hopper-random-v0" / "build.json").is_file()

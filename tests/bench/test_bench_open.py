"""Opening a cached dataset: 1M transitions of Hopper's dims (obs 11, act 3).

Targets (data-layer issue): ``load_dataset`` of a cached 1M-transition MuJoCo-sized dataset in
<= 2 s, with peak memory <= 2x the arrays' size (tracemalloc: numpy reports its buffers to it).
Measured on the episode layout of D4RL's medium data (1000-step episodes) and on that of its
random data (25-step episodes, 40k of them), where Minari's per-episode HDF5 layout is slowest.
The Minari copy's own read time is measured too, as the reason the cache opens episodes.npz.

Run with ``python -m pytest tests/bench --benchmark-enable -s``; with benchmarks disabled (the
default addopts) each test runs once, checks the memory target and warns when the time target
misses (tests/bench/speed.py).
"""

from __future__ import annotations

import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from speed import check_target

from pldt_bench.catalog import get_task
from pldt_bench.catalog.datasets import get_dataset
from pldt_bench.data import cache, minari_io
from pldt_bench.data.episodes import EpisodeSet

N = 1_000_000
TARGET_S = 2.0
TARGET_MEMORY_RATIO = 2.0

pytestmark = pytest.mark.slow


def _hopper_sized(length: int) -> EpisodeSet:
    rng = np.random.default_rng(0)
    e = N // length
    return EpisodeSet(
        observations=rng.standard_normal((N, 11), dtype=np.float32),
        actions=rng.uniform(-1, 1, size=(N, 3)).astype(np.float32),
        rewards=rng.standard_normal(N, dtype=np.float32),
        offsets=np.arange(0, N + 1, length, dtype=np.int64),
        terminated=np.arange(e) % 3 == 0,
        truncated=np.arange(e) % 3 != 0,
        final_observations=rng.standard_normal((e, 11), dtype=np.float32),
    )


@pytest.fixture(scope="module")
def home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A cache holding hopper-medium-v0 as a generated dataset (Minari copy + episodes.npz,
    1000-step episodes) and hopper-random-v0 as imported data (episodes.npz, 25-step ones)."""
    root = tmp_path_factory.mktemp("bench-home")
    mp = pytest.MonkeyPatch()
    mp.setenv("PLDT_BENCH_HOME", str(root))
    try:
        for dataset_id, length, origin in (
            ("hopper-medium-v0", 1000, "card"), ("hopper-random-v0", 25, "import:bench"),
        ):  # fmt: skip
            spec = get_dataset(dataset_id)
            # synthetic arrays, not the card's data: accepted under their own checksum
            cache._install(spec, get_task(spec.task), _hopper_sized(length), origin=origin,
                           force=True, progress=False, accept_checksum=True)  # fmt: skip
    finally:
        mp.undo()
    return root


def _timed_open(dataset_id: str) -> tuple[float, EpisodeSet]:
    best, ep = float("inf"), None
    for _ in range(3):
        t = time.perf_counter()
        ep = cache.load_dataset(dataset_id, build=False, progress=False)
        best = min(best, time.perf_counter() - t)
    assert ep is not None
    return best, ep


def _peak_ratio(dataset_id: str) -> float:
    tracemalloc.start()
    try:
        ep = cache.load_dataset(dataset_id, build=False, progress=False)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return peak / ep.nbytes


@pytest.mark.parametrize(("dataset_id", "episodes"), [("hopper-medium-v0", 1000),
                                                      ("hopper-random-v0", 40_000)])  # fmt: skip
def test_open_cached_1m(benchmark, home: Path, monkeypatch, dataset_id: str, episodes: int) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("PLDT_BENCH_HOME", str(home))
    ep = benchmark(cache.load_dataset, dataset_id, build=False, progress=False)
    assert ep.n_steps == N and ep.n_episodes == episodes
    assert ep.checksum() == _hopper_sized(N // episodes).checksum()
    seconds, _ = _timed_open(dataset_id)
    ratio = _peak_ratio(dataset_id)
    benchmark.extra_info.update(open_s=seconds, peak_memory_ratio=ratio)
    print(f"\n{dataset_id}: open {seconds:.3f} s (best of 3), peak memory {ratio:.2f}x the "
          f"arrays ({ep.nbytes / 2**20:.0f} MiB)")  # fmt: skip
    check_target(
        benchmark, seconds <= TARGET_S, f"{dataset_id}: open {seconds:.2f} s > {TARGET_S} s"
    )
    assert ratio <= TARGET_MEMORY_RATIO  # memory is not load-dependent: always asserted


def test_minari_copy_read_time(benchmark, home: Path) -> None:  # type: ignore[no-untyped-def]
    """Reading the Minari copy itself (1000 episodes) with our direct h5py reader: correct, but
    per-episode HDF5 opens make it several times slower than episodes.npz."""
    data = home / "datasets" / "hopper-medium-v0" / "data"
    t = time.perf_counter()
    ep = benchmark.pedantic(minari_io.read_minari_data, args=(data,), rounds=1, iterations=1)
    seconds = time.perf_counter() - t
    benchmark.extra_info.update(read_s=seconds)
    print(f"\nMinari copy (1000 episodes, 1M steps): read {seconds:.2f} s")
    assert ep.checksum() == _hopper_sized(1000).checksum()

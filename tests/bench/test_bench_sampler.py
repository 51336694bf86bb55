"""Sampler speed on a MuJoCo-sized dataset: 1000 episodes x 1000 steps, obs 17, act 6 (D4RL
halfcheetah-medium's shape). Target: a DT batch (64 segments of K = 20) in <= 1 ms median.

Run with ``python -m pytest tests/bench --benchmark-enable``; with benchmarks disabled (the
default addopts) each test just runs its function once as a smoke test.
"""

from __future__ import annotations

import numpy as np
import pytest

from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.samplers import PromptSampler, SegmentSampler, TransitionSampler
from pldt_bench.data.transforms import observation_stats

TARGET_S = 1e-3


@pytest.fixture(scope="module")
def mujoco_sized() -> EpisodeSet:
    rng = np.random.default_rng(0)
    n_ep, t = 1000, 1000
    n = n_ep * t
    return EpisodeSet(
        observations=rng.standard_normal((n, 17), dtype=np.float32),
        actions=rng.uniform(-1, 1, size=(n, 6)).astype(np.float32),
        rewards=rng.standard_normal(n, dtype=np.float32),
        offsets=np.arange(0, n + 1, t, dtype=np.int64),
        terminated=np.zeros(n_ep, bool),
        truncated=np.ones(n_ep, bool),
        final_observations=rng.standard_normal((n_ep, 17), dtype=np.float32),
    )


def _median_ok(benchmark) -> None:  # type: ignore[no-untyped-def]
    if not benchmark.disabled:
        assert benchmark.stats.stats.median <= TARGET_S


def test_segment_batch_speed(benchmark, mujoco_sized: EpisodeSet) -> None:  # type: ignore[no-untyped-def]
    mean, std = observation_stats(mujoco_sized)
    sampler = SegmentSampler(
        mujoco_sized, 20, 1000.0, np.random.default_rng(1), obs_mean=mean, obs_std=std
    )
    batch = benchmark(sampler.sample, 64)
    assert batch.observations.shape == (64, 20, 17) and batch.actions.shape == (64, 20, 6)
    _median_ok(benchmark)


def test_prompt_batch_speed(benchmark, mujoco_sized: EpisodeSet) -> None:  # type: ignore[no-untyped-def]
    sampler = PromptSampler(mujoco_sized, 1000.0, np.random.default_rng(1), selection="random")
    batch = benchmark(sampler.sample, 64)
    assert batch.observations.shape == (64, 5, 17)
    _median_ok(benchmark)


def test_transition_batch_speed(benchmark, mujoco_sized: EpisodeSet) -> None:  # type: ignore[no-untyped-def]
    sampler = TransitionSampler(mujoco_sized, np.random.default_rng(1))
    batch = benchmark(sampler.sample, 256)  # CORL's BC/CQL batch size
    assert batch.observations.shape == (256, 17)
    _median_ok(benchmark)

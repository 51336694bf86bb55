"""Collection speed: a SAC-sized behaviour policy must not slow the vector env down much.

Target: ``collect`` with a 256-256 squashed-Gaussian actor (SAC's, sampled like D4RL's data)
reaches at least half the raw step rate of the same SyncVectorEnv stepped with random actions
(Hopper-v5, 8 envs). Both rates include building and resetting the envs, are measured
interleaved (best of a few rounds, so other load on the machine hits both alike) and are printed.

Run with ``python -m pytest tests/bench --benchmark-enable -s`` to see the figures and the
benchmark table; with benchmarks disabled (the default addopts) the test still measures the two
rates and warns when the ratio misses (tests/bench/speed.py).
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from speed import check_target

from pldt_bench.data.collect import collect
from pldt_bench.data.policy import BehaviourPolicy, PolicySpec

N_ENVS = 8
N_STEPS = 4000
TARGET_RATIO = 0.5


def hopper_fns() -> list:
    return [lambda: gym.make("Hopper-v5") for _ in range(N_ENVS)]


def raw_rate() -> float:
    """Steps/s of the bare vector env with uniform random actions (no bookkeeping)."""
    t0 = time.perf_counter()
    vec = gym.vector.SyncVectorEnv(hopper_fns(), autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    vec.reset(seed=0)
    rng = np.random.default_rng(0)
    shape = vec.action_space.shape
    for _ in range(N_STEPS // N_ENVS):
        vec.step(rng.uniform(-1.0, 1.0, size=shape).astype(np.float32))
    vec.close()
    return N_STEPS / (time.perf_counter() - t0)


@pytest.fixture(scope="module")
def actor() -> BehaviourPolicy:
    spec = PolicySpec("squashed_gaussian", (11,), 3, hidden=(256, 256),
                      action_low=(-1.0,) * 3, action_high=(1.0,) * 3)  # fmt: skip
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return BehaviourPolicy(spec)


@pytest.mark.slow
def test_collect_keeps_half_the_raw_step_rate(benchmark, actor: BehaviourPolicy) -> None:  # type: ignore[no-untyped-def]
    def act(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return actor.act(obs, rng, deterministic=False)

    def run() -> object:
        return collect(hopper_fns(), act, N_STEPS, seed=0)

    raw, policy = [], []
    for _ in range(3):
        raw.append(raw_rate())
        t0 = time.perf_counter()
        ds = run()
        policy.append(N_STEPS / (time.perf_counter() - t0))
    assert ds.n_steps == N_STEPS  # type: ignore[attr-defined]
    ratio = max(policy) / max(raw)
    benchmark.extra_info.update(raw_steps_per_s=max(raw), collect_steps_per_s=max(policy),
                                ratio=ratio)  # fmt: skip
    print(f"\nHopper-v5 x{N_ENVS}: raw {max(raw):.0f} steps/s, collect with a 256-256 SAC actor "
          f"{max(policy):.0f} steps/s, ratio {ratio:.2f}")  # fmt: skip
    benchmark.pedantic(run, rounds=1, iterations=1)
    check_target(benchmark, ratio >= TARGET_RATIO,
                 f"collect/raw step rate {ratio:.2f} < {TARGET_RATIO} ({max(policy):.0f} vs {max(raw):.0f} steps/s)")  # fmt: skip

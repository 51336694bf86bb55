"""Shared test fixtures."""

from __future__ import annotations

import os
from typing import Literal

import gymnasium as gym
import numpy as np
import pytest
import torch

from pldt_bench.data.episodes import EpisodeSet

os.environ.setdefault("MPLBACKEND", "Agg")

# One torch thread for the whole suite: on this project's 2-core machines the default thread
# pool oversubscribes (the trainer tests took 73 s with it, 16 s without).
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _one_thread() -> object:
    """Every test starts on one torch thread, whatever an earlier one set (the runner's
    in-process runs call torch.set_num_threads), and leaves the count as it found it."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(autouse=True)
def _isolated_home(
    tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No test touches the user's real cache: PLDT_BENCH_HOME points at a fresh temp dir."""
    if "PLDT_BENCH_HOME_KEEP" not in os.environ:
        monkeypatch.setenv("PLDT_BENCH_HOME", str(tmp_path_factory.mktemp("pldt-home")))


# ---------------------------------------------------------------------------- tiny datasets
def hopper_episodes(
    n: int = 4, steps: int = 30, seed: int = 0, actions: Literal["random", "gait"] = "random"
) -> EpisodeSet:
    """A few real Hopper-v5 episodes of at most ``steps`` steps (terminated when the hopper
    falls): uniform random actions, or a scripted sinusoidal gait that walks a little. Seconds
    to make; the stand-in for a task's dataset wherever a test trains or evaluates
    (``from conftest import hopper_episodes``)."""
    env, rng, eps = gym.make("Hopper-v5"), np.random.default_rng(seed), []
    for i in range(n):
        obs, _ = env.reset(seed=seed + i)
        o, a, r, terminated = [obs], [], [], False
        for t in range(steps):
            if actions == "random":
                act = rng.uniform(-1, 1, 3).astype(np.float32)
            else:
                act = (0.5 * np.sin(0.3 * t + np.arange(3))).astype(np.float32)
            obs, rew, terminated, _, _ = env.step(act)
            o.append(obs), a.append(act), r.append(rew)
            if terminated:
                break
        eps.append(dict(observations=np.array(o, np.float32), actions=np.array(a), rewards=np.array(r),
                        terminated=terminated, truncated=not terminated))  # fmt: skip
    env.close()
    return EpisodeSet.from_episodes(eps)


# ---------------------------------------------------------------------------- fuzzing (issue 14)
def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--fuzz-long",
        action="store_true",
        help="run the long fuzz profile (1,000 mutated inputs per parser/loader, 11,000 in "
        "all; minutes) instead of CI's bounded one",
    )


@pytest.fixture(scope="session")
def fuzz_cases(request: pytest.FixtureRequest) -> int:
    """Mutated inputs per parser/loader: CI's bounded profile, or --fuzz-long's."""
    env = os.environ.get("PLDT_FUZZ_CASES")
    if env:
        return int(env)
    return 1000 if request.config.getoption("--fuzz-long") else 40

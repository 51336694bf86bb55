"""Evaluator speed: env steps/s of 10 Hopper episodes at once, against raw stepping of the same
10 envs with random actions (no policy at all).

Two policies:

- a free policy (random actions, batched): measures what the evaluator itself costs. Target:
  >= 0.5x the raw rate, best of 3 interleaved rounds each — asserted with ``--benchmark-enable``,
  a warning otherwise (tests/bench/speed.py).
- DT at K 20, 128-d, 3 layers (the DT code's MuJoCo model): target >= 0.5x the raw rate. On a
  CPU the transformer's forward pass costs far more than 10 Hopper steps: 0.53 GFLOP of matmuls
  per batched step once the window is full (torch's FlopCounterMode), 8.5 ms of one core's time
  (63 GFLOP/s) against 0.9 ms for the 10 env steps, so 0.5x would need about 600 GFLOP/s in
  fp32 — over 3x this machine's best single-core GEMM rate (about 160 GFLOP/s). The target is
  asserted only on a GPU; the figures are recorded either way (``benchmark.extra_info``) and
  printed with ``-s``. ``benchmarks/sequence_speed.py`` prints the same ratios side by side.

Run with ``python -m pytest tests/bench/test_bench_evaluator.py --benchmark-enable -s``.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from speed import check_target

from pldt_bench.algos.registry import make_agent
from pldt_bench.catalog import get_task
from pldt_bench.environments import make_task_env
from pldt_bench.evaluation import evaluate

N_ENVS, MAX_STEPS, TARGET = 10, 60, 0.5
TASK = get_task("hopper-medium")


class RandomPolicy:
    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, n_envs: int, target_return: float) -> None:
        self.n = n_envs

    def act(self, obs: np.ndarray, last_reward: np.ndarray | None) -> np.ndarray:
        return self.rng.uniform(-1, 1, (self.n, 3)).astype(np.float32)


def raw_rate(n_steps: int = 3000) -> float:
    """Steps/s of the same 10 envs stepped round-robin with random actions (resets included)."""
    envs = [make_task_env(TASK, max_episode_steps=MAX_STEPS) for _ in range(N_ENVS)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    rng = np.random.default_rng(0)
    start, done = time.perf_counter(), 0
    while done < n_steps:
        for env in envs:
            _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 3).astype(np.float32))
            if terminated or truncated:
                env.reset()
            done += 1
    rate = done / (time.perf_counter() - start)
    for env in envs:
        env.close()
    return rate


def test_evaluator_overhead(benchmark) -> None:  # type: ignore[no-untyped-def]
    # Interleaved rounds, best of each: load on a shared machine hits both rates alike (one
    # round of each read 0.4999 beside two training runs, 0.69 on quiet cores).
    def once() -> float:
        run = evaluate(RandomPolicy(), TASK, N_ENVS, seed=0, max_episode_steps=MAX_STEPS)
        return run.steps_per_second

    raws, evals = [], []
    for _ in range(3):
        raws.append(raw_rate())
        evals.append(once())
    benchmark(once)
    raw, rate = max(raws), max(evals)
    ratio = rate / raw
    benchmark.extra_info.update(raw_steps_per_s=raw, eval_steps_per_s=rate, ratio=ratio)
    print(f"\nfree policy: raw {raw:.0f} steps/s, evaluator {rate:.0f} steps/s, ratio {ratio:.2f}")
    check_target(benchmark, ratio >= TARGET, f"evaluator/raw step rate {ratio:.2f} < {TARGET}")


@pytest.mark.slow
def test_evaluator_with_dt(benchmark) -> None:  # type: ignore[no-untyped-def]
    device = "cuda" if torch.cuda.is_available() else "cpu"
    agent = make_agent("dt", TASK, None, 0, device=device)  # the DT code's MuJoCo settings
    assert (agent.config.context, agent.config.n_embd, agent.config.n_layer) == (20, 128, 3)
    raw = raw_rate()
    result = benchmark(lambda: evaluate(agent, TASK, N_ENVS, seed=0, max_episode_steps=MAX_STEPS))
    ratio = result.steps_per_second / raw
    benchmark.extra_info.update(
        device=device, raw_steps_per_s=raw, eval_steps_per_s=result.steps_per_second, ratio=ratio
    )
    print(
        f"\nDT on {device}: raw {raw:.0f} steps/s, evaluator {result.steps_per_second:.0f} steps/s, ratio {ratio:.2f}"
    )
    if device == "cuda":
        check_target(
            benchmark, ratio >= TARGET, f"DT evaluator/raw step rate {ratio:.2f} < {TARGET}"
        )

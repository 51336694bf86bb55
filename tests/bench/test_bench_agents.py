"""Update-step speed of the sequence agents at the issue's configuration: K = 20, 128-d,
batch 64, 1 head, one torch thread, HalfCheetah-sized data (obs 17, act 6).

Targets (issue 17, replacing issue 5's), recorded in ``benchmark.extra_info``, never asserted
(timings on a shared machine are not pass/fail material):

- PLDT's extra time over DT no larger than its extra FLOPs: the PLDT/DT time ratio within 10 %
  of the FLOP ratio (matmul FLOPs, ``pldt_bench.bench.count_flops``), by default and exactly.
  ``time/flop`` in extra_info is that quotient (target <= 1.1). ``share_prompt_prefix = true``
  computes fewer FLOPs (each distinct prompt through the transformer once; rows that share a
  prompt share its dropout masks, so it is not exact under dropout and stays off by default).
- DT vs d3rlpy 2.8.1: ``benchmarks/compare_dt_speed.py``; CQL: ``benchmarks/compare_cql_speed.py``.
- Every agent against this machine's GEMM peak: ``pldt-bench bench``.

Run with ``python -m pytest tests/bench/test_bench_agents.py --benchmark-enable -s``; with
benchmarks disabled (the default addopts) each test runs once as a smoke test.
``benchmarks/sequence_speed.py`` prints the same figures side by side, with more rounds.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from pldt_bench.algos.base import TaskInfo
from pldt_bench.algos.dt import DT, DTConfig
from pldt_bench.algos.pldt import PLDT, PLDTConfig
from pldt_bench.bench import count_flops
from pldt_bench.data.episodes import EpisodeSet

TASK = TaskInfo("bench", (17,), 6, False, 1000, 1000.0, (12000.0,))
AGENTS = {
    "dt-1": lambda: DT(TASK, DTConfig(n_layer=1), 0),
    "dt-3": lambda: DT(TASK, DTConfig(n_layer=3), 0),
    "pldt": lambda: PLDT(TASK, PLDTConfig(), 0),
    "pldt-shared-prompt": lambda: PLDT(TASK, PLDTConfig(share_prompt_prefix=True), 0),
}


def episodes() -> EpisodeSet:
    """100 random episodes of 1000 steps, obs 17, act 6 (HalfCheetah-sized)."""
    rng = np.random.default_rng(0)
    eps = [dict(observations=rng.normal(size=(1001, 17)).astype(np.float32),
                actions=rng.uniform(-1, 1, (1000, 6)).astype(np.float32),
                rewards=rng.normal(size=1000).astype(np.float32), terminated=False, truncated=True)
           for _ in range(100)]  # fmt: skip
    return EpisodeSet.from_episodes(eps)


def time_updates(agent, sampler, steps: int) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """Median (wall ms, this thread's CPU ms) of ``steps`` updates (sampling excluded)."""
    agent.update(sampler.sample(64), 0)  # warm-up
    wall, cpu = [], []
    for i in range(steps):
        batch = sampler.sample(64)
        w, c = time.perf_counter(), time.thread_time()
        agent.update(batch, i)
        cpu.append(time.thread_time() - c)
        wall.append(time.perf_counter() - w)
    return 1000 * float(np.median(wall)), 1000 * float(np.median(cpu))


@pytest.fixture(scope="module")
def data() -> EpisodeSet:
    return episodes()


@pytest.mark.parametrize("name", list(AGENTS))
def test_update_step(benchmark, data: EpisodeSet, name: str) -> None:  # type: ignore[no-untyped-def]
    agent = AGENTS[name]()
    sampler = agent.make_sampler(data, np.random.default_rng(0))
    batch = sampler.sample(64)
    metrics = benchmark(agent.update, batch, 0)
    assert np.isfinite(metrics["loss"])


def test_pldt_over_dt_ratio(benchmark, data: EpisodeSet) -> None:  # type: ignore[no-untyped-def]
    names = ("dt-3", "pldt", "pldt-shared-prompt")
    agents = {k: AGENTS[k]() for k in names}
    samplers = {k: a.make_sampler(data, np.random.default_rng(0)) for k, a in agents.items()}
    rounds, steps = (1, 1) if benchmark.disabled else (5, 8)
    wall: dict[str, list[float]] = {k: [] for k in names}
    cpu: dict[str, list[float]] = {k: [] for k in names}

    def alternate() -> None:
        for _ in range(rounds):
            for k in names:
                w, c = time_updates(agents[k], samplers[k], steps)
                wall[k].append(w)
                cpu[k].append(c)

    benchmark.pedantic(alternate, rounds=1, iterations=1)
    batches = {k: samplers[k].sample(64) for k in names}
    flops = {k: count_flops(lambda k=k: agents[k].update(batches[k], 0)) for k in names}
    info = {}
    for k in names[1:]:
        info[f"{k}/dt-3 wall"] = float(np.median(np.array(wall[k]) / np.array(wall["dt-3"])))
        info[f"{k}/dt-3 cpu"] = float(np.median(np.array(cpu[k]) / np.array(cpu["dt-3"])))
        info[f"{k}/dt-3 flops"] = flops[k] / flops["dt-3"]
        info[f"{k} time/flop"] = info[f"{k}/dt-3 cpu"] / info[f"{k}/dt-3 flops"]
    info.update({f"{k} ms cpu": float(np.median(v)) for k, v in cpu.items()})
    benchmark.extra_info.update(info)
    print("\n" + ", ".join(f"{k} {v:.2f}" for k, v in info.items()))

"""Update-step and evaluation speed of the sequence agents (issue 5, "Speed"), ratios measured
side by side in one process.

    python benchmarks/sequence_speed.py [--rounds 5] [--steps 10] [--skip-eval]

Configuration as the issue's: K = 20, 128-d, batch 64, 1 head, one torch thread,
HalfCheetah-sized data (obs 17, act 6, 100 episodes of 1000 steps). It prints

- ms per update step (sampling excluded) of DT with 1 and 3 layers and PLDT (3 layers, K′ = 5,
  InnerLSTM on prompt and main states) — wall time and this thread's CPU time — and the
  PLDT / DT-3 ratio (target ≤ 1.3);
- evaluation of 10 Hopper episodes (60 steps each) at once: env steps/s of ``evaluate`` over raw
  stepping of the same 10 envs with random actions (target ≥ 0.5), with a free (random) policy
  and with DT-3, with and without leaving out the window's padding columns.

The agents are measured in alternating rounds and the per-round ratios' medians reported,
because this machine's speed drifts with its load: read the ratios. CPU time (``thread_time``)
is the steadier figure on a shared machine; wall time is what the targets name.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from pldt_bench.algos.base import TaskInfo
from pldt_bench.algos.dt import DT, DTConfig
from pldt_bench.algos.pldt import PLDT, PLDTConfig
from pldt_bench.data.episodes import EpisodeSet


def episodes() -> EpisodeSet:
    rng = np.random.default_rng(0)
    eps = [dict(observations=rng.normal(size=(1001, 17)).astype(np.float32),
                actions=rng.uniform(-1, 1, (1000, 6)).astype(np.float32),
                rewards=rng.normal(size=1000).astype(np.float32), terminated=False, truncated=True)
           for _ in range(100)]  # fmt: skip
    return EpisodeSet.from_episodes(eps)


TASK = TaskInfo("bench", (17,), 6, False, 1000, 1000.0, (12000.0,))


def agents() -> dict[str, object]:
    return {
        "dt-1": DT(TASK, DTConfig(n_layer=1), 0),
        "dt-3": DT(TASK, DTConfig(n_layer=3), 0),
        "pldt": PLDT(TASK, PLDTConfig(), 0),
    }


def time_updates(agent, sampler, steps: int) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """Median (wall ms, CPU ms) of ``steps`` updates after 2 warm-up updates."""
    for i in range(2):
        agent.update(sampler.sample(64), i)
    wall, cpu = [], []
    for i in range(steps):
        batch = sampler.sample(64)
        w, c = time.perf_counter(), time.thread_time()
        agent.update(batch, i)
        cpu.append(time.thread_time() - c)
        wall.append(time.perf_counter() - w)
    return 1000 * float(np.median(wall)), 1000 * float(np.median(cpu))


def updates(rounds: int, steps: int) -> None:
    ep = episodes()
    ags = agents()
    samplers = {k: a.make_sampler(ep, np.random.default_rng(0)) for k, a in ags.items()}  # type: ignore[attr-defined]
    wall: dict[str, list[float]] = {k: [] for k in ags}
    cpu: dict[str, list[float]] = {k: [] for k in ags}
    for _ in range(rounds):
        for k, a in ags.items():
            w, c = time_updates(a, samplers[k], steps)
            wall[k].append(w)
            cpu[k].append(c)
    for k in ags:
        print(f"{k:5s} update: {np.median(wall[k]):6.1f} ms wall, {np.median(cpu[k]):6.1f} ms CPU")
    rw = np.median(np.array(wall["pldt"]) / np.array(wall["dt-3"]))
    rc = np.median(np.array(cpu["pldt"]) / np.array(cpu["dt-3"]))
    print(f"PLDT / DT-3: {rw:.2f} wall, {rc:.2f} CPU (target <= 1.3)", flush=True)


def evaluation(rounds: int) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "bench"))
    from test_bench_evaluator import MAX_STEPS, N_ENVS, RandomPolicy, raw_rate
    from test_bench_evaluator import TASK as HOPPER

    from pldt_bench.algos.cards import make_agent
    from pldt_bench.evaluation import evaluate

    dt = make_agent("dt", HOPPER, None, 0)

    def dt_policy(trim: bool):  # type: ignore[no-untyped-def]
        pol = dt.policy()
        pol.trim_padding = trim
        return pol

    cases = {
        "free policy": lambda: RandomPolicy(),
        "DT-3": lambda: dt_policy(True),
        "DT-3, full window": lambda: dt_policy(False),
    }
    ratios: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(rounds):
        for k, make in cases.items():
            raw = raw_rate(600)
            res = evaluate(make(), HOPPER, N_ENVS, seed=0, max_episode_steps=MAX_STEPS)
            ratios[k].append(res.steps_per_second / raw)
    for k, v in ratios.items():
        print(f"evaluation, {k}: {np.median(v):.3f} x raw stepping (target >= 0.5)", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds")
    ap.add_argument("--steps", type=int, default=10, help="timed updates per round")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--skip-eval", action="store_true", help="update steps only")
    ap.add_argument("--skip-updates", action="store_true", help="evaluation only")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if not args.skip_updates:
        updates(args.rounds, args.steps)
    if not args.skip_eval:
        evaluation(args.rounds)


if __name__ == "__main__":
    main()

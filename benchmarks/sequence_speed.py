"""Update-step and evaluation speed of the sequence agents (issue 5, "Speed"), ratios measured
side by side in one process.

    python benchmarks/sequence_speed.py [--rounds 5] [--steps 10] [--skip-eval]

Configuration as the issue's: K = 20, 128-d, batch 64, 1 head, one torch thread,
HalfCheetah-sized data (obs 17, act 6, 100 episodes of 1000 steps). It prints

- ms per update step (sampling excluded) of DT with 1 and 3 layers and PLDT (3 layers, K′ = 5,
  InnerLSTM on prompt and main states; row by row, and with ``share_prompt_prefix``) — wall
  time and this thread's CPU time — and the PLDT / DT-3 ratios (target ≤ 1.3);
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
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "bench"))
from test_bench_agents import AGENTS, episodes, time_updates


def updates(rounds: int, steps: int) -> None:
    ep = episodes()
    ags = {k: make() for k, make in AGENTS.items()}
    samplers = {k: a.make_sampler(ep, np.random.default_rng(0)) for k, a in ags.items()}
    wall: dict[str, list[float]] = {k: [] for k in ags}
    cpu: dict[str, list[float]] = {k: [] for k in ags}
    for _ in range(rounds):
        for k, a in ags.items():
            w, c = time_updates(a, samplers[k], steps)
            wall[k].append(w)
            cpu[k].append(c)
    for k in ags:
        print(f"{k:18s} update: {np.median(wall[k]):6.1f} ms wall, {np.median(cpu[k]):6.1f} ms CPU")
    for k in ("pldt", "pldt-shared-prompt"):
        rw = np.median(np.array(wall[k]) / np.array(wall["dt-3"]))
        rc = np.median(np.array(cpu[k]) / np.array(cpu["dt-3"]))
        print(f"{k} / dt-3: {rw:.2f} wall, {rc:.2f} CPU (target <= 1.3)", flush=True)


def evaluation(rounds: int) -> None:
    from test_bench_evaluator import MAX_STEPS, N_ENVS, RandomPolicy, raw_rate
    from test_bench_evaluator import TASK as HOPPER

    from pldt_bench.algos.registry import make_agent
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

"""CQL update step, ours vs d3rlpy 2.8.1's, side by side on this machine (issue 17).

    python benchmarks/compare_cql_speed.py --d3rlpy-python /tmp/d3rlpy-venv/bin/python

d3rlpy pins gymnasium==1.0.0, so it runs from its own venv (``python -m venv
--system-site-packages V && V/bin/pip install d3rlpy==2.8.1 -c constraints/cpu.txt``); without
it only our figures are printed. Configurations: d3rlpy's reproduction settings (actor and 2
critics 3 × 256, batch 256, 10 sampled actions; ``benchmarks/d3rlpy_cql_worker.py``) and the
leaderboard's (2 × 256, batch 128). HalfCheetah-sized data (obs 17, act 6); a "step" = sample a
batch + one update. The two libraries are measured alternately, several rounds, and the
per-round ratios' median printed, because this machine's speed drifts with its load: read the
ratio. CPU time (``thread_time``, one torch thread) is the steadier figure on a loaded machine.
GFLOP: matmul FLOPs of one update (torch's FlopCounterMode), for each library.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

CONFIGS = {
    "d3rlpy (3x256, batch 256)": (3, 256, 256),
    "leaderboard (2x256, batch 128)": (2, 256, 128),
}


def ours(layers: int, hidden: int, batch: int, steps: int) -> tuple[float, float, float]:
    """Median (wall ms, CPU ms) of ``steps`` steps (sample a batch + one update), and GFLOP."""
    from torch.utils.flop_counter import FlopCounterMode

    from pldt_bench.algos.base import TaskInfo
    from pldt_bench.algos.cql import CQL, CQLConfig
    from pldt_bench.data.episodes import EpisodeSet

    rng = np.random.default_rng(0)
    eps = [dict(observations=rng.normal(size=(1001, 17)).astype(np.float32),
                actions=rng.uniform(-1, 1, (1000, 6)).astype(np.float32),
                rewards=rng.normal(size=1000).astype(np.float32), terminated=False, truncated=True)
           for _ in range(100)]  # fmt: skip
    ep = EpisodeSet.from_episodes(eps)
    task = TaskInfo("bench", (17,), 6, False, 1000, 1.0, (1.0,))
    cfg = CQLConfig(batch_size=batch, hidden_dim=hidden, n_hidden_layers=layers)
    agent = CQL(task, cfg, 0)
    sampler = agent.make_sampler(ep, np.random.default_rng(0))
    for i in range(3):
        agent.update(sampler.sample(batch), i)
    counter = FlopCounterMode(display=False)
    with counter:
        agent.update(sampler.sample(batch), 3)
    times, cpu = [], []
    for i in range(steps):
        t0, c0 = time.perf_counter(), time.thread_time()
        agent.update(sampler.sample(batch), i)
        cpu.append(time.thread_time() - c0)
        times.append(time.perf_counter() - t0)
    return (
        1000 * float(np.median(times)),
        1000 * float(np.median(cpu)),
        counter.get_total_flops() / 1e9,
    )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--d3rlpy-python", help="python of a venv with d3rlpy==2.8.1")
    ap.add_argument("--steps", type=int, default=5, help="timed steps per round")
    ap.add_argument("--rounds", type=int, default=4, help="alternating rounds")
    ap.add_argument("--threads", type=int, default=1, help="torch threads for both")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    worker = Path(__file__).with_name("d3rlpy_cql_worker.py")
    for name, (layers, hidden, batch) in CONFIGS.items():
        mine, mine_cpu, theirs, theirs_cpu = [], [], [], []
        gflop = their_gflop = float("nan")
        for _ in range(args.rounds):
            wall, cpu, gflop = ours(layers, hidden, batch, args.steps)
            mine.append(wall)
            mine_cpu.append(cpu)
            if args.d3rlpy_python:
                out = subprocess.run(
                    [args.d3rlpy_python, str(worker), "--layers", str(layers), "--hidden",
                     str(hidden), "--batch", str(batch), "--steps", str(args.steps),
                     "--threads", str(args.threads)],
                    capture_output=True, text=True, check=True,
                )  # fmt: skip
                res = json.loads(out.stdout.strip().splitlines()[-1])
                theirs.append(res["ms_per_step"])
                theirs_cpu.append(res["cpu_ms_per_step"])
                their_gflop = res["gflop"]
        line = (
            f"{name}: ours {np.median(mine):.1f} ms/step wall, {np.median(mine_cpu):.1f} ms CPU, "
            f"{gflop:.2f} GFLOP"
        )
        if theirs:
            # per-round ratios (the two ran back to back), then their median
            rw = np.median(np.array(theirs) / np.array(mine))
            rc = np.median(np.array(theirs_cpu) / np.array(mine_cpu))
            line += (
                f"; d3rlpy {np.median(theirs):.1f} ms wall, {np.median(theirs_cpu):.1f} ms CPU, "
                f"{their_gflop:.2f} GFLOP; ours faster by {rw:.2f}x wall, {rc:.2f}x CPU"
            )
        print(line, flush=True)


if __name__ == "__main__":
    sys.exit(main())

"""DT update step, ours vs d3rlpy 2.8.1's, side by side on this machine (issue: agents, speed).

    python benchmarks/compare_dt_speed.py --d3rlpy-python /path/to/venv/bin/python

d3rlpy pins gymnasium==1.0.0, so it runs from its own venv (``python -m venv --system-site-packages
V && V/bin/pip install d3rlpy==2.8.1 -c constraints/cpu.txt``); without it only our figures are
printed. Configuration as the DT paper's MuJoCo runs: K = 20, 128-d, batch 64, 1 head, dropout
0.1, HalfCheetah-sized data (obs 17, act 6). A "step" = sample a batch + one update. The two
libraries are measured alternately, several rounds, and the medians compared, because this
machine's speed drifts by ±30 % with its load: read the ratio, not the absolute numbers. CPU time
(``thread_time``, one torch thread) is printed beside wall time: on a loaded machine it is the
steadier of the two.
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


def ours(layers: int, steps: int, precision: str) -> tuple[float, float]:
    """Median (wall ms, CPU ms) of ``steps`` steps (sample a batch + one update)."""
    from pldt_bench.algos.base import TaskInfo
    from pldt_bench.algos.dt import DT, DTConfig
    from pldt_bench.data.episodes import EpisodeSet

    rng = np.random.default_rng(0)
    eps = [dict(observations=rng.normal(size=(1001, 17)).astype(np.float32),
                actions=rng.uniform(-1, 1, (1000, 6)).astype(np.float32),
                rewards=rng.normal(size=1000).astype(np.float32), terminated=False, truncated=True)
           for _ in range(100)]  # fmt: skip
    ep = EpisodeSet.from_episodes(eps)
    task = TaskInfo("bench", (17,), 6, False, 1000, 1000.0, (12000.0,))
    agent = DT(task, DTConfig(n_layer=layers, precision=precision), 0)
    sampler = agent.make_sampler(ep, np.random.default_rng(0))
    for i in range(5):
        agent.update(sampler.sample(64), i)
    times, cpu = [], []
    for i in range(steps):
        t0, c0 = time.perf_counter(), time.thread_time()
        agent.update(sampler.sample(64), i)
        cpu.append(time.thread_time() - c0)
        times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times)), 1000 * float(np.median(cpu))


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--d3rlpy-python", help="python of a venv with d3rlpy==2.8.1")
    ap.add_argument("--steps", type=int, default=20, help="timed steps per round")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds")
    ap.add_argument("--threads", type=int, default=1, help="torch threads for both")
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"], help="ours only")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    worker = Path(__file__).with_name("d3rlpy_dt_worker.py")
    for layers in (1, 3):
        mine, mine_cpu, theirs, theirs_cpu = [], [], [], []
        for _ in range(args.rounds):
            wall, cpu = ours(layers, args.steps, args.precision)
            mine.append(wall)
            mine_cpu.append(cpu)
            if args.d3rlpy_python:
                out = subprocess.run(
                    [args.d3rlpy_python, str(worker), "--layers", str(layers), "--steps",
                     str(args.steps), "--threads", str(args.threads)],
                    capture_output=True, text=True, check=True,
                )  # fmt: skip
                res = json.loads(out.stdout.strip().splitlines()[-1])
                theirs.append(res["ms_per_step"])
                theirs_cpu.append(res["cpu_ms_per_step"])
        line = (
            f"{layers} layer(s): ours {np.median(mine):.1f} ms/step wall, "
            f"{np.median(mine_cpu):.1f} ms CPU ({args.precision})"
        )
        if theirs:
            # per-round ratios (the two ran back to back), then their median
            rw = np.median(np.array(theirs) / np.array(mine))
            rc = np.median(np.array(theirs_cpu) / np.array(mine_cpu))
            line += (
                f"; d3rlpy {np.median(theirs):.1f} ms wall, {np.median(theirs_cpu):.1f} ms CPU; "
                f"speed-up {rw:.2f}x wall, {rc:.2f}x CPU"
            )
        print(line, flush=True)


if __name__ == "__main__":
    sys.exit(main())

"""DT update step, ours vs d3rlpy 2.8.1's, side by side on this machine (issue: agents, speed).

    python benchmarks/compare_dt_speed.py --d3rlpy-python /path/to/venv/bin/python

d3rlpy pins gymnasium==1.0.0, so it runs from its own venv (``python -m venv --system-site-packages
V && V/bin/pip install d3rlpy==2.8.1 -c constraints/cpu.txt``); without it only our figures are
printed. Configuration as the DT paper's MuJoCo runs: K = 20, 128-d, batch 64, 1 head, dropout
0.1, HalfCheetah-sized data (obs 17, act 6). A "step" = sample a batch + one update. The two
libraries are measured alternately, several rounds, and the medians compared, because this
machine's speed drifts by ±30 % with its load: read the ratio, not the absolute numbers.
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


def ours(layers: int, steps: int, precision: str) -> float:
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
    times = []
    for i in range(steps):
        t0 = time.perf_counter()
        agent.update(sampler.sample(64), i)
        times.append(time.perf_counter() - t0)
    return 1000 * float(np.median(times))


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
        mine, theirs = [], []
        for _ in range(args.rounds):
            mine.append(ours(layers, args.steps, args.precision))
            if args.d3rlpy_python:
                out = subprocess.run(
                    [args.d3rlpy_python, str(worker), "--layers", str(layers), "--steps",
                     str(args.steps), "--threads", str(args.threads)],
                    capture_output=True, text=True, check=True,
                )  # fmt: skip
                theirs.append(json.loads(out.stdout.strip().splitlines()[-1])["ms_per_step"])
        line = f"{layers} layer(s): ours {np.median(mine):.1f} ms/step ({args.precision})"
        if theirs:
            line += f", d3rlpy {np.median(theirs):.1f} ms/step, speed-up {np.median(theirs) / np.median(mine):.2f}x"
        print(line, flush=True)


if __name__ == "__main__":
    sys.exit(main())

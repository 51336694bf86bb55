"""Where a sequence model's update time goes at the board's settings, and whether
``torch.compile`` buys any of it back (issue 17: the rest of the step is not GEMM).

    python benchmarks/compile_vs_eager.py dt --rounds 6
    python benchmarks/compile_vs_eager.py pldt --profile

The agent is the ``cpu-leaderboard`` suite's entry (its card and ``set``), on Hopper-shaped random
data. Without ``--profile``: an eager agent and one whose network is ``torch.compile``d
(inductor, default mode, static shapes) alternate, ``--rounds`` rounds of 5 updates each, on
one thread; printed: the medians of this thread's CPU time per update and their ratio, and the
compile's warm-up. With ``--profile``: torch's profiler over 20 eager updates, the ops by self
CPU time, so that the share of GEMM (mm, addmm, bmm), dropout's ``bernoulli_`` and the
element-wise ops can be read off. The compiled network computes the same function with other
kernels (fused element-wise ops, other reduction orders): its numbers differ from eager at
rounding level, so it is a measurement here, not an option of the trainer.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from pldt_bench import bench

SEQUENCE_AGENTS = ("dt", "gdt", "pldt")


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("agent", choices=SEQUENCE_AGENTS, help="a cpu-leaderboard agent")
    ap.add_argument("--rounds", type=int, default=6, help="alternating rounds of 5 updates")
    ap.add_argument("--profile", action="store_true", help="profile 20 eager updates instead")
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error("--rounds must be at least 1")
    torch.set_num_threads(1)
    build, batches = bench.suite_agent("cpu-leaderboard", args.agent)

    def make(compiled: bool):  # type: ignore[no-untyped-def]
        agent = build()
        if compiled:
            agent.net = torch.compile(agent.net, dynamic=False)
        return agent

    eager = make(False)
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        for i in range(5):
            eager.update(batches[i], i)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for i in range(20):
                eager.update(batches[5 + i], 5 + i)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20))
        return
    agents = {"eager": eager, "compiled": make(True)}
    start = time.perf_counter()
    for agent in agents.values():
        for i in range(3):
            agent.update(batches[i], i)
    print(f"warm-up (3 updates each, the compile included): {time.perf_counter() - start:.1f} s")
    ms: dict[str, list[float]] = {k: [] for k in agents}
    for r in range(args.rounds):
        for name, agent in agents.items():
            cpu = time.thread_time()
            for i in range(5):
                agent.update(batches[5 + (r * 5 + i) % 25], 10 + r * 5 + i)
            ms[name].append((time.thread_time() - cpu) / 5 * 1000)
    for name, v in ms.items():
        print(f"{args.agent} {name}: {np.median(v):.1f} ms/update (thread CPU, median of {len(v)})")
    ratio = np.median(ms["eager"]) / np.median(ms["compiled"])
    print(f"eager / compiled: {ratio:.2f} (above 1: compiled is faster)")


if __name__ == "__main__":
    main()

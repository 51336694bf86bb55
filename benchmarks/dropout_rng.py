"""What dropout's random numbers cost in a board update, and what a cheaper generator would save
(issue 17: the speed-up found but not landed, because it changes the random stream).

    python benchmarks/dropout_rng.py pldt --rounds 6

The agent is the ``cpu-leaderboard`` suite's entry (its card and ``set``) on Hopper-shaped random
data, one torch thread. Two dropouts alternate inside the same agent, ``--rounds`` rounds of 5
updates each: torch's ``F.dropout`` (a ``bernoulli_`` mask, what every run uses) and a stand-in
that draws the keep mask from numpy's PCG64 as float32 uniforms and applies it with one
multiply. Printed: the medians of this thread's CPU time per update and their ratio. The
stand-in computes the same function with other random numbers, so it would change every
stored run's numbers: it is a measurement here, not an option of the trainer.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F

from pldt_bench import bench

SEQUENCE_AGENTS = ("dt", "gdt", "pldt")


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("agent", choices=SEQUENCE_AGENTS, help="a cpu-leaderboard agent")
    ap.add_argument("--rounds", type=int, default=6, help="alternating rounds of 5 updates")
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error("--rounds must be at least 1")
    torch.set_num_threads(1)
    make, batches = bench.suite_agent("cpu-leaderboard", args.agent)
    agent = make()
    rng = np.random.Generator(np.random.PCG64(0))

    def numpy_mask(x: torch.Tensor, p: float = 0.5, training: bool = True,
                   inplace: bool = False) -> torch.Tensor:  # fmt: skip
        if not training or p == 0.0:
            return x
        u = torch.from_numpy(rng.random(x.shape, dtype=np.float32))
        return x * ((u >= p) * (1.0 / (1.0 - p)))

    kinds = {"F.dropout": F.dropout, "numpy PCG64 mask": numpy_mask}
    for i in range(3):
        agent.update(batches[i], i)
    ms: dict[str, list[float]] = {k: [] for k in kinds}
    try:
        for r in range(args.rounds):
            for name, fn in kinds.items():
                F.dropout = fn  # nn.Dropout and the attention both call F.dropout
                cpu = time.thread_time()
                for i in range(5):
                    agent.update(batches[5 + (r * 5 + i) % 25], 10 + r * 5 + i)
                ms[name].append((time.thread_time() - cpu) / 5 * 1000)
    finally:
        F.dropout = kinds["F.dropout"]
    for name, v in ms.items():
        print(f"{args.agent} {name}: {np.median(v):.1f} ms/update (thread CPU, median of {len(v)})")
    ratio = np.median(ms["F.dropout"]) / np.median(ms["numpy PCG64 mask"])
    print(f"F.dropout / numpy mask: {ratio:.3f} (above 1: the numpy mask is faster)")


if __name__ == "__main__":
    main()

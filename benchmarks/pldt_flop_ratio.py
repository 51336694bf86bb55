"""PLDT's update time over DT's against its FLOPs over DT's, side by side (issue 17 §2).

    python benchmarks/pldt_flop_ratio.py --layers 1 --batch 64 --rounds 8

The target: PLDT's extra time no larger than its extra FLOPs, i.e. time ratio / FLOP ratio
<= 1.1. Hopper-shaped random data (obs 11, act 3; ``--obs``/``--act`` change it), K 20,
128-d, the cards' other defaults. DT and PLDT alternate, ``--rounds`` rounds of 3 updates;
printed: medians of this thread's CPU time and of the per-round ratios. FLOPs: matmul FLOPs
of one update (``pldt_bench.bench.count_flops``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from pldt_bench.algos.base import TaskInfo
from pldt_bench.algos.dt import DT, DTConfig
from pldt_bench.algos.pldt import PLDT, PLDTConfig
from pldt_bench.bench import count_flops
from pldt_bench.data.episodes import EpisodeSet


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--obs", type=int, default=11)
    ap.add_argument("--act", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    eps = [dict(observations=rng.normal(size=(1001, args.obs)).astype(np.float32),
                actions=rng.uniform(-1, 1, (1000, args.act)).astype(np.float32),
                rewards=rng.normal(size=1000).astype(np.float32), terminated=False,
                truncated=True) for _ in range(20)]  # fmt: skip
    data = EpisodeSet.from_episodes(eps)
    task = TaskInfo("bench", (args.obs,), args.act, False, 1000, 1000.0, (3600.0,))
    L, B = args.layers, args.batch
    agents = {
        "dt": DT(task, DTConfig(n_layer=L, batch_size=B), 0),
        "pldt": PLDT(task, PLDTConfig(n_layer=L, batch_size=B), 0),
    }
    samplers = {k: a.make_sampler(data, np.random.default_rng(0)) for k, a in agents.items()}
    flops = {}
    for k, a in agents.items():
        a.update(samplers[k].sample(B), 0)
        batch = samplers[k].sample(B)
        flops[k] = count_flops(lambda a=a, batch=batch: a.update(batch, 1))
    cpu: dict[str, list[float]] = {k: [] for k in agents}
    for _ in range(args.rounds):
        for k, a in agents.items():
            times = []
            for i in range(3):
                batch = samplers[k].sample(B)
                start = time.thread_time()
                a.update(batch, i)
                times.append(time.thread_time() - start)
            cpu[k].append(1000 * float(np.median(times)))
    t_ratio = float(np.median(np.array(cpu["pldt"]) / np.array(cpu["dt"])))
    f_ratio = flops["pldt"] / flops["dt"]
    print(
        f"{L} layer(s), batch {B}: DT {np.median(cpu['dt']):.1f} ms CPU "
        f"({flops['dt'] / 1e9:.2f} GFLOP), PLDT {np.median(cpu['pldt']):.1f} ms "
        f"({flops['pldt'] / 1e9:.2f} GFLOP); time ratio {t_ratio:.3f}, FLOP ratio {f_ratio:.3f}, "
        f"time / FLOP ratio {t_ratio / f_ratio:.3f} (target <= 1.1)"
    )


if __name__ == "__main__":
    main()

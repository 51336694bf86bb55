"""Time d3rlpy 2.8.1's CQL update step (run inside a venv that has d3rlpy; see compare_cql_speed.py).

d3rlpy's reproduction settings (takuseno/d3rlpy ``reproductions/offline/cql.py``): actor and
critics VectorEncoderFactory([256, 256, 256]), batch 256, 10 sampled actions, 2 critics, actor
lr 1e-4, critic lr 3e-4, temperature lr 1e-4, alpha_learning_rate 0 (a fixed conservative
weight, as our cql_lagrange = false). ``--hidden``/``--layers``/``--batch`` change the sizes.
HalfCheetah-sized data (obs 17, act 6). Prints one JSON line: ms_per_step (wall, sampling
included), ms_update_only, cpu_ms_per_step (this thread's CPU time, steadier on a loaded
machine) and gflop (matmul FLOPs of one update, torch's FlopCounterMode).
"""

import argparse
import json
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    import d3rlpy

    rng = np.random.default_rng(0)
    n_ep, T, obs_dim, act_dim = 100, 1000, 17, 6
    obs = rng.normal(size=(n_ep * T, obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n_ep * T, act_dim)).astype(np.float32)
    rew = rng.normal(size=(n_ep * T, 1)).astype(np.float32)
    term = np.zeros(n_ep * T, dtype=np.float32)
    tout = np.zeros(n_ep * T, dtype=np.float32)
    tout[T - 1 :: T] = 1.0
    dataset = d3rlpy.dataset.MDPDataset(obs, act, rew, term, tout)
    encoder = d3rlpy.models.VectorEncoderFactory([args.hidden] * args.layers)
    cql = d3rlpy.algos.CQLConfig(
        actor_learning_rate=1e-4,
        critic_learning_rate=3e-4,
        temp_learning_rate=1e-4,
        actor_encoder_factory=encoder,
        critic_encoder_factory=encoder,
        batch_size=args.batch,
        n_action_samples=10,
        n_critics=2,
        alpha_learning_rate=0.0,
        conservative_weight=10.0,
    ).create(device="cpu:0")
    cql.create_impl((obs_dim,), act_dim)

    def batch():  # type: ignore[no-untyped-def]
        return dataset.sample_transition_batch(args.batch)

    for _ in range(3):
        cql.update(batch())
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        cql.update(batch())
    total, update, cpu = [], [], []
    for _ in range(args.steps):
        t0, c0 = time.perf_counter(), time.thread_time()
        b = batch()
        t1 = time.perf_counter()
        cql.update(b)
        t2 = time.perf_counter()
        cpu.append(time.thread_time() - c0)
        total.append(t2 - t0)
        update.append(t2 - t1)
    print(
        json.dumps(
            {
                "ms_per_step": 1000 * float(np.median(total)),
                "ms_update_only": 1000 * float(np.median(update)),
                "cpu_ms_per_step": 1000 * float(np.median(cpu)),
                "gflop": counter.get_total_flops() / 1e9,
                "d3rlpy": d3rlpy.__version__,
            }
        )
    )


if __name__ == "__main__":
    main()

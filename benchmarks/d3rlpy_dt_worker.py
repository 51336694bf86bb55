"""Time d3rlpy 2.8.1's DecisionTransformer update step (run inside a venv that has d3rlpy).

d3rlpy pins gymnasium==1.0.0, so it lives in its own virtual environment; compare_dt_speed.py
runs this file with that venv's python and prints both timings side by side. Prints one JSON
line: {"layers": L, "ms_per_step": ..., "ms_update_only": ..., "cpu_ms_per_step": ...}
(``cpu_ms_per_step``: this thread's CPU time, sampling included, steadier on a loaded machine).
"""

import argparse
import json
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--layers", type=int, default=3)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    import d3rlpy

    rng = np.random.default_rng(0)
    n_ep, T, obs_dim, act_dim = 100, 1000, 17, 6  # HalfCheetah-sized, 100k transitions
    obs = rng.normal(size=(n_ep * T, obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n_ep * T, act_dim)).astype(np.float32)
    rew = rng.normal(size=(n_ep * T, 1)).astype(np.float32)
    term = np.zeros(n_ep * T, dtype=np.float32)
    tout = np.zeros(n_ep * T, dtype=np.float32)
    tout[T - 1 :: T] = 1.0
    dataset = d3rlpy.dataset.MDPDataset(obs, act, rew, term, tout)
    # The DT paper's MuJoCo configuration: K 20, batch 64, 128-d, 1 head, dropout 0.1.
    dt = d3rlpy.algos.DecisionTransformerConfig(
        batch_size=64,
        context_size=20,
        num_heads=1,
        num_layers=args.layers,
        max_timestep=1000,
        encoder_factory=d3rlpy.models.VectorEncoderFactory(
            hidden_units=[128], exclude_last_activation=True
        ),
    ).create(device="cpu:0")
    dt.create_impl((obs_dim,), act_dim)

    def batch():
        return dataset.sample_trajectory_batch(64, length=20)

    for _ in range(5):
        dt.update(batch())
    total, update, cpu = [], [], []
    for _ in range(args.steps):
        t0, c0 = time.perf_counter(), time.thread_time()
        b = batch()
        t1 = time.perf_counter()
        dt.update(b)
        t2 = time.perf_counter()
        cpu.append(time.thread_time() - c0)
        total.append(t2 - t0)
        update.append(t2 - t1)
    print(
        json.dumps(
            {
                "layers": args.layers,
                "ms_per_step": 1000 * float(np.median(total)),
                "ms_update_only": 1000 * float(np.median(update)),
                "cpu_ms_per_step": 1000 * float(np.median(cpu)),
                "d3rlpy": d3rlpy.__version__,
                "params": int(sum(p.numel() for p in dt.impl.modules.transformer.parameters())),
            }
        )
    )


if __name__ == "__main__":
    main()

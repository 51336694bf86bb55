"""bf16 before it may be recommended (issue 17 §3): on a CPU that computes bf16 natively (Intel
AMX, AVX-512 BF16), a short DT run in bf16 must train and score like the same run in fp32.

Elsewhere (the AMD EPYC this project mostly runs on) bf16 is emulated, ~85x slower, and refused
(pldt_bench/precision.py), so the bf16 case skips and says why; the fp32-vs-fp32 case runs
everywhere and keeps the comparison itself honest (two fp32 runs with different seeds must pass
the same bounds, and a deliberately broken run must fail them).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from conftest import hopper_episodes

from pldt_bench.algos.registry import make_agent
from pldt_bench.catalog import get_task
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.precision import BF16_FLAGS, cpu_flags
from pldt_bench.scoring import normalized_score
from pldt_bench.training import TrainConfig, train

TASK = get_task("hopper-medium")
SMALL = {"n_layer": 1, "n_embd": 64, "context": 10, "batch_size": 32, "warmup_steps": 20}
STEPS, EPISODES = 300, 8
NATIVE = bool((cpu_flags() or set()) & set(BF16_FLAGS))  # the flags, not the env override


def short_run(
    episodes: EpisodeSet, tmp: Path, precision: str, seed: int
) -> tuple[float, float, float]:
    """(mean training loss over the last 50 updates, mean normalised score, its std)."""
    agent = make_agent("dt", TASK, episodes, seed, {**SMALL, "precision": precision})
    cfg = TrainConfig(steps=STEPS, eval_every=0, eval_episodes=EPISODES, log_every=10,
                      eval_max_episode_steps=200, seed=seed, checkpoint_every=0)  # fmt: skip
    result = train(agent, episodes, TASK, cfg, tmp / f"{precision}-{seed}", progress=False)
    with open(tmp / f"{precision}-{seed}" / "metrics.csv", newline="") as f:
        losses = [float(row["loss"]) for row in csv.DictReader(f)]
    assert result.final_eval is not None
    scores = normalized_score(np.asarray(result.final_eval.returns), TASK)
    return float(np.mean(losses[-5:])), float(np.mean(scores)), float(np.std(scores, ddof=1))


def agree(a: tuple[float, float, float], b: tuple[float, float, float]) -> str | None:
    """None when the runs agree within noise, else why not: the loss within 15 % of each other,
    the mean scores within 3 standard errors of their difference (and at least 2 points)."""
    loss_gap = abs(a[0] - b[0]) / max(a[0], b[0])
    if loss_gap > 0.15:
        return f"training losses differ by {100 * loss_gap:.0f}% ({a[0]:.4f} vs {b[0]:.4f})"
    se = np.sqrt((a[2] ** 2 + b[2] ** 2) / EPISODES)
    if abs(a[1] - b[1]) > max(3 * se, 2.0):
        return f"scores differ by {abs(a[1] - b[1]):.1f} points (3 standard errors {3 * se:.1f})"
    return None


@pytest.fixture(scope="module")
def episodes() -> EpisodeSet:
    return hopper_episodes(n=30, steps=100, actions="gait")


@pytest.mark.slow
def test_the_comparison_passes_two_fp32_seeds_and_fails_a_broken_run(
    episodes: EpisodeSet, tmp_path: Path
) -> None:
    a, b = short_run(episodes, tmp_path, "fp32", 0), short_run(episodes, tmp_path, "fp32", 1)
    assert agree(a, b) is None
    assert agree(a, (a[0] * 2, a[1], a[2])) is not None  # a loss twice as high is caught
    assert agree(a, (a[0], a[1] + 10 * max(a[2], 1.0), a[2])) is not None


@pytest.mark.slow
@pytest.mark.skipif(not NATIVE, reason="this CPU has no native bf16 (no amx_bf16 / avx512_bf16 "
                    "flag): bf16 is emulated and refused here")  # fmt: skip
def test_bf16_trains_and_scores_like_fp32(episodes: EpisodeSet, tmp_path: Path) -> None:
    fp32 = short_run(episodes, tmp_path, "fp32", 0)
    bf16 = short_run(episodes, tmp_path, "bf16", 0)
    assert (why := agree(fp32, bf16)) is None, why

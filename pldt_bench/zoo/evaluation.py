"""How the zoo measures a behaviour policy.

Through the one evaluator (:func:`pldt_bench.evaluation.run_episodes`): episode i is reset with
``first_seed + i``, all episodes run at once, one batched ``act`` per step, and the score is
:mod:`pldt_bench.scoring`'s. The actor draws its random numbers (SAC sampling, ε-greedy) from
one generator for the running episodes only (:class:`pldt_bench.evaluation.adapters.SeededPolicy`),
as the zoo always did: same seeds → the same numbers as every recorded evaluation.

Which quality name a measured score earns is :mod:`pldt_bench.zoo.quality`.
"""

from __future__ import annotations

import numpy as np

from pldt_bench.data.policy import Evaluation
from pldt_bench.errors import BenchError
from pldt_bench.evaluation import run_episodes
from pldt_bench.evaluation.adapters import SeededActor, SeededPolicy
from pldt_bench.scoring import normalized_score, normalized_std
from pldt_bench.zoo.envs import ZooEnv, env_factory


def evaluate(
    policy: SeededActor,
    zenv: ZooEnv,
    *,
    episodes: int = 10,
    first_seed: int = 0,
    rng: np.random.Generator | None = None,
    deterministic: bool = True,
    epsilon: float = 0.0,
    max_episode_steps: int | None = None,
) -> Evaluation:
    """Play `episodes` episodes of `zenv` (episode i: reset(seed=first_seed + i)) and summarise
    the returns; `rng` (default: seeded with `first_seed`) drives the actor's randomness.

    `max_episode_steps` caps the episodes when shorter than the task's limit, and is recorded
    (Evaluation.max_episode_steps)."""
    if episodes < 1:
        raise BenchError(f"episodes must be >= 1, got {episodes}")
    rng = rng if rng is not None else np.random.default_rng(first_seed)
    actor = SeededPolicy(policy, rng, deterministic=deterministic, epsilon=epsilon)
    make = actor.track(env_factory(zenv, max_episode_steps=max_episode_steps))
    returns, lengths, _ = run_episodes(actor, make, episodes, first_seed, target_return=None)
    mean, std = float(returns.mean()), float(returns.std())
    ref = zenv.reference
    return Evaluation(
        return_mean=mean, return_std=std, episodes=episodes, first_seed=first_seed,
        env_id=zenv.env_id, deterministic=deterministic, epsilon=epsilon,
        length_mean=float(lengths.mean()),
        normalised_score=float(normalized_score(mean, ref)) if ref.ready else None,
        normalised_std=float(normalized_std(std, ref)) if ref.ready else None,
        reference=f"{zenv.name}: {zenv.ref_source}" if ref.ready else "",
        max_episode_steps=max_episode_steps,
    )  # fmt: skip


__all__ = ["evaluate"]

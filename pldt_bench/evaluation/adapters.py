"""Adapters that let the one evaluator play policies that are not agents' ``Policy`` objects.

The zoo's behaviour policies (:class:`pldt_bench.data.policy.BehaviourPolicy`, and the uniform
random policy of :mod:`pldt_bench.zoo.reference`) act with an explicit generator:
``act(obs, rng, deterministic=..., epsilon=...)``. :class:`SeededPolicy` turns one into the
evaluator's ``Policy`` (``reset(n_envs, target_return)`` / ``act(obs, last_reward)``), holding
the generator and the acting options.

The evaluator asks for an action in every row, finished episodes included (their actions are
ignored). The zoo has always drawn its random numbers (SAC sampling, ε-greedy) for the running
episodes only, and the shipped policies' recorded evaluations were measured that way. An
adapter whose environments come from :meth:`SeededPolicy.track` knows which episodes are still
running and reproduces those numbers exactly; untracked, every row is treated as running.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, SupportsFloat

import gymnasium as gym
import numpy as np


class SeededActor(Protocol):
    """What :class:`SeededPolicy` adapts: a BehaviourPolicy's ``act`` signature."""

    def act(
        self,
        obs: np.ndarray,
        rng: np.random.Generator,
        *,
        deterministic: bool = True,
        epsilon: float = 0.0,
    ) -> np.ndarray: ...


class _EpisodeEnd(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Writes whether its episode has ended into slot ``index`` of a shared list."""

    def __init__(self, env: gym.Env, ended: list[bool], index: int) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        super().__init__(env)
        self._ended, self._index = ended, index

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        out = self.env.reset(seed=seed, options=options)
        self._ended[self._index] = False
        return out

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._ended[self._index] = bool(terminated or truncated)
        return obs, reward, terminated, truncated, info


class SeededPolicy:
    """A :class:`SeededActor` as the evaluator's ``Policy``: ``act(obs, last_reward)`` calls
    ``actor.act(obs, rng, deterministic=..., epsilon=...)`` with this adapter's generator.

    A behaviour policy has no episode context, so ``reset`` and ``last_reward`` are unused."""

    def __init__(
        self,
        actor: SeededActor,
        rng: np.random.Generator,
        *,
        deterministic: bool = True,
        epsilon: float = 0.0,
    ) -> None:
        self.actor, self.rng = actor, rng
        self.deterministic, self.epsilon = deterministic, epsilon
        self._ended: list[bool] = []  # by environment, in the order track()'s factory made them

    def track(self, make_env: Callable[[], gym.Env]) -> Callable[[], gym.Env]:
        """`make_env`, with each environment telling this adapter when its episode ends.

        Row i of the evaluator's batch is the i-th environment it made
        (:func:`pldt_bench.evaluation.run_episodes` makes them once and resets env i with
        seed + i), so ``act`` then asks the actor for the running rows only."""

        def make() -> gym.Env:
            self._ended.append(False)
            return _EpisodeEnd(make_env(), self._ended, len(self._ended) - 1)

        return make

    def reset(self, n_envs: int, target_return: float | np.ndarray | None) -> None:
        """Nothing to reset: the actor is memoryless (the tracked envs reset their flags)."""

    def act(self, obs: np.ndarray, last_reward: np.ndarray | None) -> np.ndarray:
        """(n, *obs_shape) → actions (n, ...); rows of ended episodes get the first running
        row's action (the evaluator ignores them) and draw no random numbers."""
        n = len(obs)
        running = np.ones(n, dtype=bool)
        if self._ended:
            running = ~np.asarray(self._ended[:n], dtype=bool)
        if running.all():
            return self._act(obs)
        actions = self._act(obs[running])
        out = np.repeat(actions[:1], n, axis=0)
        out[running] = actions
        return out

    def _act(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(
            self.actor.act(obs, self.rng, deterministic=self.deterministic, epsilon=self.epsilon)
        )


__all__ = ["SeededActor", "SeededPolicy"]

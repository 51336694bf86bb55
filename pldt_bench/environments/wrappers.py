"""Wrappers the task catalogue names (``wrappers = [{ name = "..." }]`` in ``envs/*.toml``).

- :class:`DelayedReward` (``delayed_reward``): all of an episode's reward at its last step, the
  delayed-reward setting of Decision Transformer (Chen et al. 2021, Sec. 5.3).
- :class:`IntervalReward` (``interval_reward``): accumulated reward released every ``k`` steps,
  a sparser-reward robustness setting between dense (k = 1) and delayed.
- :class:`FlattenGoal` (``flatten_goal``): gymnasium-robotics PointMaze's Dict observation as one
  vector, the way D4RL's maze2d agents saw it (position, velocity) plus the goal.
- :class:`~pldt_bench.environments.atari.AtariDT` (``atari_dt``): DT's Atari preprocessing.

All of them keep ``terminated`` and ``truncated`` apart, seed only through ``reset(seed=...)``
and record their constructor arguments (``gymnasium.utils.RecordConstructorArgs``), so an env's
``spec`` can rebuild it. The reward wrappers must sit *outside* the time limit, or they would
never see the truncation that ends an episode; :func:`~pldt_bench.environments.make_task_env`
places them there.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from pldt_bench.environments.atari import AtariDT
from pldt_bench.errors import BenchError


class _ReleasedReward(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Accumulate the reward and hand it out every ``interval`` steps and at the episode's end.

    ``interval=None`` releases only at the end. The per-step reward of the wrapped env is in
    ``info["dense_reward"]``, so evaluation can still report the true return and a test can
    check that nothing was lost: the emitted rewards of an episode sum to its dense return.
    """

    def __init__(self, env: gym.Env, interval: int | None) -> None:
        gym.Wrapper.__init__(self, env)
        self._interval = interval
        self._pending = 0.0
        self._steps = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        self._pending, self._steps = 0.0, 0
        return self.env.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        dense = float(reward)
        self._pending += dense
        self._steps += 1
        info["dense_reward"] = dense
        due = terminated or truncated
        if self._interval is not None and self._steps % self._interval == 0:
            due = True
        released = 0.0
        if due:
            released, self._pending = self._pending, 0.0
        return obs, released, terminated, truncated, info


class DelayedReward(_ReleasedReward):
    """Reward 0 at every step except the episode's last, which gets the episode's whole return.

    "The last step" is the step that returns ``terminated`` or ``truncated``, so the wrapper must
    wrap the ``TimeLimit``. DT's delayed setting (Chen et al. 2021, kzl/decision-transformer
    ``gym/experiment.py``, ``mode == 'delayed'``) moves each trajectory's return onto its last step
    in the data; this wrapper does the same to the evaluation env. ``info["dense_reward"]`` keeps
    the true per-step reward.
    """

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        super().__init__(env, interval=None)


class IntervalReward(_ReleasedReward):
    """Reward accumulated and released every ``interval`` steps and at the episode's end.

    Steps are counted from ``reset``; with ``interval=3`` the rewards of steps 1-3 arrive at step
    3, of steps 4-6 at step 6, and whatever is left at the last step. ``interval=1`` is the dense
    env. ``info["dense_reward"]`` keeps the true per-step reward.
    """

    def __init__(self, env: gym.Env, interval: int) -> None:
        if isinstance(interval, bool) or not isinstance(interval, int | np.integer) or interval < 1:
            raise BenchError(
                f"interval_reward: interval must be a positive integer (steps), got {interval!r}"
            )
        gym.utils.RecordConstructorArgs.__init__(self, interval=int(interval))
        super().__init__(env, interval=int(interval))


class FlattenGoal(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """PointMaze's Dict observation as one ``float64`` vector ``[observation, desired_goal]``.

    Layout for gymnasium-robotics ``PointMaze_*-v3`` (6 numbers)::

        [0:4] observation   = x, y, vx, vy of the ball (maze frame, metres, centred on the maze)
        [4:6] desired_goal  = goal_x, goal_y

    ``achieved_goal`` is left out: in PointMaze it equals ``observation[0:2]``. D4RL's maze2d
    observation was the same ``[x, y, vx, vy]`` without the goal (the goal was fixed per dataset);
    including the goal keeps the task solvable when the goal is resampled. Coordinates differ
    from D4RL's (gymnasium-robotics centres the maze at the origin).
    """

    KEYS = ("observation", "desired_goal")

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        space = env.observation_space
        if not isinstance(space, spaces.Dict) or any(k not in space.spaces for k in self.KEYS):
            raise BenchError(
                "flatten_goal needs a goal env with a Dict observation holding 'observation' and "
                f"'desired_goal' (gymnasium-robotics PointMaze); got {space}"
            )
        parts = [
            p for k in self.KEYS if isinstance(p := space[k], spaces.Box) and len(p.shape) == 1
        ]
        if len(parts) != len(self.KEYS):
            raise BenchError(f"flatten_goal needs 1-D Box parts, got {space}")
        self.observation_space = spaces.Box(
            low=np.concatenate([p.low for p in parts]).astype(np.float64),
            high=np.concatenate([p.high for p in parts]).astype(np.float64),
            dtype=np.float64,
        )

    def observation(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        # (4,) + (2,) -> (6,)
        return np.concatenate([observation[k] for k in self.KEYS]).astype(np.float64)


# Keyed by the names in pldt_bench.catalog.WRAPPER_NAMES (a test keeps the two in step).
WRAPPERS: dict[str, type[gym.Wrapper]] = {
    "delayed_reward": DelayedReward,
    "interval_reward": IntervalReward,
    "flatten_goal": FlattenGoal,
    "atari_dt": AtariDT,
}

# Wrappers that must see the episode's end, so the time limit goes inside them.
REWARD_WRAPPERS = frozenset({"delayed_reward", "interval_reward"})

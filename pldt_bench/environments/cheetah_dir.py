"""Cheetah-dir: HalfCheetah asked to run forward or backward (Prompt-DT, Xu et al., ICML 2022).

The task family comes from MAML (Finn et al. 2017) and is the one Prompt-DT and the seed paper
evaluate on; the reward follows Prompt-DT's ``half_cheetah_dir.py`` (mxu34/prompt-dt@821637a,
``envs/mujoco-control-envs/mujoco_control_envs/tp_envs/half_cheetah_dir.py``). The body, the
physics and the observation are Gymnasium's ``HalfCheetah-v5``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import utils
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv

from pldt_bench.errors import BenchError

# Prompt-DT: ctrl_cost = 0.5 * 1e-1 * sum(a^2), half of HalfCheetah-v5's default 0.1.
PROMPT_DT_CTRL_COST_WEIGHT = 0.05
DIRECTIONS = (1.0, -1.0)


def check_direction(direction: Any) -> float:
    """Return ``direction`` as a float, or raise when it is not +1 (forward) or -1 (backward)."""
    is_number = isinstance(direction, int | float | np.number) and not isinstance(direction, bool)
    if not is_number or float(direction) not in DIRECTIONS:
        raise BenchError(
            f"Cheetah-dir direction must be +1 (forward) or -1 (backward), got {direction!r}"
        )
    return float(direction)


class CheetahDirEnv(HalfCheetahEnv):
    r"""HalfCheetah rewarded for its velocity along ``direction`` (+1 forward, -1 backward).

    Registered as ``pldt_bench/CheetahDir-v0``; the benchmark's Cheetah-dir tasks build it with
    ``direction`` from ``envs/cheetah_dir.toml`` and a 200-step time limit.

    ## Action space
    ``Box(-1, 1, (6,), float32)``: torques of the back/front thigh, shin and foot, exactly as
    ``HalfCheetah-v5``.

    ## Observation space
    ``Box(-inf, inf, (17,), float64)``, as ``HalfCheetah-v5``: ``qpos[1:]`` (8: rootz, rooty and the
    six joint angles; the x position is excluded) then ``qvel`` (9). The direction is *not* in the
    observation: a policy must infer it (Prompt-DT: from its prompt).
    Prompt-DT's own env returned 20 numbers (the same 17 plus the torso's centre of mass, whose
    first entry is the x position, as float32); we keep HalfCheetah-v5's 17 so that the x position
    stays hidden as in D4RL's locomotion tasks.

    ## Reward
    ``reward = direction * x_velocity - 0.05 * ||action||^2``, where
    ``x_velocity = (x_after - x_before) / dt`` and ``dt = 0.05`` s (5 MuJoCo steps of 0.01 s).
    The control weight 0.05 is Prompt-DT's (``0.5 * 1e-1``). ``info`` holds the parts:
    ``reward_run`` (``direction * x_velocity``), ``reward_ctrl`` (``-0.05 * ||action||^2``),
    ``x_velocity``, ``x_position`` and ``direction``.

    ## Starting state
    As ``HalfCheetah-v5``: ``qpos ~ init + U(-0.1, 0.1)``, ``qvel ~ init + 0.1 * N(0, 1)``, drawn
    from the generator seeded by ``reset(seed=...)``; independent of ``direction``, so the same
    seed gives the same start for both directions.

    ## Episode end
    Never terminates (``terminated`` is always False). Truncation comes from the time limit the
    catalogue sets (200 agent steps, Prompt-DT's episode length); the registered id carries the
    same 200 for a bare ``gymnasium.make``.

    ## Arguments
    ``direction`` (+1 or -1; anything else raises :class:`~pldt_bench.errors.BenchError`),
    ``ctrl_cost_weight`` (default 0.05) and every other ``HalfCheetahEnv`` keyword
    (``forward_reward_weight`` scales the run term, default 1).
    """

    def __init__(
        self,
        direction: float = 1.0,
        ctrl_cost_weight: float = PROMPT_DT_CTRL_COST_WEIGHT,
        **kwargs: Any,
    ) -> None:
        self.direction = check_direction(direction)
        super().__init__(ctrl_cost_weight=ctrl_cost_weight, **kwargs)
        # HalfCheetahEnv recorded its own positional arguments; record ours so that pickling
        # (vector envs in subprocesses) rebuilds a CheetahDirEnv with the same direction.
        utils.EzPickle.__init__(
            self, direction=self.direction, ctrl_cost_weight=ctrl_cost_weight, **kwargs
        )

    def _get_rew(self, x_velocity: float, action: np.ndarray) -> tuple[float, dict[str, float]]:
        # Called by HalfCheetahEnv.step, which adds x_position and x_velocity to info.
        reward_run = self.direction * self._forward_reward_weight * x_velocity
        ctrl_cost = self.control_cost(action)
        reward = reward_run - ctrl_cost
        return reward, {
            "reward_run": reward_run,
            "reward_ctrl": -ctrl_cost,
            "direction": self.direction,
        }

    def _get_reset_info(self) -> dict[str, float]:
        return {**super()._get_reset_info(), "direction": self.direction}

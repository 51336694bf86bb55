"""Decision Transformer's Atari preprocessing as one wrapper (``atari_dt`` in ``envs/atari.toml``).

DT (Chen et al. 2021; kzl/decision-transformer ``atari/mingpt/trainer_atari.py``, class ``Env``)
evaluates with: no sticky actions, up to 30 no-op starts, each action repeated for 4 frames with
a max-pool over the last two, 84x84 grayscale frames, a stack of the last 4, life loss *not* an
episode end at evaluation (``env.eval()``), and ALE's 108k-frame cap. Gymnasium's
:class:`~gymnasium.wrappers.AtariPreprocessing` (Machado et al. 2018's protocol) does all of the
per-frame part; this class adds the 4-frame stack the way
:class:`~gymnasium.wrappers.FrameStackObservation` does with ``padding_type="reset"``.

Small differences from DT's code, kept on purpose because our datasets are generated through
this same wrapper (data and evaluation agree, which is what matters): gymnasium draws 1..30
no-ops (DT: 0..29), max-pools the raw frames and then resizes with ``INTER_AREA`` (DT: resizes
each frame with ``INTER_LINEAR`` and then max-pools), pads the first stack with copies of the
reset frame (DT: zeros), and returns ``uint8`` in [0, 255] (DT: float / 255; agents scale).
"""

from __future__ import annotations

from collections import deque
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import AtariPreprocessing

from pldt_bench.errors import BenchError


class AtariDT(AtariPreprocessing):
    """DT's Atari evaluation preprocessing; observations are ``uint8`` of shape (4, 84, 84).

    ## Input
    An ``ALE/<Game>-v5`` env made with ``frameskip=1`` and ``repeat_action_probability=0.0``
    (the catalogue's ``env_kwargs``); anything else raises, since frame skip and sticky actions
    would then be applied twice or be on.

    ## Observation space
    ``Box(0, 255, (stack_size, screen_size, screen_size), uint8)``: the last ``stack_size``
    preprocessed frames, oldest first (``obs[-1]`` is the newest). After ``reset`` all frames are
    the reset frame.

    ## Step
    One agent step = ``frame_skip`` (4) ALE frames with the same action; the reward is their sum
    (raw game score, unclipped); the frame is the max over the last two.

    ## Episode end
    ``terminated`` only at game over; losing a life is *not* terminal (``info["lives"]`` shows it).
    ``truncated`` when ALE's frame cap is hit (``max_num_frames_per_episode``, 108k frames in
    ``ALE/*-v5``, counting the no-op frames, as DT's ``Env``) or the agent-step time limit that
    :func:`~pldt_bench.environments.make_task_env` puts *outside* this wrapper (27k agent steps =
    108k frames).
    """

    def __init__(
        self,
        env: gym.Env,
        noop_max: int = 30,
        frame_skip: int = 4,
        screen_size: int = 84,
        stack_size: int = 4,
    ) -> None:
        # First RecordConstructorArgs call wins: record ours, not AtariPreprocessing's.
        gym.utils.RecordConstructorArgs.__init__(
            self,
            noop_max=noop_max,
            frame_skip=frame_skip,
            screen_size=screen_size,
            stack_size=stack_size,
        )
        _check_raw_ale(env)
        if isinstance(stack_size, bool) or not isinstance(stack_size, int) or stack_size < 1:
            raise BenchError(f"atari_dt: stack_size must be a positive integer, got {stack_size!r}")
        super().__init__(
            env,
            noop_max=noop_max,
            frame_skip=frame_skip,
            screen_size=screen_size,
            terminal_on_life_loss=False,
            grayscale_obs=True,
            grayscale_newaxis=False,
            scale_obs=False,
        )
        self.stack_size = stack_size
        self._frames: deque[np.ndarray] = deque(maxlen=stack_size)
        frame_shape = (self.screen_size[1], self.screen_size[0])  # AtariPreprocessing's (84, 84)
        self.observation_space = spaces.Box(
            low=0, high=255, shape=(stack_size, *frame_shape), dtype=np.uint8
        )

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        frame, info = super().reset(seed=seed, options=options)
        self._frames.clear()
        self._frames.extend([frame] * self.stack_size)
        return self._stacked(), info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        frame, reward, terminated, truncated, info = super().step(action)
        self._frames.append(frame)
        return self._stacked(), reward, terminated, truncated, info

    def _stacked(self) -> np.ndarray:
        # stack_size x (84, 84) -> (stack_size, 84, 84); a fresh array every call.
        return np.stack(self._frames, axis=0)


def _check_raw_ale(env: gym.Env) -> None:
    """Refuse an env that already skips frames or has sticky actions (DT turns both off)."""
    raw = env.unwrapped
    ale = getattr(raw, "ale", None)
    if ale is None:
        raise BenchError(f"atari_dt needs an ale-py env (ALE/<Game>-v5), got {raw}")
    if getattr(raw, "_frameskip", None) != 1:
        raise BenchError(
            f"atari_dt skips frames itself; make the ALE env with frameskip=1 "
            f"(got frameskip={getattr(raw, '_frameskip', None)!r})"
        )
    sticky = float(ale.getFloat("repeat_action_probability"))
    if sticky != 0.0:
        raise BenchError(
            "atari_dt follows DT (no sticky actions); make the ALE env with "
            f"repeat_action_probability=0.0 (got {sticky})"
        )

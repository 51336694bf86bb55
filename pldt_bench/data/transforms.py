"""Pure transforms of an :class:`EpisodeSet` or its flat arrays: reward variants, returns-to-go,
observation statistics.

Nothing here mutates its input or keeps state; every function works on whole flat arrays at
once (loops, where any, run over doubling steps or episodes, never over steps).

- :func:`delayed_rewards`: DT's delayed-reward setting (kzl/decision-transformer
  gym/experiment.py, ``mode == 'delayed'``: ``path['rewards'][-1] = path['rewards'].sum()``,
  the rest set to 0): each episode's total moved onto its last step.
- :func:`interval_rewards`: the accumulated reward released every ``interval`` steps and at the
  episode's end, the offline twin of the ``interval_reward`` env wrapper.
- :func:`returns_to_go`: per-step (discounted) sum of the rewards still to come in the episode.
- :func:`observation_stats` / :func:`normalize`: DT's state normalisation (mean, std + 1e-6).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import DataError

STD_EPS = 1e-6
"""Added to the per-dimension std, as DT does (kzl/decision-transformer gym/experiment.py:
``state_std = np.std(states, axis=0) + 1e-6``); also keeps constant dimensions finite."""


# ---------------------------------------------------------------------------- rewards
def delayed_rewards(ep: EpisodeSet) -> EpisodeSet:
    """Each episode's total reward on its last step, 0 on every other step.

    Applies to terminated and truncated episodes alike: the data ends where it ends, and the
    delayed-reward environment wrapper also pays out at truncation. Totals are summed in float64
    and stored as float32 (the dataset's reward dtype)."""
    rewards = np.zeros(ep.n_steps, dtype=np.float64)
    rewards[ep.offsets[1:] - 1] = ep.returns
    return ep.with_rewards(rewards, reward_transform="delayed")


def interval_rewards(ep: EpisodeSet, interval: int) -> EpisodeSet:
    """The reward accumulated since the last release, paid every ``interval`` steps and at the
    episode's last step; 0 elsewhere.

    Counting steps from 1 within each episode, rewards are released at steps ``interval``,
    ``2 * interval``, … and at the last step — the semantics of the ``IntervalReward(interval)``
    environment wrapper, so that a policy trained on this data sees at evaluation the rewards it
    saw in training. ``interval=1`` is the identity; each episode's sum is unchanged."""
    if isinstance(interval, bool) or not isinstance(interval, (int, np.integer)) or interval < 1:
        raise DataError(f"interval must be a positive integer number of steps, got {interval!r}")
    interval = int(interval)
    if interval == 1:
        return ep.with_rewards(ep.rewards, reward_transform="interval", reward_interval=1)
    step_in_episode = np.arange(ep.n_steps) - np.repeat(ep.offsets[:-1], ep.lengths)  # 0-based
    release = (step_in_episode + 1) % interval == 0
    release[ep.offsets[1:] - 1] = True  # every episode ends with a release
    at = np.flatnonzero(release)
    # Cumulative reward at each release step; since every episode's last step is a release, the
    # release before an episode's first one is the previous episode's end, whose cumulative sum is
    # exactly this episode's starting baseline. So a plain difference gives each payout.
    cumulative = np.cumsum(ep.rewards, dtype=np.float64)[at]
    rewards = np.zeros(ep.n_steps, dtype=np.float64)
    rewards[at] = np.diff(cumulative, prepend=0.0)
    return ep.with_rewards(rewards, reward_transform="interval", reward_interval=interval)


def returns_to_go(rewards: np.ndarray, offsets: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """(N,) float64: ``rtg[t] = sum_{t' >= t in t's episode} gamma**(t' - t) * rewards[t']``.

    ``offsets`` are an EpisodeSet's (E + 1,) episode offsets. The return-to-go never crosses an
    episode boundary and is not bootstrapped at truncation (DT's ``discount_cumsum`` over each
    path, kzl/decision-transformer gym/experiment.py). gamma = 1 uses a segmented cumulative
    sum; gamma < 1 a doubling scan (log2 of the longest episode passes, each multiplying by
    gamma**d <= 1, so it neither overflows nor loses precision on long episodes)."""
    r = np.asarray(rewards, dtype=np.float64)
    off = np.asarray(offsets, dtype=np.int64)
    if r.ndim != 1:
        raise DataError(f"rewards must be 1-D (N,), got shape {r.shape}")
    if (
        off.ndim != 1
        or off.size < 2
        or off[0] != 0
        or off[-1] != r.size
        or np.any(np.diff(off) <= 0)
    ):
        raise DataError(f"offsets must increase strictly from 0 to len(rewards) = {r.size}")
    if not 0.0 < gamma <= 1.0:
        raise DataError(f"gamma must be in (0, 1], got {gamma}")
    lengths = np.diff(off)
    end = np.repeat(off[1:], lengths)  # (N,) one past each step's episode end
    if gamma == 1.0:
        # Sum of the episode's remaining rewards: its total minus what came before step t.
        cum = np.cumsum(r)
        before = cum - r
        return cum[end - 1] - before
    out = r.copy()
    idx = np.arange(r.size)
    d = 1
    while d < lengths.max():
        # After this pass out[t] sums gamma**j * r[t + j] for j < 2d (clipped at the episode end).
        ok = idx + d < end
        out[ok] += gamma**d * out[idx[ok] + d]
        d *= 2
    return out


# ---------------------------------------------------------------------------- observations
class ObsStats(NamedTuple):
    """Per-dimension observation statistics; unpacks as ``mean, std = stats``."""

    mean: np.ndarray
    """(*obs_shape,) float32 mean over all steps."""
    std: np.ndarray
    """(*obs_shape,) float32 standard deviation + STD_EPS (never 0)."""

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """``(x - mean) / std`` as float32, broadcast over leading dimensions."""
        return normalize(x, self.mean, self.std)


def observation_stats(ep: EpisodeSet) -> ObsStats:
    """Mean and std (+ STD_EPS, DT's convention) of the observations, accumulated in float64.

    The final observations are not included, as in DT (which uses ``path['observations']``)."""
    if ep.frame_stack > 1 or ep.observations.dtype == np.uint8:
        raise DataError(
            "observation_stats is for vector observations; image frames are scaled by /255 in "
            "the agent's encoder instead"
        )
    obs = ep.observations.reshape(ep.n_steps, -1)
    mean = obs.mean(axis=0, dtype=np.float64)
    std = obs.std(axis=0, dtype=np.float64)  # numpy's two-pass formula: no cancellation
    shape = ep.observations.shape[1:]
    return ObsStats(
        mean=mean.reshape(shape).astype(np.float32),
        std=(std + STD_EPS).reshape(shape).astype(np.float32),
    )


def normalize(
    x: np.ndarray, mean: np.ndarray, std: np.ndarray, *, round_first: bool = True
) -> np.ndarray:
    """``(x - mean) / std`` as float32; ``mean`` and ``std`` broadcast over leading axes.

    ``round_first`` (the samplers', BC's and CQL's way): x is rounded to float32 first, as the
    stored datasets already are. False computes in x's own precision (float64 environment
    observations) and rounds once at the end — what the sequence policies (DT, PLDT, GDT)
    have always done at evaluation; the two differ in the last bit of about 40 % of values."""
    if round_first:
        return ((np.asarray(x, dtype=np.float32) - mean) / std).astype(np.float32, copy=False)
    return ((np.asarray(x) - mean) / std).astype(np.float32)

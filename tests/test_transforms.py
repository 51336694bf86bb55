"""Reward transforms, returns-to-go and observation statistics on hand-written episodes."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.transforms import (
    STD_EPS,
    ObsStats,
    delayed_rewards,
    interval_rewards,
    normalize,
    observation_stats,
    returns_to_go,
)
from pldt_bench.errors import DataError


def episode(obs: list, rewards: list, *, terminated: bool) -> dict:
    """One episode dict for EpisodeSet.from_episodes; obs has len(rewards) + 1 rows."""
    obs_arr = np.asarray(obs, dtype=np.float32).reshape(len(obs), -1)
    return dict(
        observations=obs_arr,
        actions=np.zeros((len(rewards), 1), np.float32),
        rewards=rewards,
        terminated=terminated,
        truncated=not terminated,
    )


@pytest.fixture
def two_episodes() -> EpisodeSet:
    # Episode 0 terminated, rewards 1..5; episode 1 truncated by a time limit, rewards [2, 4].
    return EpisodeSet.from_episodes(
        [
            episode([0, 1, 2, 3, 4, 5], [1, 2, 3, 4, 5], terminated=True),
            episode([10, 11, 12], [2, 4], terminated=False),
        ]
    )


# ---------------------------------------------------------------------------- returns-to-go
def test_returns_to_go_of_a_known_episode() -> None:
    rtg = returns_to_go(np.array([1, 2, 3], np.float32), np.array([0, 3]))
    np.testing.assert_array_equal(rtg, [6, 5, 3])
    assert rtg.dtype == np.float64


def test_returns_to_go_stops_at_episode_boundaries() -> None:
    # Episodes [1, 2, 3] and [10, 20]: the first episode's rtg never sees the second's rewards.
    rtg = returns_to_go(np.array([1, 2, 3, 10, 20]), np.array([0, 3, 5]))
    np.testing.assert_array_equal(rtg, [6, 5, 3, 30, 20])


def test_discounted_returns_to_go_by_hand() -> None:
    # gamma 0.5: [1 + 0.5*2 + 0.25*3, 2 + 0.5*3, 3] = [2.75, 3.5, 3]; then episode [4] alone.
    rtg = returns_to_go(np.array([1, 2, 3, 4]), np.array([0, 3, 4]), gamma=0.5)
    np.testing.assert_allclose(rtg, [2.75, 3.5, 3.0, 4.0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("gamma", [1.0, 0.99, 0.5])
def test_returns_to_go_matches_a_step_loop(gamma: float) -> None:
    rng = np.random.default_rng(0)
    lengths = np.array([1, 2, 7, 64, 65, 300, 1])
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    rewards = rng.normal(size=offsets[-1]).astype(np.float32)
    want = np.zeros(offsets[-1])
    for a, b in itertools.pairwise(offsets):
        acc = 0.0
        for t in range(b - 1, a - 1, -1):
            acc = float(rewards[t]) + gamma * acc
            want[t] = acc
    np.testing.assert_allclose(returns_to_go(rewards, offsets, gamma), want, rtol=1e-10, atol=1e-9)


def test_returns_to_go_rejects_bad_input() -> None:
    with pytest.raises(DataError, match="offsets"):
        returns_to_go(np.ones(3), np.array([0, 2]))
    with pytest.raises(DataError, match="gamma"):
        returns_to_go(np.ones(3), np.array([0, 3]), gamma=0.0)


# ---------------------------------------------------------------------------- rewards
def test_delayed_rewards_move_each_total_to_the_last_step(two_episodes: EpisodeSet) -> None:
    out = delayed_rewards(two_episodes)
    # 1+2+3+4+5 = 15 on the terminated episode's last step; 2+4 = 6 on the truncated one's.
    np.testing.assert_array_equal(out.rewards, [0, 0, 0, 0, 15, 0, 6])
    np.testing.assert_array_equal(out.returns, two_episodes.returns)
    assert out.metadata["reward_transform"] == "delayed"
    assert out.rewards.dtype == np.float32
    # Pure: the input keeps its rewards, everything else is shared.
    np.testing.assert_array_equal(two_episodes.rewards, [1, 2, 3, 4, 5, 2, 4])
    assert out.observations is two_episodes.observations


@pytest.mark.parametrize(
    ("interval", "want"),
    [
        (1, [1, 2, 3, 4, 5, 2, 4]),  # identity
        (2, [0, 3, 0, 7, 5, 0, 6]),  # released at steps 2, 4 and the end (5); then 2 = the end
        (3, [0, 0, 6, 0, 9, 0, 6]),  # steps 3 and the end; the 2-step episode only at its end
        (5, [0, 0, 0, 0, 15, 0, 6]),
        (99, [0, 0, 0, 0, 15, 0, 6]),  # longer than every episode: the delayed reward
    ],
)
def test_interval_rewards_by_hand(two_episodes: EpisodeSet, interval: int, want: list) -> None:
    out = interval_rewards(two_episodes, interval)
    np.testing.assert_array_equal(out.rewards, want)
    np.testing.assert_array_equal(out.returns, two_episodes.returns)
    assert out.metadata["reward_interval"] == interval


def test_interval_rewards_match_a_wrapper_style_step_loop() -> None:
    """Emulates IntervalReward(k): a per-episode step counter from 1, pay out when it hits a
    multiple of k or the episode ends (terminated or truncated)."""
    rng = np.random.default_rng(1)
    lengths = rng.integers(1, 40, size=30)
    eps = [
        episode(np.zeros(n + 1), rng.integers(-3, 4, size=n).tolist(), terminated=bool(i % 2))
        for i, n in enumerate(lengths)
    ]
    data = EpisodeSet.from_episodes(eps)
    for k in (2, 3, 7):
        want = []
        for e in range(data.n_episodes):
            r = data.episode(e).rewards
            acc = 0.0
            for t in range(1, len(r) + 1):
                acc += float(r[t - 1])
                done = t == len(r)
                if t % k == 0 or done:
                    want.append(acc)
                    acc = 0.0
                else:
                    want.append(0.0)
        np.testing.assert_array_equal(interval_rewards(data, k).rewards, want)


@pytest.mark.parametrize("bad", [0, -2, 1.5, True])
def test_interval_must_be_a_positive_integer(two_episodes: EpisodeSet, bad: object) -> None:
    with pytest.raises(DataError, match="positive integer"):
        interval_rewards(two_episodes, bad)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------- observations
def test_observation_stats_by_hand() -> None:
    # Steps' observations [1, 10] and [3, 10] (final observations excluded): mean [2, 10],
    # population std [1, 0] + 1e-6 (DT's floor keeps the constant dimension finite).
    data = EpisodeSet.from_episodes(
        [episode([[1, 10], [3, 10], [100, 100]], [0, 0], terminated=True)]
    )
    stats = observation_stats(data)
    assert isinstance(stats, ObsStats)
    mean, std = stats
    np.testing.assert_allclose(mean, [2, 10])
    np.testing.assert_allclose(std, [1 + STD_EPS, STD_EPS], rtol=1e-6)
    assert mean.dtype == std.dtype == np.float32
    np.testing.assert_allclose(stats.normalize(np.array([[3, 10]])), [[1, 0]], atol=1e-6)
    np.testing.assert_allclose(normalize(np.array([1.0, 10.0]), mean, std), [-1, 0], atol=1e-6)


def test_observation_stats_refuse_image_frames() -> None:
    frames = EpisodeSet(
        observations=np.zeros((2, 4, 4), np.uint8), actions=np.zeros(2, np.int64),
        rewards=np.zeros(2, np.float32), offsets=np.array([0, 2]),
        terminated=np.array([True]), truncated=np.array([False]),
        final_observations=np.zeros((1, 4, 4), np.uint8), frame_stack=4,
    )  # fmt: skip
    with pytest.raises(DataError, match="vector observations"):
        observation_stats(frames)


def test_interval_rewards_equal_the_environment_wrapper() -> None:
    """The offline transform and the IntervalReward / DelayedReward env wrappers (the env pack's)
    give the same per-step rewards on the same episodes, terminated and truncated."""
    gym = pytest.importorskip("gymnasium")
    wrappers = pytest.importorskip("pldt_bench.environments.wrappers")

    class Scripted(gym.Env):
        """Pays rewards[t] at step t; terminates after the last one when `terminal`."""

        observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        action_space = gym.spaces.Discrete(1)

        def __init__(self, rewards: list, terminal: bool) -> None:
            self.rewards, self.terminal, self.t = rewards, terminal, 0

        def reset(self, *, seed=None, options=None):  # type: ignore[no-untyped-def]
            super().reset(seed=seed)
            self.t = 0
            return np.zeros(1, np.float32), {}

        def step(self, action):  # type: ignore[no-untyped-def]
            self.t += 1
            done = self.terminal and self.t == len(self.rewards)
            return np.zeros(1, np.float32), self.rewards[self.t - 1], done, False, {}

    # Terminated after 7 steps; then a 5-step time limit cutting a longer episode (truncated).
    scripts = [([1, 2, 3, 4, 5, 6, 7], True, 7), ([3, 1, 4, 1, 5, 9, 2], False, 5)]
    data = EpisodeSet.from_episodes(
        [episode(np.zeros(n + 1), r[:n], terminated=term) for r, term, n in scripts]
    )
    for interval in (1, 2, 3, None):
        emitted = []
        for r, term, n in scripts:
            env = gym.wrappers.TimeLimit(Scripted(r, term), max_episode_steps=n)
            if interval is None:
                env = wrappers.DelayedReward(env)
            else:
                env = wrappers.IntervalReward(env, interval)
            env.reset(seed=0)
            done = False
            while not done:
                _, rew, terminated, truncated, _ = env.step(0)
                emitted.append(rew)
                done = terminated or truncated
        ours = delayed_rewards(data) if interval is None else interval_rewards(data, interval)
        np.testing.assert_array_equal(ours.rewards, emitted)


def test_a_reward_transform_keeps_the_checksum_of_the_data_it_started_from(
    two_episodes: EpisodeSet,
) -> None:
    dense = two_episodes
    delayed = delayed_rewards(dense)
    assert delayed.checksum() != dense.checksum()
    assert delayed.metadata["source_checksum"] == dense.checksum()
    twice = interval_rewards(delayed, 3)  # the first source is kept
    assert twice.metadata["source_checksum"] == dense.checksum()

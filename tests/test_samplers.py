"""Samplers on hand-written episodes: every expected number is written out below."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.samplers import (
    PromptBatch,
    PromptSampler,
    SegmentBatch,
    SegmentSampler,
    TransitionSampler,
)
from pldt_bench.errors import BenchError, DataError, UnknownIdError

SCALE = 1000.0


def episode(obs: list, actions: list, rewards: list, *, terminated: bool) -> dict:
    """One episode dict; obs has len(rewards) + 1 values (the final observation last)."""
    return dict(
        observations=np.asarray(obs, np.float32).reshape(len(obs), 1),
        actions=np.asarray(actions, np.float32).reshape(len(actions), 1),
        rewards=rewards,
        terminated=terminated,
        truncated=not terminated,
    )


@pytest.fixture
def three() -> EpisodeSet:
    """Flat layout (index: obs / action / reward):
    episode A (terminated), idx 0-2: obs 10 11 12 (final 13), act 1 2 3, rew 1 2 3 → rtg 6 5 3
    episode B (truncated),  idx 3-7: obs 20..24 (final 25), act 4..8, rew 0 0 0 0 10 → rtg 10 ×5
    episode C (truncated),  idx 8-9: obs 30 31 (final 32), act 9 9, rew 2 2 → rtg 4 2
    """
    return EpisodeSet.from_episodes(
        [
            episode([10, 11, 12, 13], [1, 2, 3], [1, 2, 3], terminated=True),
            episode([20, 21, 22, 23, 24, 25], [4, 5, 6, 7, 8], [0, 0, 0, 0, 10], terminated=False),
            episode([30, 31, 32], [9, 9], [2, 2], terminated=False),
        ]
    )


# K = 3, left padding: for each first real step, (observations, timesteps, rtg unscaled, mask).
# 0 marks padding (obs, timestep, rtg); actions there hold action_pad.
LEFT_K3 = {
    0: ([10, 11, 12], [0, 1, 2], [6, 5, 3], [1, 1, 1]),
    1: ([0, 11, 12], [0, 1, 2], [0, 5, 3], [0, 1, 1]),  # runs past A's end: 1 pad on the left
    2: ([0, 0, 12], [0, 0, 2], [0, 0, 3], [0, 0, 1]),
    3: ([20, 21, 22], [0, 1, 2], [10, 10, 10], [1, 1, 1]),  # B's start: no padding
    4: ([21, 22, 23], [1, 2, 3], [10, 10, 10], [1, 1, 1]),
    5: ([22, 23, 24], [2, 3, 4], [10, 10, 10], [1, 1, 1]),
    6: ([0, 23, 24], [0, 3, 4], [0, 10, 10], [0, 1, 1]),
    7: ([0, 0, 24], [0, 0, 4], [0, 0, 10], [0, 0, 1]),
    8: ([0, 30, 31], [0, 0, 1], [0, 4, 2], [0, 1, 1]),  # C is shorter than K
    9: ([0, 0, 31], [0, 0, 1], [0, 0, 2], [0, 0, 1]),
}


def first_real(batch: SegmentBatch) -> np.ndarray:
    """(B,) flat index of each row's first real step."""
    return np.array([row[m][0] for row, m in zip(batch.indices, batch.mask, strict=True)])


# ---------------------------------------------------------------------------- segments
def test_segment_windows_left_padded(three: EpisodeSet) -> None:
    batch = SegmentSampler(three, 3, SCALE, np.random.default_rng(0)).sample(400)
    starts = first_real(batch)
    assert set(starts) == set(LEFT_K3)  # every start occurs with this seed
    for b, s in enumerate(starts):
        obs, ts, rtg, mask = LEFT_K3[s]
        np.testing.assert_array_equal(batch.observations[b, :, 0], obs)
        np.testing.assert_array_equal(batch.timesteps[b], ts)
        np.testing.assert_allclose(batch.returns_to_go[b], np.array(rtg) / SCALE, rtol=1e-6)
        np.testing.assert_array_equal(batch.mask[b], np.array(mask, bool))
        np.testing.assert_array_equal(batch.actions[b, ~batch.mask[b], 0], 0.0)  # default pad
    assert batch.observations.shape == (400, 3, 1) and batch.actions.shape == (400, 3, 1)
    assert batch.observations.dtype == np.float32 and batch.returns_to_go.dtype == np.float32
    assert batch.timesteps.dtype == np.int64 and batch.mask.dtype == np.bool_
    assert len(batch) == 400


def test_segment_rtg_values_and_rewards_at_a_full_window(three: EpisodeSet) -> None:
    batch = SegmentSampler(three, 3, SCALE, np.random.default_rng(0)).sample(400)
    row = int(np.flatnonzero(first_real(batch) == 0)[0])  # episode A, whole
    np.testing.assert_allclose(batch.returns_to_go[row], [0.006, 0.005, 0.003], rtol=1e-6)
    np.testing.assert_array_equal(batch.rewards[row], [1, 2, 3])
    np.testing.assert_array_equal(batch.actions[row, :, 0], [1, 2, 3])
    np.testing.assert_array_equal(batch.indices[row], [0, 1, 2])


def test_segment_right_padding_and_action_pad(three: EpisodeSet) -> None:
    sampler = SegmentSampler(
        three, 3, SCALE, np.random.default_rng(0), pad_side="right", action_pad=-10.0
    )
    batch = sampler.sample(400)
    row = int(np.flatnonzero(first_real(batch) == 8)[0])  # C: 2 real steps, then 1 pad
    np.testing.assert_array_equal(batch.mask[row], [True, True, False])
    np.testing.assert_array_equal(batch.observations[row, :, 0], [30, 31, 0])
    np.testing.assert_array_equal(batch.actions[row, :, 0], [9, 9, -10])
    np.testing.assert_array_equal(batch.timesteps[row], [0, 1, 0])
    np.testing.assert_array_equal(batch.indices[row], [8, 9, -1])
    assert np.all(batch.actions[~batch.mask] == -10.0)
    assert np.all(batch.rewards[~batch.mask] == 0) and np.all(batch.returns_to_go[~batch.mask] == 0)


def test_no_window_crosses_an_episode_boundary() -> None:
    rng = np.random.default_rng(3)
    lengths = rng.integers(1, 30, size=50)
    eps = [
        episode(np.zeros(n + 1), np.zeros(n), np.ones(n).tolist(), terminated=False)
        for n in lengths
    ]
    data = EpisodeSet.from_episodes(eps)
    owner = data.episode_index
    for pad_side in ("left", "right"):
        batch = SegmentSampler(data, 8, 1.0, rng, pad_side=pad_side).sample(2000)
        for idx, m in zip(batch.indices, batch.mask, strict=True):
            real = idx[m]
            assert np.all(np.diff(real) == 1)  # consecutive steps
            assert np.all(owner[real] == owner[real[0]])  # of one episode
            assert np.all(idx[~m] == -1)
        # rtg with all-ones rewards = steps left in the episode, e.g. 1 on an episode's last step.
        ends = data.offsets[1:][owner[np.where(batch.mask, batch.indices, 0)]]
        left = np.where(batch.mask, ends - batch.indices, 0)
        np.testing.assert_allclose(batch.returns_to_go, left)


def test_segment_sampling_is_proportional_to_length() -> None:
    # Lengths 1, 3, 6 of 10 steps: DT draws episodes with p = 0.1, 0.3, 0.6 and a uniform start.
    eps = [
        episode(np.zeros(n + 1), np.zeros(n), np.zeros(n).tolist(), terminated=False)
        for n in (1, 3, 6)
    ]
    data = EpisodeSet.from_episodes(eps)
    n = 20000  # std of a frequency <= sqrt(0.25 / n) = 0.0035; the tolerance is 5.7 of those
    starts = first_real(SegmentSampler(data, 2, 1.0, np.random.default_rng(7)).sample(n))
    freq = np.bincount(data.episode_index[starts], minlength=3) / n
    np.testing.assert_allclose(freq, [0.1, 0.3, 0.6], atol=0.02)
    step_freq = np.bincount(starts, minlength=10)[4:] / n  # episode 3's starts: idx 4..9
    np.testing.assert_allclose(step_freq, np.full(6, 0.1), atol=0.02)
    # sample_by="episode": each trajectory equally likely.
    sampler = SegmentSampler(data, 2, 1.0, np.random.default_rng(7), sample_by="episode")
    freq = np.bincount(data.episode_index[first_real(sampler.sample(n))], minlength=3) / n
    np.testing.assert_allclose(freq, [1 / 3, 1 / 3, 1 / 3], atol=0.02)


def test_same_seed_same_batch(three: EpisodeSet) -> None:
    a = SegmentSampler(three, 3, SCALE, np.random.default_rng(42)).sample(32)
    b = SegmentSampler(three, 3, SCALE, np.random.default_rng(42)).sample(32)
    c = SegmentSampler(three, 3, SCALE, np.random.default_rng(43)).sample(32)
    for name in ("observations", "actions", "returns_to_go", "timesteps", "mask", "indices"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.indices, c.indices)


def test_segment_observation_normalisation_and_timestep_clip(three: EpisodeSet) -> None:
    sampler = SegmentSampler(
        three, 3, SCALE, np.random.default_rng(0),
        obs_mean=np.array([20.0]), obs_std=np.array([10.0]), max_ep_len=3,
    )  # fmt: skip
    batch = sampler.sample(400)
    row = int(np.flatnonzero(first_real(batch) == 5)[0])  # B's steps 2, 3, 4: obs 22 23 24
    np.testing.assert_allclose(batch.observations[row, :, 0], [0.2, 0.3, 0.4], rtol=1e-6)
    np.testing.assert_array_equal(batch.timesteps[row], [2, 2, 2])  # 3, 4 clipped to 3 - 1
    assert np.all(batch.observations[~batch.mask] == 0)  # padding is 0 after normalising


def test_frame_stacking_repeats_the_first_frame_at_an_episode_start() -> None:
    # 1x1 frames whose value is 1 + flat index: episode 0 = idx 0-1, episode 1 = idx 2-4.
    frames = np.arange(1, 6, dtype=np.uint8).reshape(5, 1, 1)
    data = EpisodeSet(
        observations=frames, actions=np.array([0, 1, 2, 3, 0]), rewards=np.zeros(5, np.float32),
        offsets=np.array([0, 2, 5]), terminated=np.array([True, False]),
        truncated=np.array([False, True]),
        final_observations=np.array([[[6]], [[7]]], np.uint8), frame_stack=3,
    )  # fmt: skip
    batch = SegmentSampler(data, 3, 1.0, np.random.default_rng(0), action_pad=-1).sample(200)
    assert batch.observations.shape == (200, 3, 3, 1, 1)
    assert batch.observations.dtype == np.uint8 and batch.actions.dtype == np.int64
    row = int(np.flatnonzero(first_real(batch) == 2)[0])  # episode 1, steps 0, 1, 2
    # Step 0: [3, 3, 3]; step 1: [3, 3, 4]; step 2: [3, 4, 5] — never episode 0's frames 1, 2.
    np.testing.assert_array_equal(
        batch.observations[row, :, :, 0, 0], [[3, 3, 3], [3, 3, 4], [3, 4, 5]]
    )
    row = int(np.flatnonzero(first_real(batch) == 1)[0])  # episode 0's last step, 2 pads
    np.testing.assert_array_equal(
        batch.observations[row, :, :, 0, 0], [[0] * 3, [0] * 3, [1, 1, 2]]
    )
    np.testing.assert_array_equal(batch.actions[row], [-1, -1, 1])


def test_to_torch_keeps_dtypes(three: EpisodeSet) -> None:
    """Every field of every batch kind, vector and uint8 frames alike: same dtype, same values
    (before, only three float/bool/int fields of a vector SegmentBatch were looked at, and frames
    turned float32 passed)."""
    torch = pytest.importorskip("torch")
    frames = EpisodeSet(
        observations=np.arange(1, 6, dtype=np.uint8).reshape(5, 1, 1),
        actions=np.array([0, 1, 2, 3, 0]), rewards=np.arange(5, dtype=np.float32),
        offsets=np.array([0, 2, 5]), terminated=np.array([True, False]),
        truncated=np.array([False, True]),
        final_observations=np.array([[[6]], [[7]]], np.uint8), frame_stack=2,
    )  # fmt: skip
    rng = np.random.default_rng(0)
    batches = [
        SegmentSampler(three, 3, SCALE, rng).sample(4),
        SegmentSampler(frames, 2, 1.0, rng).sample(4),
        PromptSampler(three, SCALE, rng, K=2).sample(3),
        TransitionSampler(three, rng).sample(4),
        TransitionSampler(frames, rng).sample(4),
    ]
    for batch in batches:
        moved = batch.to_torch("cpu")
        assert type(moved) is type(batch)
        for field in dataclasses.fields(batch):
            a, t = getattr(batch, field.name), getattr(moved, field.name)
            assert isinstance(t, torch.Tensor) and t.device.type == "cpu"
            assert t.dtype == getattr(torch, a.dtype.name), (type(batch).__name__, field.name)
            np.testing.assert_array_equal(t.numpy(), a)
    assert batches[1].to_torch().observations.dtype == torch.uint8  # frames stay uint8
    assert batches[4].to_torch().actions.dtype == torch.int64  # discrete actions stay int64


def test_segment_sampler_errors(three: EpisodeSet) -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(DataError, match="positive integer"):
        SegmentSampler(three, 0, SCALE, rng)
    with pytest.raises(DataError, match="rtg_scale"):
        SegmentSampler(three, 3, 0.0, rng)
    with pytest.raises(UnknownIdError, match="'left'"):
        SegmentSampler(three, 3, SCALE, rng, pad_side="lfet")
    with pytest.raises(UnknownIdError, match="sample_by"):
        SegmentSampler(three, 3, SCALE, rng, sample_by="return")
    with pytest.raises(DataError, match="both obs_mean and obs_std"):
        SegmentSampler(three, 3, SCALE, rng, obs_mean=np.zeros(1))
    with pytest.raises(DataError, match="observation_stats"):
        SegmentSampler(three, 3, SCALE, rng, obs_mean=np.zeros(2), obs_std=np.ones(2))
    with pytest.raises(DataError, match="batch_size"):
        SegmentSampler(three, 3, SCALE, rng).sample(0)


# ---------------------------------------------------------------------------- prompts
@pytest.fixture
def prompts() -> EpisodeSet:
    """Prompt set (K′ = 2, window "last" needs T >= 3):
    P0 idx 0-3:   obs 0 1 2 3,     rew 1 1 1 1 (return 4)
    P1 idx 4-7:   obs 10 11 12 13, rew 3 3 3 3 (return 12, the highest eligible)
    P2 idx 8-11:  obs 20 21 22 23, rew 0 1 0 1 (return 2, the lowest)
    P3 idx 12-13: obs 30 31,       rew 50 50   (return 100 but too short: skipped)
    """
    return EpisodeSet.from_episodes(
        [
            episode([0, 1, 2, 3, 4], [0] * 4, [1, 1, 1, 1], terminated=True),
            episode([10, 11, 12, 13, 14], [1] * 4, [3, 3, 3, 3], terminated=False),
            episode([20, 21, 22, 23, 24], [2] * 4, [0, 1, 0, 1], terminated=True),
            episode([30, 31, 32], [3] * 2, [50, 50], terminated=False),
        ]
    )


def prompt_episodes(batch: PromptBatch, data: EpisodeSet) -> list[int]:
    return data.episode_index[batch.indices[:, 0]].tolist()


def test_top_return_fixed_prompt_is_the_best_trajectorys_last_steps(prompts: EpisodeSet) -> None:
    sampler = PromptSampler(prompts, SCALE, np.random.default_rng(0), K=2)
    p = sampler.fixed()
    assert isinstance(p, PromptBatch)
    # P1 (T = 4): the 2 steps before its final step are steps 1, 2 (obs 11, 12).
    np.testing.assert_array_equal(p.observations[0, :, 0], [11, 12])
    np.testing.assert_array_equal(p.rewards[0], [3, 3])
    np.testing.assert_allclose(p.returns_to_go[0], [0.009, 0.006], rtol=1e-6)  # 3+3+3, 3+3
    np.testing.assert_array_equal(p.timesteps[0], [1, 2])
    np.testing.assert_array_equal(p.actions[0, :, 0], [1, 1])
    assert p.mask.all() and p.observations.shape == (1, 2, 1)
    np.testing.assert_array_equal(sampler.ranked(), [2, 0, 1])  # P3 skipped
    assert prompt_episodes(sampler.fixed(3), prompts) == [1, 0, 2]  # best first


def test_lowest_return_reproduces_the_reference_index_defect(prompts: EpisodeSet) -> None:
    sampler = PromptSampler(
        prompts, SCALE, np.random.default_rng(0), K=2, selection="lowest_return"
    )
    p = sampler.fixed()
    assert prompt_episodes(p, prompts) == [2]  # sorted_inds[-0] == sorted_inds[0]: the lowest
    np.testing.assert_array_equal(p.observations[0, :, 0], [21, 22])
    # Rows i = 0..4 take sorted_inds[-i] of [P2, P0, P1]: P2, P1, P0, P2, P1.
    assert prompt_episodes(sampler.sample(5), prompts) == [2, 1, 0, 2, 1]


def test_top_k_and_random_selection(prompts: EpisodeSet) -> None:
    top2 = PromptSampler(prompts, SCALE, np.random.default_rng(0), K=2, top_k=2).sample(200)
    assert set(prompt_episodes(top2, prompts)) == {0, 1}  # the two best eligible, both drawn
    rand = PromptSampler(prompts, SCALE, np.random.default_rng(0), K=2, selection="random")
    assert set(prompt_episodes(rand.sample(200), prompts)) == {0, 1, 2}
    picks = {
        prompt_episodes(rand.fixed(rng=np.random.default_rng(seed)), prompts)[0]
        for seed in range(20)
    }
    assert len(picks) > 1  # varies with the seed ...
    same = [rand.fixed(4, rng=np.random.default_rng(5)).indices for _ in range(2)]
    np.testing.assert_array_equal(*same)  # ... and not for a fixed one


def test_last_window_excludes_the_final_step(prompts: EpisodeSet) -> None:
    sampler = PromptSampler(prompts, SCALE, np.random.default_rng(1), K=2, selection="random")
    batch = sampler.sample(100)
    ends = prompts.offsets[1:][prompts.episode_index[batch.indices[:, 0]]]
    np.testing.assert_array_equal(batch.indices[:, -1], ends - 2)


def test_first_window_is_the_trajectory_opening(prompts: EpisodeSet) -> None:
    sampler = PromptSampler(
        prompts, SCALE, np.random.default_rng(1), K=2, selection="random", window="first"
    )
    batch = sampler.sample(100)
    starts = prompts.offsets[:-1][prompts.episode_index[batch.indices[:, 0]]]
    np.testing.assert_array_equal(batch.indices[:, 0], starts)
    np.testing.assert_array_equal(batch.indices[:, 1], starts + 1)
    np.testing.assert_array_equal(batch.timesteps[:, 0], 0)


def test_random_window_stays_inside_and_admits_exactly_k_steps(prompts: EpisodeSet) -> None:
    sampler = PromptSampler(
        prompts, SCALE, np.random.default_rng(2), K=2, selection="random", window="random"
    )
    assert sampler.ranked().tolist() == [2, 0, 1, 3]  # P3 (T = 2) now long enough
    batch = sampler.sample(400)
    owner = prompts.episode_index
    assert np.all(owner[batch.indices[:, 0]] == owner[batch.indices[:, 1]])
    assert np.all(np.diff(batch.indices, axis=1) == 1)
    assert set(batch.indices[owner[batch.indices[:, 0]] == 0, 0]) == {0, 1, 2}  # all starts


def test_multi_task_prompts(prompts: EpisodeSet, three: EpisodeSet) -> None:
    sampler = PromptSampler({"forward": prompts, "backward": three}, SCALE,
                            np.random.default_rng(0), K=2)  # fmt: skip
    assert sampler.tasks == ["forward", "backward"]
    # backward = the `three` set: B (return 10) is the best; its steps 2, 3 have obs 22, 23.
    np.testing.assert_array_equal(sampler.fixed(task="backward").observations[0, :, 0], [22, 23])
    np.testing.assert_array_equal(sampler.fixed(task="forward").observations[0, :, 0], [11, 12])
    with pytest.raises(DataError, match="pass task="):
        sampler.sample(4)
    with pytest.raises(UnknownIdError, match="did you mean 'forward'"):
        sampler.sample(4, task="forwad")


def test_prompt_errors(prompts: EpisodeSet) -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(DataError, match="shorter than the 5 steps") as err:
        PromptSampler(prompts, SCALE, rng, K=4)  # the longest episode has 4 steps
    assert "\n" not in str(err.value)
    with pytest.raises(UnknownIdError, match="top_return"):
        PromptSampler(prompts, SCALE, rng, K=2, selection="best")
    with pytest.raises(UnknownIdError):
        PromptSampler(prompts, SCALE, rng, K=2, window="middle")
    with pytest.raises(BenchError, match="positive integer"):
        PromptSampler(prompts, SCALE, rng, K=0)
    with pytest.raises(DataError, match="single prompt set"):
        PromptSampler(prompts, SCALE, rng, K=2).sample(2, task="forward")


# ---------------------------------------------------------------------------- transitions
def test_transitions_next_observation_and_terminated_at_episode_ends(three: EpisodeSet) -> None:
    # By flat index: next obs (A ends terminated → its final 13; B, C truncated → 25, 32).
    next_obs = [11, 12, 13, 21, 22, 23, 24, 25, 31, 32]
    terminated = [0, 0, 1, 0, 0, 0, 0, 0, 0, 0]  # only A's last step; B's and C's are timeouts
    obs = [10, 11, 12, 20, 21, 22, 23, 24, 30, 31]
    rewards = [1, 2, 3, 0, 0, 0, 0, 10, 2, 2]
    batch = TransitionSampler(three, np.random.default_rng(0)).sample(500)
    t = np.array([obs.index(o) for o in batch.observations[:, 0]])
    assert set(t) == set(range(10))
    np.testing.assert_array_equal(batch.next_observations[:, 0], np.take(next_obs, t))
    np.testing.assert_array_equal(batch.terminated, np.take(terminated, t).astype(bool))
    np.testing.assert_array_equal(batch.rewards, np.take(rewards, t))
    assert batch.terminated.dtype == np.bool_ and batch.actions.shape == (500, 1)
    again = TransitionSampler(three, np.random.default_rng(0)).sample(500)
    np.testing.assert_array_equal(again.observations, batch.observations)


def test_transitions_normalise_both_observations(three: EpisodeSet) -> None:
    sampler = TransitionSampler(
        three, np.random.default_rng(0), obs_mean=np.array([10.0]), obs_std=np.array([2.0])
    )
    batch = sampler.sample(100)
    # next obs is 1 above obs within an episode (step 10 → 11 is 0 → 0.5 after normalising).
    np.testing.assert_allclose(batch.next_observations - batch.observations, 0.5, rtol=1e-6)


def test_frame_stacked_transitions_end_on_the_final_frame() -> None:
    # One episode of 3 frames valued 1, 2, 3, final frame 9, frame_stack 2.
    data = EpisodeSet(
        observations=np.arange(1, 4, dtype=np.uint8).reshape(3, 1, 1),
        actions=np.zeros(3, np.int64), rewards=np.zeros(3, np.float32),
        offsets=np.array([0, 3]), terminated=np.array([True]), truncated=np.array([False]),
        final_observations=np.array([[[9]]], np.uint8), frame_stack=2,
    )  # fmt: skip
    batch = TransitionSampler(data, np.random.default_rng(0)).sample(100)
    want = {1: ([1, 1], [1, 2]), 2: ([1, 2], [2, 3]), 3: ([2, 3], [3, 9])}  # by newest frame
    for o, n, term in zip(
        batch.observations, batch.next_observations, batch.terminated, strict=True
    ):
        s, s2 = want[int(o[-1, 0, 0])]
        np.testing.assert_array_equal(o[:, 0, 0], s)
        np.testing.assert_array_equal(n[:, 0, 0], s2)
        assert term == (o[-1, 0, 0] == 3)

"""Vector-env collection: exact budgets, seeding, autoreset bookkeeping, episode flags."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.wrappers import FrameStackObservation, TimeLimit

from pldt_bench.data.collect import DEFAULT_N_ENVS, collect, random_policy
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.policy import BehaviourPolicy, PolicySpec
from pldt_bench.environments import make_task_env
from pldt_bench.errors import BenchError, DataError


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Small-batch inference is much faster on one thread next to the env (see collect)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# ---------------------------------------------------------------------------- stand-ins
class CountEnv(gym.Env):
    """obs = [episode number, t]; reward 1 per step; terminates at t == end (never if None).

    Makes the bookkeeping visible: a leaked autoreset step or a misplaced final observation shows
    up as a wrong t."""

    observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, end: int | None = None) -> None:
        self.end, self.episode, self.t = end, -1, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return np.array([self.episode, 0.0]), {}

    def step(self, action):
        self.t += 1
        done = self.end is not None and self.t >= self.end
        return np.array([self.episode, float(self.t)]), 1.0, done, False, {}


class FrameEnv(gym.Env):
    """Random 6x6 uint8 frames drawn from the env's generator; ends at random (p = 0.1)."""

    observation_space = spaces.Box(0, 255, (6, 6), np.uint8)
    action_space = spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.integers(0, 256, (6, 6), dtype=np.uint8), {}

    def step(self, action):
        frame = self.np_random.integers(0, 256, (6, 6), dtype=np.uint8)
        return frame, float(action), bool(self.np_random.random() < 0.1), False, {}


def hopper(max_steps: int = 1000):
    return lambda: gym.make("Hopper-v5", max_episode_steps=max_steps)


def sac_actor(seed: int = 0, obs_dim: int = 11, act_dim: int = 3) -> BehaviourPolicy:
    """A SAC-style actor (256-256) with random weights, made without touching torch's global RNG."""
    spec = PolicySpec("squashed_gaussian", (obs_dim,), act_dim,
                      action_low=(-1.0,) * act_dim, action_high=(1.0,) * act_dim)  # fmt: skip
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return BehaviourPolicy(spec)


def elementwise_policy(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Deterministic and row-wise exact: a batch of n gives the same rows as n batches of 1."""
    return np.tanh(0.5 * obs[:, :3] + np.sin(obs[:, 3:6])).astype(np.float32)


def lockstep_reference(env_fns, policy_fn, n_steps: int, seed: int) -> EpisodeSet:
    """The collection rules written as the plainest loop: n envs stepped in lockstep, each
    reset by hand when its episode ends, episodes kept in the order they finish."""
    n = len(env_fns)
    envs = [f() for f in env_fns]
    quota = [n_steps // n + (1 if i < n_steps % n else 0) for i in range(n)]
    rng = np.random.default_rng(seed)
    obs = [envs[i].reset(seed=seed + i)[0] for i in range(n)]
    current = [{"observations": [o], "actions": [], "rewards": []} for o in obs]
    done_eps, t = [], 0
    while t < max(quota):
        actions = policy_fn(np.stack(obs), rng)
        for i, env in enumerate(envs):
            o, r, term, trunc, _ = env.step(actions[i])
            if t >= quota[i]:
                continue
            ep = current[i]
            ep["actions"].append(actions[i])
            ep["rewards"].append(r)
            ep["observations"].append(o)
            if term or trunc or t == quota[i] - 1:  # the episode ends, or the env's share does
                ep["terminated"], ep["truncated"] = bool(term), not term
                done_eps.append(ep)
                o, _ = env.reset()
                current[i] = {"observations": [o], "actions": [], "rewards": []}
            obs[i] = o
        t += 1
    for env in envs:
        env.close()
    eps = []
    for ep in done_eps:
        o = np.asarray(ep["observations"], dtype=np.float32)
        a = np.asarray(ep["actions"], dtype=np.float32)
        eps.append({**ep, "observations": o, "actions": a})
    return EpisodeSet.from_episodes(eps)


# ---------------------------------------------------------------------------- tests
def test_exact_budget_and_shares() -> None:
    ds = collect([hopper(25)] * 3, None, 1001, seed=0)
    assert ds.n_steps == 1001
    assert ds.observations.dtype == np.float32 and ds.observations.shape == (1001, 11)
    assert ds.actions.dtype == np.float32 and np.abs(ds.actions).max() <= 1.0
    assert ds.lengths.max() <= 25
    assert ds.metadata["n_envs"] == 3 and ds.metadata["seed"] == 0
    # Fewer steps than envs: only the envs that contribute are run.
    assert collect([hopper()] * 4, None, 3, seed=0).n_steps == 3


def test_matches_lockstep_plain_loop_byte_for_byte() -> None:
    """Stochastic SAC-style sampling, episodes ending by falls and by the time limit, and the
    budget: the vector-env bookkeeping must give exactly what the plain loop gives."""
    policy = sac_actor(1)

    def act(obs, rng):
        return policy.act(obs, rng, deterministic=False)

    fns = [hopper(40)] * 3
    ds = collect(fns, act, 700, seed=5)
    ref = lockstep_reference(fns, act, 700, seed=5)
    np.testing.assert_array_equal(ds.lengths, ref.lengths)
    np.testing.assert_array_equal(ds.returns, ref.returns)
    assert ds.checksum() == ref.checksum()
    assert ds.terminated.any() and ds.truncated.any()


def test_returns_match_single_env_rollouts() -> None:
    """Each env's episodes are what a one-env loop with the same reset seed produces."""
    n, n_steps, seed = 3, 900, 11
    ds = collect([hopper(60)] * n, elementwise_policy, n_steps, seed)
    expected = []
    for i in range(n):
        env = hopper(60)()
        obs, _ = env.reset(seed=seed + i)
        ret, left = 0.0, n_steps // n
        while left:
            action = elementwise_policy(obs[None], np.random.default_rng())[0]
            obs, r, term, trunc, _ = env.step(action)
            ret += np.float32(r)
            left -= 1
            if term or trunc or not left:
                expected.append((ret, term))
                ret = 0.0
                obs, _ = env.reset()
        env.close()
    got = sorted(zip(ds.returns.tolist(), ds.terminated.tolist(), strict=True))
    want = sorted((float(r), bool(t)) for r, t in expected)
    assert len(got) == len(want)
    np.testing.assert_allclose([g[0] for g in got], [w[0] for w in want], rtol=1e-6)
    assert [g[1] for g in got] == [w[1] for w in want]


def test_same_seed_same_checksum_other_seed_differs() -> None:
    policy = sac_actor(2)

    def act(obs, rng):
        return policy.act(obs, rng, deterministic=False)

    a = collect([hopper()] * 2, act, 300, seed=3)
    b = collect([hopper()] * 2, act, 300, seed=3)
    c = collect([hopper()] * 2, act, 300, seed=4)
    assert a.checksum() == b.checksum()
    assert a.checksum() != c.checksum()


def test_no_autoreset_step_leaks_and_final_observations() -> None:
    """CountEnv: every episode must read t = 0, 1, ..., L-1 with final observation t = L."""
    fns = [lambda: TimeLimit(CountEnv(end=7), 5), lambda: CountEnv(end=3)]
    ds = collect(fns, None, 41, seed=0)
    for i in range(ds.n_episodes):
        ep = ds.episode(i)
        np.testing.assert_array_equal(ep.observations[:, 1], np.arange(len(ep)))
        assert ep.final_observation[1] == len(ep)
        assert len(np.unique(ep.observations[:, 0])) == 1  # one episode number throughout
    np.testing.assert_array_equal(ds.returns, ds.lengths)  # reward 1 per real step only
    # env 0 (21 steps): TimeLimit(5) cuts every episode, the 21st step starts a budget-cut one.
    # env 1 (20 steps): terminates every 3 steps, the last 2 steps are cut by the budget.
    assert sorted(ds.lengths.tolist()) == sorted([5] * 4 + [1] + [3] * 6 + [2])
    assert int(ds.terminated.sum()) == 6 and int(ds.truncated.sum()) == 6
    # Ordered by when they finished: the budget-cut episodes come last.
    assert ds.truncated[-2:].all() and sorted(ds.lengths[-2:].tolist()) == [1, 2]


def test_terminal_on_the_time_limits_last_step_is_terminated() -> None:
    ds = collect([lambda: TimeLimit(CountEnv(end=5), 5)], None, 10, seed=0)
    assert ds.terminated.tolist() == [True, True]
    assert ds.truncated.tolist() == [False, False]


def test_random_actions_from_the_generator() -> None:
    space = spaces.Box(np.array([-2.0, 0.0]), np.array([2.0, 0.5]), dtype=np.float32)
    draw = random_policy(space)
    a = draw(np.zeros((1000, 1)), np.random.default_rng(0))
    assert a.shape == (1000, 2) and a.dtype == np.float32
    assert (a >= space.low).all() and (a <= space.high).all()
    np.testing.assert_array_equal(a, draw(np.zeros((1000, 1)), np.random.default_rng(0)))
    np.testing.assert_allclose(a.mean(axis=0), [0.0, 0.25], atol=0.05)
    # Drawn from the generator passed in: another seed gives other actions, and the generator
    # advances (before, a policy with a generator of its own passed).
    assert not np.array_equal(a, draw(np.zeros((1000, 1)), np.random.default_rng(1)))
    gen = np.random.default_rng(0)
    assert not np.array_equal(draw(np.zeros((8, 1)), gen), draw(np.zeros((8, 1)), gen))
    pick = random_policy(spaces.Discrete(3, start=1))
    d = pick(np.zeros((300, 1)), np.random.default_rng(0))
    assert d.dtype == np.int64 and set(np.unique(d)) == {1, 2, 3}
    np.testing.assert_array_equal(d, pick(np.zeros((300, 1)), np.random.default_rng(0)))
    assert not np.array_equal(d, pick(np.zeros((300, 1)), np.random.default_rng(1)))
    ds = collect([lambda: gym.make("CartPole-v1")] * 2, None, 200, seed=0)
    assert ds.actions.dtype == np.int64 and set(np.unique(ds.actions)) == {0, 1}
    with pytest.raises(BenchError, match="bounded"):
        random_policy(spaces.Box(-np.inf, np.inf, (2,)))


def test_newest_frame_storage_rebuilds_the_envs_stacks() -> None:
    """Stored single frames + "repeat the first frame at the episode start" = the env's stack
    (FrameStackObservation pads with the reset frame by default, as atari_dt does)."""
    fns = [lambda: TimeLimit(FrameStackObservation(FrameEnv(), 4), 12)] * 2
    full = collect(fns, None, 300, seed=1)
    single = collect(fns, None, 300, seed=1, store_obs=lambda o: o[:, -1], frame_stack=4)
    assert single.observations.shape == (300, 6, 6) and single.frame_stack == 4
    assert full.observations.shape == (300, 4, 6, 6)
    np.testing.assert_array_equal(single.offsets, full.offsets)
    for i in range(single.n_episodes):
        a, b = single.offsets[i], single.offsets[i + 1]
        t = np.arange(b - a)
        idx = a + np.maximum(t[:, None] + np.arange(-3, 1), 0)  # (T, 4), oldest first
        np.testing.assert_array_equal(single.observations[idx], full.observations[a:b])
        np.testing.assert_array_equal(single.final_observations[i], full.final_observations[i][-1])


def test_collect_from_a_task_id() -> None:
    """A task id gives n_envs copies of that task's evaluation env (DEFAULT_N_ENVS by default):
    the same data as factories of make_task_env for it (before, only the step count was checked,
    and a task id collected on another task's env passed)."""
    ds = collect("hopper-medium", None, 120, seed=0, n_envs=2)
    assert ds.n_steps == 120 and ds.metadata["n_envs"] == 2
    assert ds.observations.shape == (120, 11) and ds.actions.shape == (120, 3)
    by_hand = collect([lambda: make_task_env("hopper-medium")] * 2, None, 120, seed=0)
    assert ds.checksum() == by_hand.checksum()
    np.testing.assert_array_equal(ds.observations, by_hand.observations)
    assert collect("hopper-medium", None, 16, seed=0).metadata["n_envs"] == DEFAULT_N_ENVS


def test_bad_input_raises_with_the_fix() -> None:
    with pytest.raises(BenchError, match="positive integer"):
        collect([hopper()], None, 0, seed=0)
    with pytest.raises(BenchError, match="n_envs=3"):
        collect([hopper()] * 2, None, 10, seed=0, n_envs=3)
    with pytest.raises(DataError, match="expected"):
        collect([hopper()], lambda o, rng: np.zeros((len(o), 2)), 10, seed=0)

"""BC: it clones an expert on a task it must solve, its policy normalises like the sampler,
discrete frames work, seeds reproduce, checkpoints round-trip, configs name typos."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pldt_bench.algos.base import TaskInfo, config_from_mapping
from pldt_bench.algos.bc import BC, BCConfig
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.transforms import observation_stats
from pldt_bench.errors import BenchError

torch.set_num_threads(1)
T = 20  # steps per episode of the point task


# ---------------------------------------------------------------------------- a 1-D point task
# Position x, action a ∈ [-1, 1], x' = clip(x + 0.25 a, ±1.5), reward 1 - |x|; the expert steers
# to 0 with a = clip(-2x). The agent observes 4x + 2, so a policy that forgot to normalise its
# observations the way the sampler does would steer to the wrong place.
def expert(x: np.ndarray) -> np.ndarray:
    return np.clip(-2.0 * x, -1.0, 1.0)


def observe(x: np.ndarray) -> np.ndarray:
    return (4.0 * x + 2.0).astype(np.float32)


def step(x: np.ndarray, a: np.ndarray) -> np.ndarray:
    return np.clip(x + 0.25 * a, -1.5, 1.5)


def point_data(n_episodes: int = 40, seed: int = 0) -> tuple[EpisodeSet, TaskInfo]:
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        x = rng.uniform(-1, 1, size=(1,))
        obs, acts, rews = [], [], []
        for _ in range(T):
            a = expert(x)
            obs.append(observe(x))
            acts.append(a)
            rews.append(1.0 - abs(x[0]))
            x = step(x, a)
        obs.append(observe(x))
        episodes.append(
            dict(
                observations=np.array(obs),
                actions=np.array(acts, np.float32),
                rewards=np.array(rews),
                terminated=False,
                truncated=True,
            )
        )
    data = EpisodeSet.from_episodes(episodes)
    stats = observation_stats(data)
    task = TaskInfo(
        "point", (1,), 1, False, T, 1.0, (20.0,), obs_mean=stats.mean, obs_std=stats.std
    )
    return data, task


def rollout_return(act, n: int = 50, seed: int = 1) -> float:
    """Mean return of ``act(observations) -> actions`` over n episodes of the point task."""
    x = np.random.default_rng(seed).uniform(-1, 1, size=(n, 1))
    ret = np.zeros(n)
    for _ in range(T):
        ret += 1.0 - np.abs(x[:, 0])
        x = step(x, act(observe(x)))
    return float(ret.mean())


def train(agent: BC, data: EpisodeSet, n: int, batch_size: int = 256, seed: int = 0) -> list[float]:
    sampler = agent.make_sampler(data, np.random.default_rng(seed))
    return [agent.update(sampler.sample(batch_size), i)["loss"] for i in range(n)]


# ---------------------------------------------------------------------------- continuous
def test_bc_clones_the_expert_and_reaches_its_return() -> None:
    data, task = point_data()
    agent = BC(task, BCConfig(), seed=0)  # CORL's defaults: 256-256, Adam 3e-4, batch 256
    losses = train(agent, data, 150)
    assert np.mean(losses[-10:]) < 0.1 * losses[0]  # the loss goes down
    policy = agent.policy()
    policy.reset(101, target_return=0.0)
    x = np.linspace(-1, 1, 101)[:, None]
    actions = policy.act(observe(x), None)
    assert actions.shape == (101, 1) and actions.dtype == np.float32
    assert np.mean((actions - expert(x)) ** 2) < 0.01  # the expert's action variance is ~0.4
    bc_return = rollout_return(lambda o: policy.act(o, None))
    expert_return = rollout_return(lambda o: expert((o - 2.0) / 4.0))
    idle_return = rollout_return(lambda o: np.zeros_like(o))
    assert idle_return < 0.7 * expert_return  # the task is not solved by doing nothing
    assert bc_return >= 0.9 * expert_return


def test_policy_normalises_like_the_sampler() -> None:
    data, task = point_data(n_episodes=4)
    agent = BC(task, BCConfig(hidden_dim=8), seed=0)
    batch = agent.make_sampler(data, np.random.default_rng(0)).sample(16)
    # The sampler's normalised observations, denormalised, fed to the policy: same actions.
    obs_raw = batch.observations * task.obs_std + task.obs_mean
    policy = agent.policy()
    policy.reset(16, 0.0)
    with torch.no_grad():
        direct = agent.net(torch.as_tensor(batch.observations)).numpy()
    np.testing.assert_allclose(policy.act(obs_raw, None), direct, atol=1e-5)


def test_top_fraction_trains_on_the_best_episodes() -> None:
    data, task = point_data(n_episodes=10)
    agent = BC(task, BCConfig(top_fraction=0.3), seed=0)
    kept = agent.make_sampler(data, np.random.default_rng(0)).ep
    np.testing.assert_array_equal(np.sort(kept.returns), np.sort(data.returns)[-3:])


def test_same_seed_same_weights_other_seed_differs() -> None:
    data, task = point_data(n_episodes=4)
    cfg = BCConfig(hidden_dim=32, batch_size=16)
    a, b, c = BC(task, cfg, 3), BC(task, cfg, 3), BC(task, cfg, 4)
    for agent in (a, b, c):
        train(agent, data, 3, batch_size=16)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


@pytest.mark.parametrize("top_fraction", [1.0, 0.5])
def test_reward_timing_blind_holds_bc_trains_the_same_on_delayed_and_interval_rewards(
    top_fraction: float,
) -> None:
    """BC's ``reward_timing_blind`` (a reward-variant table names it a control) is a fact:
    the same weights from dense, delayed and every-5-steps rewards, top_fraction or not."""
    from pldt_bench.data.transforms import delayed_rewards, interval_rewards

    data, task = point_data(n_episodes=8)
    cfg = BCConfig(hidden_dim=16, batch_size=16, top_fraction=top_fraction)
    states = []
    for d in (data, delayed_rewards(data), interval_rewards(data, 5)):
        assert d is data or not np.array_equal(d.rewards, data.rewards)
        agent = BC(task, cfg, 0)
        train(agent, d, 5, batch_size=16)
        states.append(agent.state_dict())
    assert BC.reward_timing_blind
    assert all(torch.equal(s[k], states[0][k]) for s in states[1:] for k in s)


def test_save_load_round_trip(tmp_path) -> None:
    data, task = point_data(n_episodes=4)
    cfg = BCConfig(hidden_dim=32)
    agent = BC(task, cfg, 0)
    train(agent, data, 5, batch_size=32)
    agent.save(tmp_path / "bc")
    other = BC(task, cfg, 1)
    obs = observe(np.linspace(-1, 1, 7)[:, None])
    p1, p2 = agent.policy(), other.policy()
    assert not np.allclose(p1.act(obs, None), p2.act(obs, None))
    other.load(tmp_path / "bc")
    np.testing.assert_array_equal(p1.act(obs, None), other.policy().act(obs, None))


# ---------------------------------------------------------------------------- discrete (Atari)
def frame_data(n_actions: int = 4, seed: int = 0) -> tuple[EpisodeSet, TaskInfo]:
    """Episodes of noisy 84×84 frames whose brightness names the expert's action."""
    rng = np.random.default_rng(seed)
    episodes = []
    for k in range(n_actions):
        frames = np.clip(50 * k + 20 + rng.integers(0, 20, size=(7, 84, 84)), 0, 255).astype(
            np.uint8
        )
        episodes.append(
            dict(
                observations=frames,
                actions=np.full(6, k, np.int64),
                rewards=np.zeros(6),
                terminated=True,
                truncated=False,
            )
        )
    data = EpisodeSet.from_episodes(episodes, frame_stack=4)
    task = TaskInfo("frames", (4, 84, 84), n_actions, True, 100, 1.0, (1.0,))
    return data, task


def test_discrete_bc_on_frames() -> None:
    data, task = frame_data()
    agent = BC(task, BCConfig(hidden_dim=64, lr=1e-3), seed=0)
    batch = agent.make_sampler(data, np.random.default_rng(0)).sample(8)
    assert batch.observations.shape == (8, 4, 84, 84) and batch.observations.dtype == np.uint8
    assert agent.net(torch.as_tensor(batch.observations)).shape == (8, 4)
    losses = [agent.update(batch, i)["loss"] for i in range(30)]
    assert np.all(np.isfinite(losses))
    assert losses[-1] < 0.5 * losses[0]
    policy = agent.policy()
    policy.reset(3, 0.0)
    actions = policy.act(batch.observations[:3], None)
    assert actions.shape == (3,) and actions.dtype == np.int64
    assert np.all((actions >= 0) & (actions < 4))
    np.testing.assert_array_equal(actions, batch.actions[:3])  # it has learnt the labels


# ---------------------------------------------------------------------------- configuration
def test_config_from_mapping_names_the_unknown_hyperparameter() -> None:
    with pytest.raises(BenchError, match=r"agents/bc\.toml.*'hiden'"):
        config_from_mapping(BCConfig, {"lr": 1e-3, "hiden": 3}, "agents/bc.toml")
    assert config_from_mapping(BCConfig, {"lr": 1e-3}, "agents/bc.toml").lr == 1e-3
    with pytest.raises(BenchError, match="top_fraction"):
        config_from_mapping(BCConfig, {"top_fraction": 0.0}, "agents/bc.toml")

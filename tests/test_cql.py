"""CQL: the conservative gap has the right sign, TD targets stop only at terminals, losses go
down, the discrete variant runs on frames, seeds reproduce, checkpoints round-trip."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from conftest import hopper_episodes

from pldt_bench.algos.base import TaskInfo, config_from_mapping
from pldt_bench.algos.cql import CQL, CQLConfig
from pldt_bench.algos.registry import config_for, make_agent
from pldt_bench.catalog import get_task
from pldt_bench.catalog.agents import load_card
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.samplers import TransitionBatch
from pldt_bench.data.transforms import observation_stats
from pldt_bench.errors import BenchError
from pldt_bench.training import TrainConfig
from pldt_bench.training import train as train_run

torch.set_num_threads(1)
T = 20
SMALL = CQLConfig(hidden_dim=64, n_hidden_layers=2, batch_size=64, cql_n_actions=4)


def point_data(
    n_episodes: int = 40, noise: float = 0.3, seed: int = 0
) -> tuple[EpisodeSet, TaskInfo]:
    """1-D point task (x' = clip(x + 0.25 a, ±1.5), reward 1 - |x|) driven by a noisy expert
    a = clip(-2x + noise); observed as 4x + 2; episodes truncated after T steps."""
    rng = np.random.default_rng(seed)
    episodes = []
    for _ in range(n_episodes):
        x = rng.uniform(-1, 1, size=(1,))
        obs, acts, rews = [], [], []
        for _ in range(T):
            a = np.clip(-2.0 * x + noise * rng.standard_normal(1), -1.0, 1.0)
            obs.append(4.0 * x + 2.0)
            acts.append(a)
            rews.append(1.0 - abs(x[0]))
            x = np.clip(x + 0.25 * a, -1.5, 1.5)
        obs.append(4.0 * x + 2.0)
        episodes.append(
            dict(
                observations=np.array(obs, np.float32),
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


def train(agent: CQL, data: EpisodeSet, n: int, seed: int = 0) -> list[dict[str, float]]:
    sampler = agent.make_sampler(data, np.random.default_rng(seed))
    return [agent.update(sampler.sample(agent.config.batch_size), i) for i in range(n)]


def mean_q(agent: CQL, obs: np.ndarray, actions: np.ndarray) -> float:
    with torch.no_grad():
        return agent.critic(torch.as_tensor(obs), torch.as_tensor(actions)).mean().item()


# ---------------------------------------------------------------------------- continuous
@pytest.mark.slow
def test_conservative_gap_data_actions_above_random_actions() -> None:
    """After training, Q(s, a_data) > Q(s, a_uniform) with the penalty; without it (α = 0, plain
    offline SAC) the same data gives no such gap — so the test fails if the penalty's sign or
    its action sets are wrong."""
    data, task = point_data()
    obs = (data.observations - task.obs_mean) / task.obs_std
    uniform = np.random.default_rng(5).uniform(-1, 1, size=data.actions.shape).astype(np.float32)
    gaps = {}
    for alpha in (10.0, 0.0):
        agent = CQL(task, dataclasses.replace(SMALL, cql_alpha=alpha), seed=0)
        metrics = train(agent, data, 300)
        assert all(math.isfinite(v) for m in metrics for v in m.values())
        gaps[alpha] = mean_q(agent, obs, data.actions) - mean_q(agent, obs, uniform)
        if alpha:
            assert metrics[0]["cql_penalty"] > 0  # unseen actions look as good as the data at init
            losses = [m["loss"] for m in metrics]
            assert np.mean(losses[-20:]) < np.mean(losses[:20])  # the loss goes down
            assert np.mean([m["cql_penalty"] for m in metrics[-20:]]) < metrics[0]["cql_penalty"]
    assert gaps[10.0] > 0.3
    assert gaps[10.0] > gaps[0.0] + 0.3


def constant_critic_(critic: torch.nn.Module, value: float) -> None:
    """Make every head of ``critic`` output ``value`` (zero last-layer weights, bias = value)."""
    for seq in critic.children():
        last = [m for m in seq.modules() if isinstance(m, torch.nn.Linear)][-1]
        torch.nn.init.zeros_(last.weight)
        torch.nn.init.constant_(last.bias, value)


def test_td_target_bootstraps_everywhere_but_at_terminals() -> None:
    task = TaskInfo("t", (3,), 2, False, 10, 1.0, (1.0,))
    agent = CQL(task, CQLConfig(hidden_dim=16, discount=0.9), seed=0)
    constant_critic_(agent.critic_target, 5.0)
    batch = TransitionBatch(
        observations=np.zeros((3, 3), np.float32), actions=np.zeros((3, 2), np.float32),
        rewards=np.array([1.0, 2.0, -1.0], np.float32), next_observations=np.ones((3, 3), np.float32),
        terminated=np.array([True, False, False]),  # the 2nd and 3rd may be truncations: bootstrap
    ).to_torch()  # fmt: skip
    np.testing.assert_allclose(
        agent.td_target(batch).numpy(), [1.0, 2.0 + 4.5, -1.0 + 4.5], rtol=1e-6
    )
    # The entropy backup subtracts α·log π(a'|s') — nothing at a terminal.
    ent = CQL(task, CQLConfig(hidden_dim=16, discount=0.9, backup_entropy=True), seed=0)
    constant_critic_(ent.critic_target, 5.0)
    out = ent.td_target(batch, alpha=1.0).numpy()
    assert out[0] == pytest.approx(1.0) and out[1] != pytest.approx(6.5)


def test_reward_normalisation_uses_the_return_range() -> None:
    data, task = point_data(n_episodes=6)
    agent = CQL(task, dataclasses.replace(SMALL, normalize_reward=True), seed=0)
    agent.make_sampler(data, np.random.default_rng(0))
    spread = data.returns.max() - data.returns.min()
    assert agent.reward_scale == pytest.approx(T / spread)  # CORL: r · 1000 / (max − min)
    same = data.with_rewards(np.ones(data.n_steps))
    with pytest.raises(BenchError, match="normalize_reward = false"):
        agent.make_sampler(same, np.random.default_rng(0))


def test_variants_run_and_stay_finite() -> None:
    """Lagrange weight, max backup, entropy backup, no importance sampling, BC warm-up."""
    data, task = point_data(n_episodes=6)
    cfg = dataclasses.replace(
        SMALL, hidden_dim=16, batch_size=16, cql_lagrange=True, cql_target_action_gap=5.0,
        cql_max_target_backup=True, backup_entropy=True, cql_importance_sample=False, bc_steps=2,
        auto_entropy=False, alpha_multiplier=0.2, orthogonal_init=False,
    )  # fmt: skip
    agent = CQL(task, cfg, seed=0)
    metrics = train(agent, data, 4)
    assert all(math.isfinite(v) for m in metrics for v in m.values())
    assert metrics[0]["alpha_prime"] == pytest.approx(math.e)  # CORL: log α′ starts at 1
    # The gap is below its target of 5, so the dual step lowers α′.
    assert metrics[-1]["alpha_prime"] < metrics[0]["alpha_prime"]
    assert all(m["alpha"] == 0.2 for m in metrics)


def test_actor_log_prob_matches_torchs_tanh_gaussian() -> None:
    """Our explicit-generator sampler gives the log-density torch's TanhTransform gives, for the
    sample itself and for given (dataset) actions; scaled bounds subtract log(scale) per dim."""
    from torch.distributions import Normal, TanhTransform, TransformedDistribution

    task = TaskInfo("t", (3,), 2, False, 10, 1.0, (1.0,), action_low=-2.0, action_high=2.0)
    actor = CQL(task, CQLConfig(hidden_dim=16, orthogonal_init=False), seed=0).actor
    with torch.no_grad():
        actor.net[-1].weight.normal_(0, 1, generator=torch.Generator().manual_seed(1))
        obs = torch.randn(5, 3, generator=torch.Generator().manual_seed(2))
        actions, log_pi = actor(obs, torch.Generator().manual_seed(3))
        mean, log_std = actor._mean_log_std(obs)
        dist = TransformedDistribution(Normal(mean, log_std.exp()), TanhTransform())
        expected = dist.log_prob(actions / 2.0).sum(-1) - 2 * math.log(2.0)
        assert actions.abs().max() <= 2.0
        np.testing.assert_allclose(log_pi.numpy(), expected.numpy(), rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(
            actor.log_prob(obs, actions).numpy(), expected.numpy(), rtol=1e-3, atol=1e-3
        )


def test_policy_is_the_deterministic_mean_within_bounds() -> None:
    data, task = point_data(n_episodes=4)
    agent = CQL(task, dataclasses.replace(SMALL, hidden_dim=16), seed=0)
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(0)))
    obs = data.observations[:5]
    actions = agent.policy().act(obs, None)
    assert actions.shape == (5, 1) and np.all(np.abs(actions) <= 1.0)
    with torch.no_grad():
        norm = torch.as_tensor((obs - task.obs_mean) / task.obs_std)
        mean = agent.actor.net(norm).chunk(2, -1)[0]
    np.testing.assert_allclose(actions, torch.tanh(mean).numpy(), atol=1e-6)


def test_same_seed_same_weights_other_seed_differs() -> None:
    data, task = point_data(n_episodes=4)
    cfg = dataclasses.replace(SMALL, hidden_dim=16, batch_size=16)
    a, b, c = CQL(task, cfg, 7), CQL(task, cfg, 7), CQL(task, cfg, 8)
    for agent in (a, b, c):
        train(agent, data, 3)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert set(sa) == set(sb)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not torch.equal(sa["actor.net.0.weight"], sc["actor.net.0.weight"])


def test_save_load_round_trip(tmp_path) -> None:
    data, task = point_data(n_episodes=4)
    cfg = dataclasses.replace(SMALL, hidden_dim=16, batch_size=16)
    agent = CQL(task, cfg, 0)
    train(agent, data, 3)
    agent.save(tmp_path / "cql")
    other = CQL(task, cfg, 1)
    other.load(tmp_path / "cql")
    obs = data.observations[:6]
    np.testing.assert_array_equal(agent.policy().act(obs, None), other.policy().act(obs, None))
    loaded = other.state_dict()
    assert all(torch.equal(v, loaded[k]) for k, v in agent.state_dict().items())


def test_resume_through_the_trainer_is_exact(tmp_path) -> None:
    """5 + 5 updates == 10 straight: the trainer checkpoints the generator CQL samples from
    (declared by CQL.generators()), under the name checkpoints have always used for it."""

    task, data = get_task("hopper-medium"), hopper_episodes(n=3, steps=25)
    tiny = {"hidden_dim": 16, "n_hidden_layers": 2, "batch_size": 8, "cql_n_actions": 3}
    agents = [make_agent("cql", task, data, 0, tiny) for _ in range(3)]
    assert agents[0].generators() == {"gen": agents[0].gen}

    def run(agent: CQL, steps: int, name: str) -> None:
        cfg = TrainConfig(
            steps=steps, eval_every=5, eval_episodes=1, log_every=5, eval_max_episode_steps=5
        )
        train_run(agent, data, task, cfg, tmp_path / name, progress=False)

    run(agents[0], 10, "straight")
    run(agents[1], 5, "resumed")
    state = torch.load(tmp_path / "resumed/checkpoints/step_00000005/trainer.pt", weights_only=True)
    assert list(json.loads(state["numpy_generators"])) == ["['sampler'].rng"]
    assert list(state["torch_generators"]) == ["['agent'].gen"]
    run(agents[2], 10, "resumed")
    a, b = agents[0].state_dict(), agents[2].state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


# ---------------------------------------------------------------------------- discrete (Atari)
def frame_batch(n_actions: int = 4, batch_size: int = 8) -> tuple[TransitionBatch, TaskInfo]:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(batch_size, 4, 84, 84), dtype=np.uint8)
    batch = TransitionBatch(
        observations=frames, actions=rng.integers(0, n_actions, batch_size),
        rewards=rng.uniform(-3, 3, batch_size).astype(np.float32),
        next_observations=np.roll(frames, 1, axis=0), terminated=np.arange(batch_size) == 0,
    )  # fmt: skip
    return batch, TaskInfo("frames", (4, 84, 84), n_actions, True, 100, 1.0, (1.0,))


def test_discrete_cql_on_frames() -> None:
    batch, task = frame_batch()
    cfg = CQLConfig(
        hidden_dim=64,
        q_lr=1e-3,
        cql_alpha=1.0,
        tau=1.0,
        target_update_period=8000,
        clip_reward=True,
    )
    agent = CQL(task, cfg, seed=0)
    assert agent.q(torch.as_tensor(batch.observations)).shape == (8, 4)
    metrics = [agent.update(batch, i) for i in range(15)]
    assert all(math.isfinite(v) for m in metrics for v in m.values())
    assert metrics[0]["cql_penalty"] > 0  # log-sum-exp over 4 actions ≥ any one of them
    assert metrics[-1]["loss"] < 0.5 * metrics[0]["loss"]
    policy = agent.policy()
    policy.reset(8, 0.0)
    actions = policy.act(batch.observations, None)
    assert actions.shape == (8,) and actions.dtype == np.int64
    assert np.all((actions >= 0) & (actions < 4))
    # Conservative: the data action now has the highest Q in most states.
    assert np.mean(actions == batch.actions) >= 0.75


def test_discrete_td_target_is_double_dqn_with_clipped_rewards() -> None:
    batch, task = frame_batch()
    agent = CQL(task, CQLConfig(hidden_dim=16, discount=0.5, clip_reward=True), seed=0)
    torch.nn.init.zeros_(agent.q_target.head.weight)
    with torch.no_grad():
        agent.q_target.head.bias.copy_(torch.tensor([1.0, 2.0, 3.0, 4.0]))
    b = batch.to_torch()
    with torch.no_grad():
        best = agent.q(b.next_observations).argmax(-1)  # the online net picks the action
    expected = np.clip(batch.rewards, -1, 1) + 0.5 * (~batch.terminated) * (best.numpy() + 1.0)
    np.testing.assert_allclose(agent.td_target(b).numpy(), expected, rtol=1e-6)


def test_target_network_is_copied_on_its_period() -> None:
    batch, task = frame_batch()
    agent = CQL(task, CQLConfig(hidden_dim=16, tau=1.0, target_update_period=2), seed=0)
    before = agent.q_target.head.weight.clone()
    agent.update(batch, 0)  # step 0: no copy yet
    assert torch.equal(agent.q_target.head.weight, before)
    agent.update(batch, 1)  # step 1: (1 + 1) % 2 == 0 → hard copy
    assert torch.equal(agent.q_target.head.weight, agent.q.head.weight)


# ---------------------------------------------------------------------------- configuration
def test_config_errors_name_the_hyperparameter() -> None:
    # Unknown names are checked once, by the card layer, which names the table and the fix.
    with pytest.raises(BenchError, match=r"agents/cql\.toml\) --set: unknown .*'cql_alhpa'"):
        config_for(load_card("cql"), get_task("hopper-medium"), {"cql_alhpa": 5.0})
    with pytest.raises(BenchError, match="tau"):
        config_from_mapping(CQLConfig, {"tau": 0.0}, "agents/cql.toml")
    images = TaskInfo("f", (4, 84, 84), 2, False, 10, 1.0, (1.0,))
    with pytest.raises(BenchError, match="vector observations"):
        CQL(images, CQLConfig(), 0)

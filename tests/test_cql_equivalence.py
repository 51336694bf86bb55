"""CQL's batched update (issue 17: the critic ensemble in one pass, actor outputs shared by the
sampled actions, one backward, fused Adam) computes what the update computed before it.

``reference_update`` is a copy of ``CQL._update_continuous`` and ``CQL.td_target`` as they were
at pldt_bench@60f5011 (each critic its own nn.Sequential forward, the actor network run on every
sampled state, three backward passes, torch's for-loop Adam). Same seed → the same initial
weights, the same random draws (the generator's state is compared after every update) and the
same updates to float tolerance, over several updates; so a stored config hash keeps its
numbers."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
import torch

from pldt_bench.algos import ensemble
from pldt_bench.algos.base import TaskInfo
from pldt_bench.algos.cql import CQL, CQLConfig, update_target
from pldt_bench.data.samplers import TransitionBatch

torch.set_num_threads(1)
TASK = TaskInfo("t", (5,), 3, False, 50, 1.0, (1.0,))
BASE = CQLConfig(hidden_dim=32, n_hidden_layers=2, batch_size=16, cql_n_actions=4)


def old_critic(agent: CQL, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    x = torch.cat([obs, actions], dim=-1)
    return torch.stack([agent.critic.q1(x).squeeze(-1), agent.critic.q2(x).squeeze(-1)])


def old_target_critic(agent: CQL, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    x = torch.cat([obs, actions], dim=-1)
    t = agent.critic_target
    return torch.stack([t.q1(x).squeeze(-1), t.q2(x).squeeze(-1)])


def old_actor(agent: CQL, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    actor = agent.actor
    mean, log_std = actor._mean_log_std(obs)
    noise = torch.randn(mean.shape, generator=agent.gen, dtype=mean.dtype)
    u = mean + log_std.exp() * noise
    return actor.offset + actor.scale * torch.tanh(u), actor._log_prob(u, mean, log_std)


@torch.no_grad()
def old_td_target(agent: CQL, b: Any, alpha: float) -> torch.Tensor:
    cfg, nxt = agent.config, b.next_observations
    if cfg.cql_max_target_backup:
        nxt_n = nxt.unsqueeze(1).expand(-1, cfg.cql_n_actions, -1)
        a, log_pi = old_actor(agent, nxt_n)
        v_n = old_target_critic(agent, nxt_n, a).min(0).values
        v_next, idx = v_n.max(-1)
        log_pi = log_pi.gather(1, idx[:, None]).squeeze(1)
    else:
        a, log_pi = old_actor(agent, nxt)
        v_next = old_target_critic(agent, nxt, a).min(0).values
    if cfg.backup_entropy:
        v_next = v_next - alpha * log_pi
    return agent._rewards(b) + cfg.discount * (1.0 - b.terminated.float()) * v_next


def reference_update(agent: CQL, batch: TransitionBatch, step: int) -> dict[str, float]:
    b = batch.to_torch()
    cfg = agent.config
    obs, act, nxt = b.observations, b.actions, b.next_observations
    B, A, n = act.shape[0], act.shape[1], cfg.cql_n_actions
    log_alpha = agent.log_alphas["log_alpha"]
    pi, log_pi = old_actor(agent, obs)
    if cfg.auto_entropy:
        alpha_loss = -(log_alpha * (log_pi.detach() + agent.target_entropy)).mean()
        alpha = log_alpha.exp().item() * cfg.alpha_multiplier
    else:
        alpha_loss, alpha = torch.zeros(()), cfg.alpha_multiplier
    if step < cfg.bc_steps:
        policy_loss = (alpha * log_pi - agent.actor.log_prob(obs, act)).mean()
    else:
        policy_loss = (alpha * log_pi - old_critic(agent, obs, pi).min(0).values).mean()
    target = old_td_target(agent, b, alpha)
    low, high = agent.task.action_low, agent.task.action_high
    with torch.no_grad():
        a_pi, logp_pi = old_actor(agent, torch.stack([obs, nxt], 1).repeat_interleave(n, 1))
    a_rand = low + (high - low) * torch.rand((B, n, A), generator=agent.gen)
    actions = torch.cat([a_rand, a_pi, act[:, None]], dim=1)
    q_all = old_critic(agent, obs[:, None].expand(-1, 3 * n + 1, -1), actions)
    q_sampled, q_data = q_all[..., :-1], q_all[..., -1]
    td_loss = ((q_data - target) ** 2).mean(-1).sum()
    if cfg.cql_importance_sample:
        log_density = torch.cat([torch.full((B, n), -A * math.log(high - low)), logp_pi], 1)
        ood = q_sampled - log_density
    else:
        ood = torch.cat([q_sampled, q_data[..., None]], -1)
    lse = torch.logsumexp(ood / cfg.cql_temp, dim=-1) * cfg.cql_temp
    gap = (lse - q_data).mean(-1)
    alpha_prime = torch.ones(())
    if cfg.cql_lagrange:
        alpha_prime = agent.log_alphas["log_alpha_prime"].exp().clamp(0.0, 1e6)
        alpha_prime_loss = -(
            alpha_prime * cfg.cql_alpha * (gap.detach() - cfg.cql_target_action_gap)
        ).mean()
        cql_loss = (alpha_prime.detach() * cfg.cql_alpha * (gap - cfg.cql_target_action_gap)).sum()
    else:
        cql_loss = cfg.cql_alpha * gap.sum()
    critic_loss = td_loss + cql_loss
    for name, loss in (("alpha", alpha_loss), ("actor", policy_loss), ("critic", critic_loss)):
        if name in agent.opts:
            agent.opts[name].zero_grad(set_to_none=True)
            loss.backward()
            agent.opts[name].step()
    if cfg.cql_lagrange:
        agent.opts["alpha_prime"].zero_grad(set_to_none=True)
        alpha_prime_loss.backward()
        agent.opts["alpha_prime"].step()
    if (step + 1) % cfg.target_update_period == 0:
        update_target(agent.critic_target, agent.critic, cfg.tau)
    return {
        "loss": critic_loss.item(), "td_loss": td_loss.item(), "cql_loss": cql_loss.item(),
        "cql_penalty": gap.mean().item(), "policy_loss": policy_loss.item(), "alpha": alpha,
        "alpha_loss": alpha_loss.item(), "alpha_prime": alpha_prime.item(),
        "log_pi": log_pi.mean().item(), "q_data": q_data.mean().item(),
        "q_random": q_sampled[..., :n].mean().item(), "q_target": target.mean().item(),
        "q_policy": q_sampled[..., n:].mean().item(),
    }  # fmt: skip


def old_optimizers(agent: CQL) -> dict[str, torch.optim.Optimizer]:
    """The optimizers as CQL built them before (torch's default, unfused Adam)."""
    cfg, la = agent.config, agent.log_alphas
    opts = {
        "actor": torch.optim.Adam(agent.actor.parameters(), lr=cfg.policy_lr),
        "critic": torch.optim.Adam(agent.critic.parameters(), lr=cfg.q_lr),
    }
    if cfg.auto_entropy:
        opts["alpha"] = torch.optim.Adam([la["log_alpha"]], lr=cfg.policy_lr)
    if cfg.cql_lagrange:
        opts["alpha_prime"] = torch.optim.Adam([la["log_alpha_prime"]], lr=cfg.q_lr)
    return opts


def batches(n: int, size: int, seed: int = 0) -> list[TransitionBatch]:
    rng = np.random.default_rng(seed)
    return [
        TransitionBatch(
            observations=rng.normal(size=(size, 5)).astype(np.float32),
            actions=rng.uniform(-1, 1, (size, 3)).astype(np.float32),
            rewards=rng.normal(size=size).astype(np.float32),
            next_observations=rng.normal(size=(size, 5)).astype(np.float32),
            terminated=rng.random(size) < 0.2,
        )
        for _ in range(n)
    ]


VARIANTS = {
    "default": {},
    "3 layers, orthogonal off": {"n_hidden_layers": 3, "orthogonal_init": False},
    "lagrange, max backup, entropy backup, no IS, bc warm-up, fixed α": {
        "cql_lagrange": True, "cql_target_action_gap": 5.0, "cql_max_target_backup": True,
        "backup_entropy": True, "cql_importance_sample": False, "bc_steps": 2,
        "auto_entropy": False, "alpha_multiplier": 0.2,
    },
}  # fmt: skip


@pytest.mark.parametrize("rows_per_pass", [ensemble.ROWS_PER_PASS, 7])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_batched_update_equals_the_previous_computation(
    variant: str, rows_per_pass: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(ensemble, "ROWS_PER_PASS", rows_per_pass)  # 7: many passes, uneven last
    cfg = dataclasses.replace(BASE, **VARIANTS[variant])
    new, ref = CQL(TASK, cfg, seed=3), CQL(TASK, cfg, seed=3)
    ref.opts = old_optimizers(ref)
    a, r = new.state_dict(), ref.state_dict()
    assert all(torch.equal(a[k], r[k]) for k in a)  # the same initial weights
    for step, batch in enumerate(batches(6, cfg.batch_size)):
        got, want = new.update(batch, step), reference_update(ref, batch, step)
        assert torch.equal(new.gen.get_state(), ref.gen.get_state())  # the same draws
        for k, v in want.items():
            assert got[k] == pytest.approx(v, rel=1e-4, abs=1e-5), (step, k)
    a, r = new.state_dict(), ref.state_dict()
    for k in a:
        torch.testing.assert_close(a[k], r[k], rtol=1e-4, atol=1e-5, msg=k)


def test_the_reference_is_sensitive() -> None:
    """The comparison above can fail: one changed draw (a different seed for the generator)
    moves the weights beyond its tolerance."""
    new, ref = CQL(TASK, BASE, seed=3), CQL(TASK, BASE, seed=3)
    ref.opts = old_optimizers(ref)
    ref.gen.manual_seed(4)
    for step, batch in enumerate(batches(3, BASE.batch_size)):
        new.update(batch, step)
        reference_update(ref, batch, step)
    a, r = new.state_dict(), ref.state_dict()
    with pytest.raises(AssertionError):
        for k in a:
            torch.testing.assert_close(a[k], r[k], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("rows_per_pass", [ensemble.ROWS_PER_PASS, 5])
def test_critic_ensemble_gradients_match_autograd(
    rows_per_pass: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The ensemble's hand-written backward against autograd through the two nn.Sequentials,
    for weights and for the inputs (the actor's loss path, weights detached); 5 rows per
    pass: 28 rows in six passes, the last one short."""
    monkeypatch.setattr(ensemble, "ROWS_PER_PASS", rows_per_pass)
    agent = CQL(TASK, dataclasses.replace(BASE, n_hidden_layers=3), seed=0)
    g = torch.Generator().manual_seed(0)
    obs, act = torch.randn(7, 4, 5, generator=g), torch.randn(7, 4, 3, generator=g)
    w = torch.randn(2, 7, 4, generator=g)
    act_a, act_b = act.clone().requires_grad_(), act.clone().requires_grad_()
    for weight_grads in (True, False):
        agent.critic.zero_grad(set_to_none=True)
        (agent.critic(obs, act_a, weight_grads=weight_grads) * w).sum().backward()
        new = [None if p.grad is None else p.grad.clone() for p in agent.critic.parameters()]
        agent.critic.zero_grad(set_to_none=True)
        (old_critic(agent, obs, act_b) * w).sum().backward()
        for got, p in zip(new, agent.critic.parameters(), strict=True):
            if weight_grads:
                torch.testing.assert_close(got, p.grad, rtol=1e-5, atol=1e-6)
            else:
                assert got is None
        torch.testing.assert_close(act_a.grad, act_b.grad, rtol=1e-5, atol=1e-6)
        act_a.grad = act_b.grad = None
    with torch.no_grad():
        torch.testing.assert_close(agent.critic(obs, act), old_critic(agent, obs, act))

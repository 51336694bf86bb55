"""Conservative Q-Learning (Kumar et al., NeurIPS 2020, arXiv:2006.04779).

Each critic's TD loss gets a penalty ``cql_alpha · E_s[logsumexp_a Q(s, a) − Q(s, a_data)]``
that pushes Q down on actions the policy might pick and up on the dataset's; it is positive
while unseen actions look at least as good as the data.

Continuous actions: SAC-based CQL(H) as tinkoff-ai/CORL ``algorithms/offline/cql.py`` (from
young-geng/CQL@934b0e8), with CORL's D4RL-locomotion configs (``configs/offline/cql/``): a
tanh-Gaussian actor and twin critics, each 3 × 256 ReLU; entropy tuned to −act_dim; soft
targets τ = 5e-3; lr 3e-5 (policy) / 3e-4 (critics); α = 10; the log-sum-exp over 10 uniform,
10 π(s) and 10 π(s′) actions, importance-weighted by their densities. CORL's Maze2D configs
use the Lagrange form (target gap 5), its hopper configs ``normalize_reward``.

Discrete actions (Atari): CQL on Double DQN as d3rlpy's ``DiscreteCQL`` (takuseno/d3rlpy
``d3rlpy/algos/qlearning/cql.py``): Nature-DQN CNN → Q(s, ·), Huber TD loss plus the penalty,
exact over all actions. Its defaults, for an Atari card: q_lr 6.25e-5, batch 32, cql_alpha 1,
a hard target copy every 8000 updates (tau 1, target_update_period 8000); clip_reward as
DQN-style Atari training (Dopamine, d3rlpy's Atari reproductions).

Bootstrapping stops only at ``terminated``, never at truncation. ``update``'s ``step`` is the
0-based update index; it schedules bc_steps and target updates.

Speed (issue 17), each change exact up to float rounding and drawing the same random numbers
in the same order (tests/test_cql_equivalence.py keeps the previous computation to compare
against): the twin critics run as one ensemble with a hand-written backward, in row passes
that stay in cache (``algos/ensemble.py``); the actor network runs once at s and once at s′ and every sampled action
reuses those outputs; the actor's loss reads the critics' weights detached (no critic weight
gradients that the next zero_grad would discard); one backward for all losses; fused Adam.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pldt_bench.algos.base import Agent, Policy, Sampler, TaskInfo, seeded
from pldt_bench.algos.bc import FeedForwardPolicy, adam, mlp, state_features
from pldt_bench.algos.ensemble import ensemble_mlp
from pldt_bench.algos.limits import at_least, finite, in_interval, non_negative, positive
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import BenchError

LOG_2PI = math.log(2 * math.pi)


@dataclass(frozen=True)
class CQLConfig:
    """CQL hyperparameters; defaults are CORL's D4RL locomotion configs (hopper: set
    normalize_reward); the discrete settings of d3rlpy's DiscreteCQL are named per field."""

    batch_size: int = 256
    """Transitions per update (CORL: 256; d3rlpy DiscreteCQL: 32)."""
    discount: float = 0.99
    """γ of the TD target."""
    q_lr: float = 3e-4
    """Adam learning rate of the critics (CORL qf_lr 3e-4; DiscreteCQL 6.25e-5)."""
    policy_lr: float = 3e-5
    """Adam learning rate of the actor and the entropy temperature (CORL: 3e-5)."""
    hidden_dim: int = 256
    """Width of the actor's and critics' hidden layers; for frames, the CNN's features."""
    n_hidden_layers: int = 3
    """Hidden layers of actor and both critics (CORL: 3, one builder for all, PR #12)."""
    orthogonal_init: bool = True
    """Orthogonal init, gain √2 hidden and 1e-2 output (young-geng/CQL); else only the output."""
    tau: float = 5e-3
    """Target-network update rate (CORL soft_target_update_rate; 1 = hard copy)."""
    target_update_period: int = 1
    """Update the target networks every this many updates (DiscreteCQL: 8000 with tau 1)."""
    cql_alpha: float = 10.0
    """Weight of the conservative penalty (CORL locomotion: 10; DiscreteCQL: 1)."""
    cql_n_actions: int = 10
    """Actions sampled per source (uniform, π(s), π(s′)) for the log-sum-exp (continuous)."""
    cql_temp: float = 1.0
    """Temperature of the log-sum-exp."""
    cql_importance_sample: bool = True
    """Subtract each sampled action's log-density inside the log-sum-exp (CQL(H) estimator)."""
    cql_lagrange: bool = False
    """Tune the penalty weight to keep the gap at cql_target_action_gap (CORL Maze2D: true)."""
    cql_target_action_gap: float = -1.0
    """Target of the Lagrange form (CORL Maze2D: 5)."""
    cql_max_target_backup: bool = False
    """Back up the max over cql_n_actions policy actions at s′ instead of one sample."""
    auto_entropy: bool = True
    """Tune the SAC temperature so the policy entropy tracks −act_dim."""
    alpha_multiplier: float = 1.0
    """Multiplies the SAC temperature (the fixed temperature when auto_entropy is false)."""
    backup_entropy: bool = False
    """Subtract α·log π(a′|s′) in the TD target (CORL: false)."""
    bc_steps: int = 0
    """First updates whose actor loss is BC (log-likelihood) instead of Q (CORL: 0)."""
    normalize_reward: bool = False
    """Scale rewards by max_episode_steps / (max − min episode return) (CORL hopper: true)."""
    clip_reward: bool = False
    """Clip rewards to [-1, 1] (DQN-style Atari training)."""

    def __post_init__(self) -> None:
        at_least(self, 1, "batch_size", "hidden_dim", "target_update_period", "cql_n_actions")
        at_least(self, 0, "n_hidden_layers", "bc_steps")
        positive(self, "q_lr", "policy_lr", "cql_temp")
        non_negative(self, "cql_alpha", "alpha_multiplier")
        finite(self, "cql_target_action_gap")
        in_interval(self, "discount", 0.0, 1.0, closed="right")
        in_interval(self, "tau", 0.0, 1.0, closed="right")


# ---------------------------------------------------------------------------- networks
def init_mlp_(net: nn.Sequential, orthogonal: bool) -> nn.Sequential:
    """young-geng/CQL's init: orthogonal (gain √2, bias 0) hidden layers and a small output
    layer (orthogonal, gain 1e-2); without ``orthogonal`` only the output layer is set (Xavier,
    gain 1e-2). CORL's actor (cql.py @1254f0b) ignores the flag it is given and keeps the default
    init; here actor and critics are initialised alike."""
    linears = [m for m in net if isinstance(m, nn.Linear)]
    if orthogonal:
        for layer in linears[:-1]:
            nn.init.orthogonal_(layer.weight, gain=math.sqrt(2))
            nn.init.zeros_(layer.bias)
        nn.init.orthogonal_(linears[-1].weight, gain=1e-2)
    else:
        nn.init.xavier_uniform_(linears[-1].weight, gain=1e-2)
    nn.init.zeros_(linears[-1].bias)
    return net


class TanhGaussianActor(nn.Module):
    """π(a|s) = tanh(N(μ(s), σ(s))) scaled to the action bounds; log σ = m·out + c, m and c
    learnt (init 1 and −1), clamped to [−20, 2] (young-geng/CQL ``TanhGaussianPolicy``).

    Sampling takes an explicit ``torch.Generator`` so every draw comes from the agent's seed."""

    def __init__(self, task: TaskInfo, cfg: CQLConfig) -> None:
        super().__init__()
        self.act_dim = task.action_dim
        net = mlp(task.obs_shape[0], 2 * task.action_dim, cfg.hidden_dim, cfg.n_hidden_layers)
        self.net = init_mlp_(net, cfg.orthogonal_init)
        self.log_std_multiplier = nn.Parameter(torch.tensor(1.0))
        self.log_std_offset = nn.Parameter(torch.tensor(-1.0))
        self.scale = (task.action_high - task.action_low) / 2
        self.offset = (task.action_high + task.action_low) / 2

    def _mean_log_std(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(obs).chunk(2, dim=-1)  # (..., act_dim) each
        log_std = self.log_std_multiplier * log_std + self.log_std_offset
        return mean, log_std.clamp(-20.0, 2.0)

    def _log_prob(self, u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
        """log density of the action offset + scale·tanh(u), u ~ N(mean, std) → (...,), summed
        over action dims; log|d tanh(u)/du| = 2 (log 2 − u − softplus(−2u)) as in torch's
        TanhTransform, stable for large |u|."""
        log_normal = -0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * LOG_2PI
        log_det = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u)) + math.log(self.scale)
        return (log_normal - log_det).sum(-1)

    def forward(
        self, obs: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised sample per observation: actions (..., act_dim), log π (...,)."""
        return self.sample(*self._mean_log_std(obs), generator)

    def sample(
        self, mean: torch.Tensor, log_std: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised sample of N(mean, σ) squashed: actions (..., act_dim), log π (...,);
        draws ``mean.shape`` normals from ``generator``, as ``forward`` does."""
        noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        u = mean + log_std.exp() * noise
        return self.offset + self.scale * torch.tanh(u), self._log_prob(u, mean, log_std)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log π(actions | obs) for given actions in the bounds (for bc_steps) → (...,)."""
        mean, log_std = self._mean_log_std(obs)
        y = ((actions - self.offset) / self.scale).clamp(-1 + 1e-6, 1 - 1e-6)
        return self._log_prob(torch.atanh(y), mean, log_std)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The evaluation action tanh(μ(s)), scaled to the bounds → (..., act_dim)."""
        return self.offset + self.scale * torch.tanh(self._mean_log_std(obs)[0])


class TwinQ(nn.Module):
    """Two critics Q_i(s, a) = MLP([s, a]) built by the same function (so of the same depth).

    Each critic keeps its own ``nn.Sequential`` (q1, q2: the parameters, their init and the
    checkpoint keys), but both run as one ensemble on their stacked weights (``ensemble_mlp``):
    the same numbers as running q1 and q2 one after the other, with fewer passes over memory."""

    def __init__(self, task: TaskInfo, cfg: CQLConfig) -> None:
        super().__init__()
        in_dim = task.obs_shape[0] + task.action_dim

        def critic() -> nn.Sequential:
            return init_mlp_(
                mlp(in_dim, 1, cfg.hidden_dim, cfg.n_hidden_layers), cfg.orthogonal_init
            )

        self.q1, self.q2 = critic(), critic()
        self.layers = [
            (a, b)
            for a, b in zip(self.q1, self.q2, strict=True)
            if isinstance(a, nn.Linear) and isinstance(b, nn.Linear)
        ]

    def forward(
        self, obs: torch.Tensor, actions: torch.Tensor, weight_grads: bool = True
    ) -> torch.Tensor:
        """obs (..., obs_dim), actions (..., act_dim) → (2, ...) both critics' values.

        ``weight_grads=False`` reads the weights detached: gradients flow to the inputs only
        (the actor's loss, which steps the actor alone, needs no critic weight gradients)."""
        x = torch.cat([obs, actions], dim=-1)
        lead = x.shape[:-1]
        params = []
        for a, b in self.layers:
            w = torch.stack([a.weight.t(), b.weight.t()])  # (2, in, out)
            bias = torch.stack([a.bias, b.bias]).unsqueeze(1)  # (2, 1, out)
            params += [w, bias] if weight_grads else [w.detach(), bias.detach()]
        return ensemble_mlp(x, params).view(2, *lead)  # (2, N, 1) → (2, ...)


class DiscreteQ(nn.Module):
    """Q(s, ·) for all actions: Nature-DQN CNN (DT's AtariEncoder) or an MLP, then linear."""

    def __init__(self, task: TaskInfo, cfg: CQLConfig) -> None:
        super().__init__()
        self.features, width = state_features(task, cfg.hidden_dim, cfg.n_hidden_layers)
        self.head = nn.Linear(width, task.action_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(obs))  # (B, n_actions)


@torch.no_grad()
def update_target(target: nn.Module, online: nn.Module, tau: float) -> None:
    """target ← (1 − τ)·target + τ·online (τ = 1: a hard copy)."""
    for t, p in zip(target.parameters(), online.parameters(), strict=True):
        t.lerp_(p, tau)


class _CriticLosses(NamedTuple):
    """The critics' side of one continuous CQL update (shapes for twin critics)."""

    critic_loss: torch.Tensor
    """() TD loss + CQL loss: what the critics minimise."""
    td_loss: torch.Tensor
    """() MSE to the TD target, summed over the two critics."""
    cql_loss: torch.Tensor
    """() the conservative penalty, weighted (by α′ with cql_lagrange)."""
    gap: torch.Tensor
    """(2,) log-sum-exp of Q over sampled actions minus Q at the data action, per critic."""
    alpha_prime: torch.Tensor
    """() the Lagrange weight α′ (1 without cql_lagrange)."""
    alpha_prime_loss: torch.Tensor
    """() α′'s dual-ascent loss (0 without cql_lagrange)."""
    q_sampled: torch.Tensor
    """(2, B, 3n) Q at the n uniform and 2n policy actions."""
    q_data: torch.Tensor
    """(2, B) Q at the data action."""
    target: torch.Tensor
    """(B,) the TD target."""


# ---------------------------------------------------------------------------- agent
class CQL(Agent):
    """Conservative Q-Learning: SAC-based for continuous actions, DQN-based for discrete."""

    name = "cql"
    Config = CQLConfig
    batch_kind = "transitions"
    supports_discrete = True

    def __init__(self, task: TaskInfo, config: CQLConfig, seed: int, device: str = "cpu") -> None:
        super().__init__(task, config, seed, device)
        cfg, d = config, self.device
        if not task.discrete and task.images:
            raise BenchError("continuous CQL takes vector observations, not image frames")
        self.reward_scale = 1.0  # set by make_sampler when normalize_reward
        # Every sampled action (policy noise, uniform actions) draws from this generator;
        # generators() hands it to the trainer, which checkpoints its state for resume.
        # (An agent built on the 'meta' device only to count its weights draws nothing.)
        self.gen = torch.Generator(device=d if d.type != "meta" else "cpu")
        self.gen.manual_seed(seed)
        with seeded(seed):  # module init draws from torch's default generator
            if task.discrete:
                self.q = DiscreteQ(task, cfg).to(d)
            else:
                self.actor = TanhGaussianActor(task, cfg).to(d)
                self.critic = TwinQ(task, cfg).to(d)
        if task.discrete:
            self.q_target = copy.deepcopy(self.q).requires_grad_(False)
            self.opts = {"q": adam(self.q.parameters(), cfg.q_lr)}
            return
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        # log α (SAC temperature, init 0) and log α′ (Lagrange CQL weight, init 1), CORL's inits.
        self.log_alphas = nn.ParameterDict({"log_alpha": nn.Parameter(torch.tensor(0.0))})
        self.log_alphas["log_alpha_prime"] = nn.Parameter(torch.tensor(1.0))
        self.log_alphas.to(d)
        self.target_entropy = -float(task.action_dim)
        self.opts = {
            "actor": adam(self.actor.parameters(), cfg.policy_lr),
            "critic": adam(self.critic.parameters(), cfg.q_lr),
        }
        if cfg.auto_entropy:
            self.opts["alpha"] = adam([self.log_alphas["log_alpha"]], cfg.policy_lr)
        if cfg.cql_lagrange:
            self.opts["alpha_prime"] = adam([self.log_alphas["log_alpha_prime"]], cfg.q_lr)

    def modules(self) -> dict[str, nn.Module]:
        if self.task.discrete:
            return {"q": self.q, "q_target": self.q_target}
        return {
            "actor": self.actor, "critic": self.critic, "critic_target": self.critic_target,
            "log_alphas": self.log_alphas,
        }  # fmt: skip

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return dict(self.opts)

    def generators(self) -> dict[str, np.random.Generator | torch.Generator]:
        """The generator every sampled action draws from (checkpointed as ``['agent'].gen``)."""
        return {"gen": self.gen}

    def make_sampler(
        self,
        episodes: EpisodeSet,
        rng: np.random.Generator,
        extra: Mapping[str, EpisodeSet] | None = None,
    ) -> Sampler:
        """Transitions; with normalize_reward, first fixes CORL's reward scale from the data
        (``modify_reward``: r · max_episode_steps / (max return − min return))."""
        if self.config.normalize_reward:
            spread = float(episodes.returns.max() - episodes.returns.min())
            if not spread > 0:
                raise BenchError(
                    "normalize_reward needs episodes with different returns (all are equal); "
                    "set normalize_reward = false for this dataset"
                )
            self.reward_scale = self.task.max_episode_steps / spread
        return super().make_sampler(episodes, rng, extra)

    # ------------------------------------------------------------------ update
    def _rewards(self, b: Any) -> torch.Tensor:
        r = b.rewards.clamp(-1.0, 1.0) if self.config.clip_reward else b.rewards
        return r * self.reward_scale  # (B,)

    @torch.no_grad()
    def td_target(
        self,
        b: Any,
        alpha: float = 0.0,
        next_dist: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """(B,) r + γ·(1 − terminated)·V_target(s′); a truncated step still bootstraps.

        Continuous: V(s′) = min of the target critics at a′ ~ π(s′) (or the max over
        cql_n_actions samples, cql_max_target_backup), minus α·log π if backup_entropy;
        ``next_dist``: π's (mean, log σ) at s′ (B, act_dim) each, when already computed.
        Discrete: Double DQN, the target net's value of the online net's argmax (d3rlpy)."""
        cfg, nxt = self.config, b.next_observations
        if self.task.discrete:
            best = self.q(nxt).argmax(-1, keepdim=True)  # (B, 1)
            v_next = self.q_target(nxt).gather(1, best).squeeze(1)
        elif cfg.cql_max_target_backup:
            n = cfg.cql_n_actions
            nxt_n = nxt.unsqueeze(1).expand(-1, n, -1)  # (B, n, obs_dim)
            mean, log_std = next_dist or self.actor._mean_log_std(nxt)
            a, log_pi = self.actor.sample(
                mean.unsqueeze(1).expand(-1, n, -1),
                log_std.unsqueeze(1).expand(-1, n, -1),
                self.gen,
            )
            v_n = self.critic_target(nxt_n, a).min(0).values  # (B, n)
            v_next, idx = v_n.max(-1)
            log_pi = log_pi.gather(1, idx[:, None]).squeeze(1)
        else:
            a, log_pi = self.actor.sample(*(next_dist or self.actor._mean_log_std(nxt)), self.gen)
            v_next = self.critic_target(nxt, a).min(0).values  # (B,)
        if not self.task.discrete and cfg.backup_entropy:
            v_next = v_next - alpha * log_pi
        return self._rewards(b) + cfg.discount * (1.0 - b.terminated.float()) * v_next

    def update(self, batch: Any, step: int) -> dict[str, float]:
        b = batch.to_torch(self.device)
        metrics = (
            self._update_discrete(b) if self.task.discrete else self._update_continuous(b, step)
        )
        if (step + 1) % self.config.target_update_period == 0:
            if self.task.discrete:
                update_target(self.q_target, self.q, self.config.tau)
            else:
                update_target(self.critic_target, self.critic, self.config.tau)
        return metrics

    def _update_discrete(self, b: Any) -> dict[str, float]:
        cfg = self.config
        q = self.q(b.observations)  # (B, n_actions)
        q_data = q.gather(1, b.actions.long()[:, None]).squeeze(1)  # (B,)
        td_loss = F.smooth_l1_loss(q_data, self.td_target(b))  # Huber, as DQN / d3rlpy
        penalty = (torch.logsumexp(q / cfg.cql_temp, dim=1) * cfg.cql_temp - q_data).mean()
        loss = td_loss + cfg.cql_alpha * penalty
        self.opts["q"].zero_grad(set_to_none=True)
        loss.backward()
        self.opts["q"].step()
        return {
            "loss": loss.item(), "td_loss": td_loss.item(), "cql_penalty": penalty.item(),
            "q_data": q_data.mean().item(), "q_mean": q.mean().item(),
        }  # fmt: skip

    def _update_continuous(self, b: Any, step: int) -> dict[str, float]:
        cfg = self.config
        obs, act, n = b.observations, b.actions, cfg.cql_n_actions

        # π's (mean, log σ) at s (with gradients, for the actor's loss) and at s′: every action
        # below is drawn from these two, the actor network runs on 2B states, not (2 + 2n)B.
        dist = self.actor._mean_log_std(obs)  # (B, A) each
        with torch.no_grad():
            dist_next = self.actor._mean_log_std(b.next_observations)

        # Actor and SAC temperature first (against the critics as they are before this update),
        # then the critics: the order of the draws from self.gen is part of the numbers.
        policy_loss, alpha_loss, alpha, log_pi = self._actor_losses(obs, act, dist, step)
        c = self._critic_losses(b, dist, dist_next, alpha)

        # ---- steps (every loss above was computed from the pre-update networks). Each loss
        # reaches only its own parameters (log α; the actor, through detached critic weights;
        # the critics; log α′), so one backward of their sum gives each its own gradient.
        total = policy_loss + c.critic_loss
        if cfg.auto_entropy:
            total = total + alpha_loss
        if cfg.cql_lagrange:
            total = total + c.alpha_prime_loss
        for opt in self.opts.values():
            opt.zero_grad(set_to_none=True)
        total.backward()
        for opt in self.opts.values():
            opt.step()
        return {
            "loss": c.critic_loss.item(), "td_loss": c.td_loss.item(),
            "cql_loss": c.cql_loss.item(), "cql_penalty": c.gap.mean().item(),
            "policy_loss": policy_loss.item(), "alpha": alpha, "alpha_loss": alpha_loss.item(),
            "alpha_prime": c.alpha_prime.item(), "log_pi": log_pi.mean().item(),
            "q_data": c.q_data.mean().item(), "q_random": c.q_sampled[..., :n].mean().item(),
            "q_target": c.target.mean().item(), "q_policy": c.q_sampled[..., n:].mean().item(),
        }  # fmt: skip

    def _actor_losses(
        self, obs: torch.Tensor, act: torch.Tensor, dist: tuple[torch.Tensor, torch.Tensor],
        step: int,
    ) -> tuple[torch.Tensor, torch.Tensor, float, torch.Tensor]:  # fmt: skip
        """(policy loss, SAC temperature loss, α, log π(a|s) of the sampled actions (B,))."""
        cfg, log_alpha = self.config, self.log_alphas["log_alpha"]
        pi, log_pi = self.actor.sample(*dist, self.gen)  # (B, A), (B,)
        if cfg.auto_entropy:
            alpha_loss = -(log_alpha * (log_pi.detach() + self.target_entropy)).mean()
            alpha = log_alpha.exp().item() * cfg.alpha_multiplier
        else:
            alpha_loss, alpha = torch.zeros((), device=obs.device), cfg.alpha_multiplier
        if step < cfg.bc_steps:
            policy_loss = (alpha * log_pi - self.actor.log_prob(obs, act)).mean()
        else:
            q_pi = self.critic(obs, pi, weight_grads=False).min(0).values  # (B,)
            policy_loss = (alpha * log_pi - q_pi).mean()
        return policy_loss, alpha_loss, alpha, log_pi

    def _critic_losses(
        self, b: Any, dist: tuple[torch.Tensor, torch.Tensor],
        dist_next: tuple[torch.Tensor, torch.Tensor], alpha: float,
    ) -> _CriticLosses:  # fmt: skip
        """TD error + CQL penalty of both critics (and α′'s dual loss, with cql_lagrange)."""
        cfg, gen = self.config, self.gen
        obs, act = b.observations, b.actions
        B, A, n = act.shape[0], act.shape[1], cfg.cql_n_actions
        target = self.td_target(b, alpha, dist_next)  # (B,)
        # Q at n uniform actions, n actions of π(·|s) and n of π(·|s′) (all scored at s), and
        # at the data action, in one pass: (B, 3n + 1, ·).
        low, high = self.task.action_low, self.task.action_high
        with torch.no_grad():  # n draws at each of s and s′: (B, 2n, A), s's first
            mean, log_std = (
                torch.stack([d.detach(), e], 1).repeat_interleave(n, 1)
                for d, e in zip(dist, dist_next, strict=True)
            )
            a_pi, logp_pi = self.actor.sample(mean, log_std, gen)
        a_rand = low + (high - low) * torch.rand((B, n, A), generator=gen, device=obs.device)
        actions = torch.cat([a_rand, a_pi, act[:, None]], dim=1)  # (B, 3n + 1, A)
        q_all = self.critic(obs[:, None].expand(-1, 3 * n + 1, -1), actions)  # (2, B, 3n + 1)
        q_sampled, q_data = q_all[..., :-1], q_all[..., -1]  # (2, B, 3n), (2, B)
        td_loss = ((q_data - target) ** 2).mean(-1).sum()  # MSE of each critic, summed
        if cfg.cql_importance_sample:
            # log-sum-exp of Q − log density: an importance-sampled estimate of log ∫ exp Q da.
            log_density = torch.cat(
                [torch.full((B, n), -A * math.log(high - low), device=obs.device), logp_pi], 1
            )
            ood = q_sampled - log_density  # (2, B, 3n)
        else:
            ood = torch.cat([q_sampled, q_data[..., None]], -1)
        lse = torch.logsumexp(ood / cfg.cql_temp, dim=-1) * cfg.cql_temp  # (2, B)
        gap = (lse - q_data).mean(-1)  # (2,) the conservative penalty of each critic
        alpha_prime = torch.ones((), device=obs.device)
        alpha_prime_loss = torch.zeros((), device=obs.device)
        if cfg.cql_lagrange:
            alpha_prime = self.log_alphas["log_alpha_prime"].exp().clamp(0.0, 1e6)
            # α′ rises while the gap exceeds its target, falls below it (dual ascent, CORL).
            alpha_prime_loss = -(
                alpha_prime * cfg.cql_alpha * (gap.detach() - cfg.cql_target_action_gap)
            ).mean()
            cql_loss = (
                alpha_prime.detach() * cfg.cql_alpha * (gap - cfg.cql_target_action_gap)
            ).sum()
        else:
            cql_loss = cfg.cql_alpha * gap.sum()
        return _CriticLosses(
            td_loss + cql_loss, td_loss, cql_loss, gap, alpha_prime, alpha_prime_loss,
            q_sampled, q_data, target,
        )  # fmt: skip

    def policy(self, **context: Any) -> Policy:
        """Deterministic tanh(μ(s)) (continuous) or argmax_a Q(s, a) (discrete)."""
        if self.task.discrete:
            return FeedForwardPolicy(lambda obs: self.q(obs).argmax(-1), self.task, self.device)
        return FeedForwardPolicy(self.actor.deterministic, self.task, self.device)

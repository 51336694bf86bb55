"""Behaviour cloning: regress the dataset's action from the state (CORL's BC baseline).

Continuous actions (tinkoff-ai/CORL ``algorithms/offline/any_percent_bc.py``): an MLP
256-256 with ReLU on the normalised state, tanh output scaled to the action bounds, MSE to the
dataset action, Adam 3e-4, batch 256 transitions. ``top_fraction`` < 1 keeps only the best
trajectories by return (CORL's ``frac``: 0.1 gives "10% BC").

Discrete actions (Atari): DT's Nature-DQN CNN on the stacked frames, linear logits,
cross-entropy to the dataset action; the policy takes the argmax.

The :class:`FeedForwardPolicy` here — memoryless, batched, observations normalised exactly as
the TransitionSampler normalises them — is shared with CQL.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pldt_bench.algos.base import Agent, Policy, Sampler, TaskInfo, seeded, to_tensor
from pldt_bench.algos.limits import at_least, in_interval, positive
from pldt_bench.algos.transformer import AtariEncoder, action_head
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.transforms import normalize


@dataclass(frozen=True)
class BCConfig:
    """BC hyperparameters; defaults are CORL's (any_percent_bc.py with frac = 1)."""

    hidden_dim: int = 256
    """Width of each hidden layer (CORL: 256); for frames, the CNN's output features."""
    n_hidden_layers: int = 2
    """Hidden layers of the state MLP (CORL: 2); unused for frames."""
    lr: float = 3e-4
    """Adam learning rate (CORL: 3e-4)."""
    batch_size: int = 256
    """Transitions per update (CORL: 256)."""
    top_fraction: float = 1.0
    """Train on this fraction of the highest-return trajectories (CORL frac; 1 = all)."""

    def __post_init__(self) -> None:
        at_least(self, 1, "hidden_dim", "batch_size")
        at_least(self, 0, "n_hidden_layers")
        positive(self, "lr")
        in_interval(self, "top_fraction", 0.0, 1.0, closed="right")


# ---------------------------------------------------------------------------- networks
def hidden_layers(in_dim: int, hidden_dim: int, n: int) -> nn.Sequential:
    """(Linear, ReLU) × n, in_dim → hidden_dim (PyTorch's default init); n = 0 is the identity."""
    layers: list[nn.Module] = []
    for i in range(n):
        layers += [nn.Linear(in_dim if i == 0 else hidden_dim, hidden_dim), nn.ReLU()]
    return nn.Sequential(*layers)


def mlp(in_dim: int, out_dim: int, hidden_dim: int, n_hidden: int) -> nn.Sequential:
    """in → (Linear, ReLU) × n_hidden → Linear → out."""
    body = hidden_layers(in_dim, hidden_dim, n_hidden)
    return nn.Sequential(*body, nn.Linear(hidden_dim if n_hidden else in_dim, out_dim))


def state_features(task: TaskInfo, hidden_dim: int, n_hidden: int) -> tuple[nn.Module, int]:
    """(B, *obs) → (B, width), and width: DT's Atari CNN for frames (width = hidden_dim), an
    MLP with ReLU for vectors (width = obs_dim when n_hidden = 0)."""
    if task.images:
        return AtariEncoder(task.obs_shape[0], hidden_dim), hidden_dim
    obs_dim = int(np.prod(task.obs_shape))
    return hidden_layers(obs_dim, hidden_dim, n_hidden), hidden_dim if n_hidden else obs_dim


class BCNet(nn.Module):
    """State → action in the task's bounds (continuous) or → logits (discrete)."""

    def __init__(self, task: TaskInfo, cfg: BCConfig) -> None:
        super().__init__()
        self.features, width = state_features(task, cfg.hidden_dim, cfg.n_hidden_layers)
        self.head = action_head(width, task.action_dim, task.discrete)  # Linear (→ tanh)
        self.discrete = task.discrete
        # tanh ∈ [-1, 1] → [low, high] (CORL multiplies by max_action for symmetric bounds).
        self.scale = (task.action_high - task.action_low) / 2
        self.offset = (task.action_high + task.action_low) / 2

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.head(self.features(obs))  # (B, act_dim) in [-1, 1], or (B, n_actions) logits
        return out if self.discrete else self.offset + self.scale * out


# ---------------------------------------------------------------------------- policy
class FeedForwardPolicy:
    """Batched evaluation for memoryless agents: ``act`` maps this step's observations to
    actions and keeps nothing between steps (the return target and rewards are ignored).

    Vector observations are normalised with the task's ``obs_mean``/``obs_std`` by the same
    function the TransitionSampler uses, so the network sees at evaluation exactly what it saw
    in training; frames go in as uint8 (the encoder scales them). ``forward`` returns actions
    (continuous, clipped here to the bounds) or integer action ids (discrete)."""

    def __init__(
        self, forward: Callable[[torch.Tensor], torch.Tensor], task: TaskInfo, device: torch.device
    ) -> None:
        self.forward, self.task, self.device = forward, task, device

    def reset(self, n_envs: int, target_return: float | np.ndarray) -> None:
        """Nothing to reset: the policy has no per-environment context."""

    @torch.no_grad()
    def act(self, obs: np.ndarray, last_reward: np.ndarray | None) -> np.ndarray:
        t = self.task
        x = np.asarray(obs)
        if t.obs_mean is not None and t.obs_std is not None:
            x = normalize(x, t.obs_mean, t.obs_std)
        out = self.forward(to_tensor(x, self.device))
        if t.discrete:
            return out.long().cpu().numpy()  # (n_envs,) int64
        return out.clamp(t.action_low, t.action_high).cpu().numpy()  # (n_envs, act_dim)


# ---------------------------------------------------------------------------- agent
def adam(params: Any, lr: float) -> torch.optim.Adam:
    """Adam with torch's fused kernel on CPU / CUDA: the same update up to float rounding, one
    pass over all parameters instead of a loop of small ops per tensor (BC's step is small
    enough for that loop to show: issue 17)."""
    params = list(params)
    fused = all(p.device.type in ("cpu", "cuda") for p in params)
    return torch.optim.Adam(params, lr=lr, fused=fused or None)


class BC(Agent):
    """Behaviour cloning (MSE for continuous actions, cross-entropy for discrete)."""

    name = "bc"
    Config = BCConfig
    batch_kind = "transitions"
    supports_discrete = True
    reward_timing_blind = True  # top_fraction ranks by total return; nothing else reads rewards

    def __init__(self, task: TaskInfo, config: BCConfig, seed: int, device: str = "cpu") -> None:
        super().__init__(task, config, seed, device)
        with seeded(seed):  # module init draws from torch's default generator
            self.net = BCNet(task, config).to(self.device)
        self.opt = adam(self.net.parameters(), config.lr)

    def modules(self) -> dict[str, nn.Module]:
        return {"net": self.net}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"opt": self.opt}

    def make_sampler(
        self,
        episodes: EpisodeSet,
        rng: np.random.Generator,
        extra: Mapping[str, EpisodeSet] | None = None,
    ) -> Sampler:
        """Transitions of all trajectories, or of the best ``top_fraction`` by return (CORL's
        ``keep_best_trajectories``, which ranks by the 0.99-discounted return; we rank by the
        undiscounted return, the quantity the benchmark scores). Normalisation keeps the task's
        statistics of the full training set, which the evaluation policy uses too. BC needs no
        ``extra`` datasets."""
        frac = self.config.top_fraction
        if frac < 1.0:
            n = max(1, int(frac * episodes.n_episodes))
            best = np.argsort(-episodes.returns, kind="stable")[:n]
            episodes = episodes.select(np.sort(best))
        return super().make_sampler(episodes, rng, extra)

    def update(self, batch: Any, step: int) -> dict[str, float]:
        b = batch.to_torch(self.device)
        pred = self.net(b.observations)  # (B, act_dim) actions or (B, n_actions) logits
        if self.task.discrete:
            loss = F.cross_entropy(pred, b.actions.long())
            metrics = {"accuracy": (pred.argmax(-1) == b.actions).float().mean().item()}
        else:
            loss = F.mse_loss(pred, b.actions)
            metrics = {}
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return {"loss": loss.item(), **metrics}

    def policy(self, **context: Any) -> Policy:
        def forward(obs: torch.Tensor) -> torch.Tensor:
            out = self.net(obs)
            return out.argmax(-1) if self.task.discrete else out

        return FeedForwardPolicy(forward, self.task, self.device)

"""A complete minimal user agent: behaviour cloning with a small MLP on single transitions.

It lives outside the pldt_bench package and enters through its card (my_agent.toml, with
``class = "my_agent:MyAgent"`` and ``path = "."``), so nothing in the package is edited:

    pldt-bench train --agent examples/my_agent/my_agent.toml --task hopper-medium --steps 2000

docs/agents.md walks through it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from pldt_bench.algos.base import Agent, Policy, TaskInfo, seeded, to_tensor


@dataclass(frozen=True)
class MyAgentConfig:
    """Hyperparameters: the card's [hyperparameters] tables and `--set` fill these fields."""

    hidden: int = 64
    """Width of the two hidden layers."""
    lr: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 64
    """Transitions per update (the trainer draws batches of this size)."""


class MLPPolicy:
    """Batched, memoryless: normalise the observations, run the MLP, clip to the bounds."""

    def __init__(self, net: nn.Module, task: TaskInfo, device: torch.device) -> None:
        self.net, self.task, self.device = net, task, device

    def reset(self, n_envs: int, target_return: float | np.ndarray) -> None:
        pass  # no per-environment context; the return target is not used by BC

    @torch.no_grad()
    def act(self, obs: np.ndarray, last_reward: np.ndarray | None) -> np.ndarray:
        t = self.task
        x = np.asarray(obs, dtype=np.float32)
        if t.obs_mean is not None and t.obs_std is not None:
            x = (x - t.obs_mean) / t.obs_std  # as the TransitionSampler normalises
        action = self.net(to_tensor(x, self.device))  # (n_envs, act_dim)
        return action.clamp(t.action_low, t.action_high).cpu().numpy()


class MyAgent(Agent):
    """MLP behaviour cloning: MSE between the predicted and the dataset's action."""

    name = "my_agent"
    Config = MyAgentConfig
    batch_kind = "transitions"  # the trainer hands update() TransitionBatch objects

    def __init__(
        self, task: TaskInfo, config: MyAgentConfig, seed: int, device: str = "cpu"
    ) -> None:
        super().__init__(task, config, seed, device)  # refuses discrete-action tasks
        obs_dim, h = int(np.prod(task.obs_shape)), config.hidden
        with seeded(seed):  # reproducible initialisation without touching global state
            self.net = nn.Sequential(
                nn.Linear(obs_dim, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(),
                nn.Linear(h, task.action_dim), nn.Tanh(),
            ).to(self.device)  # fmt: skip
        self.opt = torch.optim.Adam(self.net.parameters(), lr=config.lr)

    def modules(self) -> dict[str, nn.Module]:
        return {"net": self.net}  # everything with weights: saved, loaded, resumed

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"opt": self.opt}  # their state goes into resumable checkpoints

    def update(self, batch: Any, step: int) -> dict[str, float]:
        b = batch.to_torch(self.device)  # observations (B, obs_dim), actions (B, act_dim)
        loss = ((self.net(b.observations) - b.actions) ** 2).mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return {"loss": loss.item()}

    def policy(self, **context: Any) -> Policy:
        self.net.eval()  # the trainer switches back to training mode after evaluating
        return MLPPolicy(self.net, self.task, self.device)

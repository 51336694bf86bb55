"""What the three return-conditioned sequence agents (DT, PLDT, GDT) share outside the network:
the optimiser recipe and the batched evaluation policy that keeps each environment's last K
steps. Each agent module stays a flat read of its own tokens, network and loss.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from pldt_bench.algos.base import TaskInfo, to_tensor
from pldt_bench.data.transforms import normalize


def adamw(
    modules: list[nn.Module],
    lr: float,
    weight_decay: float,
    betas: tuple[float, float] = (0.9, 0.999),
) -> torch.optim.AdamW:
    """AdamW with weight decay on weight matrices only — not on biases, LayerNorm or
    embeddings tables' norms (nanoGPT's / minGPT's split, which DT's Atari code uses too).

    torch's fused kernel where the parameters' device has one (CPU, CUDA): the same update up
    to float rounding, one pass instead of a loop of small ops per parameter (on one CPU core
    0.75 ms instead of 3 ms per DT step)."""
    decay: list[nn.Parameter] = []
    no_decay: list[nn.Parameter] = []
    for m in modules:
        for name, p in m.named_parameters():
            if not p.requires_grad:
                continue
            (
                decay if p.dim() >= 2 and "ln" not in name and "norm" not in name else no_decay
            ).append(p)
    groups = [
        {"params": decay, "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    fused = all(p.device.type in ("cpu", "cuda") for p in decay + no_decay)
    return torch.optim.AdamW(groups, lr=lr, betas=betas, fused=fused or None)


def gradient_step(
    loss: torch.Tensor, module: nn.Module, opt: torch.optim.Optimizer, grad_clip: float
) -> dict[str, float]:
    """zero_grad → backward → clip the gradient norm (``grad_clip`` 0: no clipping) → step; the
    metrics every sequence agent logs."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    # An infinite bound scales every gradient by exactly 1 and still measures the norm.
    max_norm = grad_clip if grad_clip > 0 else math.inf
    grad_norm = torch.nn.utils.clip_grad_norm_(module.parameters(), max_norm)
    opt.step()
    return {"loss": loss.item(), "grad_norm": grad_norm.item()}


# forward(states, actions, returns_to_go, timesteps, mask, last_only=True) -> (B, 1, act_dim)
ForwardFn = Callable[..., torch.Tensor]


class SequencePolicy:
    """Batched evaluation for return-conditioned sequence models (DT's ``get_action`` loop).

    Per environment it keeps the last K steps: normalised observations, actions taken,
    returns-to-go and timesteps, left-padded and masked like training windows. Each ``act``
    shifts the window, writes the new observation with its return-to-go — the previous one
    minus the last reward / rtg_scale (DT), or unchanged on a delayed-reward task (DT's delayed
    setting) — predicts the action at the newest state token and stores it.
    """

    def __init__(
        self, forward: ForwardFn, task: TaskInfo, context: int, device: torch.device
    ) -> None:
        self.forward, self.task, self.K, self.device = forward, task, context, device
        self.n = 0
        self.trim_padding = True

    def reset(self, n_envs: int, target_return: float | np.ndarray) -> None:
        t, K = self.task, self.K
        self.n = n_envs
        self.obs = np.zeros((n_envs, K, *t.obs_shape), dtype=np.uint8 if t.images else np.float32)
        act_shape = (n_envs, K) if t.discrete else (n_envs, K, t.action_dim)
        self.actions = np.zeros(act_shape, dtype=np.int64 if t.discrete else np.float32)
        self.rtg = np.zeros((n_envs, K), dtype=np.float32)
        self.timesteps = np.zeros((n_envs, K), dtype=np.int64)
        self.mask = np.zeros((n_envs, K), dtype=bool)
        self.next_rtg = np.broadcast_to(
            np.asarray(target_return, np.float32) / t.rtg_scale, (n_envs,)
        ).copy()
        self.step = 0

    def _normalise(self, obs: np.ndarray) -> np.ndarray:
        t = self.task
        if t.obs_mean is None or t.obs_std is None:
            return obs.astype(self.obs.dtype, copy=False)
        # In the observation's own precision, rounded once (these policies always have).
        return normalize(obs, t.obs_mean, t.obs_std, round_first=False)

    @torch.no_grad()
    def act(self, obs: np.ndarray, last_reward: np.ndarray | None) -> np.ndarray:
        t = self.task
        if last_reward is not None and not t.delayed:
            self.next_rtg = self.next_rtg - np.asarray(last_reward, np.float32) / t.rtg_scale
        for arr in (self.obs, self.actions, self.rtg, self.timesteps, self.mask):
            arr[:, :-1] = arr[:, 1:]  # shift the window one step left
        self.obs[:, -1] = self._normalise(np.asarray(obs))
        self.actions[:, -1] = 0  # placeholder: the token of the action being chosen is not seen
        self.rtg[:, -1] = self.next_rtg
        self.timesteps[:, -1] = min(self.step, t.max_episode_steps - 1)
        self.mask[:, -1] = True
        self.step += 1
        # Every environment of a wave started together, so the window's first K − step columns
        # are padding everywhere: padded keys are masked and padded queries are never read, and
        # no token's value depends on its position in the window (timestep embeddings only), so
        # leaving those columns out gives the same action for a fraction of the work while the
        # episodes are younger than K steps. ``trim_padding = False`` feeds the full window.
        sl = slice(max(self.K - self.step, 0) if self.trim_padding else 0, None)
        d = self.device
        pred = self.forward(
            to_tensor(self.obs[:, sl], d), to_tensor(self.actions[:, sl], d),
            to_tensor(self.rtg[:, sl], d), to_tensor(self.timesteps[:, sl], d),
            to_tensor(self.mask[:, sl], d), last_only=True,
        )[:, -1]  # fmt: skip
        if t.discrete:
            action = pred.argmax(-1).cpu().numpy()
        else:
            action = pred.clamp(t.action_low, t.action_high).cpu().numpy()
        self.actions[:, -1] = action
        return action

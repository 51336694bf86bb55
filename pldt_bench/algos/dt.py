"""Decision Transformer (Chen et al., NeurIPS 2021; kzl/decision-transformer).

Tokens (R̂_1, s_1, a_1, …, R̂_K, s_K, a_K): one linear embedding per modality (DT's Atari CNN for
frames, an nn.Embedding + tanh for discrete actions), one timestep embedding per step added to
its three tokens, LayerNorm, a causal GPT-2 transformer, and the action a_t predicted from the
output at the s_t token (tanh for continuous actions; logits + cross-entropy for discrete).
Delayed-reward tasks keep the return-to-go constant at evaluation (DT's delayed setting).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from pldt_bench.algos.base import Agent, Policy, TaskInfo, seeded
from pldt_bench.algos.limits import at_least, divisible, in_interval, non_negative, one_of, positive
from pldt_bench.algos.sequence import SequencePolicy, adamw, gradient_step
from pldt_bench.algos.transformer import (
    ACTIVATIONS,
    CausalTransformer,
    StepEmbedder,
    action_head,
    action_loss,
    attention_mask,
    autocast,
    interleave,
    token_rows,
)
from pldt_bench.precision import check_precision


@dataclass(frozen=True)
class DTConfig:
    """DT hyperparameters; defaults are the DT code's MuJoCo settings (gym/experiment.py)."""

    context: int = 20
    """K: steps of context (DT: 20 MuJoCo, 30 Atari, 50 Pong)."""
    n_layer: int = 3
    """Transformer blocks (DT: 3 MuJoCo, 6 Atari)."""
    n_head: int = 1
    """Attention heads (DT: 1 MuJoCo, 8 Atari)."""
    n_embd: int = 128
    """Embedding width."""
    dropout: float = 0.1
    """Dropout in embeddings, attention and MLP."""
    activation: str = "relu"
    """MLP activation (DT's GPT-2 config uses relu)."""
    lr: float = 1e-4
    """AdamW learning rate (DT MuJoCo 1e-4, Atari 6e-4)."""
    weight_decay: float = 1e-4
    """AdamW weight decay on weight matrices."""
    warmup_steps: int = 10_000
    """Linear learning-rate warm-up (DT: 10k steps)."""
    grad_clip: float = 0.25
    """Gradient-norm clip (DT: 0.25); 0 turns clipping off."""
    batch_size: int = 64
    """Segments per update."""
    precision: str = "fp32"
    """'fp32', or 'bf16' to autocast matmuls to bfloat16: only on a CPU with native bf16 (AMX /
    AVX-512 BF16; refused elsewhere, see pldt_bench/precision.py); never chosen automatically."""

    def __post_init__(self) -> None:
        # Every field, before any data is built or weights drawn.
        at_least(self, 1, "context", "n_layer", "n_head", "n_embd", "batch_size")
        divisible(self, "n_embd", "n_head")
        in_interval(self, "dropout", 0.0, 1.0, closed="left")
        one_of(self, "activation", ACTIVATIONS)
        positive(self, "lr")
        non_negative(self, "weight_decay", "grad_clip")
        at_least(self, 0, "warmup_steps")
        check_precision(self.precision)


class DTNet(nn.Module):
    """Embed (R̂, s, a) × K → transformer → action from each s_t token."""

    def __init__(self, task: TaskInfo, cfg: DTConfig) -> None:
        super().__init__()
        self.embed = StepEmbedder(
            task.obs_shape, task.action_dim, task.discrete, task.max_episode_steps, cfg.n_embd
        )
        self.embed_ln = nn.LayerNorm(cfg.n_embd)
        self.transformer = CausalTransformer(
            cfg.n_layer, cfg.n_head, cfg.n_embd, cfg.dropout, cfg.activation
        )
        self.head = action_head(cfg.n_embd, task.action_dim, task.discrete)

    def forward(
        self,
        states: torch.Tensor,  # (B, K, *obs)
        actions: torch.Tensor,  # (B, K, act_dim) or (B, K)
        returns_to_go: torch.Tensor,  # (B, K)
        timesteps: torch.Tensor,  # (B, K)
        mask: torch.Tensor,  # (B, K) bool
        last_only: bool = False,  # evaluation: only the newest step's action is needed
    ) -> torch.Tensor:
        r, s, a = self.embed(returns_to_go, states, actions, timesteps)
        x = self.embed_ln(interleave(r, s, a))  # (B, 3K, C)
        rows = token_rows(states.shape[1], offset=1, device=x.device)  # the s_t tokens
        rows = rows[-1:] if last_only else rows
        h = self.transformer(x, attention_mask(mask, 3), out_rows=rows)  # (B, K or 1, C)
        return self.head(h)  # (B, K or 1, act_dim)


class DT(Agent):
    """Decision Transformer."""

    name = "dt"
    Config = DTConfig
    batch_kind = "segments"
    window_fields = ("context",)
    supports_discrete = True
    Net: type[nn.Module] = DTNet
    """The network; GDT (gdt.py) differs from DT only here."""

    def __init__(self, task: TaskInfo, config: DTConfig, seed: int, device: str = "cpu") -> None:
        super().__init__(task, config, seed, device)
        with seeded(seed):  # module init draws from torch's default generator
            self.net = self.Net(task, config).to(self.device)
        self.opt = adamw([self.net], config.lr, config.weight_decay)

    def modules(self) -> dict[str, nn.Module]:
        return {"net": self.net}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"opt": self.opt}

    def generators(self) -> dict[str, torch.Generator | np.random.Generator]:
        """None of its own: initialisation and dropout draw from torch's global generator, which
        the trainer saves itself; the sampler (the base class's SegmentSampler) reports its own."""
        return {}

    def update(self, batch: Any, step: int) -> dict[str, float]:
        b = batch.to_torch(self.device)
        with autocast(self.config.precision):
            pred = self.net(b.observations, b.actions, b.returns_to_go, b.timesteps, b.mask)
        loss = action_loss(pred.float(), b.actions, b.mask, self.task.discrete)
        return gradient_step(loss, self.net, self.opt, self.config.grad_clip)

    def policy(self, **context: Any) -> Policy:
        self.net.eval()
        return SequencePolicy(self.net, self.task, self.config.context, self.device)

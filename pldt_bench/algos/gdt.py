"""Graph Decision Transformer (Hu et al. 2023, arXiv 2303.03747).

The (R̂, s, a) token sequence is read as a causal graph whose edges follow the MDP:
R̂_t → a_t, s_t → a_t (the action depends on the state and the return asked for),
R̂_t, s_t, a_t → R̂_{t+1} (the next return-to-go follows from the reward), and
s_t, a_t → s_{t+1} (the dynamics). Attention is relation-aware (Cai & Lam, AAAI 2020): within
the causal mask every pair (i, j) is labelled *edge* (j is a parent of i, or i itself) or
*no-edge*, with a learned embedding per label added on the query and key sides
(``SelfAttention`` in transformer.py); values come from the nodes only. The action a_t is
predicted from the concatenated outputs at its two parents, s_t and R̂_t. 3 layers on D4RL,
6 on Atari (GDT-plus's patch-level image transformer is not included).

Choice recorded here: a token's relation to itself is *edge* (it is part of its own
representation); GDT's text leaves the self-pair unstated.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from pldt_bench.algos.base import TaskInfo
from pldt_bench.algos.dt import DT, DTConfig
from pldt_bench.algos.transformer import (
    CausalTransformer,
    StepEmbedder,
    action_head,
    attention_mask,
    interleave,
    token_rows,
)

R, S, A = 0, 1, 2  # token offsets within a step
# (parent offset, child offset, step delta): the causal graph's edges of one step.
EDGES = (
    (R, A, 0), (S, A, 0),  # R̂_t → a_t, s_t → a_t
    (R, R, 1), (S, R, 1), (A, R, 1),  # R̂_t, s_t, a_t → R̂_{t+1}
    (S, S, 1), (A, S, 1),  # s_t, a_t → s_{t+1}
)  # fmt: skip


def graph_relations(K: int) -> torch.Tensor:
    """(3K, 3K) int64: 1 where token j is a parent of token i in the causal graph (or i == j),
    else 0. Row = child (query), column = parent (key)."""
    rel = torch.eye(3 * K, dtype=torch.long)
    for parent, child, dt in EDGES:
        for t in range(K - dt):
            rel[3 * (t + dt) + child, 3 * t + parent] = 1
    return rel


@dataclass(frozen=True)
class GDTConfig(DTConfig):
    """GDT hyperparameters: DT's (dt.py), with GDT's 3 layers on D4RL (6 on Atari, in the card)."""


class GDTNet(nn.Module):
    """(R̂, s, a) × K → relation-aware transformer → action from concat(s_t, R̂_t) outputs."""

    def __init__(self, task: TaskInfo, cfg: GDTConfig) -> None:
        super().__init__()
        self.embed = StepEmbedder(
            task.obs_shape, task.action_dim, task.discrete, task.max_episode_steps, cfg.n_embd
        )
        self.embed_ln = nn.LayerNorm(cfg.n_embd)
        self.transformer = CausalTransformer(
            cfg.n_layer, cfg.n_head, cfg.n_embd, cfg.dropout, cfg.activation, n_relations=2
        )
        self.head = action_head(2 * cfg.n_embd, task.action_dim, task.discrete)
        self.register_buffer("relations", graph_relations(cfg.context), persistent=False)

    def forward(
        self,
        states: torch.Tensor,  # (B, K, *obs)
        actions: torch.Tensor,  # (B, K, act) or (B, K)
        returns_to_go: torch.Tensor,  # (B, K)
        timesteps: torch.Tensor,  # (B, K)
        mask: torch.Tensor,  # (B, K) bool
        last_only: bool = False,  # evaluation: only the newest step's action is needed
    ) -> torch.Tensor:
        K = states.shape[1]
        r, s, a = self.embed(returns_to_go, states, actions, timesteps)
        x = self.embed_ln(interleave(r, s, a))  # (B, 3K, C)
        s_rows, r_rows = token_rows(K, S, device=x.device), token_rows(K, R, device=x.device)
        if last_only:
            s_rows, r_rows = s_rows[-1:], r_rows[-1:]
        n = s_rows.shape[0]
        rel = self.relations[: 3 * K, : 3 * K]  # type: ignore[index]
        h = self.transformer(x, attention_mask(mask, 3), rel, torch.cat([s_rows, r_rows]))
        return self.head(torch.cat([h[:, :n], h[:, n:]], dim=-1))  # [s_t ; R̂_t] → (B, n, act)


class GDT(DT):
    """Graph Decision Transformer: DT's training and evaluation with GDTNet."""

    name = "gdt"
    Config = GDTConfig
    Net = GDTNet

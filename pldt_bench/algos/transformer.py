"""The one small causal transformer that DT, PLDT and GDT share, with their token embedders.

nanoGPT-style (Karpathy, ``model.py``): pre-LayerNorm GPT-2 blocks, fused QKV projection,
``F.scaled_dot_product_attention``. The three sequence agents differ only in

- the tokens they feed (``interleave`` lays out (R̂_1, s_1, a_1, …, R̂_K, s_K, a_K)),
- the state embedder (linear / DT's Atari CNN / PLDT's InnerLSTM, in pldt.py),
- an optional relation-aware attention bias (GDT: edge / no-edge embeddings, Cai & Lam 2020),
- the action head.

Conventions pinned by tests/test_transformer.py: token order R̂, s, a within a step; one
timestep embedding per step added to all three of its tokens (DT, not a per-token position
embedding); padding on the left, masked out of attention (a padded query attends to itself
only, so no row is empty); timestep base 0.
"""

from __future__ import annotations

import math
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from pldt_bench.precision import check_precision

ACTIVATIONS = {"relu": nn.ReLU, "gelu": nn.GELU}


class SelfAttention(nn.Module):
    """Multi-head self-attention; with ``n_relations`` > 0 it is relation-aware.

    Relation-aware (Cai & Lam, AAAI 2020, as GDT uses it): each ordered pair of tokens (i, j)
    has a relation r_ij ∈ {0, …, n_relations-1} with a learned embedding e_r added to both the
    query and the key side: score_ij = ((x_i + e_ij) W_q) · ((x_j + e_ij) W_k) / √d, while the
    values come from the nodes alone (x_j W_v). With few relation types the extra terms are a
    cheap additive bias (no (T, T, C) tensor): q_i·k'_r + q'_r·k_j + q'_r·k'_r gathered by r_ij.
    """

    def __init__(self, n_embd: int, n_head: int, dropout: float, n_relations: int = 0) -> None:
        super().__init__()
        if n_embd % n_head:
            raise ValueError(f"n_embd ({n_embd}) must be divisible by n_head ({n_head})")
        self.n_head, self.dropout = n_head, dropout
        self.qkv = nn.Linear(n_embd, 3 * n_embd)
        self.proj = nn.Linear(n_embd, n_embd)
        self.resid_drop = nn.Dropout(dropout)
        self.relation = nn.Embedding(n_relations, n_embd) if n_relations else None

    def _relation_bias(
        self, q: torch.Tensor, k: torch.Tensor, relations: torch.Tensor
    ) -> torch.Tensor:
        """(B, H, T, T) additive score bias from relation embeddings (see class docstring)."""
        assert self.relation is not None
        B, H, T, D = q.shape
        n_embd = H * D
        w_q, w_k = self.qkv.weight[:n_embd], self.qkv.weight[n_embd : 2 * n_embd]
        rq = (self.relation.weight @ w_q.T).view(-1, H, D).transpose(0, 1)  # (H, R, D)
        rk = (self.relation.weight @ w_k.T).view(-1, H, D).transpose(0, 1)  # (H, R, D)
        q_rk = q @ rk.transpose(-1, -2)  # (B, H, T, R): query i against relation keys
        rq_k = (rq @ k.transpose(-1, -2)).transpose(-1, -2)  # (B, H, T_j, R)
        rq_rk = (rq * rk).sum(-1)  # (H, R)
        rel = relations.expand(T, T)  # (T_i, T_j) relation of pair (i, j)
        idx_i = rel.unsqueeze(0).unsqueeze(0).expand(B, H, T, T)
        bias = q_rk.gather(-1, idx_i)  # [b, h, i, j] = q_i · rk[r_ij]
        bias = bias + rq_k.gather(-1, idx_i.transpose(-1, -2)).transpose(-1, -2)
        bias = bias + rq_rk[:, rel]  # (H, T, T) broadcast over B
        return bias / math.sqrt(D)

    def forward(
        self,
        x: torch.Tensor,
        allowed: torch.Tensor,
        relations: torch.Tensor | None = None,
        rows: torch.Tensor | None = None,
        prefix_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """x (B, T, C); allowed (B or 1, 1, T, T) bool, True where query i may attend key j.

        ``rows`` (Tq,) selects the queries to compute (all T when None): the output is
        (B, Tq, C). Keys and values always span all T tokens. ``prefix_kv``: keys and values
        (B, H, P, D) of P tokens before x (a shared prefix: pldt_fast.prefix_forward); ``allowed``
        is then (B, 1, T, P + T)."""
        B, T, C = x.shape
        H, D = self.n_head, C // self.n_head
        relational = self.relation is not None and relations is not None
        if rows is None or relational:  # (the relation bias needs every token's query)
            q, k, v = self.qkv(x).split(C, dim=2)
        else:  # queries only at the rows asked for; keys and values at every token
            w, b = self.qkv.weight, self.qkv.bias
            q = F.linear(x[:, rows], w[:C], b[:C])  # (B, Tq, C)
            k, v = F.linear(x, w[C:], b[C:]).split(C, dim=2)
        q = q.view(B, q.shape[1], H, D).transpose(1, 2)
        k, v = (t.view(B, T, H, D).transpose(1, 2) for t in (k, v))
        if prefix_kv is not None:
            k, v = torch.cat([prefix_kv[0], k], dim=2), torch.cat([prefix_kv[1], v], dim=2)
            T = k.shape[2]
        rows_q = rows if relational else None  # the query rows still to select
        dropout = self.dropout if self.training else 0.0
        if dropout == 0.0 and not relational:  # evaluation: SDPA's fused CPU / GPU kernels
            if rows is not None:
                allowed = allowed[:, :, rows]
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed)  # (B, H, Tq, D)
        else:
            # The math SDPA runs here on a CPU (attention dropout; a float bias), written out:
            # mask → additive bias once, scale and bias fused into one batched GEMM (baddbmm),
            # softmax, dropout drawn as SDPA draws it (at::dropout on the probabilities).
            bias = torch.zeros(allowed.shape, dtype=q.dtype, device=q.device)
            bias = bias.masked_fill_(~allowed, float("-inf"))
            if relational:
                bias = bias + self._relation_bias(q, k, relations)  # type: ignore[arg-type]
            if rows is not None:
                bias = bias[:, :, rows]
            if rows_q is not None:
                q = q[:, :, rows_q]
            Tq = q.shape[2]
            att = torch.baddbmm(
                bias.expand(B, H, Tq, T).reshape(B * H, Tq, T),
                q.reshape(B * H, Tq, D),
                k.reshape(B * H, T, D).transpose(1, 2),
                alpha=1.0 / math.sqrt(D),
            ).softmax(-1)
            att = F.dropout(att.view(B, H, Tq, T), dropout, self.training)
            y = torch.matmul(att, v)  # (B, H, Tq, D)
        y = y.transpose(1, 2).reshape(B, q.shape[2], C)
        return self.resid_drop(self.proj(y))


class Block(nn.Module):
    """GPT-2 block: x + attn(ln(x)); x + mlp(ln(x))."""

    def __init__(
        self, n_embd: int, n_head: int, dropout: float, activation: str, n_relations: int
    ) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(n_embd)
        self.attn = SelfAttention(n_embd, n_head, dropout, n_relations)
        self.ln_2 = nn.LayerNorm(n_embd)
        self.mlp = nn.Sequential(
            nn.Linear(n_embd, 4 * n_embd),
            ACTIVATIONS[activation](),  # (an in-place ReLU measured 10 % slower here)
            nn.Linear(4 * n_embd, n_embd),
            nn.Dropout(dropout),
        )

    def forward(
        self,
        x: torch.Tensor,
        allowed: torch.Tensor,
        relations: torch.Tensor | None,
        rows: torch.Tensor | None = None,
        prefix_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """(B, T, C) → (B, T, C), or (B, Tq, C) for the query ``rows`` only; ``prefix_kv``:
        see SelfAttention."""
        h = self.attn(self.ln_1(x), allowed, relations, rows, prefix_kv)
        x = (x if rows is None else x[:, rows]) + h
        return x + self.mlp(self.ln_2(x))


class CausalTransformer(nn.Module):
    """A stack of blocks over already-embedded tokens (no position embedding of its own:
    DT-style models add timestep embeddings in their embedders)."""

    def __init__(
        self,
        n_layer: int,
        n_head: int,
        n_embd: int,
        dropout: float,
        activation: str = "relu",
        n_relations: int = 0,
    ) -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(
            Block(n_embd, n_head, dropout, activation, n_relations) for _ in range(n_layer)
        )
        self.ln_f = nn.LayerNorm(n_embd)
        self.apply(init_weights)
        # GPT-2's scaled init of the residual projections (nanoGPT).
        for name, p in self.named_parameters():
            if name.endswith("proj.weight") or name.endswith("mlp.2.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * n_layer))

    def forward(
        self,
        x: torch.Tensor,
        allowed: torch.Tensor,
        relations: torch.Tensor | None = None,
        out_rows: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Tokens (B, T, C) → outputs (B, T, C), or (B, len(out_rows), C) at ``out_rows`` only.

        Only some tokens' outputs feed a head (DT: the state tokens), so the last block computes
        its queries, projection and MLP for those rows alone — the same numbers for those rows,
        about a third of the last block's work. (PLDT's shared prompt prefix runs these blocks
        in pldt_fast.prefix_forward.)"""
        x = self.drop(x)
        last = len(self.blocks) - 1
        for i, module in enumerate(self.blocks):
            block = cast(Block, module)  # nn.ModuleList is typed as holding plain Modules
            x = block(x, allowed, relations, out_rows if i == last else None)
        return self.ln_f(x)


def init_weights(module: nn.Module) -> None:
    """GPT-2 initialisation (DT's code inherits it from HuggingFace's GPT2Model)."""
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


# ------------------------------------------------------------------------ token layout
def interleave(*streams: torch.Tensor) -> torch.Tensor:
    """(B, K, C) × m → (B, m·K, C) ordered stream_0[0], stream_1[0], …, stream_0[1], …"""
    B, K, C = streams[0].shape
    return torch.stack(streams, dim=2).reshape(B, len(streams) * K, C)


def attention_mask(mask: torch.Tensor, n_streams: int) -> torch.Tensor:
    """(B, T) → (B, 1, T, T) bool: causal, no attention to padding, every query sees itself.

    ``mask`` (B, K) marks real steps; each step contributes ``n_streams`` tokens (T = m·K)."""
    key = mask.repeat_interleave(n_streams, dim=1) if n_streams > 1 else mask  # (B, T)
    T = key.shape[1]
    causal = torch.ones(T, T, dtype=torch.bool, device=mask.device).tril()
    allowed = causal & key[:, None, :]  # (B, T, T)
    allowed = allowed | torch.eye(T, dtype=torch.bool, device=mask.device)  # padded rows: self
    return allowed.unsqueeze(1)


# ------------------------------------------------------------------------ embedders
class AtariEncoder(nn.Module):
    """DT's Atari state encoder (Nature-DQN CNN → n_embd, tanh): (N, 4, 84, 84) uint8 → (N, C)."""

    def __init__(self, in_channels: int, n_embd: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, 32, 8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(),
            nn.Flatten(), nn.Linear(3136, n_embd), nn.Tanh(),
        )  # fmt: skip

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.net(frames.float() / 255.0)


def state_encoder(obs_shape: tuple[int, ...], n_embd: int) -> nn.Module:
    """Linear for vector states (DT MuJoCo), the CNN for stacked frames (DT Atari)."""
    if len(obs_shape) == 3:
        return AtariEncoder(obs_shape[0], n_embd)
    return nn.Linear(obs_shape[0], n_embd)


class StepEmbedder(nn.Module):
    """Embeds (R̂, s, a) of K steps into 3K tokens, each plus its step's timestep embedding.

    ``states`` may be embedded by an external encoder (PLDT's InnerLSTM): pass its (B, K, C)
    output as ``state_emb``; otherwise this module's own ``state`` encoder is used."""

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        action_dim: int,
        discrete: bool,
        max_timestep: int,
        n_embd: int,
        own_state_encoder: bool = True,
    ) -> None:
        super().__init__()
        self.discrete = discrete
        self.state = state_encoder(obs_shape, n_embd) if own_state_encoder else None
        self.ret = nn.Linear(1, n_embd)
        # DT Atari: nn.Embedding + tanh for actions; MuJoCo: a linear layer.
        self.action = (
            nn.Sequential(nn.Embedding(action_dim, n_embd), nn.Tanh())
            if discrete
            else nn.Linear(action_dim, n_embd)
        )
        self.timestep = nn.Embedding(max_timestep, n_embd)

    def embed_states(self, states: torch.Tensor) -> torch.Tensor:
        """(B, K, *obs) → (B, K, C) with this module's own encoder."""
        assert self.state is not None
        B, K = states.shape[:2]
        return self.state(states.reshape(B * K, *states.shape[2:])).view(B, K, -1)

    def forward(
        self,
        returns_to_go: torch.Tensor,  # (B, K)
        states: torch.Tensor | None,  # (B, K, *obs) or None when state_emb is given
        actions: torch.Tensor,  # (B, K, act_dim) float or (B, K) int64
        timesteps: torch.Tensor,  # (B, K) int64
        state_emb: torch.Tensor | None = None,  # (B, K, C)
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns the (R̂, s, a) token embeddings, each (B, K, C), timestep added."""
        t = self.timestep(timesteps)
        s = state_emb if state_emb is not None else self.embed_states(states)  # type: ignore[arg-type]
        r = self.ret(returns_to_go.unsqueeze(-1))
        a = self.action(actions.long() if self.discrete else actions)
        return r + t, s + t, a + t


def token_rows(
    n_steps: int, offset: int, start: int = 0, device: torch.device | None = None
) -> torch.Tensor:
    """Indices of one token kind (``offset`` 0 = R̂, 1 = s, 2 = a) of n_steps steps whose tokens
    begin at ``start`` (e.g. after a prompt): start + offset, start + offset + 3, …"""
    return torch.arange(start + offset, start + 3 * n_steps, 3, device=device)


def autocast(precision: str) -> torch.autocast:
    """CPU autocast: 'bf16' runs matmuls in bfloat16, only where the CPU has native bf16
    (AVX-512 BF16 / AMX; refused elsewhere, pldt_bench/precision.py); 'fp32' changes nothing."""
    check_precision(precision)
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")


def action_head(n_embd_in: int, action_dim: int, discrete: bool) -> nn.Module:
    """Linear → tanh for continuous actions in [-1, 1] (DT), plain logits for discrete."""
    if discrete:
        return nn.Linear(n_embd_in, action_dim)
    return nn.Sequential(nn.Linear(n_embd_in, action_dim), nn.Tanh())


def action_loss(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, discrete: bool
) -> torch.Tensor:
    """MSE on real steps (continuous) or cross-entropy (discrete, DT Atari); padding ignored.

    pred (B, K, act_dim) actions or logits; target (B, K, act_dim) or (B, K); mask (B, K)."""
    m = mask.reshape(-1)
    if discrete:
        return F.cross_entropy(pred.reshape(-1, pred.shape[-1])[m], target.reshape(-1).long()[m])
    return F.mse_loss(pred.reshape(-1, pred.shape[-1])[m], target.reshape(-1, target.shape[-1])[m])

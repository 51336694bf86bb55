"""PLDT: Prompt Decision Transformer with an LSTM state feature extractor (the seed method).

Yao et al., "Offline prompt reinforcement learning method based on feature extraction",
PeerJ CS 11:e2490 (2025); reference code YTL7/PLDT@d5ced4a5. See shared/PLDT.md.

The model is DT (dt.py) plus two things:

1. **A trajectory prompt**: K′ steps (R̂′, s′, a′) of a demonstration trajectory, prepended to
   the K-step main sequence, with their own return / action / timestep embeddings. The prompt
   alone adapts the policy at test time (no gradient updates). Prompt trajectories are chosen
   by return (paper Eq. 3, ``top_return``), uniformly (``random``; the paper's Fig. 15 found it
   better) or — to reproduce the reference code's ``sorted_inds[-0]`` defect — the lowest-return
   trajectory (``lowest_return``). Prompts come from the training set or from another dataset
   (``prompt_dataset``, e.g. expert / medium / random prompts for the Fig. 8 study).
2. **InnerLSTM state extraction** (ViT-style): each state is split into N fixed-size sub-blocks
   (image frames into P×P patches), each sub-block is linearly embedded, the sequence of
   sub-blocks runs through an LSTM, and the last step's output is the state's feature. Applied to
   the prompt's and the main sequence's states ("global", the paper's choice, Fig. 5) or to the
   prompt's only ("local").

Switches keep the reference code's choices measurable: ``extractor_variant="reference"`` is one
patch per state + [CLS; patch] → LayerNorm → bidirectional LSTM → Linear(2C → C), keeping the
CLS position; ``prompt_selection="lowest_return"``; ``use_prompt=False`` and
``extractor="none"`` are the paper's ablations (no prompt / no feature extraction).

Deviation kept on purpose: the embedding LayerNorm covers prompt and main tokens alike (the
reference code normalises main tokens only); the reference code's seed is never used — ours is.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping
from dataclasses import dataclass, fields
from typing import Any, Generic

import numpy as np
import torch
from torch import nn
from torch.autograd.function import once_differentiable

from pldt_bench.algos.base import Agent, Policy, TaskInfo, seeded, to_tensor
from pldt_bench.algos.dt import DTConfig
from pldt_bench.algos.sequence import SequencePolicy, adamw, gradient_step
from pldt_bench.algos.transformer import (
    CausalTransformer,
    StepEmbedder,
    action_head,
    action_loss,
    attention_mask,
    autocast,
    interleave,
    token_rows,
)
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.samplers import (
    ArrayT,
    PromptBatch,
    PromptSampler,
    Sampler,
    SegmentBatch,
    SegmentSampler,
)
from pldt_bench.errors import BenchError

SELECTIONS = ("top_return", "random", "lowest_return")


@dataclass(frozen=True)
class PLDTConfig(DTConfig):
    """PLDT hyperparameters: DT's fields (dt.py) plus the prompt and the extractor.

    The inherited defaults are the seed paper's Table 3 (MuJoCo / Adroit): K = 20, dropout 0.1,
    lr 1e-4, weight decay 1e-4, embedding 128, batch 64 (the reference code used 16), 1 head;
    its code adds 3 layers, 10k warm-up steps and clip 0.25. Table 4 (Atari) — K 50 Pong / 30
    other games, lr 6e-4, embedding 64 — is in agents/pldt.toml."""

    prompt_length: int = 5
    """K′: steps of the trajectory prompt (Tables 3 and 4: 5)."""
    use_prompt: bool = True
    """False: the paper's no-prompt ablation (Fig. 11)."""
    extractor: str = "lstm"
    """'lstm' (InnerLSTM) or 'none' (a linear state embedding: the no-extraction ablation, Fig. 12)."""
    extractor_scope: str = "global"
    """'global': prompt and main states (the paper's method); 'local': prompt states only (Fig. 5)."""
    extractor_variant: str = "paper"
    """'paper': N sub-blocks → LSTM → last step; 'reference': one patch, [CLS] → BiLSTM → CLS."""
    patch_size: int = 0
    """Sub-block size P (vector states: P numbers; frames: P×P pixels); 0 = automatic
    (vector: ceil(obs_dim / 4), i.e. 4 sub-blocks; frames: 12 → 7×7 patches of 84×84)."""
    lstm_layers: int = 1
    """LSTM layers of the extractor (Tables 3 and 4: 'inner blocks 1')."""
    prompt_selection: str = "top_return"
    """'top_return' (Eq. 3), 'random' (Fig. 15) or 'lowest_return' (the reference code's defect)."""
    prompt_top_k: int = 5
    """How many highest-return trajectories 'top_return' draws training prompts from."""
    prompt_window: str = "last"
    """Which K′ steps of the prompt trajectory: 'last' (before its final step), 'first' or
    'random' (a uniform window)."""
    prompt_dataset: str = ""
    """Dataset id to draw prompts from ('' = the training set), e.g. 'hopper-expert-v0'."""
    prompt_return: str = "rtg"
    """What the prompt's R̂′ tokens carry: 'rtg' (Prompt-DT, the reference code) or 'reward' (r′)."""
    share_prompt_prefix: bool = False
    """Training: run each distinct prompt of a batch through the transformer once (the prompt
    is a causal prefix; top_return draws from 5 trajectories, so 64 rows hold at most 5) and let
    the rows read its keys and values. Same outputs and gradients at dropout 0; with dropout the
    rows that share a prompt share its dropout masks, so it is off by default. Evaluation always
    shares (no dropout: exactly the same actions)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for name, allowed in (
            ("extractor", ("lstm", "none")), ("extractor_scope", ("global", "local")),
            ("extractor_variant", ("paper", "reference")), ("prompt_selection", SELECTIONS),
            ("prompt_window", ("last", "first", "random")), ("prompt_return", ("rtg", "reward")),
        ):  # fmt: skip
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if self.context < 1 or self.prompt_length < 1:
            raise ValueError("context (K) and prompt_length (K′) must be >= 1")


# ---------------------------------------------------------------------------- the extractor
class InnerLSTM(nn.Module):
    """State → feature (C) by an LSTM over the state's sub-blocks (see the module docstring)."""

    def __init__(self, obs_shape: tuple[int, ...], cfg: PLDTConfig) -> None:
        super().__init__()
        C = cfg.n_embd
        self.images, self.variant = len(obs_shape) == 3, cfg.extractor_variant
        if self.variant == "reference":
            # YTL7/PLDT: Conv1d(1, C, kernel=state_dim, stride=state_dim) == one linear patch.
            self.patch_size = int(np.prod(obs_shape))
            self.n_patches, patch_dim = 1, self.patch_size
        elif self.images:
            c, h, w = obs_shape
            p = cfg.patch_size or 12
            if h % p or w % p:
                raise BenchError(f"patch_size {p} must divide the {h}×{w} frames (try 12 or 7)")
            self.patch_size, self.n_patches, patch_dim = p, (h // p) * (w // p), c * p * p
        else:
            dim = obs_shape[0]
            p = cfg.patch_size or math.ceil(dim / 4)
            self.patch_size, self.n_patches, patch_dim = p, math.ceil(dim / p), p
            self.pad = self.n_patches * p - dim  # zeros appended so the state splits evenly
        self.patch = nn.Linear(patch_dim, C)
        if self.variant == "reference":
            self.cls = nn.Parameter(torch.zeros(1, 1, C))
            self.norm = nn.LayerNorm(C)
            self.lstm = nn.LSTM(C, C, cfg.lstm_layers, batch_first=True, bidirectional=True)
            self.out = nn.Linear(2 * C, C)
        else:
            self.lstm = nn.LSTM(C, C, cfg.lstm_layers, batch_first=True)

    def split(self, states: torch.Tensor) -> torch.Tensor:
        """(N, *obs) → (N, n_patches, patch_dim) sub-blocks."""
        n = states.shape[0]
        if self.variant == "reference":
            return states.reshape(n, 1, -1).float() / (255.0 if self.images else 1.0)
        if self.images:
            p = self.patch_size
            x = states.float() / 255.0  # (N, c, H, W)
            x = x.unfold(2, p, p).unfold(3, p, p)  # (N, c, H/p, W/p, p, p)
            return x.permute(0, 2, 3, 1, 4, 5).reshape(n, self.n_patches, -1)
        x = nn.functional.pad(states, (0, self.pad)) if self.pad else states
        return x.reshape(n, self.n_patches, self.patch_size)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        """(B, K, *obs) → (B, K, C)."""
        B, K = states.shape[:2]
        return self.features(states.reshape(B * K, *states.shape[2:])).view(B, K, -1)

    def features(self, states: torch.Tensor) -> torch.Tensor:
        """(N, *obs) → (N, C): one feature per state."""
        x = self.split(states)  # (N, n_patches, patch_dim)
        if self.variant == "reference":
            x = self.norm(torch.cat([self.cls.expand(x.shape[0], -1, -1), self.patch(x)], dim=1))
            return self.out(self.lstm(x)[0][:, 0])  # the CLS position
        return self._last_output(x)  # the last sub-block's output

    def _last_output(self, x: torch.Tensor) -> torch.Tensor:
        """``self.lstm(self.patch(x))[0][:, -1]``, computed faster and equal up to rounding
        (pinned by tests/test_sequence_agents.py), with nn.LSTM's parameters:

        - the sub-block embedding and layer 0's input projection are one linear map
          (W_ih (W_p x + b_p) + b_ih + b_hh = (W_ih W_p) x + …): a patch_dim → 4C GEMM instead
          of patch_dim → C → 4C;
        - each layer is one autograd Function with a hand-written backward
          (:class:`_LSTMLayer`): it skips h_0 W_hh (h_0 = 0), writes every step into buffers
          allocated once, and computes the input weights' gradient in the orientation a thin
          (patch_dim-wide) GEMM runs fast in — where autograd over nn.LSTM's ops costs about
          twice as much on a CPU."""
        lstm = self.lstm
        order = _gate_order(lstm.hidden_size, x.device)
        h = x.transpose(0, 1).contiguous()  # (S, N, patch_dim): time-major, each step contiguous
        for layer in range(lstm.num_layers):
            w_ih, w_hh = getattr(lstm, f"weight_ih_l{layer}"), getattr(lstm, f"weight_hh_l{layer}")
            bias = getattr(lstm, f"bias_ih_l{layer}") + getattr(lstm, f"bias_hh_l{layer}")
            if layer == 0:  # fold the sub-block embedding into the input projection
                bias = torch.addmv(bias, w_ih, self.patch.bias)
                w_ih = w_ih @ self.patch.weight
            h = _LSTMLayer.apply(h, w_ih[order].t(), bias[order], w_hh[order].t())  # (S, N, C)
        return h[-1]


def _gate_order(hidden: int, device: torch.device) -> torch.Tensor:
    """Row permutation of nn.LSTM's (i, f, g, o) gate blocks into (i, f, o, g): the three
    sigmoid gates contiguous, the tanh gate last."""
    i = torch.arange(hidden, device=device)
    return torch.cat([i, i + hidden, i + 3 * hidden, i + 2 * hidden])


class _LSTMLayer(torch.autograd.Function):
    """One LSTM layer over time-major inputs, h_0 = c_0 = 0.

    forward(x (S, N, P), w_ih_t (P, 4H), bias (4H,), w_hh_t (H, 4H), gates ordered (i, f, o, g))
    → hs (S, N, H): g_t = x_t w_ih_t + b + h_{t-1} w_hh_t; i, f, o = σ(·); g = tanh(·);
    c_t = f c_{t-1} + i g; h_t = o tanh(c_t) — nn.LSTM's equations. The backward is written
    out by hand (once differentiable): the same gradients as autograd through those ops, in
    fewer passes, every step's gates, cells and gradients in buffers allocated once (fresh
    per-step tensors cost more than the arithmetic here: page faults on a shared VM)."""

    @staticmethod
    def forward(
        ctx: Any, x: torch.Tensor, w_ih_t: torch.Tensor, bias: torch.Tensor, w_hh_t: torch.Tensor
    ) -> torch.Tensor:
        S, N, _ = x.shape
        G = w_hh_t.shape[1]
        H = G // 4
        acts = x.new_empty(S, N, G)  # the activated gates of every step
        cs, tcs, hs = (x.new_empty(S, N, H) for _ in range(3))  # c_t, tanh(c_t), h_t
        for t in range(S):
            g = torch.addmm(bias, x[t], w_ih_t, out=acts[t])
            if t > 0:
                g.addmm_(hs[t - 1], w_hh_t)
            g[:, : 3 * H].sigmoid_()
            g[:, 3 * H :].tanh_()
            i, f, o, gg = g[:, :H], g[:, H : 2 * H], g[:, 2 * H : 3 * H], g[:, 3 * H :]
            c = torch.mul(i, gg, out=cs[t])
            if t > 0:
                c.addcmul_(f, cs[t - 1])
            torch.mul(o, torch.tanh(c, out=tcs[t]), out=hs[t])
        ctx.save_for_backward(x, w_ih_t, w_hh_t, hs, acts, tcs, cs)
        return hs

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, dhs: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x, w_ih_t, w_hh_t, hs, acts, tcs, cs = ctx.saved_tensors
        S, N, H = hs.shape
        dgx = acts.new_empty(S, N, 4 * H)  # ∂/∂(pre-activation gates) of every step
        dw_hh = torch.zeros_like(w_hh_t)
        dh, dh_sum, dct, dc = (hs.new_empty(N, H) for _ in range(4))
        for t in reversed(range(S)):
            g, tc = acts[t], tcs[t]
            i, f, o, gg = g[:, :H], g[:, H : 2 * H], g[:, 2 * H : 3 * H], g[:, 3 * H :]
            # ∂/∂h_t: from the output, plus (before the last step) from step t + 1
            dh_t = dhs[t] if t == S - 1 else torch.add(dhs[t], dh, out=dh_sum)
            d = dgx[t]  # written gate by gate: d(activation), then × its derivative
            torch.mul(dh_t, tc, out=d[:, 2 * H : 3 * H])  # ∂h/∂o
            torch.mul(dh_t, o, out=dct)
            torch.ops.aten.tanh_backward.grad_input(dct, tc, grad_input=dct)  # ∂h/∂c
            if t < S - 1:
                dct += dc
            torch.mul(dct, gg, out=d[:, :H])  # ∂c/∂i
            if t > 0:
                torch.mul(dct, cs[t - 1], out=d[:, H : 2 * H])  # ∂c/∂f
                torch.mul(dct, f, out=dc)
            else:
                d[:, H : 2 * H].zero_()  # c_0 = 0
            torch.mul(dct, i, out=d[:, 3 * H :])  # ∂c/∂g
            # × σ' and tanh' in place, with autograd's own fused kernels
            sig = d[:, : 3 * H]
            torch.ops.aten.sigmoid_backward.grad_input(sig, g[:, : 3 * H], grad_input=sig)
            torch.ops.aten.tanh_backward.grad_input(d[:, 3 * H :], gg, grad_input=d[:, 3 * H :])
            if t > 0:  # h_0 = 0: no recurrent term at the first step
                dw_hh.addmm_(hs[t - 1].t(), d)
                torch.mm(d, w_hh_t.t(), out=dh)
        d2 = dgx.view(S * N, 4 * H)
        # x^T·d (P × 4H), not (d^T·x)^T: a GEMM with 4H outputs per row, not P (10x faster here).
        dw_ih = x.reshape(S * N, -1).t() @ d2 if ctx.needs_input_grad[1] else None
        db = d2.sum(0) if ctx.needs_input_grad[2] else None
        dx = (d2 @ w_ih_t.t()).view(S, N, -1) if ctx.needs_input_grad[0] else None
        return dx, dw_ih, db, dw_hh


# ---------------------------------------------------------------------------- the network
class PLDTNet(nn.Module):
    """[prompt (R̂′, s′, a′) × K′ ; main (R̂, s, a) × K] → transformer → action from main s_t."""

    def __init__(self, task: TaskInfo, cfg: PLDTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        lstm = cfg.extractor == "lstm"
        self.extractor = InnerLSTM(task.obs_shape, cfg) if lstm else None
        main_own = not lstm or cfg.extractor_scope == "local"
        args = (task.obs_shape, task.action_dim, task.discrete, task.max_episode_steps, cfg.n_embd)
        self.embed = StepEmbedder(*args, own_state_encoder=main_own)
        # The prompt has its own R / a / t embeddings (reference code: prompt_embed_*).
        self.prompt_embed = (
            StepEmbedder(*args, own_state_encoder=not lstm) if cfg.use_prompt else None
        )
        self.embed_ln = nn.LayerNorm(cfg.n_embd)
        self.transformer = CausalTransformer(
            cfg.n_layer, cfg.n_head, cfg.n_embd, cfg.dropout, cfg.activation
        )
        self.head = action_head(cfg.n_embd, task.action_dim, task.discrete)

    def _extract(
        self, states: torch.Tensor | None, prompt: PromptBatch[torch.Tensor] | None
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """InnerLSTM features of the main states (global scope; ``states`` None: not wanted)
        and of the prompt states, or None where the linear embedding is used instead.

        One extractor call for both: identical prompt rows (training draws prompts from a few
        trajectories — top_return: 5 — and evaluation expands one prompt to every environment)
        are extracted once and gathered back; the feature of a state does not depend on the
        other states of the batch, so this changes nothing but the work (gradients of a shared
        row sum over its copies, as they would through separate copies)."""
        if self.extractor is None:
            return None, None
        parts, n_main = [], 0
        if self.cfg.extractor_scope == "global" and states is not None:
            parts.append(states.reshape(-1, *states.shape[2:]))
            n_main = parts[0].shape[0]
        inverse = None
        if prompt is not None:
            B, Kp = prompt.observations.shape[:2]
            rows = prompt.observations.reshape(B, -1)
            unique, inverse = torch.unique(rows, dim=0, return_inverse=True)
            parts.append(unique.reshape(-1, *prompt.observations.shape[2:]))
        if not parts:
            return None, None
        feats = self.extractor.features(parts[0] if len(parts) == 1 else torch.cat(parts))
        main_feat = feats[:n_main].view(*states.shape[:2], -1) if n_main else None  # type: ignore[union-attr]
        p_feat = None
        if inverse is not None:
            p_feat = feats[n_main:].view(-1, Kp, feats.shape[-1])[inverse]  # (B, K′, C)
        return main_feat, p_feat

    def forward(
        self,
        states: torch.Tensor,  # (B, K, *obs)
        actions: torch.Tensor,  # (B, K, act) or (B, K)
        returns_to_go: torch.Tensor,  # (B, K)
        timesteps: torch.Tensor,  # (B, K)
        mask: torch.Tensor,  # (B, K) bool
        prompt: PromptBatch[torch.Tensor] | None = None,  # K′ steps; required when use_prompt
        last_only: bool = False,  # evaluation: only the newest step's action is needed
        share_prompt: bool | None = None,  # None: in evaluation, or with cfg.share_prompt_prefix
        state_features: torch.Tensor | None = None,  # (B, K, C) the InnerLSTM's, if computed
    ) -> torch.Tensor:
        cfg = self.cfg
        use_prompt = self.prompt_embed is not None
        if use_prompt and prompt is None:
            raise BenchError("this PLDT uses prompts (use_prompt = true) but none was given")
        if share_prompt is None:
            share_prompt = not self.training or cfg.share_prompt_prefix
        share = use_prompt and share_prompt
        index = None
        if share:  # each distinct prompt once (CausalTransformer's prefix)
            assert prompt is not None
            first, index = _distinct_rows(prompt)
            prompt = PromptBatch(**{f.name: getattr(prompt, f.name)[first] for f in fields(prompt)})
        main_feat, p_feat = self._extract(
            states if state_features is None else None, prompt if use_prompt else None
        )
        if state_features is not None:
            main_feat = state_features
        r, s, a = self.embed(returns_to_go, None if main_feat is not None else states, actions,
                             timesteps, state_emb=main_feat)  # fmt: skip
        tokens = interleave(r, s, a)
        K = states.shape[1]
        start = 3 * prompt.observations.shape[1] if use_prompt and not share else 0  # type: ignore[union-attr]
        rows = token_rows(K, offset=1, start=start, device=tokens.device)
        rows = rows[-1:] if last_only else rows
        if not use_prompt:
            h = self.transformer(self.embed_ln(tokens), attention_mask(mask, 3), out_rows=rows)
            return self.head(h)  # outputs at the s_t tokens → (B, K, act)
        assert prompt is not None
        p_ret = prompt.returns_to_go if cfg.prompt_return == "rtg" else prompt.rewards
        pr, ps, pa = self.prompt_embed(  # type: ignore[misc]
            p_ret, None if p_feat is not None else prompt.observations, prompt.actions,
            prompt.timesteps, state_emb=p_feat,
        )  # fmt: skip
        p_tokens = interleave(pr, ps, pa)  # (B or U, 3K′, C)
        if index is None:  # [prompt ; main] row by row
            tokens = torch.cat([p_tokens, tokens], dim=1)  # (B, 3K′ + 3K, C)
            allowed = attention_mask(torch.cat([prompt.mask, mask], dim=1), 3)
            h = self.transformer(self.embed_ln(tokens), allowed, out_rows=rows)
        else:
            P = p_tokens.shape[1]
            allowed = attention_mask(torch.cat([prompt.mask[index], mask], dim=1), 3)[:, :, P:]
            prefix = (self.embed_ln(p_tokens), attention_mask(prompt.mask, 3), index)
            h = self.transformer(self.embed_ln(tokens), allowed, out_rows=rows, prefix=prefix)
        return self.head(h)  # outputs at the main s_t tokens → (B, K, act)


class _WindowFeatures:
    """Evaluation: the InnerLSTM features of the previous window, so that each step extracts
    only the state it has not seen. A state's feature depends on that state alone, and the
    window slides by one step (or grows by one while episodes are younger than K), so when
    the new window's first columns equal the old one's last — compared, never assumed — their
    features are the old ones: the same actions for ~1/K of the extraction work."""

    def __init__(self, extractor: InnerLSTM) -> None:
        self.extractor = extractor
        self.states: torch.Tensor | None = None  # (n, w, *obs) the previous window
        self.feats: torch.Tensor | None = None  # (n, w, C) its features

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        """(n, w, *obs) → (n, w, C)."""
        w, old = states.shape[1], self.states
        keep = w - 1  # columns the previous window may already hold
        if (
            old is not None and self.feats is not None and keep >= 1
            and old.shape[0] == states.shape[0] and old.shape[1] >= keep
            and torch.equal(states[:, :keep], old[:, old.shape[1] - keep :])
        ):  # fmt: skip
            new = self.extractor(states[:, keep:])  # (n, 1, C)
            feats = torch.cat([self.feats[:, self.feats.shape[1] - keep :], new], dim=1)
        else:
            feats = self.extractor(states)
        self.states, self.feats = states.clone(), feats
        return feats


def _distinct_rows(prompt: PromptBatch[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """(first (U,), inverse (B,)): one representative row of each distinct prompt (all fields
    equal) and, per row, which one it is."""
    codes = []
    for f in fields(prompt):
        t = getattr(prompt, f.name)
        t = t.reshape(t.shape[0], -1)
        codes.append(torch.unique(t.to(torch.uint8) if t.dtype == torch.bool else t, dim=0,
                                  return_inverse=True)[1])  # fmt: skip
    _, inverse = torch.unique(torch.stack(codes, dim=1), dim=0, return_inverse=True)
    B = inverse.shape[0]
    first = torch.full((int(inverse.max()) + 1,), B, dtype=torch.long, device=inverse.device)
    first.scatter_reduce_(0, inverse, torch.arange(B, device=inverse.device), "amin")
    return first, inverse


# ---------------------------------------------------------------------------- batches
@dataclass(frozen=True)
class PromptedBatch(Generic[ArrayT]):
    """A segment batch and, row for row, the prompt of its task."""

    segments: SegmentBatch[ArrayT]
    prompts: PromptBatch[ArrayT] | None

    def to_torch(self, device: Any = "cpu") -> PromptedBatch[torch.Tensor]:
        p = None if self.prompts is None else self.prompts.to_torch(device)
        return PromptedBatch(self.segments.to_torch(device), p)


def _task_keys(episodes: EpisodeSet) -> np.ndarray | None:
    """Per-step task labels of a multi-task set (Cheetah-dir's 'direction' extra), or None."""
    for name in ("task", "direction"):
        if name in episodes.extras:
            return np.asarray(episodes.extras[name]).reshape(episodes.n_steps)
    return None


def _split_by_task(episodes: EpisodeSet) -> dict[Hashable, EpisodeSet] | EpisodeSet:
    keys = _task_keys(episodes)
    if keys is None:
        return episodes
    first = keys[episodes.offsets[:-1]]  # one label per episode (its first step's)
    return {str(k): episodes.select(np.flatnonzero(first == k)) for k in np.unique(first)}


class PromptedSampler(Sampler):
    """K-step segments plus, per row, a K′-step prompt of the same task (multi-task aware)."""

    def __init__(
        self, segments: SegmentSampler, prompts: PromptSampler | None, keys: np.ndarray | None
    ) -> None:
        self.segments, self.prompts, self.keys = segments, prompts, keys

    def generators(self) -> dict[str, np.random.Generator | torch.Generator]:
        """The segments' generator, then the prompts' (the same one when built by PLDT)."""
        gens = {f"segments.{k}": g for k, g in self.segments.generators().items()}
        if self.prompts is not None:
            gens.update({f"prompts.{k}": g for k, g in self.prompts.generators().items()})
        return gens

    def sample(self, batch_size: int) -> PromptedBatch[np.ndarray]:
        seg = self.segments.sample(batch_size)
        if self.prompts is None:
            return PromptedBatch(seg, None)
        if self.keys is None or self.prompts.tasks == [None]:
            return PromptedBatch(seg, self.prompts.sample(batch_size))
        # Multi-task: each row's prompt comes from its own task (the segment's last real step).
        row_task = self.keys[seg.indices[:, -1]].astype(str)  # left padding: last is real
        parts: dict[str, Any] = {}
        for key in np.unique(row_task):
            rows = np.flatnonzero(row_task == key)
            parts[key] = (rows, self.prompts.sample(rows.size, task=key))
        out = {}
        for f in fields(PromptBatch):
            first = next(iter(parts.values()))[1]
            arr = np.empty(
                (batch_size, *getattr(first, f.name).shape[1:]), getattr(first, f.name).dtype
            )
            for rows, pb in parts.values():
                arr[rows] = getattr(pb, f.name)
            out[f.name] = arr
        return PromptedBatch(seg, PromptBatch(**out))


# ---------------------------------------------------------------------------- the agent
class PLDT(Agent):
    """Prompt Decision Transformer with InnerLSTM state extraction."""

    name = "pldt"
    Config = PLDTConfig
    batch_kind = "segments"
    supports_discrete = True

    def __init__(self, task: TaskInfo, config: PLDTConfig, seed: int, device: str = "cpu") -> None:
        super().__init__(task, config, seed, device)
        with seeded(seed):
            self.net = PLDTNet(task, config).to(self.device)
        self.opt = adamw([self.net], config.lr, config.weight_decay)
        # Evaluation prompts (one per task key), fixed when the sampler is built and saved with
        # the weights, so a checkpoint evaluates the same without its dataset.
        self.eval_prompts: dict[str, PromptBatch[np.ndarray]] = {}

    def modules(self) -> dict[str, nn.Module]:
        return {"net": self.net}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"opt": self.opt}

    def datasets(self) -> dict[str, str]:
        """The prompt set, when prompts come from another dataset than the training set."""
        cfg = self.config
        return {"prompt": cfg.prompt_dataset} if cfg.use_prompt and cfg.prompt_dataset else {}

    def make_sampler(
        self,
        episodes: EpisodeSet,
        rng: np.random.Generator,
        extra: Mapping[str, EpisodeSet] | None = None,
    ) -> PromptedSampler:
        cfg, t = self.config, self.task
        segments = SegmentSampler(
            episodes, cfg.context, t.rtg_scale, rng, obs_mean=t.obs_mean, obs_std=t.obs_std,
            max_ep_len=t.max_episode_steps,
        )  # fmt: skip
        if not cfg.use_prompt:
            return PromptedSampler(segments, None, None)
        source = episodes
        if cfg.prompt_dataset:
            if not extra or "prompt" not in extra:
                raise BenchError(
                    f"prompt_dataset {cfg.prompt_dataset!r}: pass its EpisodeSet as "
                    "extra={'prompt': ...} (the trainer loads it: training.load_datasets)"
                )
            source = extra["prompt"]
        prompts = PromptSampler(
            _split_by_task(source), t.rtg_scale, rng, K=cfg.prompt_length,
            selection=cfg.prompt_selection, top_k=cfg.prompt_top_k, window=cfg.prompt_window,
            obs_mean=t.obs_mean, obs_std=t.obs_std, max_ep_len=t.max_episode_steps,
        )  # fmt: skip
        eval_rng = np.random.default_rng(self.seed + 1)  # a fixed draw for 'random' selection
        self.eval_prompts = {
            "default" if task is None else str(task): prompts.fixed(1, task=task, rng=eval_rng)
            for task in prompts.tasks
        }
        return PromptedSampler(segments, prompts, _task_keys(episodes))

    def update(self, batch: PromptedBatch[np.ndarray], step: int) -> dict[str, float]:
        b = batch.to_torch(self.device)
        s = b.segments
        with autocast(self.config.precision):
            pred = self.net(
                s.observations, s.actions, s.returns_to_go, s.timesteps, s.mask, b.prompts
            )
        loss = action_loss(pred.float(), s.actions, s.mask, self.task.discrete)
        return gradient_step(loss, self.net, self.opt, self.config.grad_clip)

    def policy(self, task: Any = None, **context: Any) -> Policy:
        """Batched policy; ``task`` picks the prompt of a multi-task set (Cheetah-dir direction)."""
        self.net.eval()
        prompt = None
        if self.config.use_prompt:
            if not self.eval_prompts:
                raise BenchError("PLDT has no evaluation prompt yet: train it or load a checkpoint")
            key = "default" if task is None else str(float(task) if _is_number(task) else task)
            if key not in self.eval_prompts:
                raise BenchError(
                    f"no prompt for task {key!r}; this agent has {sorted(self.eval_prompts)}"
                )
            prompt = self.eval_prompts[key].to_torch(self.device)
        net = self.net
        global_lstm = net.extractor is not None and self.config.extractor_scope == "global"
        cache = _WindowFeatures(net.extractor) if global_lstm else None  # type: ignore[arg-type]

        def forward(states, actions, rtg, timesteps, mask, last_only=False):  # type: ignore[no-untyped-def]
            n = states.shape[0]
            p = None if prompt is None else PromptBatch(
                **{f.name: getattr(prompt, f.name).expand(n, *getattr(prompt, f.name).shape[1:])
                   for f in fields(PromptBatch)}
            )  # fmt: skip
            feats = None if cache is None else cache(states)
            return net(states, actions, rtg, timesteps, mask, p, last_only=last_only,
                       state_features=feats)  # fmt: skip

        return SequencePolicy(forward, self.task, self.config.context, self.device)

    # The evaluation prompts travel with the weights ("prompt.<task>.<field>" entries).
    def state_dict(self) -> dict[str, torch.Tensor]:
        out = super().state_dict()
        for key, batch in self.eval_prompts.items():
            for f in fields(PromptBatch):
                out[f"prompt.{key}.{f.name}"] = to_tensor(
                    getattr(batch, f.name), torch.device("cpu")
                )
        return out

    def load_state_dict(self, state: Any) -> None:
        super().load_state_dict(state)
        prompts: dict[str, dict[str, np.ndarray]] = {}
        for k, v in state.items():
            if k.startswith("prompt."):
                # keys are "prompt.<task>.<field>" and a task key may hold dots ("-1.0")
                key, name = k[len("prompt.") :].rsplit(".", 1)
                prompts.setdefault(key, {})[name] = v.numpy()
        self.eval_prompts = {key: PromptBatch(**vals) for key, vals in prompts.items()}


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float | np.floating | np.integer) and not isinstance(x, bool)

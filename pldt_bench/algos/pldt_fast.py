"""PLDT's exact fast paths: the same numbers as the plain code in pldt.py, computed faster.

pldt.py reads as the paper describes the method (an ``nn.LSTM`` over each state's sub-blocks,
the prompt prepended to every row); ``PLDT(..., fast=True)`` — the default — selects the
paths below at construction, as d3rlpy picks its compiled path and nanoGPT keeps a ``flash``
flag beside the plain attention. Each one is pinned against the plain path by
tests/test_pldt_fast.py (values and gradients; under dropout where the path is used in
training):

- :func:`lstm_last_output`: the InnerLSTM's last output with the sub-block embedding folded
  into the first input projection and a hand-written recurrence and backward
  (:class:`LSTMLayer`) — about half the cost of autograd over ``nn.LSTM`` on a CPU;
- :func:`extract_once`: one extractor call for the main states and each *distinct* prompt row
  (training draws prompts from a few trajectories; evaluation expands one prompt to every
  environment);
- :func:`distinct_rows` / :func:`prefix_forward`: each distinct prompt through the transformer
  once, the rows reading its keys and values (a causal prefix does not depend on what follows).
  Exact without dropout, so evaluation always uses it; in training only when
  ``share_prompt_prefix`` asks (with dropout the rows that share a prompt share its masks);
- :class:`WindowFeatures`: evaluation extracts only the state each sliding window adds.

Rows are gathered with ``index_select``, never ``tensor[index]``: with repeated indices (a
prompt shared by many rows) the latter's backward (index_put_ with accumulate) adds the copies
in a thread-dependent order on a CPU, so the same seed gave different weights at 2 threads;
on a CPU index_select's backward (index_add_) adds them in a fixed order
(tests/test_pldt_fast.py::test_an_update_is_bitwise_repeatable_at_two_threads). On CUDA,
index_add_ uses atomic adds: bitwise repeatability is promised on a CPU only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd.function import once_differentiable

from pldt_bench.algos.transformer import Block, CausalTransformer, SelfAttention
from pldt_bench.data.samplers import PromptBatch


# ---------------------------------------------------------------------------- the LSTM
def lstm_last_output(patch: nn.Linear, lstm: nn.LSTM, x: torch.Tensor) -> torch.Tensor:
    """``lstm(patch(x))[0][:, -1]`` for x (N, S, patch_dim) → (N, C), equal up to rounding,
    with nn.LSTM's own parameters (so checkpoints and the plain path share them):

    - the sub-block embedding and layer 0's input projection are one linear map
      (W_ih (W_p x + b_p) + b_ih + b_hh = (W_ih W_p) x + …): a patch_dim → 4C GEMM instead
      of patch_dim → C → 4C;
    - each layer is one autograd Function with a hand-written backward (:class:`LSTMLayer`):
      it skips h_0 W_hh (h_0 = 0), writes every step into buffers allocated once, and computes
      the input weights' gradient in the orientation a thin (patch_dim-wide) GEMM runs fast
      in — where autograd over nn.LSTM's ops costs about twice as much on a CPU."""
    order = _gate_order(lstm.hidden_size, x.device)
    h = x.transpose(0, 1).contiguous()  # (S, N, patch_dim): time-major, each step contiguous
    for layer in range(lstm.num_layers):
        w_ih, w_hh = getattr(lstm, f"weight_ih_l{layer}"), getattr(lstm, f"weight_hh_l{layer}")
        bias = getattr(lstm, f"bias_ih_l{layer}") + getattr(lstm, f"bias_hh_l{layer}")
        if layer == 0:  # fold the sub-block embedding into the input projection
            bias = torch.addmv(bias, w_ih, patch.bias)
            w_ih = w_ih @ patch.weight
        h = LSTMLayer.apply(
            h,
            w_ih.index_select(0, order).t(),
            bias.index_select(0, order),
            w_hh.index_select(0, order).t(),
        )  # (S, N, C)
    return h[-1]


def _gate_order(hidden: int, device: torch.device) -> torch.Tensor:
    """Row permutation of nn.LSTM's (i, f, g, o) gate blocks into (i, f, o, g): the three
    sigmoid gates contiguous, the tanh gate last."""
    i = torch.arange(hidden, device=device)
    return torch.cat([i, i + hidden, i + 3 * hidden, i + 2 * hidden])


class LSTMLayer(torch.autograd.Function):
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


# ---------------------------------------------------------------------------- extraction
Features = Callable[[torch.Tensor], torch.Tensor]
"""(N, *obs) → (N, C): one feature per state (InnerLSTM.features)."""


def extract_once(
    features: Features, states: torch.Tensor | None, prompt_states: torch.Tensor | None
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Features (B, K, C) of ``states`` (B, K, *obs) and (B, K′, C) of ``prompt_states``
    (B, K′, *obs) — either may be None: not wanted — from one extractor call in which each
    distinct prompt row is extracted once and gathered back. A state's feature does not depend
    on the other states of the batch, so this changes nothing but the work (gradients of a
    shared row sum over its copies, as they would through separate copies)."""
    parts, n_main = [], 0
    if states is not None:
        parts.append(states.reshape(-1, *states.shape[2:]))
        n_main = parts[0].shape[0]
    inverse = None
    if prompt_states is not None:
        B, Kp = prompt_states.shape[:2]
        rows = prompt_states.reshape(B, -1)
        unique, inverse = torch.unique(rows, dim=0, return_inverse=True)
        parts.append(unique.reshape(-1, *prompt_states.shape[2:]))
    if not parts:
        return None, None
    feats = features(parts[0] if len(parts) == 1 else torch.cat(parts))
    main_feat = feats[:n_main].view(*states.shape[:2], -1) if n_main else None  # type: ignore[union-attr]
    p_feat = None
    if inverse is not None:
        p_feat = feats[n_main:].view(-1, Kp, feats.shape[-1]).index_select(0, inverse)  # (B, K′, C)
    return main_feat, p_feat


class WindowFeatures:
    """Evaluation: the InnerLSTM features of the previous window, so that each step extracts
    only the state it has not seen. A state's feature depends on that state alone, and the
    window slides by one step (or grows by one while episodes are younger than K), so when
    the new window's first columns equal the old one's last — compared, never assumed — their
    features are the old ones: the same actions for ~1/K of the extraction work."""

    def __init__(self, extractor: Callable[[torch.Tensor], torch.Tensor]) -> None:
        self.extractor = extractor  # (n, w, *obs) → (n, w, C)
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


# ---------------------------------------------------------------------------- the prompt prefix
def distinct_rows(prompt: PromptBatch[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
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


def select_rows(prompt: PromptBatch[torch.Tensor], rows: torch.Tensor) -> PromptBatch[torch.Tensor]:
    """The prompt batch's ``rows`` (every field)."""
    return PromptBatch(**{f.name: getattr(prompt, f.name)[rows] for f in fields(prompt)})


def keys_values(attn: SelfAttention, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """x (B, T, C) → the keys and values (B, H, T, D) that ``attn.forward`` computes from it."""
    B, T, C = x.shape
    k, v = F.linear(x, attn.qkv.weight[C:], attn.qkv.bias[C:]).split(C, dim=2)
    return (
        k.view(B, T, attn.n_head, C // attn.n_head).transpose(1, 2),
        v.view(B, T, attn.n_head, C // attn.n_head).transpose(1, 2),
    )


def prefix_forward(
    transformer: CausalTransformer,
    x: torch.Tensor,
    allowed: torch.Tensor,
    out_rows: torch.Tensor | None,
    prefix: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
) -> torch.Tensor:
    """``transformer([p[index]; x])`` at x's tokens, each distinct prefix computed once.

    ``prefix = (p, p_allowed, index)``: U distinct prefixes p (U, P, C) with their own
    attention mask (U, 1, P, P), row b of x (B, T, C) preceded by prefix ``index[b]``
    (PLDT's prompt); ``allowed`` (B, 1, T, P + T) is x's mask over [prefix; x]. A causal prefix
    does not depend on what follows it, so each distinct one runs through the blocks once and
    the rows read its keys and values — the outputs of the row-by-row forward without dropout
    (with dropout the prefix's masks are shared by the rows that share it). The last block
    needs only the prefix's keys and values. Returns (B, T, C) or (B, len(out_rows), C)."""
    p, p_allowed, index = prefix
    x = transformer.drop(x)
    p = transformer.drop(p)
    last = len(transformer.blocks) - 1
    for i, module in enumerate(transformer.blocks):
        block = cast(Block, module)  # nn.ModuleList is typed as holding plain Modules
        k, v = keys_values(block.attn, block.ln_1(p))
        if i < last:
            p = block(p, p_allowed, None)
        kv = (k.index_select(0, index), v.index_select(0, index))
        x = block(x, allowed, None, out_rows if i == last else None, kv)
    return transformer.ln_f(x)

"""An ensemble of ReLU MLPs run layer by layer over all members, with a hand-written backward.

CQL's twin critics (:class:`pldt_bench.algos.cql.TwinQ`) run through :func:`ensemble_mlp`: the
same numbers as running each critic's ``nn.Sequential`` one after the other (tests/
test_cql_equivalence.py compares the two, values and gradients), with fewer passes over memory.
Issue 17 measured why each piece is here; the docstrings below say what each one saves.
"""

from __future__ import annotations

from typing import Any

import torch
from torch.autograd.function import once_differentiable

ROWS_PER_PASS = 1024
"""Rows the critic ensemble computes at once. CQL scores (3n + 1)·B state-actions (7 936 at
batch 256): in one pass each layer's activations (8 MB per critic) leave the cache before the
next layer reads them; in passes of ~1 000 rows the critics ran 1.1-1.2x faster on the
development machine (AMD EPYC, one core), about d3rlpy's pass size (B·n rows)."""


def ensemble_mlp(x: torch.Tensor, params: list[torch.Tensor]) -> torch.Tensor:
    """x (..., in), its rows N, through the ensemble [w_1 (E, in, h), b_1 (E, 1, h), …] → (E, N, out).

    Rows go in passes of ``ROWS_PER_PASS``, each through all layers (forward, then backward):
    a pass's activations stay in cache between its layers (see ``ROWS_PER_PASS``)."""
    x = x.reshape(1, -1, x.shape[-1])  # (1, N, in)
    parts = [_EnsembleMLP.apply(c, *params) for c in x.split(ROWS_PER_PASS, dim=1)]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)  # (E, N, out)


class _EnsembleMLP(torch.autograd.Function):
    """An ensemble of ReLU MLPs, layer by layer over all members (``_bmm``), with a
    hand-written backward.

    forward(x (1 or E, N, in), w_1 (E, in, h), b_1 (E, 1, h), …, w_L, b_L) → (E, N, out):
    h_l = relu(h_{l−1} w_l + b_l), no ReLU after the last layer. What autograd through
    ``baddbmm`` / ``relu`` computes, with fewer passes over the (E, N, h) activations: the bias
    and ReLU are one in-place pass after the GEMM (``_add_relu_``), and the backward masks each
    layer's input gradient in place instead of allocating a new tensor for it (allocating and
    first-touching these 8-16 MB buffers cost as much as the pass itself on the development
    machine). Gradients of x are computed only when asked for."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, *params: torch.Tensor) -> torch.Tensor:
        ws, bs = params[0::2], params[1::2]
        E, last = ws[0].shape[0], len(ws) - 1
        hs, h = [], x
        for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
            hs.append(h)
            z = _bmm(h.expand(E, -1, -1), w)  # (E, N, out)
            h = torch.ops.aten._add_relu_(z, b) if i < last else z.add_(b)
        ctx.save_for_backward(*hs, *ws)
        ctx.n_layers = len(ws)
        return h

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, dy: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        saved, L = ctx.saved_tensors, ctx.n_layers
        hs, ws = saved[:L], saved[L:]
        E = ws[0].shape[0]
        grads: list[torch.Tensor | None] = [None] * (2 * L)
        dx = None
        dz = dy.contiguous()  # (E, N, out) gradient at layer l's pre-activation
        for i in reversed(range(L)):
            if ctx.needs_input_grad[1 + 2 * i]:
                grads[2 * i] = _bmm(hs[i].expand(E, -1, -1).transpose(1, 2), dz)
                grads[2 * i + 1] = dz.sum(1, keepdim=True)
            if i == 0:
                if ctx.needs_input_grad[0]:
                    dx = _bmm(dz, ws[0].transpose(1, 2))
                    dx = dx if hs[0].shape[0] == E else dx.sum(0, keepdim=True)
                break
            dh = _bmm(dz, ws[i].transpose(1, 2))  # (E, N, in)
            # × relu'(z_{l−1}): zero where layer l − 1's output is 0, in place.
            dz = torch.ops.aten.threshold_backward.grad_input(dh, hs[i], 0.0, grad_input=dh)
        return (dx, *grads)


def _bmm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``torch.bmm(a, b)`` for a small ensemble, one ``mm`` per member into one output: the
    same products; on one CPU core torch's bmm ran the critics' thin GEMMs (the 256 → 1 head,
    its gradients) 3-7x slower than mm, and the square ones no faster. A contraction over one
    element (the head's input gradient, an outer product) is a broadcast product."""
    if a.shape[2] == 1:
        return a * b  # (E, N, 1) × (E, 1, out)
    out = a.new_empty(a.shape[0], a.shape[1], b.shape[2])
    for e in range(a.shape[0]):
        torch.mm(a[e], b[e], out=out[e])
    return out

"""PLDT's fast paths (pldt_fast.py) against its plain code (pldt.py, ``fast=False``).

Each fast path must give the plain path's numbers: values and gradients in float64 to 1e-12,
under dropout with the same seed where the path runs in training, and the same evaluation
actions. The plain path itself is pinned to ``nn.LSTM`` as the paper describes the extractor.
"""

from __future__ import annotations

from dataclasses import fields, replace
from typing import Any

import numpy as np
import pytest
import torch
from test_sequence_agents import SMALL, TASK, make, toy_episodes

from pldt_bench.algos.base import seeded
from pldt_bench.algos.pldt import PLDT, InnerLSTM, PLDTConfig
from pldt_bench.algos.pldt_fast import WindowFeatures
from pldt_bench.errors import BenchError

VARIANTS = {
    "global": {},
    "local": {"extractor_scope": "local"},
    "lstm-2-layers": {"lstm_layers": 2},
    "reference-extractor": {"extractor_variant": "reference"},
    "no-extractor": {"extractor": "none"},
    "no-prompt": {"use_prompt": False},
}


def twins(**kw: Any) -> tuple[PLDT, PLDT]:
    """A fast and a plain PLDT with the same weights (same seed, same modules)."""
    fast = make(PLDT, PLDTConfig, **kw)
    plain = PLDT(fast.task, fast.config, fast.seed, fast=False)
    for (name, a), b in zip(
        fast.net.state_dict().items(), plain.net.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), name
    return fast, plain


def double_args(agent: PLDT, pick: list[int] | None = None) -> tuple[Any, ...]:
    """One sampled batch as the net's float64 arguments; ``pick`` repeats prompt rows (as
    top_return's few trajectories do)."""
    batch = agent.make_sampler(toy_episodes(), np.random.default_rng(0)).sample(6).to_torch()
    s, p = batch.segments, batch.prompts
    if p is not None:
        if pick is not None:
            p = type(p)(**{f.name: getattr(p, f.name)[pick] for f in fields(p)})
        p = replace(p, observations=p.observations.double(), returns_to_go=p.returns_to_go.double(),
                    rewards=p.rewards.double(), actions=p.actions.double())  # fmt: skip
    return (s.observations.double(), s.actions.double(), s.returns_to_go.double(), s.timesteps,
            s.mask, p)  # fmt: skip


def assert_same_grads(
    a: tuple[torch.Tensor | None, ...], b: tuple[torch.Tensor | None, ...]
) -> int:
    n = 0
    for x, y in zip(a, b, strict=True):
        assert (x is None) == (y is None)
        if x is not None:
            assert torch.allclose(x, y, rtol=0, atol=1e-12)
            n += int(x.abs().max() > 0)
    return n


# ------------------------------------------------------------------ the LSTM
@pytest.mark.parametrize("layers", [1, 2])
def test_inner_lstm_fast_path_equals_nn_lstm_in_values_and_gradients(layers: int) -> None:
    # The folded sub-block embedding and the hand-written recurrence backward (pldt_fast.py)
    # against the plain nn.LSTM path on the same parameters, in float64 so any formula slip shows.
    cfg = PLDTConfig(n_embd=16, lstm_layers=layers)
    with seeded(0):
        fast = InnerLSTM((17,), cfg).double()
    plain = InnerLSTM((17,), cfg, fast=False).double()
    plain.load_state_dict(fast.state_dict())
    x = torch.randn(6, 3, 17, dtype=torch.float64)
    ref = plain(x).reshape(18, -1)
    assert torch.equal(ref, plain.lstm(plain.patch(plain.split(x.reshape(18, 17))))[0][:, -1])
    out = fast(x).reshape(18, -1)
    assert torch.allclose(out, ref, rtol=0, atol=1e-12)
    w = torch.randn_like(ref)
    g_ref = torch.autograd.grad((ref * w).sum(), list(plain.parameters()))
    g_fast = torch.autograd.grad((out * w).sum(), list(fast.parameters()))
    assert assert_same_grads(g_fast, g_ref) == len(g_ref)  # every parameter gets a gradient


def test_the_reference_extractor_has_no_fast_path() -> None:
    assert not InnerLSTM((17,), PLDTConfig(n_embd=16, extractor_variant="reference")).fast
    assert InnerLSTM((17,), PLDTConfig(n_embd=16)).fast
    assert not InnerLSTM((17,), PLDTConfig(n_embd=16), fast=False).fast


# ------------------------------------------------------------------ extraction
@pytest.mark.parametrize("scope", ["global", "local"])
def test_shared_prompt_rows_are_extracted_once_with_the_same_values_and_gradients(
    scope: str,
) -> None:
    fast, plain = twins(extractor_scope=scope)
    fast.net.double(), plain.net.double()
    states, *_, p = double_args(fast, pick=[0, 1, 0, 2, 1, 0])
    main, feat = fast.net.extract(states, p)
    ref_main, ref_feat = plain.net.extract(states, p)
    assert torch.allclose(feat, ref_feat, rtol=0, atol=1e-12)
    w = torch.randn_like(ref_feat)
    loss, ref_loss = (feat * w).sum(), (ref_feat * w).sum()
    if scope == "global":
        assert torch.allclose(main, ref_main, rtol=0, atol=1e-12)
        wm = torch.randn_like(ref_main)
        loss, ref_loss = loss + (main * wm).sum(), ref_loss + (ref_main * wm).sum()
    else:
        assert main is None and ref_main is None
    g = torch.autograd.grad(loss, list(fast.net.extractor.parameters()))
    g_ref = torch.autograd.grad(ref_loss, list(plain.net.extractor.parameters()))
    assert assert_same_grads(g, g_ref) > 0


# ------------------------------------------------------------------ the whole network
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_fast_and_plain_networks_agree_under_dropout_with_the_same_seed(variant: str) -> None:
    # Training (dropout 0.1, row by row on both paths): the same dropout draws, so the same
    # outputs and gradients; evaluation: the fast path shares the prompt prefix.
    fast, plain = twins(n_layer=2, dropout=0.1, **VARIANTS[variant])
    fast.net.double(), plain.net.double()
    args = double_args(fast, pick=[0, 1, 0, 2, 1, 0])
    outs, grads = [], []
    for agent in (fast, plain):
        agent.net.train()
        with seeded(5):
            out = agent.net(*args)
        outs.append(out)
        grads.append(torch.autograd.grad(out.square().sum(), list(agent.net.parameters()),
                                         allow_unused=True))  # fmt: skip
    assert torch.allclose(outs[0], outs[1], rtol=0, atol=1e-12)
    assert assert_same_grads(*grads) > 10
    with seeded(6):
        other = fast.net(*args)
    assert not torch.allclose(other, outs[0])  # dropout was on: another seed, other numbers
    for agent in (fast, plain):
        agent.net.eval()
    for last_only in (False, True):
        with torch.no_grad():
            a, b = (ag.net(*args, last_only=last_only) for ag in (fast, plain))
        assert torch.allclose(a, b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("scope", ["global", "local"])
def test_shared_prompt_prefix_gives_the_same_outputs_and_gradients(scope: str) -> None:
    # Each distinct prompt through the transformer once (pldt_fast.prefix_forward) against the
    # plain [prompt ; main] row by row: evaluation (always shared) and training at dropout 0.
    fast, plain = twins(n_layer=2, extractor_scope=scope)
    fast.net.double(), plain.net.double()
    args = double_args(fast, pick=[0, 1, 0, 2, 1, 0])
    fast.net.eval(), plain.net.eval()
    for last_only in (False, True):
        shared = fast.net(*args, last_only=last_only)  # evaluation shares by default
        assert torch.allclose(shared, plain.net(*args, last_only=last_only), rtol=0, atol=1e-12)
        rowwise = fast.net(*args, last_only=last_only, share_prompt=False)
        assert torch.allclose(shared, rowwise, rtol=0, atol=1e-12)
    fast.net.train(), plain.net.train()  # dropout 0 in SMALL
    g_shared = torch.autograd.grad(fast.net(*args, share_prompt=True).square().sum(),
                                   list(fast.net.parameters()), allow_unused=True)  # fmt: skip
    g_rows = torch.autograd.grad(plain.net(*args).square().sum(), list(plain.net.parameters()),
                                 allow_unused=True)  # fmt: skip
    assert assert_same_grads(g_shared, g_rows) > 10
    assert not fast.config.share_prompt_prefix  # training default: row by row


def test_the_plain_path_refuses_the_shared_prefix() -> None:
    with pytest.raises(BenchError, match="fast=True"):
        PLDT(TASK, PLDTConfig(**SMALL, share_prompt_prefix=True), 0, fast=False)
    _, plain = twins()
    with pytest.raises(BenchError, match="fast=True"):
        plain.net(*double_args(plain), share_prompt=True)


def test_fast_and_plain_agents_train_to_the_same_losses() -> None:
    # A few float32 updates with dropout from the same seeds: equal up to float rounding.
    losses = []
    for fast in (True, False):
        agent = make(PLDT, PLDTConfig, n_layer=2, dropout=0.1)
        agent = agent if fast else PLDT(agent.task, agent.config, agent.seed, fast=False)
        sampler = agent.make_sampler(toy_episodes(), np.random.default_rng(0))
        with seeded(3):
            losses.append([agent.update(sampler.sample(8), i)["loss"] for i in range(5)])
    np.testing.assert_allclose(losses[0], losses[1], rtol=1e-5)
    assert len(set(losses[0])) == 5


# ------------------------------------------------------------------ evaluation
def _record_extractor(agent: PLDT) -> list[int]:
    """Counts the window columns each extractor call gets."""
    extracted: list[int] = []
    ext = agent.net.extractor
    assert ext is not None
    inner = ext.forward

    def count(states: torch.Tensor) -> torch.Tensor:
        extracted.append(states.shape[1])
        return inner(states)

    ext.forward = count  # type: ignore[method-assign]
    return extracted


@pytest.mark.parametrize("trim", [True, False])
def test_pldt_policy_reuses_window_features_with_the_same_actions(trim: bool) -> None:
    # Evaluation extracts only the newest state of each sliding window (pldt_fast.WindowFeatures)
    # and shares the prompt; every action must equal the plain policy's, which extracts every
    # window afresh and runs the prompt row by row.
    fast, plain = twins(n_layer=2)
    for agent in (fast, plain):
        agent.make_sampler(toy_episodes(), np.random.default_rng(0))
    extracted = {id(a): _record_extractor(a) for a in (fast, plain)}
    policies = [fast.policy(), plain.policy()]
    for pol in policies:
        pol.trim_padding = trim
        pol.reset(3, 20.0)
    rng = np.random.default_rng(1)
    K = SMALL["context"]
    for step in range(K + 4):
        obs = rng.normal(size=(3, 5))  # float64, as the environments return
        reward = None if step == 0 else rng.normal(size=3).astype(np.float32)
        a, b = (pol.act(obs, reward) for pol in policies)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    got = extracted[id(fast)]
    assert got[0] >= 1 and got[1:] == [1] * (K + 3)  # one new column per step
    # the plain policy extracts the whole window, then the prompt (K′ = 5), at every step
    assert extracted[id(plain)][-2:] == [K, fast.config.prompt_length]


def test_window_features_recompute_when_the_window_does_not_slide() -> None:
    calls: list[int] = []

    def ext(states: torch.Tensor) -> torch.Tensor:
        calls.append(states.shape[1])
        return states.sum(-1, keepdim=True)

    cache = WindowFeatures(ext)
    x = torch.randn(2, 4, 3)
    cache(x)
    slid = torch.cat([x[:, 1:], torch.randn(2, 1, 3)], dim=1)
    assert torch.equal(cache(slid), ext(slid)) and calls[:2] == [4, 1]
    other = torch.randn(2, 4, 3)  # not a slide of the last window: extracted afresh
    calls.clear()
    assert torch.equal(cache(other), other.sum(-1, keepdim=True)) and calls == [4]


@pytest.mark.slow
@pytest.mark.parametrize("share_prefix", [False, True])
def test_an_update_is_bitwise_repeatable_at_two_threads(share_prefix: bool) -> None:
    """Same weights, batch and seed → the same gradients, at torch's multi-threaded setting
    too. Training draws prompts from a few trajectories, so extraction gathers the features
    of a few distinct prompt rows into many: ``feats[index]``'s backward (index_put_ with
    accumulate) adds the duplicates in a thread-dependent order on a CPU and changed PLDT's
    extractor gradients in about half of the repeats; index_select's backward does not."""
    agent = make(PLDT, PLDTConfig, n_embd=128, context=20, batch_size=64, dropout=0.1,
                 share_prompt_prefix=share_prefix)  # fmt: skip
    batch = agent.make_sampler(toy_episodes(), np.random.default_rng(0)).sample(64).to_torch()
    s = batch.segments
    assert batch.prompts is not None
    rows = torch.unique(batch.prompts.observations.reshape(64, -1), dim=0).shape[0]
    assert rows < 64  # rows share prompts: the gather has duplicates to add

    def grads() -> list[torch.Tensor]:
        agent.net.zero_grad()
        with seeded(0):
            pred = agent.net(s.observations, s.actions, s.returns_to_go, s.timesteps, s.mask,
                             batch.prompts)  # fmt: skip
        pred.square().sum().backward()
        return [p.grad.clone() for p in agent.net.parameters() if p.grad is not None]

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        first = grads()
        for _ in range(8):  # the old gather differed in about half of the repeats
            assert all(torch.equal(a, b) for a, b in zip(first, grads(), strict=True))
    finally:
        torch.set_num_threads(threads)

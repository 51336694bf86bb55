"""DT, PLDT and GDT: token layout, masking, padding, the graph, the prompt, the switches.

PLDT's fast paths against its plain code: test_pldt_fast.py."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from pldt_bench.algos.base import TaskInfo, seeded
from pldt_bench.algos.dt import DT, DTConfig
from pldt_bench.algos.gdt import EDGES, GDT, GDTConfig, graph_relations
from pldt_bench.algos.pldt import PLDT, InnerLSTM, PLDTConfig
from pldt_bench.algos.transformer import SelfAttention, StepEmbedder, attention_mask, interleave
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.samplers import SegmentSampler

torch.set_num_threads(1)
TASK = TaskInfo("toy", (5,), 2, False, 50, 10.0, (20.0,))
SMALL = dict(context=4, n_layer=1, n_embd=16, dropout=0.0, warmup_steps=0, batch_size=16)


def toy_episodes(n: int = 12, T: int = 20, seed: int = 0) -> EpisodeSet:
    """Episodes whose action is a fixed linear function of the state: a task a model must learn."""
    rng = np.random.default_rng(seed)
    W = np.array([[0.5, -0.3], [0.2, 0.4], [-0.4, 0.1], [0.3, 0.3], [0.0, -0.5]], np.float32)
    eps = []
    for i in range(n):
        obs = rng.normal(size=(T + 1, 5)).astype(np.float32)
        act = np.tanh(obs[:-1] @ W)
        eps.append(dict(observations=obs, actions=act, rewards=rng.random(T) + i * 0.1,
                        terminated=False, truncated=True))  # fmt: skip
    return EpisodeSet.from_episodes(eps)


def make(agent_cls, cfg_cls, seed=0, task=TASK, **kw):  # type: ignore[no-untyped-def]
    return agent_cls(task, cfg_cls(**{**SMALL, **kw}), seed)


# ------------------------------------------------------------------ token layout and masks
def test_interleave_orders_return_state_action_per_step() -> None:
    r, s, a = (
        torch.full((1, 3, 1), float(v)) + torch.arange(3.0).view(1, 3, 1) * 10 for v in (0, 1, 2)
    )
    assert interleave(r, s, a)[0, :, 0].tolist() == [0, 1, 2, 10, 11, 12, 20, 21, 22]


def test_one_timestep_embedding_is_added_to_all_three_tokens_of_a_step() -> None:
    emb = StepEmbedder((5,), 2, False, 50, 8)
    for m in (emb.state, emb.ret, emb.action):
        torch.nn.init.zeros_(m.weight)
        torch.nn.init.zeros_(m.bias)
    t = torch.tensor([[0, 7, 49]])
    r, s, a = emb(torch.zeros(1, 3), torch.zeros(1, 3, 5), torch.zeros(1, 3, 2), t)
    expected = emb.timestep(t)
    assert torch.equal(r, expected) and torch.equal(s, expected) and torch.equal(a, expected)


def test_attention_mask_is_causal_skips_padding_and_keeps_the_diagonal() -> None:
    mask = torch.tensor([[False, True]])  # step 0 padded (left padding), step 1 real
    allowed = attention_mask(mask, 3)[0, 0]
    assert allowed.shape == (6, 6)
    expected = torch.zeros(6, 6, dtype=torch.bool)
    for i in range(6):
        expected[i, i] = True
        for j in range(3, i + 1):
            expected[i, j] = True
    assert torch.equal(allowed, expected)


@pytest.mark.parametrize("agent", ["dt", "gdt", "pldt"])
def test_padding_content_does_not_change_predictions_at_real_steps(agent: str) -> None:
    cls, cfg = {"dt": (DT, DTConfig), "gdt": (GDT, GDTConfig), "pldt": (PLDT, PLDTConfig)}[agent]
    model = make(cls, cfg)
    ep = toy_episodes()
    sampler = model.make_sampler(ep, np.random.default_rng(0))
    net = model.net.eval()
    B, K = 3, 4
    g = torch.Generator().manual_seed(0)
    states, actions = torch.randn(B, K, 5, generator=g), torch.randn(B, K, 2, generator=g)
    rtg, t = torch.randn(B, K, generator=g), torch.arange(K).repeat(B, 1)
    mask = torch.tensor([[False, False, True, True]] * B)
    extra = () if agent != "pldt" else (sampler.sample(B).prompts.to_torch(),)
    out = net(states, actions, rtg, t, mask, *extra)
    states2, actions2, rtg2 = states.clone(), actions.clone(), rtg.clone()
    states2[:, :2] += 100.0
    actions2[:, :2] -= 7.0
    rtg2[:, :2] = 3.0
    out2 = net(states2, actions2, rtg2, t, mask, *extra)
    assert torch.allclose(out[:, 2:], out2[:, 2:], atol=1e-5)


@pytest.mark.parametrize("agent", ["dt", "gdt"])
def test_causal_a_future_step_does_not_change_earlier_predictions(agent: str) -> None:
    cls, cfg = {"dt": (DT, DTConfig), "gdt": (GDT, GDTConfig)}[agent]
    net = make(cls, cfg).net.eval()
    g = torch.Generator().manual_seed(1)
    states, actions, rtg = (
        torch.randn(2, 4, 5, generator=g),
        torch.randn(2, 4, 2, generator=g),
        torch.randn(2, 4, generator=g),
    )
    t, mask = torch.arange(4).repeat(2, 1), torch.ones(2, 4, dtype=torch.bool)
    out = net(states, actions, rtg, t, mask)
    states[:, 3] += 5.0
    actions[:, 2] += 5.0  # a_2 comes after s_2: it may not influence the prediction at s_2
    out2 = net(states, actions, rtg, t, mask)
    assert torch.allclose(out[:, :3], out2[:, :3], atol=1e-5)
    assert not torch.allclose(out[:, 3], out2[:, 3])


# ------------------------------------------------------------------ GDT
def test_gdt_graph_matches_the_edge_list() -> None:
    rel = graph_relations(2)  # tokens: R0 s0 a0 R1 s1 a1 -> 0..5
    parents = {(i, j) for i in range(6) for j in range(6) if rel[i, j] and i != j}
    assert parents == {(2, 0), (2, 1), (5, 3), (5, 4), (3, 0), (3, 1), (3, 2), (4, 1), (4, 2)}
    assert rel.diagonal().eq(1).all()
    assert len(EDGES) == 7
    big = graph_relations(20)
    assert int(big.sum()) == 60 + 2 * 20 + 5 * 19  # self + within-step + cross-step edges


def test_relation_aware_attention_equals_the_brute_force_formula() -> None:
    torch.manual_seed(0)
    att = SelfAttention(8, 2, 0.0, n_relations=2).eval()
    x = torch.randn(1, 5, 8)
    rel = torch.randint(0, 2, (5, 5))
    allowed = torch.ones(1, 1, 5, 5, dtype=torch.bool).tril()
    out = att(x, allowed, rel)
    # brute force: score_ij = ((x_i + e_ij) Wq + bq) . ((x_j + e_ij) Wk + bk) / sqrt(d)
    W, b = att.qkv.weight, att.qkv.bias
    e = att.relation.weight[rel]  # (5, 5, 8)
    xi, xj = x[0][:, None, :] + e, x[0][None, :, :] + e
    q = (xi @ W[:8].T + b[:8]).view(5, 5, 2, 4)
    k = (xj @ W[8:16].T + b[8:16]).view(5, 5, 2, 4)
    v = (x[0] @ W[16:].T + b[16:]).view(5, 2, 4)
    score = (q * k).sum(-1).permute(2, 0, 1) / math.sqrt(4)  # (H, i, j)
    score = score.masked_fill(~allowed[0], float("-inf")).softmax(-1)
    y = torch.einsum("hij,jhd->ihd", score, v).reshape(5, 8)
    assert torch.allclose(out[0], att.proj(y), atol=1e-5)


@pytest.mark.parametrize("n_head", [1, 2])
def test_training_attention_equals_sdpa_with_the_same_dropout_draws(n_head: int) -> None:
    # Training attention is written out (transformer.py); it must give SDPA's values and draw
    # its dropout masks exactly as SDPA does, so seeded runs are unchanged.
    torch.manual_seed(0)
    att = SelfAttention(8, n_head, 0.3).train()
    x = torch.randn(3, 6, 8)
    mask = torch.tensor([[True] * 2, [False, True], [True] * 2])
    allowed = attention_mask(mask, 3)
    rows = torch.tensor([1, 4])
    for r in (None, rows):
        torch.manual_seed(1)
        out = att(x, allowed, rows=r)
        torch.manual_seed(1)
        q, k, v = (
            t.view(3, 6, n_head, 8 // n_head).transpose(1, 2) for t in att.qkv(x).split(8, 2)
        )
        if r is not None:
            q, a = q[:, :, r], allowed[:, :, r]
        else:
            a = allowed
        y = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=a, dropout_p=0.3)
        ref = att.resid_drop(att.proj(y.transpose(1, 2).reshape(3, q.shape[2], 8)))
        assert torch.allclose(out, ref, rtol=0, atol=1e-6)
        assert (out == 0).any()  # dropout was on


# ------------------------------------------------------------------ PLDT
def test_inner_lstm_splits_states_into_sub_blocks() -> None:
    ext = InnerLSTM((17,), PLDTConfig(n_embd=16))
    assert (ext.patch_size, ext.n_patches, ext.pad) == (5, 4, 3)  # 17 -> 4 blocks of 5, 3 zeros
    x = torch.arange(17.0).view(1, 17)
    blocks = ext.split(x)
    assert blocks.shape == (1, 4, 5)
    assert blocks[0, 0].tolist() == [0, 1, 2, 3, 4] and blocks[0, 3].tolist() == [15, 16, 0, 0, 0]
    img = InnerLSTM((4, 84, 84), PLDTConfig(n_embd=16))
    assert (img.n_patches, img.patch.in_features) == (49, 4 * 12 * 12)
    frames = torch.zeros(1, 4, 84, 84, dtype=torch.uint8)
    frames[0, 2, 12:24, 0:12] = 255  # channel 2 of the patch in row 1, column 0 -> patch 7
    patches = img.split(frames)
    assert patches[0, 7].view(4, 12, 12)[2].eq(1).all() and patches[0, 7].sum() == 144
    assert patches.sum() == 144
    ref = InnerLSTM((17,), PLDTConfig(n_embd=16, extractor_variant="reference"))
    assert ref.n_patches == 1 and ref.lstm.bidirectional and ref.out.in_features == 32
    assert ref(torch.randn(2, 3, 17)).shape == (2, 3, 16)


def test_inner_lstm_feature_is_the_last_sub_block_output() -> None:
    ext = InnerLSTM((6,), PLDTConfig(n_embd=8, patch_size=2)).eval()
    x = torch.randn(1, 1, 6)
    seq = ext.lstm(ext.patch(ext.split(x.view(1, 6))))[0]  # (1, 3, 8)
    assert torch.allclose(ext(x)[0, 0], seq[0, -1])


def test_prompt_changes_the_output_and_the_no_prompt_switch_removes_it() -> None:
    ep = toy_episodes()
    agent = make(PLDT, PLDTConfig)
    sampler = agent.make_sampler(ep, np.random.default_rng(0))
    batch = sampler.sample(4).to_torch()
    s = batch.segments
    net = agent.net.eval()
    out = net(s.observations, s.actions, s.returns_to_go, s.timesteps, s.mask, batch.prompts)
    other = replace(batch.prompts, observations=batch.prompts.observations + 1.0)
    out2 = net(s.observations, s.actions, s.returns_to_go, s.timesteps, s.mask, other)
    assert not torch.allclose(out, out2)

    plain = make(PLDT, PLDTConfig, use_prompt=False)
    assert plain.net.prompt_embed is None
    assert plain.make_sampler(ep, np.random.default_rng(0)).sample(4).prompts is None
    o1 = plain.net.eval()(
        s.observations, s.actions, s.returns_to_go, s.timesteps, s.mask, batch.prompts
    )
    o2 = plain.net(s.observations, s.actions, s.returns_to_go, s.timesteps, s.mask, other)
    assert torch.equal(o1, o2)


def test_ablation_switches_build_the_right_parts() -> None:
    assert make(PLDT, PLDTConfig, extractor="none").net.extractor is None
    local = make(PLDT, PLDTConfig, extractor_scope="local").net
    assert local.extractor is not None and local.embed.state is not None  # main states: linear
    glob = make(PLDT, PLDTConfig).net
    assert glob.embed.state is None and glob.prompt_embed.state is None  # both via the LSTM
    with pytest.raises(ValueError, match="prompt_selection"):
        PLDTConfig(prompt_selection="best")


@pytest.mark.parametrize("selection,pick", [("top_return", -1), ("lowest_return", 0)])
def test_evaluation_prompt_follows_the_selection(selection: str, pick: int) -> None:
    ep = toy_episodes()  # returns increase with the episode index
    agent = make(PLDT, PLDTConfig, prompt_selection=selection)
    agent.make_sampler(ep, np.random.default_rng(0))
    (prompt,) = agent.eval_prompts.values()
    chosen = int(np.argsort(ep.returns)[pick])
    # window "last": the K' = 5 steps before the final step of the chosen trajectory
    expected = ep.offsets[chosen + 1] - 6 + np.arange(5)
    assert prompt.indices[0].tolist() == expected.tolist()


def test_pldt_prompts_survive_save_and_load(tmp_path: Path) -> None:
    ep = toy_episodes()
    agent = make(PLDT, PLDTConfig)
    agent.make_sampler(ep, np.random.default_rng(0))
    agent.save(tmp_path / "ckpt")
    fresh = make(PLDT, PLDTConfig)
    fresh.load(tmp_path / "ckpt")
    obs = np.random.default_rng(1).normal(size=(3, 5)).astype(np.float32)
    acts = []
    for a in (agent, fresh):
        pol = a.policy()
        pol.reset(3, 20.0)
        acts.append(pol.act(obs, None))
    np.testing.assert_array_equal(acts[0], acts[1])


# ------------------------------------------------------------------ learning and determinism
@pytest.mark.parametrize("agent", ["dt", "gdt", "pldt"])
def test_each_agent_learns_the_toy_mapping(agent: str) -> None:
    cls, cfg = {"dt": (DT, DTConfig), "gdt": (GDT, GDTConfig), "pldt": (PLDT, PLDTConfig)}[agent]
    model = make(cls, cfg, lr=3e-3)
    sampler = model.make_sampler(toy_episodes(), np.random.default_rng(0))
    losses = [model.update(sampler.sample(32), i)["loss"] for i in range(250)]
    assert np.mean(losses[:10]) > 0.05
    assert np.mean(losses[-20:]) < 0.25 * np.mean(losses[:10])


def test_same_seed_same_weights_different_seed_different() -> None:
    def run(seed: int) -> dict[str, torch.Tensor]:
        model = make(DT, DTConfig, seed=seed, dropout=0.1)
        sampler = model.make_sampler(toy_episodes(), np.random.default_rng(seed))
        with seeded(seed):  # dropout draws from torch's generator; the trainer seeds it so
            for i in range(5):
                model.update(sampler.sample(8), i)
        return model.state_dict()

    a, b, c = run(0), run(0), run(1)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_policy_decrements_return_to_go_unless_delayed() -> None:
    for delayed, expected in ((False, 2.0 - 0.5), (True, 2.0)):
        task = replace(TASK, delayed=delayed)
        pol = DT(task, DTConfig(**SMALL), 0).policy()
        pol.reset(2, 20.0)  # rtg_scale 10 -> 2.0
        obs = np.zeros((2, 5), np.float32)
        pol.act(obs, None)
        pol.act(obs, np.array([5.0, 5.0]))
        assert pol.rtg[:, -1].tolist() == [expected] * 2
        assert pol.timesteps[:, -2:].tolist() == [[0, 1]] * 2
        assert pol.mask[:, -3:].tolist() == [[False, True, True]] * 2


@pytest.mark.parametrize("agent", ["dt", "pldt", "gdt"])
def test_discrete_frames(agent: str) -> None:
    cls, cfg = {"dt": (DT, DTConfig), "gdt": (GDT, GDTConfig), "pldt": (PLDT, PLDTConfig)}[agent]
    task = TaskInfo("atari", (4, 84, 84), 4, True, 100, 1.0, (20.0,))
    rng = np.random.default_rng(0)
    eps = [dict(observations=rng.integers(0, 255, (13, 84, 84), dtype=np.uint8),
                actions=rng.integers(0, 4, 12), rewards=rng.random(12), terminated=True,
                truncated=False) for _ in range(3)]  # fmt: skip
    ep = EpisodeSet.from_episodes(eps, frame_stack=4)
    model = cls(task, cfg(**{**SMALL, "context": 3}), 0)
    sampler = model.make_sampler(ep, rng)
    assert isinstance(sampler, SegmentSampler) or agent == "pldt"
    losses = [model.update(sampler.sample(4), i)["loss"] for i in range(3)]
    assert all(np.isfinite(losses))
    pol = model.policy()
    pol.reset(2, 20.0)
    a = pol.act(rng.integers(0, 255, (2, 4, 84, 84), dtype=np.uint8), None)
    assert a.dtype == np.int64 and a.shape == (2,) and ((a >= 0) & (a < 4)).all()


def test_multi_task_prompts_with_dotted_keys_survive_save_and_load(tmp_path: Path) -> None:
    # Cheetah-dir: the prompt's task key is the direction, e.g. "-1.0" (a dot inside the key).
    ep = toy_episodes()
    per_episode = np.where(np.arange(ep.n_episodes) % 2 == 0, 1.0, -1.0)
    direction = np.repeat(per_episode, ep.lengths)
    obs = ep.observations.copy()
    obs[:, 0] = 10 * direction  # the state itself tells which task a step belongs to
    ep = EpisodeSet(obs, ep.actions, ep.rewards, ep.offsets, ep.terminated, ep.truncated,
                    ep.final_observations, extras={"direction": direction})  # fmt: skip
    agent = make(PLDT, PLDTConfig)
    sampler = agent.make_sampler(ep, np.random.default_rng(0))
    assert sorted(agent.eval_prompts) == ["-1.0", "1.0"]
    batch = sampler.sample(8)
    row_dir = direction[batch.segments.indices[:, -1]]
    assert set(row_dir) == {1.0, -1.0}
    assert (batch.prompts.observations[:, :, 0] == 10 * row_dir[:, None]).all()  # own task's prompt
    agent.save(tmp_path / "ckpt")
    fresh = make(PLDT, PLDTConfig)
    fresh.load(tmp_path / "ckpt")
    assert sorted(fresh.eval_prompts) == ["-1.0", "1.0"]
    for d in (1.0, -1.0):
        np.testing.assert_array_equal(
            fresh.eval_prompts[str(d)].observations, agent.eval_prompts[str(d)].observations
        )
        assert (fresh.eval_prompts[str(d)].observations[..., 0] == 10 * d).all()
        fresh.policy(task=d)


@pytest.mark.parametrize("agent", ["dt", "gdt", "pldt"])
def test_last_only_equals_the_last_row_of_the_full_forward(agent: str) -> None:
    cls, cfg = {"dt": (DT, DTConfig), "gdt": (GDT, GDTConfig), "pldt": (PLDT, PLDTConfig)}[agent]
    model = make(cls, cfg)
    sampler = model.make_sampler(toy_episodes(), np.random.default_rng(0))
    batch = sampler.sample(3)
    seg, extra = (batch.segments, (batch.prompts.to_torch(),)) if agent == "pldt" else (batch, ())
    s = seg.to_torch()
    net = model.net.eval()
    full = net(s.observations, s.actions, s.returns_to_go, s.timesteps, s.mask, *extra)
    last = net(
        s.observations, s.actions, s.returns_to_go, s.timesteps, s.mask, *extra, last_only=True
    )
    assert last.shape == (3, 1, 2)
    assert torch.allclose(full[:, -1:], last, atol=1e-6)


@pytest.mark.parametrize("agent", ["dt", "gdt", "pldt"])
def test_policy_leaving_out_the_padding_columns_gives_the_same_actions(agent: str) -> None:
    cls, cfg = {"dt": (DT, DTConfig), "gdt": (GDT, GDTConfig), "pldt": (PLDT, PLDTConfig)}[agent]
    model = make(cls, cfg)
    model.make_sampler(toy_episodes(), np.random.default_rng(0))  # PLDT: evaluation prompt
    trimmed, full = model.policy(), model.policy()
    full.trim_padding = False
    seen = []
    for pol in (trimmed, full):
        pol.forward = _recording(pol.forward, seen)
        pol.reset(3, 20.0)
    rng = np.random.default_rng(1)
    for step in range(SMALL["context"] + 2):  # younger than K, then a full sliding window
        obs = rng.normal(size=(3, 5)).astype(np.float32)
        reward = None if step == 0 else rng.normal(size=3).astype(np.float32)
        a, b = trimmed.act(obs, reward), full.act(obs, reward)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    K = SMALL["context"]
    assert seen[0::2] == [min(t + 1, K) for t in range(K + 2)]  # trimmed windows grow to K
    assert seen[1::2] == [K] * (K + 2)


def _recording(forward, seen):  # type: ignore[no-untyped-def]
    def wrapped(states, *args, **kw):  # type: ignore[no-untyped-def]
        seen.append(states.shape[1])
        return forward(states, *args, **kw)

    return wrapped


def test_fused_adamw_gives_the_same_weights_as_the_per_parameter_loop() -> None:
    a, b = make(DT, DTConfig), make(DT, DTConfig)
    assert a.opt.defaults["fused"]
    groups = [{k: v for k, v in g.items() if k == "params" or k == "weight_decay"}
              for g in b.opt.param_groups]  # fmt: skip
    b.opt = torch.optim.AdamW(groups, lr=b.config.lr, fused=False)
    sampler_a = a.make_sampler(toy_episodes(), np.random.default_rng(0))
    sampler_b = b.make_sampler(toy_episodes(), np.random.default_rng(0))
    for i in range(5):
        a.update(sampler_a.sample(8), i)
        b.update(sampler_b.sample(8), i)
    pa, pb = dict(a.net.named_parameters()), dict(b.net.named_parameters())
    moved = 0
    for name, p in pa.items():
        assert torch.allclose(p, pb[name], rtol=0, atol=1e-6), name
        moved += int(not torch.equal(p, make(DT, DTConfig).net.state_dict()[name]))
    assert moved > 10


def test_policy_normalises_float64_observations_in_their_own_precision() -> None:
    # SequencePolicy normalises with data.transforms.normalize(round_first=False): the float64
    # observation minus the float32 mean over the std, rounded to float32 once — what the
    # sequence policies have always computed (rounding first differs in the last bit).
    rng = np.random.default_rng(0)
    mean, std = rng.normal(size=5).astype(np.float32), (rng.random(5) + 0.5).astype(np.float32)
    model = DT(replace(TASK, obs_mean=mean, obs_std=std), DTConfig(**SMALL), 0)
    obs = rng.normal(size=(200, 5)) * 3
    got = model.policy()._normalise(obs)
    assert got.dtype == np.float32 and np.array_equal(got, ((obs - mean) / std).astype(np.float32))
    assert not np.array_equal(got, ((obs.astype(np.float32) - mean) / std).astype(np.float32))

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

This module is the method as written. ``PLDT(..., fast=True)`` — the default — selects the exact
fast paths of pldt_fast.py at construction (a hand-written LSTM recurrence, each distinct prompt
row extracted once, the prompt as a shared transformer prefix at evaluation, the sliding
window's features reused); ``fast=False`` runs the plain code: the same numbers up to float
rounding (tests/test_pldt_fast.py), slower.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping
from dataclasses import dataclass, fields
from typing import Any, Generic

import numpy as np
import torch
from torch import nn

from pldt_bench.algos import pldt_fast as fast
from pldt_bench.algos.base import Agent, Policy, TaskInfo, seeded, to_tensor
from pldt_bench.algos.dt import DTConfig
from pldt_bench.algos.limits import at_least, one_of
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
            one_of(self, name, allowed)
        at_least(self, 1, "prompt_length", "lstm_layers", "prompt_top_k")
        at_least(self, 0, "patch_size")


# ---------------------------------------------------------------------------- the extractor
class InnerLSTM(nn.Module):
    """State → feature (C) by an LSTM over the state's sub-blocks (see the module docstring).

    ``fast`` (the paper variant only): the same feature from pldt_fast.lstm_last_output, with
    this module's parameters; False runs ``nn.LSTM`` as written below."""

    def __init__(self, obs_shape: tuple[int, ...], cfg: PLDTConfig, fast: bool = True) -> None:
        super().__init__()
        C = cfg.n_embd
        self.images, self.variant = len(obs_shape) == 3, cfg.extractor_variant
        self.fast = fast and self.variant == "paper"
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
            x = states.reshape(n, 1, -1).to(self.patch.weight.dtype)  # frames: uint8 → float
            return x / (255.0 if self.images else 1.0)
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
        if self.fast:
            return fast.lstm_last_output(self.patch, self.lstm, x)
        return self.lstm(self.patch(x))[0][:, -1]  # the last sub-block's output


# ---------------------------------------------------------------------------- the network
class PLDTNet(nn.Module):
    """[prompt (R̂′, s′, a′) × K′ ; main (R̂, s, a) × K] → transformer → action from main s_t.

    ``fast`` selects pldt_fast's exact paths (one extractor call with each distinct prompt row
    once; evaluation — and training with ``share_prompt_prefix`` — running each distinct prompt
    through the transformer once); False is the plain forward below, row by row."""

    def __init__(self, task: TaskInfo, cfg: PLDTConfig, fast: bool = True) -> None:
        super().__init__()
        if cfg.share_prompt_prefix and not fast:
            raise BenchError(
                "share_prompt_prefix is one of PLDT's fast paths: build it with fast=True"
            )
        self.cfg, self.fast = cfg, fast
        lstm = cfg.extractor == "lstm"
        self.extractor = InnerLSTM(task.obs_shape, cfg, fast) if lstm else None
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

    def extract(
        self, states: torch.Tensor | None, prompt: PromptBatch[torch.Tensor] | None
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """InnerLSTM features (B, K, C) of the main states (global scope; ``states`` None: not
        wanted) and (B, K′, C) of the prompt's, or None where the linear embedding is used."""
        if self.extractor is None:
            return None, None
        main = states if self.cfg.extractor_scope == "global" else None
        p_states = None if prompt is None else prompt.observations
        if self.fast:
            return fast.extract_once(self.extractor.features, main, p_states)
        return (
            None if main is None else self.extractor(main),
            None if p_states is None else self.extractor(p_states),
        )

    def forward(
        self,
        states: torch.Tensor,  # (B, K, *obs)
        actions: torch.Tensor,  # (B, K, act) or (B, K)
        returns_to_go: torch.Tensor,  # (B, K)
        timesteps: torch.Tensor,  # (B, K)
        mask: torch.Tensor,  # (B, K) bool
        prompt: PromptBatch[torch.Tensor] | None = None,  # K′ steps; required when use_prompt
        last_only: bool = False,  # evaluation: only the newest step's action is needed
        share_prompt: bool | None = None,  # fast path; None: in evaluation, or as configured
        state_features: torch.Tensor | None = None,  # (B, K, C) the InnerLSTM's, if computed
    ) -> torch.Tensor:
        """Actions (B, K, act) — or (B, 1, act) with ``last_only`` — from the main s_t tokens."""
        if self.prompt_embed is None:
            prompt = None  # the no-prompt ablation
        elif prompt is None:
            raise BenchError("this PLDT uses prompts (use_prompt = true) but none was given")
        elif self._shares_prompt(share_prompt):
            return self._forward_shared_prompt(
                states, actions, returns_to_go, timesteps, mask, prompt, last_only, state_features
            )
        if state_features is None:
            state_features, p_feat = self.extract(states, prompt)
        else:  # the main states' features were handed in (evaluation's WindowFeatures)
            p_feat = self.extract(None, prompt)[1]
        tokens = self._main_tokens(states, actions, returns_to_go, timesteps, state_features)
        if prompt is not None:  # [prompt ; main], row by row
            tokens = torch.cat([self._prompt_tokens(prompt, p_feat), tokens], dim=1)
            mask = torch.cat([prompt.mask, mask], dim=1)  # (B, K′ + K)
        K = states.shape[1]
        rows = token_rows(K, offset=1, start=tokens.shape[1] - 3 * K, device=tokens.device)
        rows = rows[-1:] if last_only else rows
        h = self.transformer(self.embed_ln(tokens), attention_mask(mask, 3), out_rows=rows)
        return self.head(h)  # outputs at the main s_t tokens → (B, K or 1, act)

    def _main_tokens(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        returns_to_go: torch.Tensor,
        timesteps: torch.Tensor,
        state_feat: torch.Tensor | None,
    ) -> torch.Tensor:
        """(B, 3K, C): R̂, s, a per step; the states embedded by ``state_feat`` (the
        InnerLSTM's) or, where None, by the embedder's own linear layer."""
        r, s, a = self.embed(returns_to_go, None if state_feat is not None else states, actions,
                             timesteps, state_emb=state_feat)  # fmt: skip
        return interleave(r, s, a)

    def _prompt_tokens(
        self, prompt: PromptBatch[torch.Tensor], p_feat: torch.Tensor | None
    ) -> torch.Tensor:
        """(B, 3K′, C): the prompt's R̂′ (or r′), s′, a′ tokens, with their own embeddings."""
        p_ret = prompt.returns_to_go if self.cfg.prompt_return == "rtg" else prompt.rewards
        pr, ps, pa = self.prompt_embed(  # type: ignore[misc]
            p_ret, None if p_feat is not None else prompt.observations, prompt.actions,
            prompt.timesteps, state_emb=p_feat,
        )  # fmt: skip
        return interleave(pr, ps, pa)

    # ------------------------------------------------------------ the shared prompt (fast)
    def _shares_prompt(self, share_prompt: bool | None) -> bool:
        if share_prompt is None:
            return self.fast and (not self.training or self.cfg.share_prompt_prefix)
        if share_prompt and not self.fast:
            raise BenchError("sharing the prompt prefix is one of PLDT's fast paths (fast=True)")
        return share_prompt

    def _forward_shared_prompt(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        returns_to_go: torch.Tensor,
        timesteps: torch.Tensor,
        mask: torch.Tensor,
        prompt: PromptBatch[torch.Tensor],
        last_only: bool,
        state_features: torch.Tensor | None,
    ) -> torch.Tensor:
        """``forward``'s outputs with each distinct prompt through the transformer once
        (pldt_fast.prefix_forward): the same numbers without dropout."""
        first, index = fast.distinct_rows(prompt)  # (U,), (B,)
        prompt = fast.select_rows(prompt, first)  # U distinct prompts
        if state_features is None:
            state_features, p_feat = self.extract(states, prompt)
        else:  # the main states' features were handed in (evaluation's WindowFeatures)
            p_feat = self.extract(None, prompt)[1]
        tokens = self._main_tokens(states, actions, returns_to_go, timesteps, state_features)
        rows = token_rows(states.shape[1], offset=1, device=tokens.device)
        rows = rows[-1:] if last_only else rows
        p_tokens = self._prompt_tokens(prompt, p_feat)  # (U, 3K′, C)
        P = p_tokens.shape[1]
        allowed = attention_mask(torch.cat([prompt.mask[index], mask], dim=1), 3)[:, :, P:]
        prefix = (self.embed_ln(p_tokens), attention_mask(prompt.mask, 3), index)
        h = fast.prefix_forward(self.transformer, self.embed_ln(tokens), allowed, rows, prefix)
        return self.head(h)  # outputs at the main s_t tokens → (B, K or 1, act)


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
    """Prompt Decision Transformer with InnerLSTM state extraction.

    ``fast`` (default True) selects pldt_fast's exact paths at construction; False runs the
    plain code of this module (the same numbers up to float rounding, slower)."""

    name = "pldt"
    Config = PLDTConfig
    batch_kind = "segments"
    window_fields = ("context", "prompt_length")
    supports_discrete = True

    def __init__(
        self, task: TaskInfo, config: PLDTConfig, seed: int, device: str = "cpu", fast: bool = True
    ) -> None:
        super().__init__(task, config, seed, device)
        self.fast = fast
        with seeded(seed):
            self.net = PLDTNet(task, config, fast).to(self.device)
        self.opt = adamw([self.net], config.lr, config.weight_decay)
        # Evaluation prompts (one per task key), fixed when the sampler is built and saved with
        # the weights, so a checkpoint evaluates the same without its dataset.
        self.eval_prompts: dict[str, PromptBatch[np.ndarray]] = {}

    def modules(self) -> dict[str, nn.Module]:
        return {"net": self.net}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"opt": self.opt}

    def generators(self) -> dict[str, torch.Generator | np.random.Generator]:
        """None of its own: initialisation and dropout draw from torch's global generator, which
        the trainer saves itself; the sampler reports its generators."""
        return {}

    def datasets(self) -> dict[str, str]:
        """{'prompt': prompt_dataset} when the prompts come from another dataset, else {}."""
        cfg = self.config
        return {"prompt": cfg.prompt_dataset} if cfg.use_prompt and cfg.prompt_dataset else {}

    def make_sampler(
        self,
        episodes: EpisodeSet,
        rng: np.random.Generator,
        extra: Mapping[str, EpisodeSet] | None = None,
    ) -> PromptedSampler:
        """Segments of ``episodes``, and prompts drawn from ``extra['prompt']`` (the loaded
        ``prompt_dataset``, see :meth:`datasets`) or from ``episodes`` themselves."""
        cfg, t = self.config, self.task
        segments = SegmentSampler(
            episodes, cfg.context, t.rtg_scale, rng, obs_mean=t.obs_mean, obs_std=t.obs_std,
            max_ep_len=t.max_episode_steps,
        )  # fmt: skip
        if not cfg.use_prompt:
            return PromptedSampler(segments, None, None)
        source = episodes
        if cfg.prompt_dataset:
            if extra is None or "prompt" not in extra:
                raise BenchError(
                    f"PLDT draws its prompts from {cfg.prompt_dataset!r} (prompt_dataset), which "
                    "was not handed in: pass make_sampler(..., extra={'prompt': <its episodes>}) "
                    "as the trainer does from agent.datasets()"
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
        prompt = self._eval_prompt(task)
        net = self.net
        global_lstm = net.extractor is not None and self.config.extractor_scope == "global"
        cache = fast.WindowFeatures(net.extractor) if self.fast and global_lstm else None  # type: ignore[arg-type]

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

    def _eval_prompt(self, task: Any) -> PromptBatch[torch.Tensor] | None:
        """The evaluation prompt of ``task`` (None: the task set's only one), or None without
        prompts."""
        if not self.config.use_prompt:
            return None
        if not self.eval_prompts:
            raise BenchError("PLDT has no evaluation prompt yet: train it or load a checkpoint")
        key = "default" if task is None else str(float(task) if _is_number(task) else task)
        if key not in self.eval_prompts:
            raise BenchError(
                f"no prompt for task {key!r}; this agent has {sorted(self.eval_prompts)}"
            )
        return self.eval_prompts[key].to_torch(self.device)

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

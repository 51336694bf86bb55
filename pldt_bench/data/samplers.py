"""Samplers: the batches every agent trains on, drawn from an :class:`EpisodeSet` with an explicit
``np.random.Generator``. Numpy only; ``batch.to_torch(device)`` converts at the agent's side.

- :class:`SegmentSampler` → :class:`SegmentBatch`: K-step windows with scaled return-to-go,
  timesteps and a padding mask (DT, PLDT, GDT, and BC on the last K states).
- :class:`PromptSampler` → :class:`PromptBatch`: K′-step trajectory prompts chosen by return
  rank or at random (PLDT, Prompt-DT), from the training set or another one, per task.
- :class:`TransitionSampler` → :class:`TransitionBatch`: uniform (s, a, r, s′, terminated)
  (BC, CQL).

Every sampler is a :class:`Sampler`: ``sample(batch_size)``, and ``generators()`` naming the
random generators it draws from, which the trainer checkpoints so that a resumed run draws
the same batches as an uninterrupted one.

Conventions shared by the sequence batches (pinned by tests/test_samplers.py):

- **timesteps** are the 0-based position of the step within its episode (DT's
  ``np.arange(si, si + tlen)``), optionally clipped to ``max_ep_len - 1`` like DT's "padding
  cutoff" so a timestep-embedding table of size ``max_ep_len`` never overflows.
- **returns_to_go[b, k]** is the undiscounted sum of the rewards from that step to the end of
  its episode in the data, divided by ``rtg_scale``; it never crosses an episode and is not
  bootstrapped at truncation. DT's loader also carries a (K+1)-th value (for return prediction,
  which its trainer drops: ``rtg[:, :-1]``); we keep (B, K) — the step after the window is
  ``rtg[k] - reward[k] / rtg_scale`` at the last real position, or 0 past the episode's end.
- **mask[b, k]** is True on real steps and False on padding. Padded positions hold 0 in
  observations (after normalisation), rewards, returns_to_go and timesteps, ``action_pad`` in
  actions, and -1 in ``indices``.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, Generic, Protocol, TypeVar, runtime_checkable

import numpy as np

from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.transforms import normalize, returns_to_go
from pldt_bench.errors import DataError, UnknownIdError

if TYPE_CHECKING:
    import torch

PAD_SIDES = ("left", "right")
SAMPLE_BY = ("length", "episode")
SELECTIONS = ("top_return", "random", "lowest_return")
WINDOWS = ("last", "first", "random")


# ---------------------------------------------------------------------------- the protocol
@runtime_checkable
class Sampler(Protocol):
    """What the trainer draws batches from (``Agent.make_sampler`` builds one).

    Subclass it to inherit ``generators() -> {}``; a sampler that draws random numbers returns
    its generators there, or a resumed run silently draws other batches."""

    def sample(self, batch_size: int) -> Any:
        """One training batch of ``batch_size`` rows."""
        ...

    def generators(self) -> dict[str, np.random.Generator | torch.Generator]:
        """Every random generator the sampler draws from, by its attribute path from the
        sampler (``"rng"``, ``"segments.rng"``): the trainer checkpoints their states under
        ``['sampler'].<path>``, the names checkpoints have always used."""
        return {}


# ---------------------------------------------------------------------------- batches
ArrayT = TypeVar("ArrayT", np.ndarray, "torch.Tensor")
"""What a batch's fields hold: numpy arrays as sampled, torch tensors after ``to_torch``."""


class _ToTorch:
    def _to_torch(self, device: Any) -> Any:
        """``type(self)`` with every field ``torch.as_tensor(field, device=device)``."""
        import torch

        names = [f.name for f in fields(self)]  # type: ignore[arg-type]
        return type(self)(**{k: torch.as_tensor(getattr(self, k), device=device) for k in names})


@dataclass(frozen=True)
class SegmentBatch(_ToTorch, Generic[ArrayT]):
    """B windows of K consecutive steps of one episode each (see the module docstring)."""

    observations: ArrayT
    """(B, K, *obs) float32, or (B, K, frame_stack, H, W) uint8 frames for image tasks."""
    actions: ArrayT
    """(B, K, act_dim) float32, or (B, K) int64 for discrete actions."""
    rewards: ArrayT
    """(B, K) float32 per-step rewards."""
    returns_to_go: ArrayT
    """(B, K) float32 return-to-go divided by rtg_scale."""
    timesteps: ArrayT
    """(B, K) int64 0-based step within the episode."""
    mask: ArrayT
    """(B, K) bool, True on real steps, False on padding."""
    indices: ArrayT
    """(B, K) int64 flat step index into the EpisodeSet (for its extras), -1 on padding."""

    def __len__(self) -> int:
        return int(self.mask.shape[0])

    def to_torch(self, device: Any = "cpu") -> SegmentBatch[torch.Tensor]:
        """The same batch with every field a torch tensor on ``device`` (bool, int64, float32
        and uint8 kept; images stay uint8 so the host→device copy is 4× smaller)."""
        return self._to_torch(device)


@dataclass(frozen=True)
class PromptBatch(SegmentBatch[ArrayT]):
    """B prompts of K′ steps (same fields as SegmentBatch, K′ in place of K).

    Prompts carry both the per-step rewards r′ (the PLDT paper's prompt tokens) and the scaled
    return-to-go (what Prompt-DT's code feeds); the agent picks. A prompt is never padded (too
    short trajectories are skipped), so ``mask`` is all True; it is kept so that the prompt and
    main masks concatenate."""

    def to_torch(self, device: Any = "cpu") -> PromptBatch[torch.Tensor]:
        """The same prompts with every field a torch tensor on ``device``."""
        return self._to_torch(device)


@dataclass(frozen=True)
class TransitionBatch(_ToTorch, Generic[ArrayT]):
    """B transitions drawn uniformly over all steps of the dataset."""

    observations: ArrayT
    """(B, *obs) float32, or (B, frame_stack, H, W) uint8."""
    actions: ArrayT
    """(B, act_dim) float32, or (B,) int64."""
    rewards: ArrayT
    """(B,) float32."""
    next_observations: ArrayT
    """(B, *obs): the next step's observation; an episode's final_observation at its last step."""
    terminated: ArrayT
    """(B,) bool: True only on the last step of a terminated episode (never at truncation)."""

    def __len__(self) -> int:
        return int(self.rewards.shape[0])

    def to_torch(self, device: Any = "cpu") -> TransitionBatch[torch.Tensor]:
        """The same batch with every field a torch tensor on ``device`` (dtypes kept)."""
        return self._to_torch(device)


# ---------------------------------------------------------------------------- helpers
def _check_choice(kind: str, value: str, known: tuple[str, ...]) -> None:
    if value not in known:
        raise UnknownIdError(kind, str(value), known, f"(choose one of {', '.join(known)})")


def _check_positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise DataError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _check_stats(
    ep: EpisodeSet, obs_mean: np.ndarray | None, obs_std: np.ndarray | None
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Validated float32 observation statistics, or (None, None) for no normalisation."""
    if (obs_mean is None) != (obs_std is None):
        raise DataError("give both obs_mean and obs_std (from observation_stats) or neither")
    if obs_mean is None or obs_std is None:
        return None, None
    if ep.frame_stack > 1:
        raise DataError("obs_mean/obs_std apply to vector observations, not image frames")
    shape = ep.observations.shape[1:]
    mean, std = np.asarray(obs_mean, dtype=np.float32), np.asarray(obs_std, dtype=np.float32)
    if mean.shape != shape or std.shape != shape:
        raise DataError(
            f"obs_mean/obs_std have shapes {mean.shape}/{std.shape}, the observations {shape}; "
            "compute them with observation_stats on this task's training set"
        )
    return mean, std


def _frame_indices(t: np.ndarray, start: np.ndarray, frame_stack: int) -> np.ndarray:
    """Flat frame indices for observations at steps ``t`` (shape S) of episodes starting at
    ``start`` (broadcastable to S): ``t`` itself, or for frame stacking (S, frame_stack) =
    ``t - frame_stack + 1 … t`` with the episode's first frame repeated before its start."""
    if frame_stack == 1:
        return t
    back = np.arange(1 - frame_stack, 1)  # (fs,) oldest first, as Gymnasium's FrameStack
    return np.maximum(t[..., None] + back, np.asarray(start)[..., None])


class _Steps:
    """Per-step arrays shared by the sequence samplers, computed once per EpisodeSet."""

    def __init__(
        self,
        ep: EpisodeSet,
        rtg_scale: float,
        obs_mean: np.ndarray | None,
        obs_std: np.ndarray | None,
        action_pad: float,
        max_ep_len: int | None,
    ) -> None:
        if not rtg_scale > 0:
            raise DataError(f"rtg_scale must be positive, got {rtg_scale}")
        obs_mean, obs_std = _check_stats(ep, obs_mean, obs_std)
        discrete = np.issubdtype(ep.actions.dtype, np.integer)
        if discrete and float(action_pad) != int(action_pad):
            raise DataError(f"discrete actions need an integer action_pad, got {action_pad}")
        if max_ep_len is not None:
            max_ep_len = _check_positive_int("max_ep_len", max_ep_len)
        self.ep = ep
        self.obs_mean, self.obs_std = obs_mean, obs_std
        self.action_pad = np.asarray(action_pad, dtype=ep.actions.dtype)
        self.max_ep_len = max_ep_len
        # (N,) float32 scaled return-to-go, summed in float64 once here.
        self.rtg = (returns_to_go(ep.rewards, ep.offsets) / rtg_scale).astype(np.float32)

    def windows(
        self, episode: np.ndarray, first: np.ndarray, length: np.ndarray, K: int, pad_side: str
    ) -> dict[str, np.ndarray]:
        """Fields of a batch of windows: row b holds steps ``first[b] … first[b] + length[b] - 1``
        of episode ``episode[b]`` (flat indices, 1 <= length <= K), padded to K on ``pad_side``."""
        ep = self.ep
        pos = np.arange(K)  # (K,)
        if pad_side == "left":
            n_pad = (K - length)[:, None]  # (B, 1)
            real = pos >= n_pad  # (B, K)
            idx = first[:, None] + (pos - n_pad)
        else:
            real = pos < length[:, None]
            idx = first[:, None] + pos
        pad = ~real
        safe = np.where(real, idx, first[:, None])  # (B, K) a valid index everywhere
        start = ep.offsets[episode][:, None]  # (B, 1)

        obs = ep.observations[_frame_indices(safe, start, ep.frame_stack)]  # (B, K, *obs)
        if self.obs_mean is not None and self.obs_std is not None:
            obs = normalize(obs, self.obs_mean, self.obs_std)
        timesteps = safe - start
        if self.max_ep_len is not None:
            np.minimum(timesteps, self.max_ep_len - 1, out=timesteps)
        actions, rewards, rtg = ep.actions[safe], ep.rewards[safe], self.rtg[safe]
        # Fancy indexing returned fresh arrays, so padding can be written in place.
        obs[pad] = 0
        actions[pad] = self.action_pad
        rewards[pad] = 0.0
        rtg[pad] = 0.0
        timesteps[pad] = 0
        idx[pad] = -1
        return dict(
            observations=obs, actions=actions, rewards=rewards, returns_to_go=rtg,
            timesteps=timesteps, mask=real, indices=idx,
        )  # fmt: skip


# ---------------------------------------------------------------------------- segments
class SegmentSampler(Sampler):
    """K-step windows for sequence models, drawn the way DT draws them.

    DT (kzl/decision-transformer gym/experiment.py ``get_batch``) picks a trajectory with
    probability ∝ its length and a start ``si`` uniform over its steps, takes steps
    ``si … si+K-1`` cut at the episode's end, and pads the short windows on the LEFT. Length-
    weighted trajectory + uniform start is exactly a uniform draw over all N steps, which is how
    ``sample_by="length"`` (the default) draws it; ``sample_by="episode"`` weights every
    trajectory equally instead. A window never crosses an episode boundary: it ends at the
    episode's last step, and the missing steps become padding.

    Padding (``pad_side="left"``, DT's; or ``"right"``): zeros for observations, rewards,
    returns-to-go and timesteps; ``action_pad`` for actions. DT pads actions with -10 and pads
    states with 0 *before* normalising (so its padded states are ``-mean/std``); the values are
    masked out of attention and loss either way, so we pad with 0 after normalising and default
    ``action_pad`` to 0 (pass ``action_pad=-10.0`` for DT's action padding).

    Image tasks (``ep.frame_stack > 1``): each step's observation is the stack of its last
    ``frame_stack`` single frames within the episode, the first frame repeated before the
    episode's start, giving (B, K, frame_stack, H, W) uint8.
    """

    def __init__(
        self,
        ep: EpisodeSet,
        K: int,
        rtg_scale: float,
        rng: np.random.Generator,
        *,
        obs_mean: np.ndarray | None = None,
        obs_std: np.ndarray | None = None,
        pad_side: str = "left",
        sample_by: str = "length",
        action_pad: float = 0.0,
        max_ep_len: int | None = None,
    ) -> None:
        self.K = _check_positive_int("K (context length)", K)
        _check_choice("pad_side", pad_side, PAD_SIDES)
        _check_choice("sample_by", sample_by, SAMPLE_BY)
        self.ep, self.rng = ep, rng
        self.pad_side, self.sample_by = pad_side, sample_by
        self._steps = _Steps(ep, rtg_scale, obs_mean, obs_std, action_pad, max_ep_len)

    def generators(self) -> dict[str, np.random.Generator | torch.Generator]:
        """The one generator every draw comes from."""
        return {"rng": self.rng}

    def sample(self, batch_size: int) -> SegmentBatch:
        """``batch_size`` windows, drawn independently (with replacement)."""
        b = _check_positive_int("batch_size", batch_size)
        ep, off = self.ep, self.ep.offsets
        if self.sample_by == "length":
            first = self.rng.integers(0, ep.n_steps, size=b)
            episode = np.searchsorted(off, first, side="right") - 1
        else:
            episode = self.rng.integers(0, ep.n_episodes, size=b)
            first = off[episode] + self.rng.integers(0, ep.lengths[episode])
        length = np.minimum(self.K, off[episode + 1] - first)
        return SegmentBatch(**self._steps.windows(episode, first, length, self.K, self.pad_side))


# ---------------------------------------------------------------------------- prompts
class _PromptPool:
    """One prompt source: its eligible trajectories ranked by return, and their windows."""

    def __init__(self, ep: EpisodeSet, steps: _Steps, K: int, window: str, label: str) -> None:
        # "last" needs K steps before the final one; "first" and "random" K steps anywhere.
        need = K + 1 if window == "last" else K
        eligible = np.flatnonzero(ep.lengths >= need)
        if eligible.size == 0:
            raise DataError(
                f"every trajectory of the prompt set{label} is shorter than the {need} steps a "
                f"{K}-step prompt (window={window!r}) needs (longest: {ep.lengths.max()}); "
                "use a shorter prompt or a prompt set with longer episodes"
            )
        self.ep, self.steps, self.K, self.window = ep, steps, K, window
        # Ascending by return, ties in dataset order (DT/Prompt-DT: np.argsort(returns)).
        self.ranked = eligible[np.argsort(ep.returns[eligible], kind="stable")]

    def batch(self, episode: np.ndarray, rng: np.random.Generator) -> PromptBatch:
        off, K = self.ep.offsets, self.K
        if self.window == "last":
            # mxu34/prompt-dt get_prompt and YTL7/PLDT: si = T - K - 1, the final step excluded.
            first = off[episode + 1] - K - 1
        elif self.window == "first":  # the trajectory's opening K steps (issue 13's ablation)
            first = off[episode].copy()
        else:
            first = off[episode] + rng.integers(0, self.ep.lengths[episode] - K + 1)
        length = np.full(episode.shape, K)
        return PromptBatch(**self.steps.windows(episode, first, length, K, "left"))


class PromptSampler(Sampler):
    """K′-step trajectory prompts for PLDT / Prompt-DT.

    ``source`` is the prompt set: the training set itself (the PLDT reference code), another
    quality of the same task (expert / medium / random prompts for the prompt-quality study), or
    a mapping task → EpisodeSet for multi-task training (Cheetah-dir: one set per direction; then
    ``sample``/``fixed`` take ``task=``). ``obs_mean``/``obs_std`` should be the *training* set's
    statistics (a mapping per task for multi-task), as Prompt-DT normalises prompt states.

    Which trajectory (``selection``), per batch row:

    - ``"top_return"`` (default; paper Eq. 3): uniform over the ``top_k`` highest-return
      trajectories; ``fixed`` gives the highest first.
    - ``"random"``: uniform over all trajectories (Prompt-DT's ``stochastic_prompt``; the PLDT
      paper's Fig. 15 found it better).
    - ``"lowest_return"``: the reference code's ``sorted_inds[-i]`` for row i = 0, 1, …, with
      ``sorted_inds`` ascending by return: since ``-0 == 0`` row 0 — and ``fixed(1)``, the only
      prompt its evaluation uses — is the LOWEST-return trajectory, rows 1, 2, … the highest,
      second highest, … (cycling past the end). Deterministic; reproduces YTL7/PLDT's defect.

    Which steps (``window``): ``"last"`` (default): the K′ steps before the final step (both
    reference codes: ``si = max(0, T - K′ - 1)``); ``"first"``: its first K′ steps (before a
    Hopper that falls has begun to fall); ``"random"``: a uniform K′-step window inside
    the trajectory. Trajectories too short for a full window (T < K′ + 1 for "last", T < K′ for
    "random") are skipped — never padded — and do not count in the ranking; if none is long
    enough, a DataError says so. Return-to-go in prompts is taken over the whole trajectory (as
    in Prompt-DT), timesteps are the steps' positions in it (0-based).
    """

    def __init__(
        self,
        source: EpisodeSet | Mapping[Hashable, EpisodeSet],
        rtg_scale: float,
        rng: np.random.Generator,
        *,
        K: int = 5,
        selection: str = "top_return",
        top_k: int = 5,
        window: str = "last",
        obs_mean: np.ndarray | Mapping[Hashable, np.ndarray] | None = None,
        obs_std: np.ndarray | Mapping[Hashable, np.ndarray] | None = None,
        action_pad: float = 0.0,
        max_ep_len: int | None = None,
    ) -> None:
        self.K = _check_positive_int("K (prompt length K′)", K)
        self.top_k = _check_positive_int("top_k", top_k)
        _check_choice("prompt selection", selection, SELECTIONS)
        _check_choice("prompt window", window, WINDOWS)
        self.selection, self.window, self.rng = selection, window, rng
        sets: Mapping[Hashable, EpisodeSet] = (
            {None: source} if isinstance(source, EpisodeSet) else source
        )
        if not sets:
            raise DataError("the prompt source mapping is empty: give one EpisodeSet per task")

        def per_task(value: Any, task: Hashable) -> Any:
            if not isinstance(value, Mapping):
                return value
            if task not in value:
                raise DataError(f"obs_mean/obs_std give no statistics for prompt task {task!r}")
            return value[task]

        self._pools = {
            task: _PromptPool(
                ep,
                _Steps(ep, rtg_scale, per_task(obs_mean, task), per_task(obs_std, task),
                       action_pad, max_ep_len),
                self.K, window, "" if task is None else f" of task {task!r}",
            )
            for task, ep in sets.items()
        }  # fmt: skip

    @property
    def tasks(self) -> list[Hashable]:
        """The tasks the prompts cover ([None] for a single prompt set)."""
        return list(self._pools)

    def ranked(self, task: Hashable = None) -> np.ndarray:
        """(E′,) eligible trajectory indices of the prompt set, ascending by return."""
        return self._pool(task).ranked

    def _pool(self, task: Hashable) -> _PromptPool:
        if task in self._pools:
            return self._pools[task]
        known = [str(t) for t in self._pools]
        if task is None:
            raise DataError(
                f"this PromptSampler holds one prompt set per task; pass task= one of {known}"
            )
        if None in self._pools:
            raise DataError(f"this PromptSampler has a single prompt set; drop task={task!r}")
        raise UnknownIdError("prompt task", str(task), known)

    def generators(self) -> dict[str, np.random.Generator | torch.Generator]:
        """The one generator every draw comes from."""
        return {"rng": self.rng}

    def sample(self, batch_size: int, task: Hashable = None) -> PromptBatch:
        """One prompt per batch row, for training (rows drawn independently)."""
        b = _check_positive_int("batch_size", batch_size)
        pool = self._pool(task)
        return pool.batch(self._choose(pool.ranked, b, self.rng, best_first=False), self.rng)

    def fixed(
        self, n: int = 1, task: Hashable = None, rng: np.random.Generator | None = None
    ) -> PromptBatch:
        """The prompt(s) used at evaluation: ``top_return`` the highest-return trajectory (then
        the next ones, within the top k), ``lowest_return`` the lowest (then as ``sample``),
        ``random`` drawn from ``rng`` (default: the sampler's). With ``window="random"`` the
        window start is drawn from that rng too; otherwise the result depends on nothing random."""
        n = _check_positive_int("n", n)
        rng = self.rng if rng is None else rng
        pool = self._pool(task)
        return pool.batch(self._choose(pool.ranked, n, rng, best_first=True), rng)

    def _choose(
        self, ranked: np.ndarray, n: int, rng: np.random.Generator, best_first: bool
    ) -> np.ndarray:
        """(n,) trajectory indices, one per row, from ``ranked`` (ascending by return)."""
        if self.selection == "top_return":
            top = ranked[::-1][: self.top_k]  # best first; all of them if fewer than top_k
            return top[np.arange(n) % top.size] if best_first else top[rng.integers(0, top.size, n)]
        if self.selection == "random":
            return ranked[rng.integers(0, ranked.size, n)]
        return ranked[-np.arange(n) % ranked.size]  # the reference's sorted_inds[-i], i = 0, 1, …


# ---------------------------------------------------------------------------- transitions
class TransitionSampler(Sampler):
    """Uniform single-step transitions for BC and CQL.

    ``next_observations`` of an episode's last step is its ``final_observation`` (never the next
    episode's first); ``terminated`` is True only there and only for terminated episodes, so a
    time-limit truncation stays bootstrappable. Frame-stacked tasks stack both observations the
    same way as SegmentSampler."""

    def __init__(
        self,
        ep: EpisodeSet,
        rng: np.random.Generator,
        *,
        obs_mean: np.ndarray | None = None,
        obs_std: np.ndarray | None = None,
    ) -> None:
        self.ep, self.rng = ep, rng
        self.obs_mean, self.obs_std = _check_stats(ep, obs_mean, obs_std)

    def generators(self) -> dict[str, np.random.Generator | torch.Generator]:
        """The one generator every draw comes from."""
        return {"rng": self.rng}

    def sample(self, batch_size: int) -> TransitionBatch:
        """``batch_size`` transitions uniform over all steps (with replacement)."""
        b = _check_positive_int("batch_size", batch_size)
        ep, fs = self.ep, self.ep.frame_stack
        t = self.rng.integers(0, ep.n_steps, size=b)  # (B,)
        episode = np.searchsorted(ep.offsets, t, side="right") - 1
        start, end = ep.offsets[episode], ep.offsets[episode + 1]
        obs = ep.observations[_frame_indices(t, start, fs)]
        nxt_idx = _frame_indices(t + 1, start, fs)  # (B,) or (B, fs); == end: final obs
        final = nxt_idx == (end if fs == 1 else end[:, None])
        nxt = ep.observations[np.minimum(nxt_idx, ep.n_steps - 1)]
        owner = episode if fs == 1 else np.broadcast_to(episode[:, None], final.shape)
        nxt[final] = ep.final_observations[owner[final]]
        if self.obs_mean is not None and self.obs_std is not None:
            obs = normalize(obs, self.obs_mean, self.obs_std)
            nxt = normalize(nxt, self.obs_mean, self.obs_std)
        last = t == end - 1
        return TransitionBatch(
            observations=obs,
            actions=ep.actions[t],
            rewards=ep.rewards[t],
            next_observations=nxt,
            terminated=last & ep.terminated[episode],
        )

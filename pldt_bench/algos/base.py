"""The agent protocol: the one extension point every agent — ours or a user's — implements.

An :class:`Agent` declares the batches it trains on (``batch_kind``: K-step ``"segments"`` or
single-step ``"transitions"``; it may override :meth:`Agent.make_sampler` for more, as PLDT does
for prompts), turns a batch into an update (:meth:`Agent.update` → metrics), hands out a
:class:`Policy` for evaluation, and saves / loads its weights as safetensors. The trainer,
evaluator, results store and report never know which agent they run.

What the trainer reads from an agent, all declared here (it looks nowhere else):
``batch_size`` and ``warmup_steps`` (properties over the Config's fields),
``modules()`` / ``optimizers()`` (weights and optimiser state to checkpoint), ``generators()``
(random generators to checkpoint for an exact resume), ``datasets()`` (datasets beside the
task's that the trainer loads and hands to ``make_sampler``), ``update`` and ``policy``.

A :class:`Policy` is batched over environments: ``reset(n_envs, target_return)``, then
``act(obs, last_reward)`` once per step for all environments at once; it keeps its own
per-environment context (the last K steps for sequence models, the prompt for PLDT).
"""

from __future__ import annotations

import dataclasses
import json
import math
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol, cast, runtime_checkable

import gymnasium as gym
import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save
from torch import nn

from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.samplers import Sampler, SegmentSampler, TransitionSampler
from pldt_bench.data.transforms import observation_stats
from pldt_bench.errors import BenchError
from pldt_bench.io import atomic_write_bytes, atomic_write_text

CHECKPOINT_FORMAT = 1


@dataclass(frozen=True)
class TaskInfo:
    """What an agent may know about its task: spaces, return convention, dataset statistics."""

    task_id: str
    """Task id ('hopper-medium')."""
    obs_shape: tuple[int, ...]
    """Per-step observation shape the agent sees ((11,), or (4, 84, 84) stacked frames)."""
    action_dim: int
    """Continuous: action dimensions; discrete: number of actions."""
    discrete: bool
    """True for a Discrete action space (Atari)."""
    max_episode_steps: int
    """Episode time limit; sizes timestep embeddings."""
    rtg_scale: float
    """Divisor for returns-to-go entering a sequence model."""
    rtg_targets: tuple[float, ...]
    """Conditioning returns for evaluation (first = the main one)."""
    delayed: bool = False
    """Delayed-reward task: sequence policies do not decrement the return-to-go."""
    obs_mean: np.ndarray | None = None
    """(obs_dim,) dataset observation mean for normalisation (vector tasks), or None."""
    obs_std: np.ndarray | None = None
    """(obs_dim,) dataset observation std (floored), or None."""
    action_low: float = -1.0
    """Lower bound of every continuous action dimension."""
    action_high: float = 1.0
    """Upper bound of every continuous action dimension."""

    @property
    def images(self) -> bool:
        return len(self.obs_shape) == 3

    @classmethod
    def from_task(
        cls, task: Any, episodes: EpisodeSet | None = None, normalize: bool = True
    ) -> TaskInfo:
        """From a TaskSpec and its training set (statistics from the data, spaces from the env;
        importing any pldt_bench module registered the environments)."""
        env = gym.make(task.gym_id)
        try:
            obs_space, act_space = env.observation_space, env.action_space
        finally:
            env.close()
        # Observations are a Box (vectors, or frame-stacked images): their shape is never None.
        obs_shape = cast("tuple[int, ...]", obs_space.shape)
        discrete = isinstance(act_space, gym.spaces.Discrete)
        mean = std = None
        if normalize and episodes is not None and len(obs_shape) == 1:
            mean, std = observation_stats(episodes)
        low = high = 0.0
        if isinstance(act_space, gym.spaces.Discrete):
            action_dim = int(act_space.n)
        else:
            box = cast("gym.spaces.Box", act_space)  # continuous actions
            low, high = float(np.min(box.low)), float(np.max(box.high))
            action_dim = int(np.prod(box.shape))
        return cls(
            task_id=task.id,
            obs_shape=tuple(obs_shape),
            action_dim=action_dim,
            discrete=discrete,
            max_episode_steps=task.max_episode_steps,
            rtg_scale=task.rtg_scale,
            rtg_targets=tuple(task.rtg_targets),
            delayed=task.delayed,
            obs_mean=mean,
            obs_std=std,
            action_low=low,
            action_high=high,
        )

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        for k in ("obs_mean", "obs_std"):
            out[k] = None if out[k] is None else np.asarray(out[k]).tolist()
        out["obs_shape"], out["rtg_targets"] = list(self.obs_shape), list(self.rtg_targets)
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> TaskInfo:
        """The inverse of :meth:`to_json`. Statistics that are not finite (or a std that is
        not positive) raise ValueError: a policy would act on NaN observations."""
        d = dict(data)
        for k in ("obs_mean", "obs_std"):
            d[k] = None if d.get(k) is None else np.asarray(d[k], dtype=np.float32)
            if d[k] is not None and not np.all(np.isfinite(d[k])):
                raise ValueError(f"its task's {k} holds NaN or inf")
        if d["obs_std"] is not None and not np.all(d["obs_std"] > 0):
            raise ValueError("its task's obs_std has values <= 0")
        d["obs_shape"], d["rtg_targets"] = tuple(d["obs_shape"]), tuple(d["rtg_targets"])
        if not all(math.isfinite(float(x)) for x in (d["rtg_scale"], *d["rtg_targets"])):
            raise ValueError("its task's rtg_scale or rtg_targets hold NaN or inf")
        return cls(**d)


@runtime_checkable
class Policy(Protocol):
    """A batched evaluation policy with its own per-environment context."""

    def reset(self, n_envs: int, target_return: float | np.ndarray) -> None:
        """Start new episodes in ``n_envs`` environments, conditioned on ``target_return``."""

    def act(self, obs: np.ndarray, last_reward: np.ndarray | None) -> np.ndarray:
        """Actions (n_envs, act_dim) or (n_envs,) for observations (n_envs, *obs_shape).

        ``last_reward`` holds the reward each environment returned for the previous action
        (None at the first step)."""


def config_from_mapping(config_cls: type, values: Mapping[str, Any], where: str) -> Any:
    """Build a frozen config dataclass from plain values (TOML, JSON): numbers and booleans
    checked and coerced, lists made tuples; a wrong type or a value the Config refuses fails
    naming the hyperparameter. The names are checked by the caller that knows where they came
    from (the agent card names the table: ``AgentCard.config_for``); a name the Config lacks
    still fails here, as the dataclass's own one-line error."""
    clean = {}
    for name, value in values.items():
        default = getattr(config_cls, name, None)
        if isinstance(default, bool) and not isinstance(value, bool):
            raise BenchError(
                f"{where}: hyperparameter {name!r} must be true or false, got {value!r}"
            )
        if isinstance(default, int | float) and not isinstance(default, bool):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise BenchError(
                    f"{where}: hyperparameter {name!r} must be a number, got {value!r}"
                )
            if isinstance(value, float) and not math.isfinite(value):
                raise BenchError(
                    f"{where}: hyperparameter {name!r} = {value!r} is not a finite number; "
                    "give a real value"
                )
            if isinstance(default, int) and isinstance(value, int) and abs(value) > 2**31 - 1:
                raise BenchError(
                    f"{where}: hyperparameter {name!r} = {value} is out of range (at most "
                    f"{2**31 - 1:,}); give a size this machine can hold"
                )
            value = type(default)(value) if isinstance(default, float) else value
        if isinstance(default, tuple) and isinstance(value, list):
            value = tuple(value)
        clean[name] = value
    try:
        return config_cls(**clean)
    except (TypeError, ValueError) as exc:
        raise BenchError(f"{where}: {exc}") from None


class Agent(ABC):
    """Base class of all agents (one level of inheritance, STYLE.md §2).

    Subclasses set ``name``, ``Config`` (a frozen dataclass whose fields are the agent's
    hyperparameters, each with a one-line docstring, ``batch_size`` among them) and
    ``batch_kind``; build their networks and optimisers in ``__init__``; implement ``update``
    and ``policy``. Everything that holds weights must be reachable from ``modules()`` and
    ``optimizers()``, and every random generator the agent draws from from ``generators()``,
    so that checkpoints, determinism and resume work without per-agent code in the trainer.
    """

    name: ClassVar[str] = "agent"
    Config: ClassVar[type]
    batch_kind: ClassVar[str] = "segments"
    supports_discrete: ClassVar[bool] = False
    supports_continuous: ClassVar[bool] = True
    reward_timing_blind: ClassVar[bool] = False
    """True when training reads no per-step reward, at most each trajectory's total return
    (which delayed and interval rewards keep): in a reward-variant table the agent is a control."""
    window_fields: ClassVar[tuple[str, ...]] = ()
    """Config fields that are windows of steps of an episode (DT's context K, PLDT's prompt K′):
    the trainer refuses one longer than the task's episodes before loading any data."""

    def __init__(self, task: TaskInfo, config: Any, seed: int, device: str = "cpu") -> None:
        if task.discrete and not self.supports_discrete:
            raise BenchError(
                f"agent {self.name!r} has no discrete-action variant; task {task.task_id!r} has "
                "discrete actions (pick an agent whose card lists the atari family)"
            )
        if not task.discrete and not self.supports_continuous:
            raise BenchError(
                f"agent {self.name!r} only handles discrete actions ({task.task_id!r} is continuous)"
            )
        self.task, self.config, self.seed, self.device = task, config, seed, torch.device(device)

    # -------------------------------------------------------------- to implement
    @abstractmethod
    def modules(self) -> dict[str, nn.Module]:
        """Named modules holding all weights (saved in checkpoints)."""

    @abstractmethod
    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """Named optimisers (their state goes into resumable checkpoints)."""

    @abstractmethod
    def update(self, batch: Any, step: int) -> dict[str, float]:
        """One gradient step on ``batch``; returns scalar metrics ('loss', ...)."""

    @abstractmethod
    def policy(self, **context: Any) -> Policy:
        """An evaluation policy (``context``: e.g. ``task=`` for multi-task prompts)."""

    # -------------------------------------------------------------- defaults
    @property
    def batch_size(self) -> int:
        """Rows per training batch (the trainer draws batches of it): the Config's
        ``batch_size``, refused unless a positive integer."""
        value = getattr(self.config, "batch_size", None)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise BenchError(
                f"agent {self.name!r}: its Config needs a positive integer field 'batch_size' "
                f"(got {value!r}); the trainer draws batches of that size"
            )
        return value

    @property
    def warmup_steps(self) -> int:
        """Updates of linear learning-rate warm-up for every optimiser, which the trainer
        schedules (DT's ``min((t + 1) / warmup_steps, 1)``): the Config's ``warmup_steps``, or
        0 (no warm-up) for a Config without one (only the DT family has it)."""
        return int(getattr(self.config, "warmup_steps", 0) or 0)

    def generators(self) -> dict[str, np.random.Generator | torch.Generator]:
        """Every random generator the agent itself draws from during training (besides
        torch's global one, which the trainer seeds and checkpoints), by its attribute path
        from the agent (CQL: ``{"gen": self.gen}``). The trainer saves their states in every
        checkpoint, as ``['agent'].<path>``, so a resumed run continues the same draws."""
        return {}

    def datasets(self) -> dict[str, str]:
        """Datasets this agent trains on beside the task's, by role → dataset or task id
        (PLDT with ``prompt_dataset``: ``{"prompt": ...}``). The trainer loads them and passes
        them to :meth:`make_sampler` as ``extra``; the agent does no I/O itself."""
        return {}

    def make_sampler(
        self,
        episodes: EpisodeSet,
        rng: np.random.Generator,
        extra: Mapping[str, EpisodeSet] | None = None,
    ) -> Sampler:
        """The sampler the trainer draws batches from (by ``batch_kind``); ``extra`` holds the
        datasets :meth:`datasets` names, by role (the default sampler needs none)."""
        t = self.task
        if self.batch_kind == "transitions":
            return TransitionSampler(episodes, rng, obs_mean=t.obs_mean, obs_std=t.obs_std)
        return SegmentSampler(
            episodes, self.config.context, t.rtg_scale, rng, obs_mean=t.obs_mean,
            obs_std=t.obs_std, max_ep_len=t.max_episode_steps,
        )  # fmt: skip

    def train(self, mode: bool = True) -> None:
        for m in self.modules().values():
            m.train(mode)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """All weights as one flat {'<module>.<param>': tensor} mapping (safetensors-ready)."""
        out = {}
        for name, module in self.modules().items():
            for k, v in module.state_dict().items():
                out[f"{name}.{k}"] = v.detach().cpu().contiguous()
        return out

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        for name, module in self.modules().items():
            prefix = f"{name}."
            part = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
            try:
                module.load_state_dict(part)
            except RuntimeError as exc:
                raise BenchError(
                    f"checkpoint weights do not fit agent {self.name!r} ({str(exc).splitlines()[0]}); "
                    "was it trained with another agent, task or configuration?"
                ) from None

    def describe(self) -> dict[str, Any]:
        """Identity written next to the weights: agent, config, task."""
        return {
            "format": "pldt-bench-agent",
            "format_version": CHECKPOINT_FORMAT,
            "agent": self.name,
            "class": f"{type(self).__module__}:{type(self).__qualname__}",
            "config": dataclasses.asdict(self.config),
            "task": self.task.to_json(),
            "seed": self.seed,
            "n_parameters": int(
                sum(p.numel() for m in self.modules().values() for p in m.parameters())
            ),
        }

    def save(self, path: str | Path) -> Path:
        """Write ``<path>.safetensors`` (weights) and ``<path>.json`` (identity), atomically."""
        path = Path(path)
        atomic_write_bytes(path.with_suffix(".safetensors"), save(self.state_dict()))
        atomic_write_text(path.with_suffix(".json"), json.dumps(self.describe(), indent=2))
        return path

    def load(self, path: str | Path) -> None:
        """Load weights written by :meth:`save`, refusing another agent's or task's file."""
        path = Path(path)
        meta_path, weights_path = path.with_suffix(".json"), path.with_suffix(".safetensors")
        if not meta_path.exists() or not weights_path.exists():
            raise BenchError(f"no checkpoint at {path} (.json and .safetensors); check the path")
        meta = json.loads(meta_path.read_text())
        check_checkpoint_identity(meta, self.name, self.task.task_id)
        try:
            state = load_file(weights_path)
        except (SafetensorError, OSError) as exc:
            raise BenchError(f"{weights_path} is corrupt ({exc}); retrain or restore it") from None
        self.load_state_dict(state)


def check_checkpoint_identity(meta: Mapping[str, Any], agent: str, task_id: str) -> None:
    """A checkpoint must come from the same agent and the same task (or its delayed sibling)."""
    if meta.get("format") != "pldt-bench-agent":
        raise BenchError(
            "not a pldt-bench agent checkpoint (.json lacks format 'pldt-bench-agent')"
        )
    if meta["agent"] != agent:
        raise BenchError(
            f"checkpoint is of agent {meta['agent']!r}, not {agent!r}; load it with --agent {meta['agent']}"
        )
    trained_on = meta["task"]["task_id"]
    if trained_on != task_id:
        raise BenchError(
            f"checkpoint was trained on task {trained_on!r}, not {task_id!r}; evaluate it with --task {trained_on}"
        )


@contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Run a block with torch's global generator seeded, restoring its state afterwards.

    Module initialisation and dropout draw from torch's default generator; this keeps them
    reproducible without library code leaving the global state changed."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


def to_tensor(x: np.ndarray, device: torch.device) -> torch.Tensor:
    """Numpy → torch without a copy where possible (float64 → float32)."""
    t = torch.from_numpy(np.ascontiguousarray(x))
    if t.dtype == torch.float64:
        t = t.float()
    return t.to(device)

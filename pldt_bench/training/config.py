"""A training run's budget and bookkeeping (:class:`TrainConfig`), and the one way a budget —
an agent card's ``[training]`` table, a suite's ``[budget]``, the ``train`` command's flags —
becomes one (:meth:`TrainConfig.from_budget`, with its defaults in :data:`BUDGET_DEFAULTS`).

Stored results are keyed by a hash over part of the TrainConfig the suite path builds
(``runner.suite.config_hash``): ``from_budget`` must keep building the same one for the same
budget, or every stored run reads as another configuration.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import torch

from pldt_bench.errors import BenchError

EVAL_SEED_OFFSET = 1_000_000
"""Default evaluation seeds start at 1_000_000 + 1000 × seed: apart from the small seeds data
collection uses, and distinct for each training seed (up to 1000 episodes)."""

BUDGET_FIELDS = (
    "steps", "eval_every", "eval_episodes", "eval_max_episode_steps", "eval_n_envs",
    "checkpoint_every", "checkpoint_every_s", "log_every",
)  # fmt: skip
"""The TrainConfig fields a budget may set (a suite's [budget], the train command's flags)."""

BUDGET_DEFAULTS: Mapping[str, Any] = MappingProxyType(
    {"eval_every": 0, "eval_episodes": 10, "log_every": 100, "checkpoint_every_s": 300.0}
)
"""What a budget that sets neither the card nor the caller gives: evaluate at the end only, 10
episodes, a metrics row every 100 updates, a checkpoint every 5 minutes and every tenth of the
steps (``checkpoint_every``: ``max(1, steps // 10)``; a fixed 10k would lose a whole short run
to a crash). ``steps`` has no default. TrainConfig's own field defaults are DT's 100k-step run,
for library calls that build one directly."""


@dataclass(frozen=True)
class TrainConfig:
    """Budget and bookkeeping of one training run (the agent's hyperparameters are its Config)."""

    steps: int = 100_000
    """Gradient updates in total (DT: 100k)."""
    eval_every: int = 10_000
    """Evaluate every this many updates (0: only at the end); the end is always evaluated."""
    eval_episodes: int = 10
    """Episodes per evaluation."""
    checkpoint_every: int = 10_000
    """Checkpoint every this many updates (0: only by time and at the end)."""
    checkpoint_every_s: float = 600.0
    """Also checkpoint when this many seconds passed since the last one (0: off)."""
    log_every: int = 100
    """Write a metrics.csv row (means over the window) every this many updates."""
    seed: int = 0
    """Seeds the sampler's generator and torch's generator (dropout) for the run."""
    device: str = "cpu"
    """Device the agent was built on (checked against the agent)."""
    target_return: float | None = None
    """Return to condition on at evaluation (None: the task's first rtg target)."""
    eval_seed: int | None = None
    """First evaluation episode's seed (None: EVAL_SEED_OFFSET + 1000 × seed)."""
    eval_max_episode_steps: int | None = None
    """Shorter evaluation episodes than the task's time limit (tests, smoke runs)."""
    eval_n_envs: int | None = None
    """Environments run at once during evaluation (None: all episodes at once)."""
    keep_checkpoints: int = 1
    """How many checkpoint folders to keep (the newest)."""
    tensorboard: bool = True
    """Write TensorBoard events when torch.utils.tensorboard imports."""

    @classmethod
    def from_budget(
        cls,
        card: Mapping[str, Any],
        budget: Mapping[str, Any] | None = None,
        *,
        seed: int = 0,
        target_return: float | None = None,
        device: str = "cpu",
        tensorboard: bool = False,
        where: str = "training budget",
        fix_steps: str = "give a number of steps",
    ) -> TrainConfig:
        """The TrainConfig of a budget: ``card`` (the agent card's ``[training]`` for the task:
        the authors' steps, eval_every, eval_episodes) overridden by ``budget`` (a suite's
        ``[budget]`` and the agent's own, or the ``train`` command's flags), the rest from
        :data:`BUDGET_DEFAULTS`. When ``budget`` shortens the run below the card's evaluation
        interval without setting one, the run evaluates at its end only (the authors'
        interval is for their length of run). Errors start with ``where``; ``fix_steps`` says
        how to give the steps when neither side does."""
        ours = dict(budget or {})
        unknown = sorted((set(card) | set(ours)) - set(BUDGET_FIELDS))
        if unknown:
            raise BenchError(
                f"{where}: unknown budget field(s) {', '.join(map(repr, unknown))}; allowed: "
                f"{', '.join(BUDGET_FIELDS)}"
            )
        from_card = dict(card)
        shorter = "steps" in ours and from_card.get("eval_every", 0) > ours["steps"]
        if shorter and "eval_every" not in ours:
            from_card["eval_every"] = 0
        merged: dict[str, Any] = {**BUDGET_DEFAULTS, **from_card, **ours}
        if "steps" not in merged:
            raise BenchError(
                f"{where}: no training budget (the agent card's [training] sets no steps); "
                f"{fix_steps}"
            )
        steps = merged["steps"]
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise BenchError(f"{where}: steps must be an integer >= 1, got {steps!r} (--steps)")
        if merged["eval_every"] > steps:
            raise BenchError(
                f"{where}: eval_every = {merged['eval_every']} is more than steps = {steps}; "
                "lower eval_every (0 evaluates only at the end)"
            )
        cfg = cls(
            steps=steps, eval_every=merged["eval_every"], eval_episodes=merged["eval_episodes"],
            checkpoint_every=merged.get("checkpoint_every", max(1, steps // 10)),
            checkpoint_every_s=float(merged["checkpoint_every_s"]),
            log_every=min(merged["log_every"], steps), seed=seed, device=device,
            target_return=target_return,
            eval_max_episode_steps=merged.get("eval_max_episode_steps"),
            eval_n_envs=merged.get("eval_n_envs"), tensorboard=tensorboard,
        )  # fmt: skip
        try:
            cfg.check()
        except BenchError as exc:
            raise BenchError(f"{where}: {exc}") from None
        return cfg

    def check(self) -> None:
        """Refuse impossible budgets with one line naming the fix."""

        def whole(name: str, minimum: int) -> int:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
                raise BenchError(
                    f"{name} must be an integer >= {minimum}, got {v!r} (--{name.replace('_', '-')})"
                )
            return v

        whole("steps", 1)
        whole("eval_every", 0)
        whole("eval_episodes", 1)
        whole("checkpoint_every", 0)
        whole("log_every", 1)
        whole("keep_checkpoints", 1)
        if self.eval_max_episode_steps is not None:
            whole("eval_max_episode_steps", 1)
        if self.eval_n_envs is not None:
            whole("eval_n_envs", 1)
        if self.target_return is not None and not math.isfinite(self.target_return):
            raise BenchError(
                f"target_return must be a finite number, got {self.target_return} (--target-return)"
            )
        if not self.checkpoint_every_s >= 0:
            raise BenchError(
                f"checkpoint_every_s must be >= 0 seconds, got {self.checkpoint_every_s}"
            )
        check_device(self.device)

    @property
    def first_eval_seed(self) -> int:
        return EVAL_SEED_OFFSET + 1000 * self.seed if self.eval_seed is None else self.eval_seed


def check_device(device: str) -> None:
    """Refuse a device this torch cannot use (``--device cuda`` on a CPU-only build) up front."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise BenchError(
            f"unknown device {device!r}; use 'cpu', 'cuda' or 'cuda:N' (--device)"
        ) from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise BenchError(
                f"device {device!r} asked for, but this torch ({torch.__version__}) sees no CUDA "
                "GPU; use --device cpu, or install a CUDA build of torch on a machine with a GPU"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise BenchError(
                f"device {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s); "
                "pick one of them"
            )
    elif dev.type not in ("cpu", "mps"):
        raise BenchError(f"device {device!r} is not supported; use 'cpu' or 'cuda' (--device)")
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise BenchError(f"device {device!r}: MPS is not available here; use --device cpu")

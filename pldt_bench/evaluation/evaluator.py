"""The one evaluator: N seeded episodes at once, one batched ``policy.act`` per step.

Protocol (what every score in the benchmark means):

- Environment ``i`` (0-based over all episodes of a call) is reset with ``seed + i`` and plays
  exactly one episode; steps after it ended are never taken or counted. Episodes run ``n_envs``
  at a time (default: all at once); each wave calls ``policy.reset(n, target_return)``.
- The policy sees the reward each environment emitted for its previous action (``last_reward``;
  None at the first step) — on a delayed-reward task that is the delayed reward, exactly what
  the agent trained on. The *score* is the true return: the sum of ``info["dense_reward"]``
  where the reward wrappers put it (delayed / interval tasks), the emitted reward otherwise.
- Multi-task Cheetah-dir (``task.directions`` with several entries): every direction is
  evaluated with the same episode seeds, its env built with ``direction=d`` and the policy
  asked for with ``task=d`` (PLDT's prompt for that direction); results are reported per
  direction and overall (all episodes together).
- Deterministic for a seed: torch's generator is seeded (and restored afterwards, so an
  evaluation during training leaves the training's random stream untouched).

Environments come from :func:`pldt_bench.environments.make_task_env` (the factory behind
``gymnasium.make(task.gym_id)``) and are stepped as a list: Gymnasium's ``SyncVectorEnv`` steps
every sub-env on every call and auto-resets finished ones (NEXT_STEP mode), so with episodes of
very different lengths (Hopper: tens to 1000 steps) most of its work would be thrown away; here
only the environments whose episode is still running are stepped, and a finished one keeps its
last observation in the batch (its action is ignored).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from pldt_bench.algos.base import Agent, seeded
from pldt_bench.catalog import Reference, TaskSpec, get_task, registry
from pldt_bench.environments import make_task_env
from pldt_bench.errors import BenchError
from pldt_bench.scoring import normalized_score


@dataclass(frozen=True)
class EvalResult:
    """Returns of one evaluation, with what is needed to read them."""

    task_id: str
    """Task evaluated."""
    returns: np.ndarray
    """(n,) float64 true undiscounted episode returns (dense reward on delayed tasks)."""
    lengths: np.ndarray
    """(n,) int64 episode lengths in agent steps."""
    normalized: np.ndarray | None
    """(n,) normalised scores (100 × (R − min) / (max − min)), or None without a reference."""
    seed: int
    """Episode i was reset with seed + i."""
    target_return: float | None
    """Return the policy was conditioned on."""
    wall_time: float
    """Seconds the evaluation took (environment building excluded)."""
    env_steps: int
    """Environment steps taken (the sum of ``lengths``)."""
    per_direction: Mapping[float, EvalResult] = field(default_factory=lambda: MappingProxyType({}))
    """Multi-task Cheetah-dir: the result of each direction (empty otherwise)."""

    @property
    def n_episodes(self) -> int:
        return int(self.returns.shape[0])

    @property
    def mean(self) -> float:
        """Mean return."""
        return float(self.returns.mean())

    @property
    def std(self) -> float:
        """Population std of the returns (ddof 0)."""
        return float(self.returns.std())

    @property
    def score(self) -> float | None:
        """Mean normalised score, or None without a reference."""
        return None if self.normalized is None else float(self.normalized.mean())

    @property
    def score_std(self) -> float | None:
        """Std of the normalised scores (= 100 × std / (max − min) for one reference)."""
        return None if self.normalized is None else float(self.normalized.std())

    @property
    def steps_per_second(self) -> float:
        """Environment steps per second of wall time."""
        return self.env_steps / self.wall_time if self.wall_time > 0 else float("inf")

    def to_json(self) -> dict[str, Any]:
        """Plain JSON-able data (``pldt-bench evaluate --json``, the trainer's evals.jsonl)."""
        return {
            "task_id": self.task_id,
            "seed": self.seed,
            "target_return": self.target_return,
            "returns": [float(r) for r in self.returns],
            "lengths": [int(n) for n in self.lengths],
            "normalized": None if self.normalized is None else [float(s) for s in self.normalized],
            "mean": self.mean,
            "std": self.std,
            "score": self.score,
            "score_std": self.score_std,
            "wall_time": self.wall_time,
            "env_steps": self.env_steps,
            "steps_per_second": self.steps_per_second,
            "per_direction": {str(d): r.to_json() for d, r in self.per_direction.items()},
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> EvalResult:
        norm = data.get("normalized")
        return cls(
            task_id=data["task_id"],
            returns=np.asarray(data["returns"], dtype=np.float64),
            lengths=np.asarray(data["lengths"], dtype=np.int64),
            normalized=None if norm is None else np.asarray(norm, dtype=np.float64),
            seed=int(data["seed"]),
            target_return=data.get("target_return"),
            wall_time=float(data["wall_time"]),
            env_steps=int(data["env_steps"]),
            per_direction=MappingProxyType(
                {float(d): cls.from_json(r) for d, r in data.get("per_direction", {}).items()}
            ),
        )

    def summary(self) -> str:
        """One line: mean ± std return, and the normalised score when there is one."""
        text = f"return {self.mean:.2f} ± {self.std:.2f} over {self.n_episodes} episodes"
        if self.score is not None:
            text += f", normalised score {self.score:.2f} ± {self.score_std:.2f}"
        return text


@contextmanager
def seeded_devices(seed: int, device: Any = "cpu") -> Iterator[None]:
    """torch's CPU generator (``base.seeded``) and, for a CUDA device, that device's generator
    seeded for a block and restored afterwards: library code leaves global state unchanged, and
    an evaluation inside training does not shift the training's random stream."""
    import torch

    device = torch.device(device)
    with seeded(seed):
        if device.type != "cuda":
            yield
            return
        index = torch.cuda.current_device() if device.index is None else device.index
        with torch.random.fork_rng(devices=[index]):
            torch.cuda.manual_seed(seed)
            yield


def _positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise BenchError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _normalise(returns: np.ndarray, ref: Reference) -> np.ndarray | None:

    return normalized_score(returns, ref) if ref.ready else None


def _direction_reference(task: TaskSpec, direction: float) -> Reference:
    """The reference of a multi-direction task's single-direction sibling (same env, same
    variant), the catalogue's definition of the multi-task score; the task's own otherwise."""
    for other in registry():
        if (
            other.family == task.family
            and other.env_id == task.env_id
            and other.directions == (direction,)
            and other.variant == task.variant
            and other.reference.ready
        ):
            return other.reference
    return task.reference


def run_episodes(
    policy: Any,
    make_env: Callable[[], Any],
    episodes: int,
    seed: int,
    target_return: float | None,
    n_envs: int | None = None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Play ``episodes`` seeded first episodes, ``n_envs`` at a time; (returns, lengths, secs).

    The core loop of :func:`evaluate`, usable with any env factory (tests use plain Gymnasium
    envs)."""
    episodes = _positive_int("episodes", episodes)
    n_envs = episodes if n_envs is None else min(_positive_int("n_envs", n_envs), episodes)
    returns = np.zeros(episodes, dtype=np.float64)
    lengths = np.zeros(episodes, dtype=np.int64)
    envs = [make_env() for _ in range(n_envs)]
    wall = 0.0
    try:
        for first in range(0, episodes, n_envs):
            m = min(n_envs, episodes - first)
            start = time.perf_counter()
            obs = np.stack([envs[i].reset(seed=seed + first + i)[0] for i in range(m)])
            policy.reset(m, target_return)
            done = np.zeros(m, dtype=bool)
            ret, length = returns[first : first + m], lengths[first : first + m]  # views
            last_reward: np.ndarray | None = None
            while not done.all():
                actions = np.asarray(policy.act(obs, last_reward))
                if actions.shape[:1] != (m,):
                    raise BenchError(
                        f"policy.act returned actions of shape {actions.shape} for {m} "
                        f"environments; it must return one action per environment ({m}, ...)"
                    )
                if actions.dtype.kind == "f" and not np.isfinite(actions).all():
                    raise BenchError(
                        f"policy.act returned NaN or inf actions at step {int(length.max())} of "
                        "an evaluation episode; the agent's weights or its inputs hold NaN"
                    )
                rewards = np.zeros(m, dtype=np.float32)
                for i in np.flatnonzero(~done):
                    o, r, terminated, truncated, info = envs[i].step(actions[i])
                    obs[i] = o
                    rewards[i] = r
                    ret[i] += float(info.get("dense_reward", r))
                    length[i] += 1
                    done[i] = terminated or truncated
                last_reward = rewards
            wall += time.perf_counter() - start
    finally:
        for env in envs:
            env.close()
    return returns, lengths, wall


def evaluate(
    policy_or_agent: Any,
    task: TaskSpec | str,
    episodes: int,
    seed: int,
    target_return: float | None = None,
    n_envs: int | None = None,
    *,
    max_episode_steps: int | None = None,
    env_overrides: Mapping[str, Any] | None = None,
    **policy_context: Any,
) -> EvalResult:
    """Evaluate an Agent (its ``policy(**policy_context)``) or a ready Policy on ``task``.

    ``target_return`` defaults to the task's first return-to-go target; ``max_episode_steps``
    shortens (or lengthens) the task's time limit, e.g. for tests; ``env_overrides`` go to the
    environment (``direction=-1.0``). See the module docstring for the protocol."""

    spec = get_task(task) if isinstance(task, str) else task
    episodes = _positive_int("episodes", episodes)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise BenchError(f"seed must be an integer, got {seed!r}")
    target = float(spec.rtg_targets[0]) if target_return is None else float(target_return)
    overrides = dict(env_overrides or {})
    if max_episode_steps is not None:
        overrides["max_episode_steps"] = _positive_int("max_episode_steps", max_episode_steps)

    def policy_for(**context: Any) -> Any:
        if isinstance(policy_or_agent, Agent):
            return policy_or_agent.policy(**{**policy_context, **context})
        if not hasattr(policy_or_agent, "act") or not hasattr(policy_or_agent, "reset"):
            raise BenchError(
                f"evaluate needs an Agent or a Policy (reset/act), got {type(policy_or_agent).__name__}"
            )
        return policy_or_agent

    def make_env(env_kwargs: Mapping[str, Any]) -> Any:
        env = make_task_env(spec, **env_kwargs)
        if isinstance(policy_or_agent, Agent):
            want = tuple(policy_or_agent.task.obs_shape)
            got = tuple(env.observation_space.shape or ())
            if want != got:
                env.close()
                raise BenchError(
                    f"the agent was built for task {policy_or_agent.task.task_id!r} "
                    f"(observations {want}) but task {spec.id!r} gives {got}; "
                    "evaluate it on the task it was trained on"
                )
        return env

    def one(policy: Any, env_kwargs: Mapping[str, Any], ref: Reference) -> EvalResult:
        device = policy_or_agent.device if isinstance(policy_or_agent, Agent) else "cpu"
        with seeded_devices(int(seed), device):
            returns, lengths, wall = run_episodes(
                policy, lambda: make_env(env_kwargs), episodes, int(seed), target, n_envs
            )
        return EvalResult(
            task_id=spec.id, returns=returns, lengths=lengths, normalized=_normalise(returns, ref),
            seed=int(seed), target_return=target, wall_time=wall, env_steps=int(lengths.sum()),
        )  # fmt: skip

    if len(spec.directions) < 2 or "direction" in overrides:
        return one(policy_for(), overrides, spec.reference)

    parts = {
        float(d): one(
            policy_for(task=float(d)), {**overrides, "direction": float(d)},
            _direction_reference(spec, float(d)),
        )
        for d in spec.directions
    }  # fmt: skip
    results = list(parts.values())
    normalized = None
    if all(r.normalized is not None for r in results):
        normalized = np.concatenate([r.normalized for r in results])  # type: ignore[misc]
    return EvalResult(
        task_id=spec.id,
        returns=np.concatenate([r.returns for r in results]),
        lengths=np.concatenate([r.lengths for r in results]),
        normalized=normalized,
        seed=int(seed),
        target_return=target,
        wall_time=sum(r.wall_time for r in results),
        env_steps=sum(r.env_steps for r in results),
        per_direction=MappingProxyType(parts),
    )

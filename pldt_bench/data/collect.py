"""Collect an :class:`EpisodeSet` by running a behaviour policy in a vector environment.

The one collection loop of the package (every recipe in ``generate.py`` goes through it): a
``gymnasium.vector.SyncVectorEnv`` of ``n_envs`` copies of the task's environment, one batched
policy call per vector step, and exactly ``n_steps`` transitions out.

Bookkeeping, decided once here:

- **Seeding.** Env ``i`` is reset once with ``seed + i``; later episodes come from the vector
  env's autoreset (the env's own generator, seeded by that first reset). Every random number of
  the policy comes from one ``np.random.Generator(seed)``, called once per vector step with the
  whole batch. Same seed → identical arrays, on any machine.
- **Autoreset.** The vector env runs in ``AutoresetMode.SAME_STEP``: a step that ends an
  episode returns the *reset* observation of the next episode, and the episode's true last
  observation is in ``info["final_obs"]``. Every vector step therefore yields one real
  transition per env and nothing has to be thrown away. (The default, NEXT_STEP, would instead
  spend one extra step per episode whose action is ignored and whose reward is 0; that step must
  never enter a dataset, and SAME_STEP makes it impossible by construction.) A plain loop that
  steps ``n_envs`` envs in lockstep and resets each by hand when it ends gives the same data —
  ``tests/test_collect.py`` checks this byte for byte.
- **Budget.** Env ``i`` contributes ``n_steps // n_envs`` transitions, plus one for the first
  ``n_steps % n_envs`` envs. An episode still running when its env's share is used up is kept,
  marked ``truncated`` (bootstrap allowed), with the observation after its last action as its
  final observation.
- **How an episode ended.** ``terminated`` (the MDP ended) and ``truncated`` (a time limit or
  the budget) are kept apart. Gymnasium may report both at once (a terminal state reached on the
  time limit's last step); the episode is then ``terminated``, since no bootstrap is allowed.
- **Order.** Episodes are emitted in the order they finished: by the vector step of their last
  transition, ties by env index; the budget-cut episodes end last.

The synchronous vector env is used because it is faster here: on the 2-core development
machine, Hopper-v5 with random actions stepped at about 2.7k steps/s with SyncVectorEnv(8) and
about 1k with AsyncVectorEnv(8) (worker processes fight over the same cores, and each step pays
inter-process transfer).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.environments import make_task_env
from pldt_bench.errors import BenchError, DataError

if TYPE_CHECKING:
    from pldt_bench.catalog import TaskSpec

PolicyFn = Callable[[np.ndarray, np.random.Generator], np.ndarray]
"""A batched policy: (observations (n, *obs_shape), rng) → actions (n, act_dim) or (n,)."""

EnvFn = Callable[[], gym.Env]
"""A zero-argument factory of one environment (what ``SyncVectorEnv`` takes)."""

DEFAULT_N_ENVS = 8
"""Envs per vector env: enough to amortise one batched network call, cheap on 2 cores."""


def make_env(task: TaskSpec | str, **overrides: Any) -> gym.Env:
    """The task's evaluation environment (the env pack's ``make_task_env``).

    Kept as one module-level indirection so that every recipe builds its envs the same way."""
    return make_task_env(task, **overrides)


def task_env_fns(task: TaskSpec | str, n_envs: int, **overrides: Any) -> list[EnvFn]:
    """``n_envs`` factories of the task's environment, for :func:`collect`."""
    if n_envs < 1:
        raise BenchError(f"n_envs must be at least 1, got {n_envs}")
    return [lambda: make_env(task, **overrides) for _ in range(n_envs)]


def random_policy(action_space: gym.Space) -> PolicyFn:
    """Uniform random actions drawn from the generator passed in (never the space's own RNG).

    D4RL's random datasets (scripts/generation/mujoco/collect_data.py --random) used
    ``env.action_space.sample()``, i.e. uniform over the Box; this draws the same distribution
    from our explicit generator so that a seed fixes the data."""
    if isinstance(action_space, gym.spaces.Discrete):
        start, n = int(action_space.start), int(action_space.n)

        def discrete(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
            return (start + rng.integers(n, size=len(obs))).astype(np.int64)

        return discrete
    if isinstance(action_space, gym.spaces.Box):
        low = action_space.low.astype(np.float64)
        high = action_space.high.astype(np.float64)
        if not (np.isfinite(low).all() and np.isfinite(high).all()):
            raise BenchError(
                "uniform random actions need a bounded Box action space; give a policy instead"
            )

        def box(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
            return rng.uniform(low, high, size=(len(obs), *low.shape)).astype(np.float32)

        return box
    raise BenchError(
        f"random actions support Box and Discrete action spaces, not {type(action_space).__name__}"
    )


def collect(
    envs: Sequence[EnvFn] | TaskSpec | str,
    policy_fn: PolicyFn | None,
    n_steps: int,
    seed: int,
    n_envs: int | None = None,
    progress: bool = False,
    *,
    store_obs: Callable[[np.ndarray], np.ndarray] | None = None,
    frame_stack: int = 1,
    metadata: Mapping[str, Any] | None = None,
    desc: str = "collect",
    torch_threads: int | None = 1,
) -> EpisodeSet:
    """Run `policy_fn` for exactly `n_steps` transitions and return them as an EpisodeSet.

    envs: env factories (one per vector-env slot) or a task / task id (then `n_envs` copies of
    its evaluation env, default DEFAULT_N_ENVS). policy_fn: batched policy, or None for uniform
    random actions. store_obs: maps a batch of observations (n, *obs_shape) to what is stored,
    e.g. ``lambda o: o[:, -1]`` keeps the newest frame of a frame stack (then say
    ``frame_stack=4``). torch_threads: torch's intra-op threads while collecting (restored
    after; None leaves them alone). One is fastest for small batches next to a stepping env: a
    256-256 SAC actor on a batch of 8 took 0.4 ms per call with 1 thread and 6.6 ms with 2 on
    the 2-core development machine. See the module docstring for seeding, autoreset and budget
    rules."""
    if isinstance(n_steps, bool) or not isinstance(n_steps, int | np.integer) or n_steps < 1:
        raise BenchError(f"n_steps must be a positive integer, got {n_steps!r}")
    if isinstance(envs, str) or not isinstance(envs, Sequence):
        env_fns = task_env_fns(envs, DEFAULT_N_ENVS if n_envs is None else n_envs)
    else:
        env_fns = list(cast(Sequence[EnvFn], envs))
        if n_envs is not None and n_envs != len(env_fns):
            raise BenchError(
                f"n_envs={n_envs} but {len(env_fns)} env factories were given; pass one of them"
            )
    if not env_fns:
        raise BenchError("no environments given: pass at least one env factory")
    # Never run an env that would contribute nothing.
    env_fns = env_fns[: min(len(env_fns), int(n_steps))]
    n = len(env_fns)
    quota = np.full(n, n_steps // n, dtype=np.int64)
    quota[: n_steps % n] += 1
    horizon = int(quota.max())

    torch: Any = sys.modules.get("torch")  # only a policy that uses torch has imported it
    threads = torch.get_num_threads() if torch is not None and torch_threads else None
    vec = gym.vector.SyncVectorEnv(env_fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    try:
        if threads is not None:
            torch.set_num_threads(torch_threads)
        return _run(vec, policy_fn, quota, horizon, int(seed), store_obs, frame_stack,
                    metadata, progress, desc)  # fmt: skip
    finally:
        vec.close()
        if threads is not None:
            torch.set_num_threads(threads)


@dataclass
class _Lockstep:
    """What the vector env produced, in lockstep: row t holds every env's t-th transition."""

    obs: np.ndarray  # (horizon, n, *stored_obs_shape): the observation each action saw
    actions: np.ndarray  # (horizon, n, *act_shape) float32, or (horizon, n) int64
    rewards: np.ndarray  # (horizon, n) float32
    terminated: np.ndarray  # (horizon, n) bool
    truncated: np.ndarray  # (horizon, n) bool, never together with terminated
    finals: dict[tuple[int, int], np.ndarray]  # (t, env) → obs after an episode's last step


def _run(
    vec: gym.vector.VectorEnv,
    policy_fn: PolicyFn | None,
    quota: np.ndarray,
    horizon: int,
    seed: int,
    store_obs: Callable[[np.ndarray], np.ndarray] | None,
    frame_stack: int,
    metadata: Mapping[str, Any] | None,
    progress: bool,
    desc: str,
) -> EpisodeSet:
    if policy_fn is None:
        policy_fn = random_policy(vec.single_action_space)
    store = store_obs if store_obs is not None else (lambda o: o)
    steps = _step_lockstep(vec, policy_fn, quota, horizon, seed, store, progress, desc)
    return _episode_set(steps, quota, seed, frame_stack, metadata)


def _step_lockstep(
    vec: gym.vector.VectorEnv,
    policy_fn: PolicyFn,
    quota: np.ndarray,
    horizon: int,
    seed: int,
    store: Callable[[np.ndarray], np.ndarray],
    progress: bool,
    desc: str,
) -> _Lockstep:
    """Step every env `horizon` times with one batched policy call per step (module docstring:
    seeding, autoreset, budget); env j's transitions after its quota are stepped but unused."""
    n = vec.num_envs
    act_space = vec.single_action_space
    discrete = isinstance(act_space, gym.spaces.Discrete)
    rng = np.random.default_rng(seed)

    obs, _ = vec.reset(seed=seed)  # env i gets seed + i (SyncVectorEnv.reset)
    first = _as_stored(store(obs))
    act_shape = () if discrete else tuple(act_space.shape or ())
    buf = _Lockstep(
        obs=np.empty((horizon, n, *first.shape[1:]), dtype=first.dtype),
        actions=np.empty((horizon, n, *act_shape), dtype=np.int64 if discrete else np.float32),
        rewards=np.empty((horizon, n), dtype=np.float32),
        terminated=np.zeros((horizon, n), dtype=bool),
        truncated=np.zeros((horizon, n), dtype=bool),
        finals={},
    )
    low = high = None
    if isinstance(act_space, gym.spaces.Box):
        low, high = act_space.low, act_space.high

    bar = tqdm(total=int(quota.sum()), disable=not progress, unit="step", desc=desc)
    try:
        stored = first
        for t in range(horizon):
            actions = np.asarray(policy_fn(obs, rng))
            want = (n, *act_shape)
            if actions.shape != want:
                raise DataError(
                    f"the policy returned actions of shape {actions.shape}, expected {want}; "
                    "is it the policy of another task?"
                )
            if low is not None:
                # Store the action the env really applies (MuJoCo clips ctrl to its range too).
                actions = np.clip(actions, low, high)
            next_obs, rewards, terminated, truncated, infos = vec.step(actions)
            buf.obs[t] = stored
            buf.actions[t] = actions
            buf.rewards[t] = rewards
            buf.terminated[t] = terminated
            buf.truncated[t] = truncated & ~terminated  # terminal on the last step: terminated
            next_stored = _as_stored(store(next_obs))
            for j in np.flatnonzero(terminated | truncated).tolist():
                if t < quota[j]:
                    final = np.asarray(infos["final_obs"][j])[None]
                    buf.finals[(t, j)] = _as_stored(store(final))[0]
            for j in np.flatnonzero(quota == t + 1).tolist():
                if not (terminated[j] or truncated[j]):
                    buf.finals[(t, j)] = next_stored[j].copy()  # budget cut
            obs, stored = next_obs, next_stored
            bar.update(int((quota > t).sum()))
    finally:
        bar.close()
    return buf


def _episode_set(
    steps: _Lockstep,
    quota: np.ndarray,
    seed: int,
    frame_stack: int,
    metadata: Mapping[str, Any] | None,
) -> EpisodeSet:
    """The lockstep columns cut into episodes, in the order they finished (module docstring)."""
    horizon, n = steps.rewards.shape
    # Episodes per env: split its column at every end; the budget cut ends the last one.
    episodes = []  # (end_t, env, start_t, terminated, truncated)
    for i in range(n):
        q = int(quota[i])
        start = 0
        for e in np.flatnonzero(steps.terminated[:q, i] | steps.truncated[:q, i]).tolist():
            episodes.append(
                (e, i, start, bool(steps.terminated[e, i]), bool(steps.truncated[e, i]))
            )
            start = e + 1
        if start < q:
            episodes.append((q - 1, i, start, False, True))
    episodes.sort(key=lambda ep: (ep[0], ep[1]))

    rows = np.concatenate([np.arange(s, e + 1) * n + i for e, i, s, _, _ in episodes])
    lengths = np.array([e - s + 1 for e, _, s, _, _ in episodes], dtype=np.int64)
    flat = lambda a: a.reshape(horizon * n, *a.shape[2:])[rows]  # noqa: E731
    meta = {
        "collector": "pldt_bench.data.collect",
        "seed": seed,
        "n_envs": n,
        "n_steps": int(quota.sum()),
        "autoreset_mode": "same_step",
        **dict(metadata or {}),
    }
    return EpisodeSet(
        observations=flat(steps.obs),
        actions=flat(steps.actions),
        rewards=flat(steps.rewards),
        offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        terminated=np.array([ep[3] for ep in episodes], dtype=bool),
        truncated=np.array([ep[4] for ep in episodes], dtype=bool),
        final_observations=np.stack([steps.finals[(e, i)] for e, i, _, _, _ in episodes]),
        frame_stack=frame_stack,
        metadata=meta,
    )


def _as_stored(obs: np.ndarray) -> np.ndarray:
    """Observations as stored: float vectors as float32, images (uint8) unchanged."""
    obs = np.asarray(obs)
    if np.issubdtype(obs.dtype, np.floating):
        return obs.astype(np.float32)
    return obs.copy()


__all__ = [
    "DEFAULT_N_ENVS",
    "EnvFn",
    "PolicyFn",
    "collect",
    "make_env",
    "random_policy",
    "task_env_fns",
]

"""The task factory and the Gymnasium registration of every catalogue task.

``import pldt_bench`` calls :func:`register_all`, which registers

- ``pldt_bench/CheetahDir-v0``: the bare Cheetah-dir env (:mod:`.cheetah_dir`), and
- ``pldt_bench/<task id>`` (``TaskSpec.gym_id``) for every task of ``pldt_bench.catalog``,

so ``gymnasium.make("pldt_bench/hopper-medium-delayed")`` gives that task's evaluation env, built
by :func:`make_task_env`. Registering only records entry-point *strings*: MuJoCo, ale-py and
gymnasium-robotics are imported on the first ``make`` that needs them, never at package import.

Time limits count agent steps. The catalogue's ``max_episode_steps`` is applied by our own
``TimeLimit``, put after the wrappers that change what a step is (``atari_dt``: one agent step
= 4 frames) and before the reward wrappers that must see the episode end (``delayed_reward``,
``interval_reward``). The underlying env's registered limit is switched off
(``max_episode_steps=-1``), since it may differ from the benchmark's (AdroitHandPen-v1 registers
200 steps, D4RL and our catalogue use 100; PointMaze_Open-v3 registers 300, D4RL's maze2d-open
150).

To shorten or lengthen episodes, pass ``max_episode_steps`` to :func:`make_task_env`. Do not pass
it to ``gymnasium.make("pldt_bench/...")``: gymnasium keeps that argument for itself and adds an
*outer* ``TimeLimit`` that the reward wrappers cannot see, so a delayed task would end without
ever releasing its reward.
"""

from __future__ import annotations

import importlib
import sys
from typing import Any

import gymnasium as gym
from gymnasium.wrappers import TimeLimit

from pldt_bench.catalog import TaskSpec, get_task, registry
from pldt_bench.environments.wrappers import REWARD_WRAPPERS, WRAPPERS
from pldt_bench.errors import BenchError, CatalogError

CHEETAH_DIR_ID = "pldt_bench/CheetahDir-v0"
_CHEETAH_DIR_ENTRY = "pldt_bench.environments.cheetah_dir:CheetahDirEnv"
# Prompt-DT's Cheetah-dir episodes are 200 steps; the tasks set the same from the catalogue.
_CHEETAH_DIR_STEPS = 200
_TASK_ENTRY = "pldt_bench.environments.registration:make_task_env"

# Which package registers which Gymnasium ids; imported lazily by make_task_env.
_PROVIDERS = (
    ("ALE/", "ale_py"),
    ("PointMaze_", "gymnasium_robotics"),
    ("Adroit", "gymnasium_robotics"),
)


def _register(env_id: str, entry_point: str, **kwargs: Any) -> None:
    """Register once; a second call with the same entry point is a no-op (no override warning)."""
    existing = gym.registry.get(env_id)
    if existing is not None and existing.entry_point == entry_point:
        return
    gym.register(id=env_id, entry_point=entry_point, **kwargs)


def register_all() -> None:
    """Register ``pldt_bench/CheetahDir-v0`` and ``pldt_bench/<task id>`` per task; idempotent."""
    _register(CHEETAH_DIR_ID, _CHEETAH_DIR_ENTRY, max_episode_steps=_CHEETAH_DIR_STEPS)
    for spec in registry():
        # No max_episode_steps here: make_task_env puts the TimeLimit where it belongs (see the
        # module docstring), and that TimeLimit still reports it as env.spec.max_episode_steps.
        _register(spec.gym_id, _TASK_ENTRY, kwargs={"task": spec.id})


# MuJoCo warnings known to be harmless here, kept off stderr. MuJoCo 4 deprecates the
# `settotalmass` compiler attribute that Gymnasium's half_cheetah.xml (HalfCheetah-v5 and our
# Cheetah-dir) uses; the model still compiles to the same masses, and the warning was printed on
# every environment creation (dozens of lines per suite run).
KNOWN_MUJOCO_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)


def quiet_known_mujoco_warnings() -> None:
    """Install a MuJoCo warning handler that drops :data:`KNOWN_MUJOCO_WARNINGS` and prints
    every other warning to stderr as MuJoCo does (``WARNING: <text>``) — but, unlike MuJoCo's
    default handler, does not also append it to ``MUJOCO_LOG.TXT`` in the working directory.
    Leaves a handler the user installed alone; does nothing without MuJoCo. Idempotent."""
    try:
        import mujoco
    except ImportError:
        return
    if mujoco.get_mju_user_warning() is not None:
        return

    def warn(message: str) -> None:
        if not any(known in message for known in KNOWN_MUJOCO_WARNINGS):
            sys.stderr.write(f"WARNING: {message}\n")

    mujoco.set_mju_user_warning(warn)


def _ensure_env_registered(env_id: str) -> None:
    """Import the package that registers ``env_id`` (ale-py, gymnasium-robotics) on first use."""
    if env_id in gym.registry:
        return
    if env_id == CHEETAH_DIR_ID:
        register_all()
        return
    for prefix, module_name in _PROVIDERS:
        if env_id.startswith(prefix):
            try:
                module = importlib.import_module(module_name)
            except ImportError as exc:
                raise BenchError(
                    f"{env_id} needs the package {module_name!r} ({exc}); "
                    f"install it with `pip install {module_name.replace('_', '-')}`"
                ) from None
            gym.register_envs(module)
            return


def make_task_env(task: TaskSpec | str, **overrides: Any) -> gym.Env:
    """Build a task's evaluation env: the catalogue's env, kwargs and wrappers, in order.

    ``overrides`` go to ``gymnasium.make`` of the underlying env (they win over the catalogue's
    ``env_kwargs``: ``direction=-1.0``, ``render_mode="rgb_array"``), except
    ``max_episode_steps``, which replaces the task's time limit in agent steps.

    The result is ``gymnasium.make(env_id, **env_kwargs)`` without its registered limit, then
    the observation wrappers (``flatten_goal``, ``atari_dt``), then
    ``TimeLimit(max_episode_steps)``, then the reward wrappers (``delayed_reward``,
    ``interval_reward``).
    """
    spec = get_task(task) if isinstance(task, str) else task
    max_steps = overrides.pop("max_episode_steps", spec.max_episode_steps)
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise BenchError(
            f"max_episode_steps must be a positive integer (agent steps), got {max_steps!r}"
        )
    names = [w.name for w in spec.wrappers]
    first_reward = next((i for i, n in enumerate(names) if n in REWARD_WRAPPERS), len(names))
    if any(n not in REWARD_WRAPPERS for n in names[first_reward:]):
        raise CatalogError(
            f"task {spec.id!r}: wrappers {names} put an observation wrapper after a reward "
            f"wrapper; list {' and '.join(sorted(REWARD_WRAPPERS))} last in envs/{spec.family}.toml"
        )

    _ensure_env_registered(spec.env_id)
    quiet_known_mujoco_warnings()
    kwargs = {**spec.env_kwargs, **overrides}
    env = gym.make(spec.env_id, max_episode_steps=-1, **kwargs)
    try:
        for i, wrapper in enumerate(spec.wrappers):
            if i == first_reward:
                env = TimeLimit(env, max_steps)
            env = WRAPPERS[wrapper.name](env, **wrapper.kwargs)
        if first_reward == len(names):
            env = TimeLimit(env, max_steps)
    except BaseException:
        env.close()  # a wrapper refused its input: do not leak the simulator
        raise
    return env

"""The zoo's environments: the catalogue's task environment, plus Atari's training signals.

A zoo job trains and evaluates on one catalogue env (``hopper``, ``pen``, ``breakout``,
``cheetah_dir_forward``), described by a :class:`ZooEnv` that the run's ``config.json`` keeps
(``zoo_env``). Its environment is :func:`pldt_bench.environments.make_task_env` of that env's
dense task — the benchmark's own evaluation environment: the catalogue's id, kwargs, wrappers
and time limit in agent steps (AdroitHandPen-v1 registers 200 steps, D4RL's pen and its
references use 100). Training adds :func:`training_wrappers`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

import gymnasium as gym
import numpy as np

from pldt_bench.catalog import FAMILIES, Reference, TaskSpec, registry
from pldt_bench.environments import make_task_env
from pldt_bench.environments.wrappers import REWARD_WRAPPERS
from pldt_bench.errors import UnknownIdError
from pldt_bench.scoring import normalized_score


@dataclass(frozen=True)
class ZooEnv:
    """Which environment a zoo job trains on, and how its returns are normalised."""

    name: str
    """Catalogue env name ('hopper', 'cheetah_dir_forward', 'pen', 'breakout')."""
    family: str
    """Catalogue family ('mujoco', 'cheetah_dir', 'adroit', 'atari')."""
    env_id: str
    """Gymnasium id ('Hopper-v5', 'pldt_bench/CheetahDir-v0')."""
    env_kwargs: Mapping[str, Any]
    """Keyword arguments for gymnasium.make (Cheetah-dir: direction)."""
    max_episode_steps: int
    """Episode time limit (the catalogue's)."""
    ref_min: float | None
    """Return scored 0 (None while the catalogue's reference is a placeholder)."""
    ref_max: float | None
    """Return scored 100."""
    ref_source: str
    """Where the references come from."""

    @property
    def reference(self) -> Reference:
        """The references as the catalogue's type (what :mod:`pldt_bench.scoring` takes); the
        status is descriptive only (a ZooEnv does not keep the catalogue's: scoring reads min
        and max)."""
        ready = self.ref_min is not None and self.ref_max is not None
        return Reference(self.ref_min, self.ref_max, self.ref_source,
                         status="measured" if ready else "placeholder")  # fmt: skip


def _dense_tasks() -> dict[str, TaskSpec]:
    """The first dense (variant-less) task of every catalogue env name."""
    tasks: dict[str, TaskSpec] = {}
    for task in registry():
        if task.variant is None:
            tasks.setdefault(task.env_name, task)
    return tasks


def zoo_env(name: str) -> ZooEnv:
    """Look an environment up in the task catalogue by env name ('hopper', 'cheetah-dir')."""
    key = name.replace("-", "_")
    tasks = _dense_tasks()
    if key not in tasks:
        raise UnknownIdError(
            "zoo environment", name, tasks, hint="use a catalogue env name ('hopper', 'pen', ...)"
        )
    t = tasks[key]
    ref = t.reference
    return ZooEnv(
        name=key, family=t.family, env_id=t.env_id, env_kwargs=dict(t.env_kwargs),
        max_episode_steps=t.max_episode_steps, ref_min=ref.min if ref.ready else None,
        ref_max=ref.max if ref.ready else None, ref_source=ref.source,
    )  # fmt: skip


def task_spec(zenv: ZooEnv, max_episode_steps: int | None = None) -> TaskSpec:
    """The task :func:`make_task_env` builds `zenv`'s environment from.

    A catalogue env: its dense task, with `zenv`'s id, kwargs, time limit and references (a
    run's ``zoo_env`` is kept as it was when the run started), without reward wrappers (the
    zoo trains and scores the dense reward). An env of no catalogue family (tests): a bare task,
    no wrappers, the catalogue not read. `max_episode_steps` shortens the time limit (an evaluation cap)."""
    limit = zenv.max_episode_steps
    if max_episode_steps is not None:
        limit = min(limit, max_episode_steps) if limit else max_episode_steps
    base = _dense_tasks().get(zenv.name) if zenv.family in FAMILIES else None
    fields: dict[str, Any] = {
        "env_id": zenv.env_id, "env_kwargs": MappingProxyType(dict(zenv.env_kwargs)),
        "max_episode_steps": limit, "reference": zenv.reference,
    }  # fmt: skip
    if base is not None:
        wrappers = tuple(w for w in base.wrappers if w.name not in REWARD_WRAPPERS)
        return dataclasses.replace(base, wrappers=wrappers, **fields)
    return TaskSpec(
        id=f"zoo-{zenv.name}", family=zenv.family, env_name=zenv.name, wrappers=(),
        dataset_id="", quality="", rtg_targets=(0.0,), rtg_scale=1.0, score_kind="measured",
        paper_scores=MappingProxyType({}), paper_source="",
        description=f"zoo environment {zenv.name} (not in the catalogue)", **fields,
    )  # fmt: skip


def training_wrappers(env: gym.Env, zenv: ZooEnv) -> gym.Env:
    """The training-time signals on top of the task environment.

    Atari: life loss is terminal and rewards are clipped to their sign (Mnih et al. 2015, as
    SB3's AtariWrapper); evaluations score the game's true return without them. The life-loss
    flag is the one of the ``atari_dt`` wrapper (gymnasium's AtariPreprocessing), which checks
    it inside the frame skip: the episode ends on the very frame the life is lost, as the zoo's
    Atari runs always trained. Other families train on the task environment as it is."""
    if zenv.family != "atari":
        return env
    env.set_wrapper_attr("terminal_on_life_loss", True)
    return gym.wrappers.TransformReward(env, lambda r: float(np.sign(float(r))))


def make_env(zenv: ZooEnv, *, train: bool = False, max_episode_steps: int | None = None) -> gym.Env:
    """`zenv`'s environment (every job goes through here): the task environment, with the
    training wrappers when `train`; `max_episode_steps` caps its time limit."""
    env = make_task_env(task_spec(zenv, max_episode_steps))
    return training_wrappers(env, zenv) if train else env


def env_factory(
    zenv: ZooEnv, *, train: bool = False, max_episode_steps: int | None = None
) -> Callable[[], gym.Env]:
    """A maker of `zenv`'s environment (see :func:`make_env`)."""
    return lambda: make_env(zenv, train=train, max_episode_steps=max_episode_steps)


def normalised(value: float, env: ZooEnv) -> float | None:
    """100·(R − ref_min)/(ref_max − ref_min) (:mod:`pldt_bench.scoring`), or None without
    references."""
    ref = env.reference
    return float(normalized_score(value, ref)) if ref.ready else None


__all__ = [
    "ZooEnv", "env_factory", "make_env", "normalised", "task_spec", "training_wrappers",
    "zoo_env",
]  # fmt: skip

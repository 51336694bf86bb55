"""Generate a dataset from its card: the D4RL recipes, offline and seeded.

:func:`generate` reads a :class:`~pldt_bench.catalog.datasets.DatasetSpec` and dispatches on its
``recipe``:

- ``random``: uniform random actions, as D4RL's ``*-random`` (collect_data.py ``--random``).
  Params: ``n_envs``, ``env_kwargs``.
- ``policy``: one behaviour policy; by default sampling its Gaussian like D4RL's SAC data
  (collect_data.py: ``distr.sample()``). Params: ``deterministic`` (False), ``noise_std``,
  ``epsilon``, ``n_envs``, ``env_kwargs``.
- ``replay``: the recorded replay buffer of the medium policy's training run, an EpisodeSet npz
  at ``params["file"]`` (relative to the ``datasets/`` catalogue; default
  ``replay/<dataset id>.npz``), taken as is — D4RL's medium-replay is that run's buffer.
  ``n_steps`` is an upper bound. Params: ``file``.
- ``mixture``: the ``components`` datasets concatenated in order (medium-expert = medium,
  expert); their sizes must add up to ``n_steps``.
- ``waypoint``: the Maze2D waypoint controller (:mod:`pldt_bench.data.maze`). Params:
  ``noise_std`` (0.5), ``goal_radius`` (0.1), ``resample_goals`` (True), ``relabel``
  (``"target"``: rewards and observed goal are the task's fixed target, as D4RL's relabelled
  maze2d data; ``"current"``: they follow the goal the controller chases), ``n_envs``.
- ``dqn_mixture``: DQN-replay in miniature: each DQN snapshot in ``policies`` (training stages,
  earliest first) collects an equal share ε-greedily; frames stored singly. Params: ``epsilon``
  (0.01), ``n_envs``, ``env_kwargs``.

A card file's ``[defaults]`` params reach all its cards, so a parameter that only another
recipe uses is ignored; a name no recipe uses is refused (a typo).

Every set gets the same provenance in ``metadata``: dataset and task ids, recipe, seed, params,
policy names with the sha256 of their JSON file and of their weights, ``n_envs`` and package
versions. Data of a delayed-reward task is generated on its dense parent's environment (the
reward transform is the data layer's job, applied when the dataset is loaded).

Atari frames: the ``atari_dt`` env returns stacks (4, 84, 84), oldest first, and pads the first
stack of an episode with copies of the reset frame (``FrameStackObservation(padding_type="reset")``
semantics). We store only the newest frame per step, ``(N, 84, 84)`` uint8 with
``frame_stack = 4``; the samplers rebuild the stack by repeating the episode's first frame, which
gives back exactly the env's observation (``tests/test_generate.py`` checks it). An env that
pads otherwise is refused.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np

from pldt_bench import provenance
from pldt_bench.catalog import get_task
from pldt_bench.data import collect as _collect
from pldt_bench.data import maze
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.policy_meta import read_metadata, resolve_policy
from pldt_bench.errors import DataError, UnknownIdError
from pldt_bench.io import jsonable, sha256_file
from pldt_bench.paths import catalog_dir

if TYPE_CHECKING:
    from pldt_bench.catalog import TaskSpec
    from pldt_bench.catalog.datasets import DatasetSpec
    from pldt_bench.data.policy import BehaviourPolicy

Loader = Callable[[str], EpisodeSet]
"""Gives the EpisodeSet of a dataset id: how the 'mixture' recipe reads its components (the
cache passes its ``load_dataset``, which builds a missing component first)."""

# DQN-replay (Agarwal et al. 2020) was logged by Dopamine's DQN while it trained, acting
# ε-greedily with DQNAgent.epsilon_train = 0.01 after the decay (google/dopamine
# dopamine/agents/dqn/configs/dqn.gin). Our stages are snapshots, so the logging ε is that one.
DQN_EPSILON = 0.01

_PARAMS: Mapping[str, frozenset[str]] = MappingProxyType({
    "random": frozenset({"n_envs", "env_kwargs"}),
    "policy": frozenset({"deterministic", "noise_std", "epsilon", "n_envs", "env_kwargs"}),
    "replay": frozenset({"file"}),
    "mixture": frozenset(),
    "waypoint": frozenset({"noise_std", "goal_radius", "resample_goals", "relabel", "n_envs"}),
    "dqn_mixture": frozenset({"epsilon", "n_envs", "env_kwargs"}),
})  # fmt: skip
# A card file's [defaults] params reach every card of the file, so a parameter another recipe
# uses is ignored rather than refused; only names no recipe knows are (typos). dqn_replay_game
# names the game for users who point a card at the real DQN-replay files.
_KNOWN_PARAMS = frozenset().union(*_PARAMS.values(), {"dqn_replay_game"})
RECIPES = tuple(_PARAMS)


def generate(
    spec: DatasetSpec, task: TaskSpec, *, progress: bool = True, load: Loader | None = None
) -> EpisodeSet:
    """Build the dataset `spec` describes for `task` (see module docstring); same card, same
    bytes.

    `load` reads the components of a 'mixture' card (the cache hands in its ``load_dataset``:
    generation sits below the cache and never imports it); other recipes ignore it."""
    recipe = spec.recipe
    if recipe is None:
        raise DataError(
            f"dataset {spec.id!r} comes from {spec.source!r} files, not a recipe; load it "
            "through pldt_bench.data.cache instead of generating it"
        )
    if recipe not in _PARAMS:
        raise UnknownIdError("recipe", recipe, RECIPES, hint=f"(dataset {spec.id!r}; fix its card)")
    params = dict(spec.params or {})
    unknown = sorted(set(params) - _KNOWN_PARAMS)
    if unknown:
        allowed = ", ".join(sorted(_PARAMS[recipe])) or "none"
        raise DataError(
            f"dataset {spec.id!r}: unknown parameter {unknown[0]!r} (recipe {recipe!r} uses: "
            f"{allowed}); fix the card"
        )
    env_task = task
    if task.parent is not None:  # a delayed variant: generate on the dense parent's env
        env_task = get_task(task.parent)
    if recipe == "mixture":
        ds, extra = _mixture(spec, load, task)
    else:
        ds, extra = _RECIPE_FNS[recipe](spec, env_task, params, progress)
    # A replay file's own metadata goes under "source_metadata", not over ours.
    collected = {} if recipe == "replay" else dict(ds.metadata)
    meta = {
        **collected,
        "generator": "pldt_bench.data.generate",
        "dataset_id": spec.id,
        "task": task.id,
        "env_id": env_task.env_id,
        "recipe": recipe,
        "seed": int(spec.seed),
        "n_steps": ds.n_steps,
        "params": jsonable(params),
        "params_used": sorted(set(params) & _PARAMS[recipe]),
        "policies": [_policy_record(name) for name in spec.policies],
        "n_envs": extra.pop("n_envs", ds.metadata.get("n_envs")),
        "versions": provenance.generator_versions(),
        **extra,
    }
    return dataclasses.replace(ds, metadata=MappingProxyType(meta))


# ---------------------------------------------------------------------------- recipes
Recipe = Callable[[Any, Any, dict[str, Any], bool], tuple[EpisodeSet, dict[str, Any]]]


def _random(spec: Any, task: Any, params: dict[str, Any], progress: bool) -> Any:
    _no_policies(spec)
    fns = _collect.task_env_fns(task, _n_envs(params), **params.get("env_kwargs", {}))
    ds = _collect.collect(fns, None, _n_steps(spec), spec.seed, progress=progress, desc=spec.id)
    return ds, {}


def _policy(spec: Any, task: Any, params: dict[str, Any], progress: bool) -> Any:
    if len(spec.policies) != 1:
        raise DataError(
            f"dataset {spec.id!r}: recipe 'policy' needs exactly one policy, got "
            f"{len(spec.policies)}; list several datasets and a 'mixture' instead"
        )
    policy = _load_policy(spec.policies[0])
    # D4RL's medium/expert data sampled the SAC policy's action distribution.
    deterministic = bool(params.get("deterministic", False))
    noise_std = float(params.get("noise_std", 0.0))
    epsilon = float(params.get("epsilon", 0.0))

    def act(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return policy.act(
            obs, rng, deterministic=deterministic, noise_std=noise_std, epsilon=epsilon
        )

    fns = _collect.task_env_fns(task, _n_envs(params), **params.get("env_kwargs", {}))
    ds = _collect.collect(fns, act, _n_steps(spec), spec.seed, progress=progress, desc=spec.id)
    acting = {"deterministic": deterministic, "noise_std": noise_std, "epsilon": epsilon}
    return ds, {"acting": acting}


def _replay(spec: Any, task: Any, params: dict[str, Any], progress: bool) -> Any:
    # The card names the policy whose training run recorded the buffer (provenance only).
    file = str(params.get("file", f"replay/{spec.id}.npz"))
    path = Path(catalog_dir("datasets")) / file  # an absolute `file` stays absolute
    if not path.exists():
        raise DataError(
            f"dataset {spec.id!r}: replay buffer {path} is missing; export the zoo run's buffer "
            "there (`pldt-bench policies replay RUN --out PATH`) or point params.file at the file"
        )
    ds = EpisodeSet.load_npz(
        path, fix="restore it (`git checkout -- FILE` for the committed one) or export it again"
    )
    n = spec.n_steps  # an upper bound: the run stopped when it reached medium return
    if isinstance(n, int) and not isinstance(n, bool) and 0 < n < ds.n_steps:
        raise DataError(
            f"dataset {spec.id!r}: {path.name} holds {ds.n_steps} steps, more than the card's "
            f"n_steps = {n}; raise n_steps in the card or check the file"
        )
    return ds, {
        "file": file,
        "file_sha256": sha256_file(path),
        "source_metadata": jsonable(dict(ds.metadata)),
        "n_envs": None,
    }


def _mixture(spec: Any, load: Loader | None, task: TaskSpec) -> Any:
    """The components concatenated in order. For a multi-task set (a task of several
    Cheetah-dir directions) every step is labelled with its component's direction (extra
    ``direction``), which is how PLDT knows which prompt a training segment gets and the
    evaluator which direction a prompt is for."""
    if not spec.components:
        raise DataError(f"dataset {spec.id!r}: recipe 'mixture' needs components; list them")
    if spec.id in spec.components:
        raise DataError(f"dataset {spec.id!r} lists itself as a component; fix the card")
    if load is None:
        raise DataError(
            f"dataset {spec.id!r}: recipe 'mixture' reads its components through a loader; "
            "build it with `pldt-bench datasets build` (or pass generate(..., load=...))"
        )
    parts = [load(cid) for cid in spec.components]
    if len(task.directions) > 1:
        parts = [
            _with_direction(p, cid, task) for cid, p in zip(spec.components, parts, strict=True)
        ]
    ds = EpisodeSet.concatenate(parts)
    _check_size(spec, ds)
    return ds, {
        "components": [
            {"id": cid, "checksum": p.checksum(), "n_steps": p.n_steps, "n_episodes": p.n_episodes}
            for cid, p in zip(spec.components, parts, strict=True)
        ],
        "n_envs": None,
    }


def _with_direction(part: EpisodeSet, cid: str, task: TaskSpec) -> EpisodeSet:
    """A one-direction component of a multi-direction mixture, each step labelled with it."""
    component_task = part.metadata.get("task")
    own = get_task(str(component_task)).directions if component_task else ()
    if len(own) != 1 or own[0] not in task.directions:
        raise DataError(
            f"dataset component {cid!r} of multi-direction task {task.id!r} must come from a "
            f"task of one of its directions {list(task.directions)} (its task has {list(own)}); "
            "fix the card's components"
        )
    label = np.full(part.n_steps, own[0], dtype=np.float32)
    return dataclasses.replace(part, extras=MappingProxyType({**part.extras, "direction": label}))


def _waypoint(spec: Any, task: Any, params: dict[str, Any], progress: bool) -> Any:
    _no_policies(spec)
    ds = maze.collect_maze(
        task,
        _n_steps(spec),
        spec.seed,
        n_envs=_n_envs(params),
        noise_std=float(params.get("noise_std", maze.ACTION_NOISE_STD)),
        goal_radius=float(params.get("goal_radius", maze.GOAL_RADIUS)),
        resample_goals=bool(params.get("resample_goals", True)),
        relabel=str(params.get("relabel", maze.RELABEL)),
        progress=progress,
        desc=spec.id,
    )
    return ds, {}


def _dqn_mixture(spec: Any, task: Any, params: dict[str, Any], progress: bool) -> Any:
    if not spec.policies:
        raise DataError(
            f"dataset {spec.id!r}: recipe 'dqn_mixture' needs the DQN stage snapshots in "
            "`policies`, earliest first"
        )
    epsilon = float(params.get("epsilon", DQN_EPSILON))
    n_envs = _n_envs(params)
    env_kwargs = params.get("env_kwargs", {})
    stack = _check_frame_stack(task, env_kwargs)
    n_steps = _n_steps(spec)
    if n_steps < len(spec.policies):
        raise DataError(f"dataset {spec.id!r}: n_steps must be at least one per policy")
    shares = [n_steps // len(spec.policies)] * len(spec.policies)
    for k in range(n_steps % len(spec.policies)):
        shares[k] += 1
    parts, stages = [], []
    for k, (name, share) in enumerate(zip(spec.policies, shares, strict=True)):
        policy = _load_policy(name)

        def act(obs: np.ndarray, rng: np.random.Generator, policy: Any = policy) -> np.ndarray:
            return policy.act(obs, rng, epsilon=epsilon)

        seed = int(spec.seed) + k * n_envs  # every env of every stage has its own reset seed
        fns = _collect.task_env_fns(task, n_envs, **env_kwargs)
        part = _collect.collect(
            fns, act, share, seed, progress=progress, store_obs=_newest_frame,
            frame_stack=stack, desc=f"{spec.id} [{name}]",
        )  # fmt: skip
        parts.append(part)
        stages.append({"policy": name, "seed": seed, "n_steps": share,
                       "n_episodes": part.n_episodes,
                       "return_mean": float(part.returns.mean())})  # fmt: skip
    ds = EpisodeSet.concatenate(parts)
    return ds, {"epsilon": epsilon, "frame_stack": stack, "stages": stages, "n_envs": n_envs}


_RECIPE_FNS: Mapping[str, Recipe] = MappingProxyType({
    "random": _random, "policy": _policy, "replay": _replay, "waypoint": _waypoint,
    "dqn_mixture": _dqn_mixture,
})  # fmt: skip
"""The recipes that run an environment ('mixture' reads datasets: :func:`_mixture`)."""


# ---------------------------------------------------------------------------- helpers
def _newest_frame(obs: np.ndarray) -> np.ndarray:
    # (n, stack, H, W) -> (n, H, W): the last frame is the newest (atari_dt, FrameStack).
    return obs[:, -1]


def _check_frame_stack(task: Any, env_kwargs: Mapping[str, Any]) -> int:
    """The env's stack size, after checking its first stack repeats the reset frame (what the
    samplers assume when they rebuild stacks from single frames)."""
    env = _collect.make_env(task, **env_kwargs)
    try:
        shape = env.observation_space.shape
        if shape is None or len(shape) != 3:
            raise DataError(
                f"task {task.id!r}: 'dqn_mixture' needs stacked frames (stack, H, W), got "
                f"observations of shape {shape}"
            )
        obs, _ = env.reset(seed=0)
        obs = np.asarray(obs)
        if not all(np.array_equal(obs[j], obs[-1]) for j in range(len(obs))):
            raise DataError(
                f"task {task.id!r}: the env's first frame stack is not the reset frame repeated "
                "(zero padding?); use FrameStackObservation(padding_type='reset') semantics"
            )
        return int(shape[0])
    finally:
        env.close()


def _n_envs(params: Mapping[str, Any]) -> int:
    n = params.get("n_envs", _collect.DEFAULT_N_ENVS)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise DataError(f"params.n_envs must be a positive integer, got {n!r}")
    return n


def _n_steps(spec: Any) -> int:
    n = spec.n_steps
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise DataError(f"dataset {spec.id!r}: n_steps must be a positive integer, got {n!r}")
    return n


def _check_size(spec: Any, ds: EpisodeSet) -> None:
    n = spec.n_steps
    if isinstance(n, int) and not isinstance(n, bool) and n > 0 and n != ds.n_steps:
        raise DataError(
            f"dataset {spec.id!r}: the card says n_steps = {n} but its sources hold "
            f"{ds.n_steps} steps; set n_steps = {ds.n_steps} in the card or fix the sources"
        )


def _no_policies(spec: Any) -> None:
    if spec.policies:
        raise DataError(
            f"dataset {spec.id!r}: recipe {spec.recipe!r} uses no policy but the card lists "
            f"{list(spec.policies)}; remove them or use recipe 'policy'"
        )


def _load_policy(name: str) -> BehaviourPolicy:
    """A behaviour policy with its network, for the recipes that act with one."""
    # Lazy: data.policy imports torch (seconds), and the cache imports this module for every
    # build and `pldt-bench datasets list`; the random, waypoint, replay and mixture recipes
    # never need it.
    from pldt_bench.data.policy import load_policy

    return load_policy(name)


def _policy_record(name: str) -> dict[str, Any]:
    """A policy's name, the sha256 of its JSON file and the weights' sha256 it records."""
    path = resolve_policy(name)
    return {
        "name": name,
        "json_sha256": sha256_file(path),
        "weights_sha256": read_metadata(path).get("weights", {}).get("sha256", ""),
    }


def versions() -> dict[str, str]:
    """Package versions recorded with every generated dataset (:mod:`pldt_bench.provenance`)."""
    return provenance.generator_versions()


__all__ = ["DQN_EPSILON", "RECIPES", "Loader", "generate", "versions"]

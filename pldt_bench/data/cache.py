"""The local dataset cache: build on first use, never silently rebuild, open fast.

The public API of the data layer's datasets: :func:`load_dataset` (what the trainer calls),
:func:`build_dataset`, :func:`import_dataset`, :func:`verify` and the slice checks. It decides
what a card's data comes from — its recipe (:mod:`pldt_bench.data.generate`), the user's Minari
store or D4RL file, a DQN-replay folder (:mod:`pldt_bench.data.sources`) — checks it against the
task's spaces and its card's checksum, and records its provenance. Where the data lives on
disk, how it is opened, staged and locked is :mod:`pldt_bench.data.store` (its layout is
documented there). Nothing here downloads anything.
"""

from __future__ import annotations

import dataclasses
import os
import secrets
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from pldt_bench import provenance
from pldt_bench.catalog import TaskSpec, get_task, registry
from pldt_bench.catalog.datasets import SLICE_RECIPES, DatasetSpec, dataset_registry
from pldt_bench.data import minari_io, sources, store
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.generate import generate
from pldt_bench.data.store import (
    BUILD_FILE,
    CACHE_FORMAT,
    EPISODES_FILE,
    MINARI_DIR,
    build_record,
    cache_root,
    dataset_dir,
    entry_info,
    is_built,
)
from pldt_bench.data.transforms import delayed_rewards
from pldt_bench.environments import make_task_env
from pldt_bench.errors import DataError, UnknownIdError
from pldt_bench.io import check_free_space, check_writable, disk_error_any

# Imported / built actions may stray this fraction of the action box's width outside it
# (rounding in a file); further out they are another task's or another scale's actions.
ACTION_BOX_TOLERANCE = 1e-3


# ---------------------------------------------------------------------------- ids
def resolve(task_or_dataset_id: str) -> tuple[DatasetSpec, TaskSpec | None]:
    """The card of a dataset id, or of a task id's dataset (with the task)."""
    cards = dataset_registry()
    if task_or_dataset_id in cards:
        return cards[task_or_dataset_id], None
    tasks = registry()
    if task_or_dataset_id in tasks:
        task = tasks[task_or_dataset_id]
        return cards[task.dataset_id], task
    env = task_or_dataset_id.split("-")[0]
    qualities = sorted(
        {t.quality for t in tasks if t.variant is None and t.id.startswith(env + "-")}
    )
    hint = f"known qualities for {env!r}: {', '.join(qualities)}; " if qualities else ""
    raise UnknownIdError(
        "task or dataset",
        task_or_dataset_id,
        [*cards.cards, *tasks.tasks],
        hint=f"({hint}`pldt-bench datasets list` lists them)",
    )


# ---------------------------------------------------------------------------- public API
def load_dataset(
    task_or_dataset_id: str, *, build: bool = True, progress: bool = True
) -> EpisodeSet:
    """The EpisodeSet of a task (its dataset, reward transform applied) or of a dataset id.

    A dataset missing from the cache is built first (``build=True``) or reported with the
    command that builds it. A dataset already in the cache is never rebuilt. Loading by task id
    also checks the data against the task's spaces and applies the task's reward transform
    (``delayed``: DT's delayed-reward setting)."""
    spec, task = resolve(task_or_dataset_id)
    ep = store.open_cached(spec, progress=progress)
    if ep is None:
        if not build:
            raise DataError(
                f"dataset {spec.id!r} is not in the cache ({dataset_dir(spec.id)}); run "
                f"`pldt-bench datasets build {spec.id}`"
            )
        ep = build_dataset(spec.id, progress=progress)
    if task is not None:
        ep.check_spaces(*task_spaces(task))
        if task.reward_transform is not None:
            ep = _reward_transform(task.reward_transform)(ep)
    return ep


def build_dataset(
    task_or_dataset_id: str,
    force: bool = False,
    *,
    progress: bool = True,
    accept_checksum: bool = False,
) -> EpisodeSet:
    """Build a dataset into the cache (no-op when present, unless `force`) and return it.

    Generated datasets run their recipe (``pldt_bench.data.generate``); 'minari' cards read the
    user's Minari store or D4RL file; 'd4rl_hdf5' and 'dqn_replay' cards read the files they
    name. Never downloads. Data whose checksum is not the one the card pins is refused, unless
    `accept_checksum`: then it is kept under its own checksum, the mismatch recorded in its
    provenance (``accepted_mismatch``) and reported by :func:`verify`."""
    spec, _ = resolve(task_or_dataset_id)
    if not force:
        ep = store.open_cached(spec, progress=progress)
        if ep is not None:
            store.sweep_if_free(spec.id)
            return ep
    task = get_task(spec.task)
    check_writable(cache_root(), "dataset cache")
    with store.build_lock(spec.id):
        if not force:  # another process may have finished the same build while we waited
            ep = store.open_cached(spec, progress=progress)
            if ep is not None:
                return ep
        if spec.source == "generated":
            _check_space_for(spec, task)
        return _build_locked(spec, task, force=force, progress=progress,
                             accept_checksum=accept_checksum)  # fmt: skip


def _build_locked(
    spec: DatasetSpec, task: TaskSpec, *, force: bool, progress: bool, accept_checksum: bool
) -> EpisodeSet:
    started, load = time.perf_counter(), provenance.loadavg()
    if spec.source == "generated":
        ep, origin = _generate(spec, task, progress), "card"
    elif spec.source == "minari":
        ep, origin = _read_user_minari(spec, task, progress), "card"
    elif spec.source == "d4rl_hdf5":
        ep = sources.read_d4rl_hdf5(_d4rl_path(spec), append_goal=_goal_task(task))
        origin = "card"
    else:  # dqn_replay
        folder = spec.params.get("path") or os.environ.get("PLDT_BENCH_DQN_REPLAY")
        if not folder:
            raise DataError(
                f"dataset {spec.id!r} reads a DQN-replay folder: set params.path in its card "
                "or PLDT_BENCH_DQN_REPLAY to the game's folder"
            )
        ep = sources.read_dqn_replay(folder, n_steps=spec.n_steps, seed=spec.seed,
                                     progress=progress)  # fmt: skip
        origin = "card"
    return _install(spec, task, ep, origin=origin, force=force, progress=progress,
                    accept_checksum=accept_checksum, build=(started, load))  # fmt: skip


def import_dataset(
    task_or_dataset_id: str,
    *,
    d4rl: str | Path | None = None,
    minari: str | Path | None = None,
    dqn_replay: str | Path | None = None,
    n_steps: int | None = None,
    seed: int | None = None,
    force: bool = False,
    progress: bool = True,
) -> EpisodeSet:
    """Point a task at data the user already has: convert it into the cache under the task's
    dataset id, checked against the task's spaces, with its origin recorded.

    Exactly one of `d4rl` (an hdf5 file), `minari` (a Minari id in the local store, or a
    folder) or `dqn_replay` (a game's folder; sampled with DT's protocol: `n_steps` defaults to
    DT's 500k, whatever size the card generates, and `seed` to the card's) is given."""
    given = [(k, v) for k, v in (("d4rl", d4rl), ("minari", minari),
                                 ("dqn_replay", dqn_replay)) if v is not None]  # fmt: skip
    if len(given) != 1:
        raise DataError(
            "give exactly one of --from-d4rl FILE, --from-minari ID_OR_DIR, --from-dqn-replay DIR"
        )
    spec, _ = resolve(task_or_dataset_id)
    task = get_task(spec.task)
    if is_built(spec.id) and not force:
        raise DataError(
            f"dataset {spec.id!r} is already in the cache ({dataset_dir(spec.id)}); add --force "
            "to replace it"
        )
    kind, where = given[0]
    check_writable(cache_root(), "dataset cache")
    with store.build_lock(spec.id):
        if kind == "d4rl":
            ep = sources.read_d4rl_hdf5(where, append_goal=_goal_task(task))
        elif kind == "minari":
            ep = sources.read_minari(where, progress=progress)
        else:
            ep = sources.read_dqn_replay(
                where,
                n_steps=sources.DT_ATARI_STEPS if n_steps is None else n_steps,
                seed=spec.seed if seed is None else seed,
                progress=progress,
            )
        return _install(spec, task, ep, origin=f"import:{kind}", force=force, progress=progress)


@dataclass(frozen=True)
class VerifyReport:
    """What :func:`verify` checked and found (it raises DataError on any mismatch)."""

    dataset_id: str
    """The dataset checked."""
    checksum: str
    """EpisodeSet checksum of the cached data."""
    pinned: str | None
    """Checksum the card pins (None: not yet pinned)."""
    origin: str
    """'card' (made from the card) or 'import:<kind>' (converted from the user's files)."""
    minari_checked: bool
    """True when the Minari copy was read back and matched episodes.npz."""
    n_steps: int
    """Transitions in the dataset."""
    n_episodes: int
    """Episodes in the dataset."""
    matches_card: bool | None = None
    """Whether the checksum is the card's (None: nothing pinned, or imported data); False only
    for a build made with ``accept_checksum``."""


@dataclass(frozen=True)
class SliceReport:
    """What :func:`check_slice` regenerated and compared (it raises DataError on a mismatch)."""

    dataset_id: str
    """The dataset whose recipe ran."""
    n_steps: int
    """Transitions regenerated (the card's ``slice_steps``)."""
    checksum: str
    """EpisodeSet checksum of the regenerated slice."""
    pinned: str
    """The card's ``slice_checksum`` (equal to ``checksum``, or check_slice raises)."""
    wall_s: float
    """Seconds the regeneration took."""


def verify(task_or_dataset_id: str, *, progress: bool = False) -> VerifyReport:
    """Re-read a cached dataset and check it against itself, its Minari copy and its card."""
    spec, _ = resolve(task_or_dataset_id)
    d = dataset_dir(spec.id)
    if not is_built(spec.id):
        raise DataError(
            f"dataset {spec.id!r} is not in the cache ({d}); run `pldt-bench datasets build "
            f"{spec.id}`"
        )
    npz, minari_data = d / store.EPISODES_FILE, d / store.MINARI_DIR
    ep = EpisodeSet.load_npz(npz, fix=store.rebuild_fix(spec.id)) if npz.is_file() else None
    minari_ok = False
    if (minari_data / minari_io.METADATA_FILE).is_file():
        m = minari_io.read_minari_data(minari_data, progress=progress)
        stored = minari_io.read_metadata(minari_data).get(minari_io.METADATA_KEY, {})
        if not isinstance(stored, dict) or m.checksum() != stored.get("checksum"):
            raise DataError(
                f"{minari_data}: the Minari data does not match the checksum it was written with "
                f"(file corrupt or edited); rebuild with `pldt-bench datasets build {spec.id} "
                "--force`"
            )
        if ep is not None and m.checksum() != ep.checksum():
            raise DataError(
                f"{d}: the Minari copy and {store.EPISODES_FILE} hold different data; rebuild with "
                f"`pldt-bench datasets build {spec.id} --force`"
            )
        ep, minari_ok = ep or m, True
    assert ep is not None
    checksum = ep.checksum()
    origin = str(ep.metadata.get("origin", "card"))
    store.check_identity(spec, d, checksum, ep.metadata)
    store.check_pinned(spec, checksum, ep.metadata)
    matches = None if spec.checksum is None or origin != "card" else checksum == spec.checksum
    return VerifyReport(spec.id, checksum, spec.checksum, origin, minari_ok, ep.n_steps,
                        ep.n_episodes, matches)  # fmt: skip


def regenerate_slice(
    task_or_dataset_id: str, n_steps: int | None = None, **changes: Any
) -> EpisodeSet:
    """Run a generated card's recipe for `n_steps` transitions (default: the card's
    ``slice_steps``) outside the cache, in the form the cache stores (float32, flags set).

    `changes` replace card fields (``seed=…``, ``params={…}``): what a test uses to show that
    another seed or noise gives other data."""
    spec, _ = resolve(task_or_dataset_id)
    n = spec.slice_steps if n_steps is None else n_steps
    if spec.recipe not in SLICE_RECIPES or n < 1:
        raise DataError(
            f"dataset {spec.id!r} has no slice to regenerate (recipe {spec.recipe!r}"
            + ("" if spec.recipe in SLICE_RECIPES else f"; slices: {', '.join(SLICE_RECIPES)}")
            + "); build it and `pldt-bench datasets verify` it whole"
        )
    small = dataclasses.replace(spec, n_steps=n, **changes)
    return store.normalise(_generate(small, get_task(spec.task), False))


def check_slice(task_or_dataset_id: str) -> SliceReport:
    """Regenerate the card's slice and compare it with the card's ``slice_checksum``."""
    spec, _ = resolve(task_or_dataset_id)
    if spec.recipe not in SLICE_RECIPES:
        raise DataError(
            f"dataset {spec.id!r} has no slice (recipe {spec.recipe!r}; slices: "
            f"{', '.join(SLICE_RECIPES)}): `pldt-bench datasets build {spec.id}` then "
            "`datasets verify` checks it whole against its card"
        )
    if spec.slice_checksum is None:
        raise DataError(
            f"dataset {spec.id!r} pins no slice checksum in its card ({spec.card_file}); "
            f"`pldt-bench datasets record {spec.id} --pin` measures and writes one"
        )
    started = time.perf_counter()
    checksum = regenerate_slice(spec.id).checksum()
    wall = time.perf_counter() - started
    if checksum != spec.slice_checksum:
        raise DataError(mismatch_cause(spec, checksum, f"regenerated ({spec.slice_steps} steps)"))
    return SliceReport(spec.id, spec.slice_steps, checksum, spec.slice_checksum, round(wall, 1))


def mismatch_cause(spec: DatasetSpec, checksum: str, what: str = "built here") -> str:
    """The one-line refusal of freshly generated data whose checksum is not the card's."""
    return (
        f"dataset {spec.id!r} {what} has checksum {checksum} but its card ({spec.card_file}) "
        f"pins {spec.checksum if what == 'built here' else spec.slice_checksum}: this machine "
        "generates other data, most likely other MuJoCo/numpy/torch versions (install "
        "constraints/cpu.txt; datasets/builds.json lists the pinned build's) or another CPU's "
        f"floating point; `pldt-bench datasets verify {spec.id} --slice` tells in seconds, "
        "`datasets build --force --accept-checksum` keeps this data under its own checksum, and "
        "after a recipe change on purpose delete the card's checksum, slice_steps and "
        f"slice_checksum lines, build, and `pldt-bench datasets record {spec.id} --pin`"
    )


# ---------------------------------------------------------------------------- the task's side
def task_spaces(task: TaskSpec) -> tuple[Any, Any]:
    """(observation space, action space) of a task's evaluation environment (made once)."""
    return _spaces_of(task.id)


@cache
def _spaces_of(task_id: str) -> tuple[Any, Any]:
    try:
        env = make_task_env(task_id)
    except Exception as exc:  # any failure to build the env is reported the same way
        raise DataError(
            f"cannot make the environment of task {task_id!r} to check its data ({exc})"
        ) from None
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def _goal_task(task: TaskSpec) -> bool:
    """Goal-reaching tasks whose observation carries the goal (Maze2D's flatten_goal)."""
    return any(w.name == "flatten_goal" for w in task.wrappers)


def _reward_transform(name: str) -> Callable[[EpisodeSet], EpisodeSet]:
    if name == "delayed":
        return delayed_rewards
    raise DataError(f"unknown reward transform {name!r}; the data layer knows 'delayed'")


# ---------------------------------------------------------------------------- sources
def _generate(spec: DatasetSpec, task: TaskSpec, progress: bool) -> EpisodeSet:
    """Run the card's recipe; a mixture reads its components through this cache (built first
    when missing, with the same progress display: none when the caller asked for none)."""

    def load(ident: str) -> EpisodeSet:
        return load_dataset(ident, progress=progress)

    return generate(spec, task, progress=progress, load=load)


def _d4rl_path(spec: DatasetSpec) -> Path:
    assert spec.d4rl_file is not None
    path = Path(spec.d4rl_file).expanduser()
    return path if path.is_absolute() else sources.d4rl_dir() / path


def _read_user_minari(spec: DatasetSpec, task: TaskSpec, progress: bool) -> EpisodeSet:
    """A 'minari' card: the Minari store first, then D4RL's file; never a download."""
    assert spec.minari_id is not None
    if sources.find_minari(spec.minari_id) is not None:
        return sources.read_minari(spec.minari_id, progress=progress)
    if spec.d4rl_file is not None and _d4rl_path(spec).is_file():
        return sources.read_d4rl_hdf5(_d4rl_path(spec), append_goal=_goal_task(task))
    alt = f" or D4RL's {spec.d4rl_file} to {_d4rl_path(spec)}" if spec.d4rl_file else ""
    raise DataError(
        f"dataset {spec.id!r} holds human data that cannot be generated here: put the Minari "
        f"dataset {spec.minari_id!r} at {sources.minari_root() / spec.minari_id}{alt} "
        "(`minari download` / D4RL on a machine with internet); pldt-bench never downloads"
    )


# ---------------------------------------------------------------------------- installing
def _check_space_for(spec: DatasetSpec, task: TaskSpec) -> None:
    """Refuse a generated build the disk cannot hold, before the generation runs: the card
    gives the size (steps x bytes per step, the Minari copy and episodes.npz both)."""
    obs_space, act_space = task_spaces(task)
    obs = int(np.prod(obs_space.shape or (1,)))
    per_obs = 1 if obs_space.dtype == np.uint8 else 4
    if per_obs == 1 and len(obs_space.shape or ()) == 3:  # stacked frames are stored once
        obs //= int(obs_space.shape[0])
    act = int(np.prod(getattr(act_space, "shape", ()) or (1,)))
    per_step = obs * per_obs + act * 8 + 4 + 8
    check_free_space(cache_root(), 2 * spec.n_steps * per_step + (16 << 20), f"dataset {spec.id!r}")


def _install(
    spec: DatasetSpec,
    task: TaskSpec,
    ep: EpisodeSet,
    *,
    origin: str,
    force: bool,
    progress: bool,
    accept_checksum: bool = False,
    build: tuple[float, float | None] | None = None,
) -> EpisodeSet:
    """Check `ep`, write it (and for generated data its Minari copy, and the build record)
    into a temporary folder, and rename that into place. A full or read-only disk is one line;
    the temporary folder is removed whatever happens."""
    ep = store.normalise(ep)
    obs_space, act_space = task_spaces(task)
    try:
        ep.check_spaces(obs_space, act_space, box_tolerance=ACTION_BOX_TOLERANCE)
    except DataError as exc:
        raise DataError(f"dataset {spec.id!r} does not fit task {task.id!r}: {exc}") from None
    checksum = ep.checksum()
    mismatch = origin == "card" and spec.checksum is not None and checksum != spec.checksum
    if mismatch and not accept_checksum:
        raise DataError(mismatch_cause(spec, checksum))
    prov = _provenance(spec, task, ep, origin)
    if origin == "card" and spec.checksum is not None:
        prov.update(card_checksum=spec.checksum, accepted_mismatch=mismatch)
    ep = dataclasses.replace(ep, metadata=MappingProxyType(prov))
    root = cache_root()
    check_free_space(root, 2 * ep.nbytes + (16 << 20), f"dataset {spec.id!r}")
    tmp = root / f".tmp-{spec.id}-{os.getpid()}-{secrets.token_hex(4)}"
    final = dataset_dir(spec.id)
    try:
        tmp.mkdir(parents=True)
        return store.stage(spec, task, ep, tmp, final, origin=origin, force=force,
                           progress=progress, build=build,
                           spaces=(obs_space, act_space))  # fmt: skip
    except (OSError, ValueError, RuntimeError) as exc:  # h5py wraps ENOSPC in ValueError
        err = disk_error_any(exc, root)
        if err is None:
            raise
        raise err from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _provenance(spec: DatasetSpec, task: TaskSpec, ep: EpisodeSet, origin: str) -> dict[str, Any]:
    card = {f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)}
    return minari_io._json_safe(
        {
            **dict(ep.metadata),
            "dataset_id": spec.id,
            "task": task.id,
            "origin": origin,
            "checksum": ep.checksum(),
            "n_steps": ep.n_steps,
            "n_episodes": ep.n_episodes,
            "card": card,
            "versions": {**provenance.versions(), **dict(ep.metadata.get("versions", {}))},
            "git_revision": provenance.git_revision(),
            "cache_format": store.CACHE_FORMAT,
        }
    )


__all__ = [
    "BUILD_FILE",
    "CACHE_FORMAT",
    "EPISODES_FILE",
    "MINARI_DIR",
    "SliceReport",
    "VerifyReport",
    "build_dataset",
    "build_record",
    "cache_root",
    "check_slice",
    "dataset_dir",
    "entry_info",
    "import_dataset",
    "is_built",
    "load_dataset",
    "mismatch_cause",
    "regenerate_slice",
    "resolve",
    "task_spaces",
    "verify",
]

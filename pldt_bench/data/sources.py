"""Readers for data users already have: Minari datasets, D4RL hdf5 files, DQN-replay folders.

Each reader returns an :class:`EpisodeSet` and decides episode boundaries from the file's own
flags, never by counting steps: D4RL's ``terminals`` (the MDP ended) and ``timeouts`` (a time
limit) stay apart; Minari's per-step ``terminations`` / ``truncations``; DQN-replay's
``terminal`` (game over). Nothing is ever downloaded: a missing dataset raises a one-line
:class:`DataError` that says which file or id to fetch and where to put it.
"""

from __future__ import annotations

import gzip
import os
import re
import tokenize
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any, NamedTuple

import numpy as np
from numpy.lib import format as npy
from tqdm.auto import tqdm

from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.minari_io import DICT_KEYS, read_minari_data
from pldt_bench.errors import DataError

# ---------------------------------------------------------------------------- Minari


def minari_root() -> Path:
    """The local Minari store: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets`` (Minari's
    own default, minari/storage/datasets_root_dir.py)."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env).expanduser() if env else Path.home() / ".minari" / "datasets"


def find_minari(minari_id: str) -> Path | None:
    """The ``data`` folder of Minari dataset `minari_id` in the local store, or None."""
    data = minari_root() / minari_id / "data"
    return data if (data / "metadata.json").is_file() else None


def _minari_missing(minari_id: str) -> DataError:
    where = minari_root() / minari_id
    return DataError(
        f"Minari dataset {minari_id!r} is not in the local Minari store: copy its folder (holding "
        f"data/metadata.json and data/main_data.hdf5) to {where} or set MINARI_DATASETS_PATH "
        f"to the store that has it (`minari download {minari_id}` on a machine with internet); "
        "pldt-bench never downloads"
    )


def read_minari(
    minari_id_or_path: str | Path,
    *,
    dict_keys: Sequence[str] = DICT_KEYS,
    progress: bool = False,
) -> EpisodeSet:
    """Read a Minari dataset by id (from the local store) or by folder path.

    A path may be the dataset folder (holding ``data/``) or its ``data`` folder itself, so that
    datasets downloaded elsewhere can be read where they lie. Dict observations are flattened
    in `dict_keys` order (PointMaze: [observation(4), desired_goal(2)])."""
    target = Path(minari_id_or_path).expanduser()
    if target.is_dir():
        data = target / "data" if (target / "data" / "metadata.json").is_file() else target
        label = str(target)
    else:
        minari_id = str(minari_id_or_path)
        found = find_minari(minari_id)
        if found is None:
            raise _minari_missing(minari_id)
        data, label = found, minari_id
    return read_minari_data(
        data, dict_keys=dict_keys, progress=progress,
        metadata={"source": "minari", "minari_id": label, "path": str(data)},
    )  # fmt: skip


# ---------------------------------------------------------------------------- D4RL


def d4rl_dir() -> Path:
    """Where D4RL keeps its files: ``$D4RL_DATASET_DIR`` or ``~/.d4rl/datasets`` (D4RL's
    d4rl/offline_env.py default)."""
    env = os.environ.get("D4RL_DATASET_DIR")
    return Path(env).expanduser() if env else Path.home() / ".d4rl" / "datasets"


_D4RL_REQUIRED = ("observations", "actions", "rewards", "terminals", "timeouts")


def _real(f: Any, name: str, path: Path, ndim: int) -> np.ndarray:
    """Dataset `name` of an hdf5 file as a real-valued array with at least `ndim` dims (steps
    first); complex numbers (their imaginary part would be dropped), strings, compound and
    scalar datasets are refused."""
    # Lazy: h5py's import costs ~0.4 s and only reading a user's D4RL file needs it here.
    import h5py

    node = f[name]
    if not isinstance(node, h5py.Dataset):
        raise DataError(f"{path}: {name!r} is a group, not an array; is this a D4RL file?")
    kind = node.dtype.kind
    if kind not in "biuf":
        what = {"c": "complex numbers", "S": "byte strings", "U": "strings", "O": "objects",
                "V": "compound records"}.get(kind, f"dtype {node.dtype}")  # fmt: skip
        raise DataError(
            f"{path}: {name!r} holds {what}, not real numbers; convert it to float32 first"
        )
    if node.ndim < ndim:
        raise DataError(
            f"{path}: {name!r} has shape {node.shape}; expected {ndim} or more dimensions "
            "(steps first)"
        )
    return np.asarray(node[()])


def _f32(arr: np.ndarray, name: str, path: Path) -> np.ndarray:
    """`arr` as float32; values beyond float32's range are refused here, by name (the cast
    would turn them into inf, with a numpy warning, and the finiteness check blame inf)."""
    with np.errstate(over="ignore", invalid="ignore"):
        out = arr.astype(np.float32, copy=False)
    if out is not arr and np.isinf(out).any() and not np.isinf(arr).any():
        raise DataError(
            f"{path}: {name!r} holds values beyond float32's range (±3.4e38, largest "
            f"{float(np.nanmax(np.abs(arr))):.3g}); is this the task's data?"
        )
    return out


def _flags(f: Any, name: str, path: Path) -> np.ndarray:
    """A D4RL flag array (terminals, timeouts) as bools: booleans, or numbers that are 0 or 1
    (a 0.5 would otherwise mark every such step an episode end)."""
    arr = _real(f, name, path, ndim=1).reshape(-1)
    if arr.dtype != np.bool_:
        bad = ~np.isin(arr, (0, 1))
        if bad.any():
            first = int(np.argmax(bad))
            raise DataError(
                f"{path}: {name!r} holds {int(bad.sum())} values that are not 0/1 (first "
                f"{arr[first]!r} at step {first}); flags must be booleans"
            )
    return arr.astype(bool)


class _D4RLArrays(NamedTuple):
    """The arrays of a D4RL file, read and type-checked, before episodes are cut."""

    obs: np.ndarray  # (N, obs_dim) float32
    act: np.ndarray  # (N, ...) as stored
    rew: np.ndarray  # (N,) float32
    terminals: np.ndarray  # (N,) bool
    timeouts: np.ndarray  # (N,) bool
    nxt: np.ndarray | None  # (N, obs_dim) float32: next_observations, when the file has them
    goal: np.ndarray | None  # (N, goal_dim) float32: infos/goal, when asked for


def read_d4rl_hdf5(path: str | Path, *, append_goal: bool = False) -> EpisodeSet:
    """Read a D4RL hdf5 file (``observations, actions, rewards, terminals, timeouts``).

    Step t ends an episode when ``terminals[t]`` (terminated: the MDP ended) or
    ``timeouts[t]`` (truncated: a time limit); a step with both counts as terminated. The last
    step of the file ends the last episode (truncated unless terminal). The final observation
    of an episode is ``next_observations[t]`` when the file has them (v2 MuJoCo files); without
    them it is the last observation itself, and ``metadata['final_observations']`` says so.
    `append_goal` appends ``infos/goal`` to every observation (Maze2D: 4 + 2 numbers).
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise DataError(
            f"no D4RL file at {path}; put the file there (D4RL keeps them in {d4rl_dir()}) "
            "or pass the right path"
        )
    obs, act, rew, terminals, timeouts, nxt, goal = _read_d4rl_arrays(path, append_goal)
    n = rew.shape[0]
    if n == 0:
        raise DataError(f"empty dataset: {path} holds no steps")
    arrays = {"observations": obs, "actions": act, "terminals": terminals, "timeouts": timeouts}
    if nxt is not None:
        arrays["next_observations"] = nxt
    if goal is not None:
        arrays["infos/goal"] = goal
    for name, arr in arrays.items():
        if arr.shape[0] != n:
            raise DataError(f"{path}: {name!r} has {arr.shape[0]} rows but 'rewards' has {n}")
    if goal is not None:
        obs = np.concatenate([obs, goal], axis=1)
        if nxt is not None:
            nxt = np.concatenate([nxt, goal], axis=1)  # the goal stays put within an episode
    if np.issubdtype(act.dtype, np.integer):
        if act.ndim > 1 and int(np.prod(act.shape[1:])) != 1:
            raise DataError(
                f"{path}: 'actions' are integers of shape {act.shape}: discrete actions are one "
                f"index per step, shape ({n},); continuous ones must be stored as floats"
            )
        act = act.astype(np.int64).reshape(-1)
    else:
        act = _f32(act, "actions", path)
    ends = terminals | timeouts
    ends[-1] = True
    last = np.flatnonzero(ends)  # (E,) index of each episode's last step
    offsets = np.concatenate([[0], last + 1]).astype(np.int64)
    terminated = terminals[last]
    final = (nxt if nxt is not None else obs)[last]
    metadata = {
        "source": "d4rl_hdf5",
        "path": str(path),
        "final_observations": "next_observations" if nxt is not None
        else "approximate: the episode's last observation (the file has no next_observations)",
    }  # fmt: skip
    try:
        return EpisodeSet(
            observations=obs, actions=act, rewards=rew, offsets=offsets,
            terminated=terminated, truncated=~terminated, final_observations=final,
            metadata=MappingProxyType(metadata),
        )  # fmt: skip
    except DataError as exc:
        raise DataError(f"{path}: {exc}") from None


def _read_d4rl_arrays(path: Path, append_goal: bool) -> _D4RLArrays:
    """Every array read_d4rl_hdf5 needs, with a one-line DataError for a bad file."""
    import h5py  # lazy: see _real

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DataError(f"{path} is truncated or corrupt ({exc}); fetch the file again") from None
    try:
        with f:
            missing = [k for k in _D4RL_REQUIRED if k not in f]
            if missing:
                hint = (
                    " (D4RL v0 files have no 'timeouts'; use the -v1/-v2 file)"
                    if missing == ["timeouts"] else ""
                )  # fmt: skip
                raise DataError(f"{path} lacks the D4RL key {missing[0]!r}{hint}")
            obs = _f32(_real(f, "observations", path, ndim=2), "observations", path)
            act = _real(f, "actions", path, ndim=1)
            rew = _f32(_real(f, "rewards", path, ndim=1), "rewards", path).reshape(-1)
            terminals = _flags(f, "terminals", path)
            timeouts = _flags(f, "timeouts", path)
            nxt = (
                _f32(_real(f, "next_observations", path, ndim=2), "next_observations", path)
                if "next_observations" in f else None
            )  # fmt: skip
            goal = None
            if append_goal:
                if "infos/goal" not in f:
                    raise DataError(
                        f"{path} has no 'infos/goal', which this goal-reaching task needs "
                        "appended to the observation; is it a Maze2D file?"
                    )
                goal = _f32(_real(f, "infos/goal", path, ndim=2), "infos/goal", path)
    except (OSError, KeyError, TypeError, ValueError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
        raise DataError(f"{path} is truncated or corrupt ({first}); fetch the file again") from None
    return _D4RLArrays(obs, act, rew, terminals, timeouts, nxt, goal)


# ---------------------------------------------------------------------------- DQN-replay
# Dopamine's replay checkpoints (dopamine/replay_memory/circular_replay_buffer.py, `save`):
# every array of the circular buffer is np.save'd into a gzip file named
# `$store$_<name>_ckpt.<N>.gz`; DQN-replay (Agarwal et al. 2020) ships 50 of them per run, each
# holding 1M transitions (observation: (1M, 84, 84) uint8 single frames; action int32; reward
# float32; terminal uint8).
_STORE = "$store$_{name}_ckpt.{n}.gz"
_STORE_RE = re.compile(r"^\$store\$_action_ckpt\.(\d+)\.gz$")
_STORE_NAMES = ("observation", "action", "reward", "terminal")


def _replay_logs(folder: Path) -> Path:
    """The folder holding the ``$store$`` files: `folder` itself, ``folder/replay_logs`` or
    ``folder/1/replay_logs`` (DQN-replay's <Game>/<run>/replay_logs layout)."""
    for cand in (folder, folder / "replay_logs", folder / "1" / "replay_logs"):
        if cand.is_dir() and any(_STORE_RE.match(p.name) for p in cand.iterdir()):
            return cand
    raise DataError(
        f"no DQN-replay checkpoints ($store$_action_ckpt.N.gz) in {folder}; point at the "
        "game's folder from gs://atari-replay-datasets/dqn/<Game> (or its 1/replay_logs)"
    )


def _npy_header(f: Any, path: Path) -> tuple[tuple[int, ...], np.dtype]:
    try:
        version = npy.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = npy.read_array_header_1_0(f)
        else:
            shape, fortran, dtype = npy.read_array_header_2_0(f)
    except (
        ValueError,
        OSError,
        EOFError,
        zlib.error,
        SyntaxError,
        TypeError,
        tokenize.TokenError,
    ) as exc:  # numpy parses the header as a Python literal
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
        raise DataError(f"{path} is not a gzipped .npy array ({first}); fetch it again") from None
    if fortran or dtype.hasobject:
        raise DataError(f"{path}: unexpected array layout (Fortran order or objects)")
    return tuple(shape), dtype


def _read_npy_gz(path: Path, rows: int | None = None) -> np.ndarray:
    """The first `rows` rows (all when None) of a gzipped .npy file."""
    with _NpyGzStream(path) as stream:
        out = np.empty((stream.shape[0] if rows is None else rows, *stream.shape[1:]), stream.dtype)
        stream.read_into(out)
    return out


class _NpyGzStream:
    """Sequential reader of a gzipped .npy file: rows are decompressed in order into arrays
    the caller owns, so a 7 GB frame checkpoint never sits in memory whole."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self._f = gzip.open(path, "rb")
        except FileNotFoundError:
            raise DataError(
                f"{path} is missing; every checkpoint needs all four $store$ files"
            ) from None
        self.shape, self.dtype = _npy_header(self._f, path)
        self._row = 0

    def __enter__(self) -> _NpyGzStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self._f.close()

    def read_into(self, out: np.ndarray) -> None:
        """Fill `out` (C-contiguous, rows of this file's shape and dtype) with the next rows."""
        if out.dtype != self.dtype or tuple(out.shape[1:]) != tuple(self.shape[1:]):
            raise DataError(
                f"{self.path} holds {self.dtype}{tuple(self.shape[1:])} entries, expected "
                f"{out.dtype}{tuple(out.shape[1:])}"
            )
        if self._row + out.shape[0] > self.shape[0]:
            raise DataError(
                f"{self.path} holds {self.shape[0]} entries, fewer than the "
                f"{self._row + out.shape[0]} needed"
            )
        view = memoryview(out).cast("B")  # type: ignore[arg-type]  # ndarray is a buffer
        got = 0
        try:
            while got < view.nbytes:
                n = self._f.readinto(view[got:])
                if not n:
                    raise DataError(f"{self.path} is truncated; fetch it again")
                got += n
        except (OSError, EOFError, zlib.error) as exc:
            raise DataError(
                f"{self.path} is truncated or corrupt ({exc}); fetch it again"
            ) from None
        self._row += out.shape[0]


# DT's Atari datasets: 1% of a DQN-replay run (kzl/decision-transformer atari/run_dt_atari.py).
DT_ATARI_STEPS = 500_000


def read_dqn_replay(
    folder: str | Path,
    *,
    n_steps: int = DT_ATARI_STEPS,
    seed: int = 0,
    num_buffers: int = 50,
    trajectories_per_buffer: int = 10,
    progress: bool = False,
) -> EpisodeSet:
    """Sample a DQN-replay run the way DT did (kzl/decision-transformer atari/create_dataset.py).

    DT's protocol (500k transitions, num_buffers = 50, trajectories_per_buffer = 10): until
    `n_steps` transitions are gathered, pick a checkpoint uniformly among suffixes
    ``50 - num_buffers .. 49``, continue it from where the last visit to it stopped, and take
    consecutive transitions until the terminal flag has been seen trajectories_per_buffer + 1
    times (DT's counter stops at the terminal after it reached 0: 11 trajectories). A visit that
    runs off the end of a checkpoint is discarded, as DT does; unlike DT, that checkpoint is then
    not drawn again (DT would loop on it). Episodes end at terminal flags (terminated).

    What we keep differently from DT on purpose: frames are single (84, 84) uint8 frames with
    ``frame_stack = 4``, stacked at sample time with the episode's first frame repeated, where
    DT's Dopamine stacks borrow the previous episode's frames at an episode's start. The first
    episode read from a checkpoint may begin mid-game (Dopamine buffers are circular); their
    number is in ``metadata['partial_first_episodes']``. RNG: ``np.random.default_rng(seed)``.
    """
    if n_steps <= 0:
        raise DataError(f"n_steps must be positive, got {n_steps}")
    folder = _replay_logs(Path(folder).expanduser())
    found = sorted(int(m.group(1)) for p in folder.iterdir() if (m := _STORE_RE.match(p.name)))
    candidates = [n for n in found if 50 - num_buffers <= n < 50] or found
    visits, terminals = _dt_visits(folder, candidates, n_steps, seed, trajectories_per_buffer)
    obs, act, rew, term = _read_visits(folder, visits, terminals, progress)
    used = sorted({c for c, _, _ in visits})
    last = np.flatnonzero(term)  # every visit ends at a terminal, so this covers all steps
    offsets = np.concatenate([[0], last + 1]).astype(np.int64)
    first_reads = sum(1 for c in used if any(v[0] == c and v[1] == 0 for v in visits))
    metadata = {
        "source": "dqn_replay",
        "path": str(folder),
        "protocol": "DT create_dataset.py (kzl/decision-transformer): random checkpoint "
        f"visits of {trajectories_per_buffer + 1} trajectories until {n_steps} transitions",
        "seed": seed,
        "n_steps_requested": n_steps,
        "visits": [[c, s, e] for c, s, e in visits],
        "partial_first_episodes": first_reads,
        "final_observations": "approximate: each episode's last frame (episodes end at game over)",
    }
    try:
        return EpisodeSet(
            observations=obs, actions=act, rewards=rew, offsets=offsets,
            terminated=np.ones(last.shape[0], bool), truncated=np.zeros(last.shape[0], bool),
            final_observations=obs[last], frame_stack=4, metadata=MappingProxyType(metadata),
        )  # fmt: skip
    except DataError as exc:
        raise DataError(f"{folder}: {exc}") from None


def _dt_visits(
    folder: Path, candidates: list[int], n_steps: int, seed: int, trajectories_per_buffer: int
) -> tuple[list[tuple[int, int, int]], dict[int, np.ndarray]]:
    """DT's checkpoint visits, (checkpoint, start, end) in visit order, until `n_steps`
    transitions (read_dqn_replay's docstring), and the terminal flags of each checkpoint read."""
    rng = np.random.default_rng(seed)
    terminals: dict[int, np.ndarray] = {}
    taken = dict.fromkeys(candidates, 0)  # DT's transitions_per_buffer
    exhausted: set[int] = set()
    visits: list[tuple[int, int, int]] = []  # (checkpoint, start, end) in visit order
    total = 0
    while total < n_steps:
        avail = [n for n in candidates if n not in exhausted]
        if not avail:
            raise DataError(
                f"{folder} holds only {total} usable transitions, fewer than n_steps = "
                f"{n_steps}; lower n_steps or add checkpoints"
            )
        ckpt = avail[int(rng.integers(len(avail)))]
        if ckpt not in terminals:
            term = _read_npy_gz(folder / _STORE.format(name="terminal", n=ckpt))
            terminals[ckpt] = term.reshape(-1).astype(bool)
        start = taken[ckpt]
        stops = np.flatnonzero(terminals[ckpt][start:])
        need = trajectories_per_buffer + 1
        end = start + int(stops[need - 1]) + 1 if stops.shape[0] >= need else len(terminals[ckpt])
        if end >= len(terminals[ckpt]):  # DT: `if i >= 1000000` discards the visit
            exhausted.add(ckpt)
            continue
        visits.append((ckpt, start, end))
        taken[ckpt] = end
        total += end - start
    return visits, terminals


def _read_visits(
    folder: Path,
    visits: list[tuple[int, int, int]],
    terminals: Mapping[int, np.ndarray],
    progress: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(frames (T, 84, 84) uint8, actions (T,) int64, rewards (T,) float32, terminals (T,)
    bool) of the visits, concatenated in visit order; each checkpoint is read once."""
    total = sum(e - s for _, s, e in visits)
    # A checkpoint's visits tile its prefix [0, end of its last visit) in order.
    taken = {c: e for c, _, e in visits}
    used = sorted(taken)
    obs = np.empty((total, 84, 84), np.uint8)
    act = np.empty(total, np.int64)
    rew = np.empty(total, np.float32)
    term = np.empty(total, bool)
    # Output position of each visit, in visit order.
    out_at = np.cumsum([0] + [e - s for _, s, e in visits])[:-1]
    for ckpt in tqdm(used, desc="reading DQN-replay", unit="ckpt", disable=not progress):
        rows = taken[ckpt]
        small = {
            name: _read_npy_gz(folder / _STORE.format(name=name, n=ckpt), rows).reshape(rows)
            for name in ("action", "reward")
        }
        # ... so its frames stream straight into their places in the output.
        with _NpyGzStream(folder / _STORE.format(name="observation", n=ckpt)) as frames:
            if tuple(frames.shape[1:]) != (84, 84) or frames.dtype != np.uint8:
                raise DataError(
                    f"{frames.path}: frames are {frames.dtype}{tuple(frames.shape[1:])}, "
                    "expected uint8 (84, 84) as DQN-replay stores them"
                )
            for (c, s, e), o in zip(visits, out_at, strict=True):
                if c == ckpt:
                    frames.read_into(obs[o : o + e - s])
                    act[o : o + e - s] = small["action"][s:e]
                    rew[o : o + e - s] = small["reward"][s:e]
                    term[o : o + e - s] = terminals[ckpt][s:e]
    return obs, act, rew, term

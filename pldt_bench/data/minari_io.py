"""EpisodeSet ↔ Minari dataset on disk.

Writing goes through ``minari.create_dataset_from_buffers`` (not ``DataCollector``, which needs
jax), so what we write is a Minari dataset by construction: ``<root>/<id>/data/metadata.json``
and ``main_data.hdf5`` with one group per episode. Frames are stored raw
(``jpeg_encoding=False``): Minari's default JPEG encoding is lossy and would change the data.
Our own provenance goes into ``metadata.json`` under the key ``pldt_bench``.

Reading uses h5py's low-level API on Minari's HDF5 layout (``episode_<i>/observations`` with
T+1 rows, ``actions``, ``rewards``, ``terminations``, ``truncations``, optional ``infos``)
straight into preallocated flat arrays: no per-episode Python objects, no concatenation, so the
peak memory is the arrays themselves. Minari's own loader builds an ``EpisodeData`` per episode
and is several times slower. Other storage formats (arrow, parquet) and JPEG-encoded frames
fall back to ``minari.MinariDataset``.

Cost, measured on this project's 2-core machine (datasets/README.md): HDF5 opens every
episode's datasets separately, about 0.3-1 ms per episode, so a Minari file of 1M steps in
1000 episodes reads in ~1-2 s, but one of 20k short episodes in ~15-35 s. The cache therefore
keeps an ``episodes.npz`` beside the Minari copy for opening (see ``store.py``).
"""

from __future__ import annotations

import contextlib
import json
import os
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import DataError

MAIN_FILE = "main_data.hdf5"
METADATA_FILE = "metadata.json"
METADATA_KEY = "pldt_bench"
"""Key of our provenance block inside Minari's metadata.json."""
FORMAT_VERSION = 1
# Dict observations (PointMaze) are flattened in this order: the task's `flatten_goal`
# observation is [x, y, vx, vy, goal_x, goal_y] = [observation(4), desired_goal(2)].
DICT_KEYS = ("observation", "desired_goal")


# ---------------------------------------------------------------------------- writing
@contextlib.contextmanager
def _minari_root(root: Path) -> Iterator[None]:
    """Point Minari at `root` for the duration (it reads MINARI_DATASETS_PATH at call time)."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _json_safe(value: Any) -> Any:
    """Metadata as plain JSON types (numpy scalars and arrays, tuples, mapping proxies)."""

    def default(obj: Any) -> Any:
        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, Mapping):
            return dict(obj)
        if isinstance(obj, set | frozenset):
            return sorted(obj)
        if isinstance(obj, Path):
            return str(obj)
        raise TypeError(f"metadata value of type {type(obj).__name__} is not JSON-serialisable")

    return json.loads(json.dumps(value, default=default))


def data_spaces(
    episodes: EpisodeSet, observation_space: Any = None, action_space: Any = None
) -> tuple[Any, Any]:
    """Gymnasium spaces that describe the stored arrays (one frame, not the stack).

    The task's spaces lend their bounds when the shapes agree; dtypes always follow the data
    (observations are stored as float32 even where the environment says float64)."""
    obs = episodes.observations
    shape = tuple(obs.shape[1:])
    if obs.dtype == np.uint8:
        obs_space = gym.spaces.Box(0, 255, shape, np.uint8)
    elif isinstance(observation_space, gym.spaces.Box) and tuple(observation_space.shape) == shape:
        obs_space = gym.spaces.Box(
            observation_space.low.astype(obs.dtype), observation_space.high.astype(obs.dtype),
            shape, obs.dtype,
        )  # fmt: skip
    else:
        obs_space = gym.spaces.Box(-np.inf, np.inf, shape, obs.dtype)
    act = episodes.actions
    act_space: gym.Space
    if np.issubdtype(act.dtype, np.integer):
        n = action_space.n if isinstance(action_space, gym.spaces.Discrete) else int(act.max()) + 1
        act_space = gym.spaces.Discrete(int(n))
    elif isinstance(action_space, gym.spaces.Box) and action_space.shape == act.shape[1:]:
        act_space = gym.spaces.Box(
            action_space.low.astype(act.dtype), action_space.high.astype(act.dtype),
            act.shape[1:], act.dtype,
        )  # fmt: skip
    else:
        act_space = gym.spaces.Box(-np.inf, np.inf, act.shape[1:], act.dtype)
    return obs_space, act_space


def _buffers(episodes: EpisodeSet) -> Iterator[Any]:
    """One minari EpisodeBuffer per episode, made lazily (peak memory: one episode)."""
    from minari.data_collector import EpisodeBuffer  # lazy: see write_minari

    off = episodes.offsets
    for i in range(episodes.n_episodes):
        a, b = int(off[i]), int(off[i + 1])
        n = b - a
        term, trunc = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        term[-1], trunc[-1] = episodes.terminated[i], episodes.truncated[i]
        infos = {k: v[a:b] for k, v in episodes.extras.items()} or None
        yield EpisodeBuffer(
            id=i,
            observations=np.concatenate(
                [episodes.observations[a:b], episodes.final_observations[i : i + 1]]
            ),  # (T+1, *obs_shape): Minari keeps the final observation in the episode
            actions=episodes.actions[a:b],
            rewards=episodes.rewards[a:b],
            terminations=term,
            truncations=trunc,
            infos=infos,
        )


def write_minari(
    episodes: EpisodeSet,
    dataset_id: str,
    root: str | Path,
    *,
    observation_space: Any = None,
    action_space: Any = None,
    env_spec: Any = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    description: str = "",
    algorithm_name: str = "",
    code_permalink: str = "",
    author: str = "pldt-bench",
) -> Path:
    """Write `episodes` as Minari dataset `dataset_id` under the Minari root `root`.

    Returns ``root/dataset_id/data``. `observation_space`/`action_space` are the task's spaces
    (bounds only; see :func:`data_spaces`). `env_spec` (a Gymnasium EnvSpec) is recorded when it
    serialises, so that ``MinariDataset.recover_environment`` works. ``episodes.metadata``,
    ``frame_stack``, the extras' names and the checksum go under ``metadata.json['pldt_bench']``.
    """
    # Lazy: minari's import costs ~1 s, and only writing or reading a Minari copy needs it
    # (opening a cached dataset reads episodes.npz).
    import minari

    root = Path(root)
    obs_space, act_space = data_spaces(episodes, observation_space, action_space)
    with _minari_root(root), warnings.catch_warnings():
        # Minari warns about every optional field left out (eval_env, env_spec); we record the
        # environment ourselves below.
        warnings.simplefilter("ignore", UserWarning)
        dataset = minari.create_dataset_from_buffers(
            dataset_id,
            _buffers(episodes),  # type: ignore[arg-type]  # any iterable works; lazily built
            observation_space=obs_space,
            action_space=act_space,
            algorithm_name=algorithm_name or "pldt-bench",
            author=author,
            author_email="-",
            code_permalink=code_permalink or "-",
            description=description or dataset_id,
            jpeg_encoding=False,
        )
    extra: dict[str, Any] = {
        METADATA_KEY: _json_safe(
            {
                "format_version": FORMAT_VERSION,
                "checksum": episodes.checksum(),
                "frame_stack": episodes.frame_stack,
                "extras": sorted(episodes.extras),
                "metadata": dict(episodes.metadata),
            }
        )
    }
    if ref_min_score is not None and ref_max_score is not None:
        extra.update(ref_min_score=float(ref_min_score), ref_max_score=float(ref_max_score))
    if env_spec is not None:
        try:
            extra["env_spec"] = env_spec.to_json()
        except (TypeError, ValueError):  # callable entry points do not serialise
            pass
    dataset.storage.update_metadata(extra)
    return root / dataset_id / "data"


# ---------------------------------------------------------------------------- reading
def read_metadata(data_dir: str | Path) -> dict[str, Any]:
    """Minari's metadata.json of a dataset's ``data`` folder, or DataError naming the problem."""
    path = Path(data_dir) / METADATA_FILE
    try:
        meta = json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise DataError(f"{path.parent} is not a Minari dataset (no {METADATA_FILE})") from None
    except UnicodeDecodeError:
        raise DataError(f"{path} is not UTF-8 text (corrupt); restore the dataset folder") from None
    except (OSError, ValueError, RecursionError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
        raise DataError(f"{path} is corrupt ({first}); restore the dataset folder") from None
    if not isinstance(meta, dict):
        raise DataError(f"{path} does not hold a JSON object (corrupt); restore the dataset folder")
    return meta


def _read_rows(dset: Any, out: np.ndarray, start: int = 0) -> None:
    """Rows start:start+len(out) of HDF5 dataset `dset` into C-contiguous `out` (HDF5 converts
    the dtype on the way, e.g. float64 on disk → float32 in memory, without a temporary)."""
    from h5py import h5s  # lazy: see _read_hdf5

    fspace = dset.get_space()
    shape = fspace.shape
    count = (out.shape[0], *shape[1:])
    if start + out.shape[0] > shape[0] or tuple(out.shape[1:]) != tuple(shape[1:]):
        raise ValueError(f"dataset of shape {shape} cannot fill rows {start}..+{out.shape}")
    fspace.select_hyperslab((start,) + (0,) * (len(shape) - 1), count)
    dset.read(h5s.create_simple(count), fspace, out)


def _obs_layout(space: Any, dict_keys: Sequence[str]) -> tuple[tuple[int, ...], Any, list]:
    """(per-step shape, dtype, [(key, width)] for Dict spaces) of the flat observation array."""
    if isinstance(space, gym.spaces.Dict):
        missing = [k for k in dict_keys if k not in space.spaces]
        if missing:
            raise DataError(
                f"Dict observations have keys {sorted(space.spaces)}, not {missing[0]!r}; "
                "this dataset does not belong to a goal-conditioned (PointMaze) task"
            )
        parts = [(k, int(np.prod(space.spaces[k].shape or ()))) for k in dict_keys]
        return (sum(w for _, w in parts),), np.dtype(np.float32), parts
    if not isinstance(space, gym.spaces.Box):
        raise DataError(f"unsupported Minari observation space {space}; expected Box or Dict")
    dtype = np.dtype(np.uint8) if space.dtype == np.uint8 else np.dtype(np.float32)
    return tuple(space.shape), dtype, []


def read_minari_data(
    data_dir: str | Path,
    *,
    dict_keys: Sequence[str] = DICT_KEYS,
    progress: bool = False,
    metadata: Mapping[str, Any] | None = None,
) -> EpisodeSet:
    """Read the Minari dataset stored in `data_dir` (its ``data`` folder) into an EpisodeSet.

    Episode ends come from the last step's flags: terminated if ``terminations[-1]``; else
    truncated if ``truncations[-1]`` or if neither is set (the end of collected data). Dict
    observations are flattened in `dict_keys` order. Datasets we wrote get back their
    frame_stack, extras and metadata; for others `metadata` (plus Minari's own fields) is used.
    """
    data_dir = Path(data_dir)
    meta = read_metadata(data_dir)
    ours = meta.get(METADATA_KEY) or {}
    from minari.serialization import deserialize_space  # lazy: see write_minari

    try:
        obs_space = deserialize_space(meta["observation_space"])
        act_space = deserialize_space(meta["action_space"])
        n_total, e_total = int(meta["total_steps"]), int(meta["total_episodes"])
    except Exception as exc:  # minari's deserialiser raises many kinds
        raise DataError(
            f"{data_dir / METADATA_FILE} lacks the spaces or sizes Minari records "
            f"({type(exc).__name__}: {str(exc)[:120]}); "
            "restore the dataset folder"
        ) from None
    if n_total <= 0 or e_total <= 0:
        raise DataError(f"empty dataset: {data_dir} holds no episodes; collect or import data")
    if e_total > n_total or n_total > 2**31:
        raise DataError(
            f"{data_dir / METADATA_FILE}: {e_total} episodes of {n_total} steps is impossible "
            "(corrupt metadata); restore the dataset folder"
        )
    try:
        return _read_checked(data_dir, meta, ours, obs_space, act_space, n_total, e_total,
                             dict_keys, metadata, progress)  # fmt: skip
    except DataError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, OSError, MemoryError,
            RecursionError) as exc:  # fmt: skip
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
        raise DataError(
            f"{data_dir} is not a readable Minari dataset ({type(exc).__name__}: {first}); "
            "restore the dataset folder"
        ) from None


def _read_checked(
    data_dir: Path, meta: Mapping[str, Any], ours: Any, obs_space: Any, act_space: Any,
    n_total: int, e_total: int, dict_keys: Sequence[str], metadata: Mapping[str, Any] | None,
    progress: bool,
) -> EpisodeSet:  # fmt: skip
    if not isinstance(ours, dict):
        raise DataError(f"{data_dir / METADATA_FILE}: {METADATA_KEY!r} is not an object")
    info = dict(metadata or {})
    info.setdefault("minari", _json_safe({k: meta[k] for k in _MINARI_FIELDS if k in meta}))
    if ours:
        info = {**ours.get("metadata", {})}
    frame_stack = int(ours.get("frame_stack", 1))
    extra_keys = list(ours.get("extras", []))

    image = obs_space.__class__.__name__ == "Box" and obs_space.dtype == np.uint8
    if meta.get("data_format", "hdf5") != "hdf5" or (image and meta.get("jpeg_encoding", True)):
        ep = _read_with_minari(data_dir, dict_keys, frame_stack, info)
    else:
        ep = _read_hdf5(
            data_dir / MAIN_FILE, obs_space, act_space, n_total, e_total, dict_keys,
            extra_keys, frame_stack, info, progress,
        )  # fmt: skip
    return ep


_MINARI_FIELDS = (
    "dataset_id", "algorithm_name", "author", "code_permalink", "minari_version",
    "ref_min_score", "ref_max_score", "description", "total_steps", "total_episodes",
)  # fmt: skip


@dataclass
class _Columns:
    """The flat arrays of an EpisodeSet, filled episode by episode from an HDF5 file."""

    obs: np.ndarray  # (n_total, *obs_shape)
    fin: np.ndarray  # (e_total, *obs_shape): each episode's final observation
    act: np.ndarray  # (n_total,) int64 or (n_total, *act_shape) float32
    rew: np.ndarray  # (n_total,) float32
    offsets: np.ndarray  # (e_total + 1,) int64
    term: np.ndarray  # (e_total,) bool
    trunc: np.ndarray  # (e_total,) bool
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (n_total, ...)

    @classmethod
    def empty(
        cls, obs_shape: tuple[int, ...], obs_dtype: Any, act_space: Any, n_total: int,
        e_total: int,
    ) -> _Columns:  # fmt: skip
        discrete = isinstance(act_space, gym.spaces.Discrete)
        act_shape = (n_total,) if discrete else (n_total, *act_space.shape)
        return cls(
            obs=np.empty((n_total, *obs_shape), obs_dtype),
            fin=np.empty((e_total, *obs_shape), obs_dtype),
            act=np.empty(act_shape, np.int64 if discrete else np.float32),
            rew=np.empty(n_total, np.float32),
            offsets=np.zeros(e_total + 1, np.int64),
            term=np.zeros(e_total, bool),
            trunc=np.zeros(e_total, bool),
        )


def _read_hdf5(
    path: Path,
    obs_space: Any,
    act_space: Any,
    n_total: int,
    e_total: int,
    dict_keys: Sequence[str],
    extra_keys: list[str],
    frame_stack: int,
    info: dict[str, Any],
    progress: bool,
) -> EpisodeSet:
    """Read Minari's HDF5 file with h5py's low-level API straight into preallocated arrays
    (Minari's own reader opens every episode through several Python layers)."""
    # Lazy: h5py's import costs ~0.4 s and only reading a Minari copy needs it.
    import h5py
    from h5py import h5g

    obs_shape, obs_dtype, parts = _obs_layout(obs_space, dict_keys)
    cols = _Columns.empty(obs_shape, obs_dtype, act_space, n_total, e_total)
    a = 0
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError:
        raise DataError(f"{path} is missing; the Minari dataset folder is incomplete") from None
    except OSError as exc:
        raise DataError(f"{path} is truncated or corrupt ({exc}); restore or rebuild it") from None
    try:
        with f:
            fid = f.id
            for i in tqdm(range(e_total), desc=f"reading {path.parent.parent.name}",
                          unit="ep", disable=not progress, leave=False):  # fmt: skip
                g = h5g.open(fid, f"episode_{i}".encode())
                a += _read_episode(g, i, a, cols, parts, extra_keys, path, n_total)
                cols.offsets[i + 1] = a
    except KeyError as exc:
        raise DataError(
            f"{path}: missing episode data ({exc}); the file is not a complete Minari dataset"
        ) from None
    except (OSError, ValueError) as exc:
        if "doesn't exist" in str(exc):  # h5g.open raises ValueError for a missing group
            raise DataError(
                f"{path}: missing episode data ({exc}); the file is not a complete Minari dataset"
            ) from None
        raise DataError(f"{path} is truncated or corrupt ({exc}); restore or rebuild it") from None
    if a != n_total:
        raise DataError(
            f"{path}: episodes hold {a} steps but metadata.json says {n_total}; the dataset is "
            "corrupt or was written partially"
        )
    try:
        return EpisodeSet(
            observations=cols.obs, actions=cols.act, rewards=cols.rew, offsets=cols.offsets,
            terminated=cols.term, truncated=cols.trunc, final_observations=cols.fin,
            frame_stack=frame_stack, extras=MappingProxyType(cols.extras),
            metadata=MappingProxyType(info),
        )  # fmt: skip
    except DataError as exc:
        raise DataError(f"{path}: {exc}") from None


def _read_episode(
    g: Any, i: int, a: int, cols: _Columns, parts: list, extra_keys: list[str], path: Path,
    n_total: int,
) -> int:  # fmt: skip
    """Episode `i` (HDF5 group `g`) into rows a:a+t of `cols`; returns its length t."""
    from h5py import h5d, h5g  # lazy: see _read_hdf5

    r = h5d.open(g, b"rewards")
    t = int(r.shape[0])
    if t == 0:
        raise DataError(f"{path}: episode {i} has no steps; the file is corrupt")
    if a + t > n_total:
        raise DataError(
            f"{path}: episodes hold more steps than metadata.json's total_steps "
            f"({n_total}); the dataset is corrupt"
        )
    _read_rows(r, cols.rew[a : a + t])
    if parts:
        og = h5g.open(g, b"observations")
        col = 0
        for key, width in parts:
            tmp = np.empty((t + 1, width), np.float32)
            _read_rows(h5d.open(og, key.encode()), tmp)
            cols.obs[a : a + t, col : col + width] = tmp[:t]
            cols.fin[i, col : col + width] = tmp[t]
            col += width
    else:
        o = h5d.open(g, b"observations")
        _read_rows(o, cols.obs[a : a + t])
        _read_rows(o, cols.fin[i : i + 1], t)
    _read_rows(h5d.open(g, b"actions"), cols.act[a : a + t])
    flag = np.zeros(1, bool)
    _read_rows(h5d.open(g, b"terminations"), flag, t - 1)
    cols.term[i] = flag[0]
    _read_rows(h5d.open(g, b"truncations"), flag, t - 1)
    cols.trunc[i] = flag[0] and not cols.term[i]  # a terminal state wins over a time limit
    if not (cols.term[i] or cols.trunc[i]):
        cols.trunc[i] = True  # no flag at all: the collection stopped there
    if extra_keys:
        ig = h5g.open(g, b"infos")
        for key in extra_keys:
            d = h5d.open(ig, key.encode())
            if key not in cols.extras:
                cols.extras[key] = np.empty((n_total, *d.shape[1:]), d.dtype)
            _read_rows(d, cols.extras[key][a : a + t])
    return t


def _read_with_minari(
    data_dir: Path, dict_keys: Sequence[str], frame_stack: int, info: dict[str, Any]
) -> EpisodeSet:
    """Slow path for storage formats and encodings we do not read ourselves."""
    import minari  # lazy: see write_minari

    try:
        dataset = minari.MinariDataset(data_dir)
        episodes = []
        for ep in dataset.iterate_episodes():
            o = ep.observations
            if isinstance(o, dict):
                o = np.concatenate([np.asarray(o[k], np.float32) for k in dict_keys], axis=1)
            o = np.asarray(o)
            o = o if o.dtype == np.uint8 else o.astype(np.float32)
            acts = np.asarray(ep.actions)
            acts = (
                acts.astype(np.int64)
                if np.issubdtype(acts.dtype, np.integer)
                else acts.astype(np.float32)
            )
            terminated = bool(ep.terminations[-1])
            episodes.append(
                dict(observations=o, actions=acts, rewards=ep.rewards, terminated=terminated,
                     truncated=not terminated)
            )  # fmt: skip
    except (ImportError, ValueError, OSError, KeyError) as exc:
        raise DataError(f"{data_dir}: Minari could not read it ({exc})") from None
    return EpisodeSet.from_episodes(episodes, frame_stack=frame_stack, metadata=info)

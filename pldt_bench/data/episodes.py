"""`EpisodeSet`: the one in-memory form of an offline dataset.

Flat arrays over all steps plus episode offsets, the layout D4RL's hdf5 files and Minari's
buffers both reduce to. Episode boundaries are decided here, once: episode ``i`` covers steps
``offsets[i]:offsets[i+1]``; how it ended is kept per episode in two separate flags
(``terminated``: the MDP ended, no bootstrap; ``truncated``: a time limit or the end of the
collected data, bootstrap allowed). A timeout is never a terminal.

Image observations (Atari) are stored as single uint8 frames, ``(N, 84, 84)``, and stacked at
sample time (``frame_stack`` frames, the first frame repeated at an episode's start) — never
stored four times over.
"""

from __future__ import annotations

import hashlib
import json
import os
import tokenize
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from pldt_bench.errors import DataError

FORMAT_VERSION = 1
REBUILD = "delete it and rebuild"
"""What an error about a damaged episode file says to do, unless its reader names a fix."""


@dataclass(frozen=True, eq=False)
class Episode:
    """One episode, as views into an EpisodeSet's arrays (no copies)."""

    observations: np.ndarray  # (T, *obs_shape)
    actions: np.ndarray  # (T, act_dim) float32, or (T,) int64 for discrete actions
    rewards: np.ndarray  # (T,) float32
    final_observation: np.ndarray  # (*obs_shape,) the observation after the last action
    terminated: bool
    truncated: bool

    def __len__(self) -> int:
        return int(self.rewards.shape[0])


@dataclass(frozen=True, eq=False)
class EpisodeSet:
    """An offline dataset: flat per-step arrays plus episode offsets (see module docstring)."""

    observations: np.ndarray
    """(N, *obs_shape) float32 vectors, or (N, H, W) uint8 single frames."""
    actions: np.ndarray
    """(N, act_dim) float32, or (N,) int64 for discrete action spaces."""
    rewards: np.ndarray
    """(N,) float32; rewards[t] is the reward for taking actions[t] in observations[t]."""
    offsets: np.ndarray
    """(E + 1,) int64, offsets[0] == 0, offsets[-1] == N, strictly increasing."""
    terminated: np.ndarray
    """(E,) bool: episode i ended in a terminal state of the MDP."""
    truncated: np.ndarray
    """(E,) bool: episode i was cut by a time limit or the end of collection (not terminal)."""
    final_observations: np.ndarray
    """(E, *obs_shape): the observation reached after each episode's last action."""
    frame_stack: int = 1
    """Frames stacked at sample time (4 for Atari); 1 for vector observations."""
    extras: Mapping[str, np.ndarray] = field(default_factory=lambda: MappingProxyType({}))
    """Optional per-step arrays of shape (N, ...), e.g. 'goals' or 'qpos'."""
    metadata: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    """Free-form provenance (JSON-serialisable): source, behaviour policy, seeds, versions."""

    def __post_init__(self) -> None:
        self.validate()

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_episodes(
        cls,
        episodes: Iterable[Mapping[str, Any]],
        *,
        frame_stack: int = 1,
        metadata: Mapping[str, Any] | None = None,
    ) -> EpisodeSet:
        """Build from per-episode dicts with keys observations (T+1 rows: the final one
        included, as Minari stores them), actions (T), rewards (T), terminated, truncated and
        optionally extras (dict of (T, ...) arrays)."""
        eps = list(episodes)
        if not eps:
            raise DataError("empty dataset: no episodes given; collect or load at least one")
        obs, fin, act, rew = [], [], [], []
        extras: dict[str, list[np.ndarray]] = {}
        for i, ep in enumerate(eps):
            o = np.asarray(ep["observations"])
            t = len(ep["rewards"])
            if t == 0:
                raise DataError(f"episode {i} has no steps; drop zero-length episodes first")
            if o.shape[0] != t + 1:
                raise DataError(
                    f"episode {i}: {o.shape[0]} observations for {t} rewards; expected T+1 "
                    "(the final observation included)"
                )
            obs.append(o[:-1])
            fin.append(o[-1])
            act.append(np.asarray(ep["actions"]))
            rew.append(np.asarray(ep["rewards"], dtype=np.float32))
            for k, v in (ep.get("extras") or {}).items():
                extras.setdefault(k, []).append(np.asarray(v))
        lengths = np.array([len(r) for r in rew], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        return cls(
            observations=np.concatenate(obs),
            actions=np.concatenate(act),
            rewards=np.concatenate(rew),
            offsets=offsets,
            terminated=np.array([bool(e["terminated"]) for e in eps]),
            truncated=np.array([bool(e["truncated"]) for e in eps]),
            final_observations=np.stack(fin),
            frame_stack=frame_stack,
            extras=MappingProxyType({k: np.concatenate(v) for k, v in extras.items()}),
            metadata=MappingProxyType(dict(metadata or {})),
        )

    @classmethod
    def concatenate(
        cls, parts: Sequence[EpisodeSet], metadata: Mapping[str, Any] | None = None
    ) -> EpisodeSet:
        """Episodes of several sets, in order (medium-expert = medium then expert)."""
        if not parts:
            raise DataError("nothing to concatenate: give at least one EpisodeSet")
        if len({p.frame_stack for p in parts}) != 1:
            raise DataError("cannot concatenate datasets with different frame_stack")
        keys = set(parts[0].extras)
        if any(set(p.extras) != keys for p in parts):
            raise DataError("cannot concatenate datasets with different extras")
        starts = np.cumsum([0] + [p.n_steps for p in parts[:-1]])
        offsets = np.concatenate(
            [parts[0].offsets[:1]] + [p.offsets[1:] + s for p, s in zip(parts, starts, strict=True)]
        )
        return cls(
            observations=np.concatenate([p.observations for p in parts]),
            actions=np.concatenate([p.actions for p in parts]),
            rewards=np.concatenate([p.rewards for p in parts]),
            offsets=offsets.astype(np.int64),
            terminated=np.concatenate([p.terminated for p in parts]),
            truncated=np.concatenate([p.truncated for p in parts]),
            final_observations=np.concatenate([p.final_observations for p in parts]),
            frame_stack=parts[0].frame_stack,
            extras=MappingProxyType(
                {k: np.concatenate([p.extras[k] for p in parts]) for k in keys}
            ),
            metadata=MappingProxyType(dict(metadata or {})),
        )

    # ---------------------------------------------------------------- validation
    def validate(self) -> None:
        """Check shapes, dtypes, boundaries and finiteness; raise DataError naming the problem."""
        n = self.rewards.shape[0] if self.rewards.ndim == 1 else -1
        if self.rewards.ndim != 1:
            raise DataError(f"rewards must be 1-D (N,), got shape {self.rewards.shape}")
        if n == 0:
            raise DataError("empty dataset: it has no steps")
        for name in ("observations", "actions"):
            arr = getattr(self, name)
            if arr.shape[0] != n:
                raise DataError(f"{name} has {arr.shape[0]} rows but rewards has {n}")
        off = self.offsets
        if off.ndim != 1 or off.shape[0] < 2 or off[0] != 0 or off[-1] != n:
            raise DataError(f"offsets must run from 0 to {n} (N), got {off[:3]}...{off[-2:]}")
        if np.any(np.diff(off) <= 0):
            bad = int(np.argmax(np.diff(off) <= 0))
            raise DataError(f"episode {bad} has zero length; drop empty episodes before loading")
        e = off.shape[0] - 1
        for name in ("terminated", "truncated"):
            arr = getattr(self, name)
            if arr.shape != (e,) or arr.dtype != np.bool_:
                raise DataError(
                    f"{name} must be a bool array of shape ({e},), got {arr.dtype}{arr.shape}"
                )
        if np.any(self.terminated & self.truncated):
            bad = int(np.argmax(self.terminated & self.truncated))
            raise DataError(
                f"episode {bad} is both terminated and truncated; a timeout is not a terminal"
            )
        obs_shape = self.observations.shape[1:]
        if self.final_observations.shape != (e, *obs_shape):
            raise DataError(
                f"final_observations must have shape {(e, *obs_shape)}, "
                f"got {self.final_observations.shape}"
            )
        for k, v in self.extras.items():
            if v.shape[0] != n:
                raise DataError(f"extra {k!r} has {v.shape[0]} rows but the dataset has {n} steps")
        if self.frame_stack < 1:
            raise DataError(f"frame_stack must be >= 1, got {self.frame_stack}")
        for name in ("observations", "actions", "rewards", "final_observations"):
            arr = getattr(self, name)
            if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
                row = int(
                    np.argwhere(~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1))[0, 0]
                )
                raise DataError(
                    f"{name} holds NaN or inf (first at row {row}); clean the source data"
                )

    def check_spaces(
        self, observation_space: Any, action_space: Any, *, box_tolerance: float | None = None
    ) -> None:
        """Check the arrays against a task's Gymnasium spaces (shapes and discrete ranges).

        With `box_tolerance` (what building and importing use), continuous actions must also
        lie inside the action box, widened by that fraction of its width (rounding in a file
        is fine; actions of another scale are not), and every array must hold real numbers."""
        import gymnasium as gym

        for name in ("observations", "actions", "rewards"):
            kind = getattr(self, name).dtype.kind
            if kind not in "biuf":
                raise DataError(
                    f"{name} have dtype {getattr(self, name).dtype}, not real numbers; convert "
                    "the source data to float (or integer actions) first"
                )

        obs_shape = tuple(self.observations.shape[1:])
        want = tuple(observation_space.shape)
        if self.frame_stack > 1:
            want = want[1:] if want[0] == self.frame_stack else want
        if obs_shape != want:
            raise DataError(
                f"observations have shape {obs_shape} per step but the task's observation space "
                f"is {tuple(observation_space.shape)}; is this the dataset of another task?"
            )
        if isinstance(action_space, gym.spaces.Discrete):
            if self.actions.ndim != 1 or not np.issubdtype(self.actions.dtype, np.integer):
                raise DataError("discrete task: actions must be integers of shape (N,)")
            if self.actions.min() < 0 or self.actions.max() >= action_space.n:
                raise DataError(f"actions outside 0..{action_space.n - 1} for this task")
        else:
            if self.actions.shape[1:] != tuple(action_space.shape):
                raise DataError(
                    f"actions have shape {self.actions.shape[1:]} per step but the task's action "
                    f"space is {tuple(action_space.shape)}; is this the dataset of another task?"
                )
            if box_tolerance is not None:
                low = np.asarray(action_space.low, dtype=np.float64)
                high = np.asarray(action_space.high, dtype=np.float64)
                slack = box_tolerance * np.where(np.isfinite(high - low), high - low, 0.0)
                act = self.actions.astype(np.float64, copy=False)
                outside = np.any((act < low - slack) | (act > high + slack), axis=-1)
                n_out = int(outside.sum())
                if n_out:
                    first = int(np.argmax(outside))
                    raise DataError(
                        f"{n_out} of {self.n_steps} actions lie outside the task's action box "
                        f"[{float(low.min()):g}, {float(high.max()):g}] (first at step {first}, "
                        f"tolerance {box_tolerance:g} of its width); is this the task's data? "
                        "If the values are only rounding, clip them to the box (np.clip) first"
                    )

    # ---------------------------------------------------------------- views
    @property
    def n_steps(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def n_episodes(self) -> int:
        return int(self.offsets.shape[0] - 1)

    @property
    def lengths(self) -> np.ndarray:
        """(E,) int64 episode lengths."""
        return np.diff(self.offsets)

    @property
    def returns(self) -> np.ndarray:
        """(E,) float64 undiscounted episode returns."""
        return np.add.reduceat(self.rewards.astype(np.float64), self.offsets[:-1])

    @property
    def episode_index(self) -> np.ndarray:
        """(N,) int64: the episode each step belongs to."""
        return np.repeat(np.arange(self.n_episodes), self.lengths)

    def episode(self, i: int) -> Episode:
        if not -self.n_episodes <= i < self.n_episodes:
            raise IndexError(f"episode {i} out of range (dataset has {self.n_episodes})")
        i %= self.n_episodes
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return Episode(
            self.observations[a:b],
            self.actions[a:b],
            self.rewards[a:b],
            self.final_observations[i],
            bool(self.terminated[i]),
            bool(self.truncated[i]),
        )

    def select(self, episodes: Sequence[int] | np.ndarray) -> EpisodeSet:
        """A new set holding only the given episodes (in the given order)."""
        idx = np.asarray(episodes, dtype=np.int64)
        if idx.size == 0:
            raise DataError("selection is empty: choose at least one episode")
        steps = np.concatenate([np.arange(self.offsets[i], self.offsets[i + 1]) for i in idx])
        lengths = self.lengths[idx]
        return EpisodeSet(
            observations=self.observations[steps],
            actions=self.actions[steps],
            rewards=self.rewards[steps],
            offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            terminated=self.terminated[idx],
            truncated=self.truncated[idx],
            final_observations=self.final_observations[idx],
            frame_stack=self.frame_stack,
            extras=MappingProxyType({k: v[steps] for k, v in self.extras.items()}),
            metadata=self.metadata,
        )

    def with_rewards(self, rewards: np.ndarray, **metadata: Any) -> EpisodeSet:
        """The same set with other per-step rewards (used by reward transforms). Its metadata
        records ``source_checksum``, the checksum of the set the first transform started from
        (this set's own, unless its metadata says it was transformed already): what a run on
        moved rewards compares with the data its task trains on."""
        rewards = np.asarray(rewards, dtype=np.float32)
        if rewards.shape != self.rewards.shape:
            raise DataError(
                f"new rewards have shape {rewards.shape}, expected {self.rewards.shape}"
            )
        derived = self.metadata.get("reward_transform") is not None
        source = (derived and self.metadata.get("source_checksum")) or self.checksum()
        return EpisodeSet(
            self.observations, self.actions, rewards, self.offsets, self.terminated,
            self.truncated, self.final_observations, self.frame_stack, self.extras,
            MappingProxyType({**self.metadata, "source_checksum": source, **metadata}),
        )  # fmt: skip

    @property
    def nbytes(self) -> int:
        arrays = [self.observations, self.actions, self.rewards, self.final_observations]
        return sum(a.nbytes for a in arrays) + sum(v.nbytes for v in self.extras.values())

    def checksum(self) -> str:
        """sha256 over the content (arrays in a fixed order, dtype and shape included).

        Metadata is not part of it: two sets with the same data have the same checksum."""
        h = hashlib.sha256(f"pldt-bench-episodeset-v{FORMAT_VERSION}".encode())
        named = [(name, getattr(self, name)) for name in self._ARRAYS]
        named += sorted(self.extras.items())
        for name, arr in named:
            arr = np.ascontiguousarray(arr)
            h.update(f"{name}:{arr.dtype.str}:{arr.shape}".encode())
            h.update(arr.data.cast("B"))  # arr.data is memoryview(arr)
        h.update(f"frame_stack:{self.frame_stack}".encode())
        return "sha256:" + h.hexdigest()

    # ---------------------------------------------------------------- npz files
    _ARRAYS = ("observations", "actions", "rewards", "offsets", "terminated", "truncated",
               "final_observations")  # fmt: skip

    def save_npz(self, path: str | Path, compress: bool = True) -> Path:
        """Write to one .npz (no pickle), atomically: a temp file renamed when complete."""
        path = Path(path)
        arrays = {name: getattr(self, name) for name in self._ARRAYS}
        arrays.update({f"extra/{k}": v for k, v in self.extras.items()})
        header = {
            "format": "pldt-bench-episodeset",
            "format_version": FORMAT_VERSION,
            "frame_stack": self.frame_stack,
            "checksum": self.checksum(),
            "metadata": dict(self.metadata),
        }
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        try:
            with open(tmp, "wb") as f:
                (np.savez_compressed if compress else np.savez)(f, **arrays)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        return path

    @classmethod
    def load_npz(cls, path: str | Path, *, fix: str = REBUILD) -> EpisodeSet:
        """Read a file written by :meth:`save_npz`; verifies the stored checksum. ``fix``: what
        an error about a damaged file tells the user to do (a cache entry's rebuild command; a
        user's own file is theirs to write again, not to delete)."""
        return cls.load_npz_verified(path, fix=fix)[0]

    @classmethod
    def load_npz_verified(cls, path: str | Path, *, fix: str = REBUILD) -> tuple[EpisodeSet, str]:
        """:meth:`load_npz` and the checksum of the data actually read (which equals the one
        stored in the file's header, or this raises): what a cache compares with a card."""
        path = Path(path)
        bad = f"{path} is truncated or corrupt"
        try:
            with np.load(path, allow_pickle=False) as z:
                if not hasattr(z, "files"):  # a bare .npy, not an archive
                    raise ValueError("not an npz archive")
                header = json.loads(bytes(z["header"]).decode())
                arrays = {name: z[name] for name in cls._ARRAYS}
                extras = {k[6:]: z[k] for k in z.files if k.startswith("extra/")}
        except FileNotFoundError:
            raise DataError(f"no dataset file at {path}; check the path") from None
        except IsADirectoryError:
            raise DataError(f"{path} is a folder, not an .npz episode file") from None
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, UnicodeDecodeError,
                RecursionError, TypeError, SyntaxError, tokenize.TokenError) as exc:  # fmt: skip
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
            raise DataError(f"{bad} ({first}); {fix}") from None
        if not isinstance(header, dict) or header.get("format") != "pldt-bench-episodeset":
            raise DataError(f"{path} is not a pldt-bench episode file; {fix}")
        version, frame_stack = header.get("format_version", 0), header.get("frame_stack")
        if not isinstance(version, int) or isinstance(version, bool):
            raise DataError(f"{bad} (format_version {version!r}); {fix}")
        if version > FORMAT_VERSION:
            raise DataError(f"{path} was written by a newer pldt-bench; upgrade the package")
        if isinstance(frame_stack, bool) or not isinstance(frame_stack, int):
            raise DataError(f"{bad} (frame_stack {frame_stack!r}); {fix}")
        metadata = header.get("metadata", {})
        if not isinstance(metadata, dict):
            raise DataError(f"{bad} (metadata is not an object); {fix}")
        try:
            out = cls(**arrays, frame_stack=frame_stack, extras=MappingProxyType(extras),
                      metadata=MappingProxyType(metadata))  # fmt: skip
            checksum = out.checksum()
        except DataError as exc:
            raise DataError(f"{path}: {exc}; {fix}") from None
        except (TypeError, ValueError, IndexError, AttributeError) as exc:
            raise DataError(f"{bad} ({type(exc).__name__}); {fix}") from None
        if checksum != header.get("checksum"):
            raise DataError(f"{path}: checksum mismatch (file corrupt or edited); {fix}")
        return out, checksum

    def __repr__(self) -> str:
        return (
            f"EpisodeSet({self.n_episodes} episodes, {self.n_steps} steps, "
            f"obs {self.observations.dtype}{tuple(self.observations.shape[1:])}, "
            f"act {self.actions.dtype}{tuple(self.actions.shape[1:])})"
        )

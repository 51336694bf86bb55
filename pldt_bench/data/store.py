"""The dataset store on disk: where each dataset lives, how it is opened and checked, how a
build is staged and renamed into place, and the lock that keeps one build at a time.

Layout, under ``$PLDT_BENCH_HOME/datasets`` (:func:`cache_root`)::

    <dataset id>/
        episodes.npz        the EpisodeSet, uncompressed (compressed for image data), with its
                            checksum and provenance in the header: what load_dataset opens
        data/               generated datasets only: the same data as a Minari dataset
            metadata.json   (Minari's fields, reference scores, and our provenance under
            main_data.hdf5   'pldt_bench'), so `MINARI_DATASETS_PATH=<cache root>` makes
                             `minari.load_dataset("<dataset id>")` work

Why two files for generated data: Minari's HDF5 layout opens every episode's datasets one by
one (measured ~0.3-1 ms per episode here, see datasets/README.md), so a million short-episode
steps would take tens of seconds to open; ``episodes.npz`` opens in a fraction of a second
whatever the episode count. The Minari copy is the interchange format and the source of truth:
a missing ``episodes.npz`` is re-derived from it (that is not a rebuild), and
:func:`pldt_bench.data.cache.verify` checks that the two agree. Data imported from elsewhere
(Minari, D4RL, DQN-replay) is stored as ``episodes.npz`` only: the user already holds the
original.

Every build writes into a hidden temporary folder next to the final one and renames it into
place when complete, so an interrupted build leaves nothing at the final path. Nothing here
downloads anything.

What to build and from which source is :mod:`pldt_bench.data.cache` (the public API); this
module holds what every source shares once its data is in hand.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import sys
import time
import tokenize
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pldt_bench import provenance
from pldt_bench.catalog import TaskSpec
from pldt_bench.catalog.datasets import DatasetSpec
from pldt_bench.data import minari_io
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import DataError
from pldt_bench.io import LockHeld, atomic_write_text, file_lock
from pldt_bench.paths import home

CACHE_FORMAT = 1
EPISODES_FILE = "episodes.npz"
MINARI_DIR = "data"
BUILD_FILE = "build.json"  # how long the last build took, on what machine (not part of the data)


# ---------------------------------------------------------------------------- layout
def cache_root() -> Path:
    """Folder holding one sub-folder per built dataset (a Minari store for the generated ones)."""
    return home() / "datasets"


def dataset_dir(dataset_id: str) -> Path:
    """Where dataset `dataset_id` lives in the cache (whether built or not)."""
    return cache_root() / dataset_id


def is_built(dataset_id: str) -> bool:
    """True when the cache holds the dataset (its episodes file or its Minari copy)."""
    d = dataset_dir(dataset_id)
    return (d / EPISODES_FILE).is_file() or (d / MINARI_DIR / minari_io.METADATA_FILE).is_file()


# ---------------------------------------------------------------------------- reading, checked
def rebuild_fix(dataset_id: str) -> str:
    """How a damaged cache entry is replaced (the end of its error's line)."""
    return (
        f"`pldt-bench datasets build {dataset_id} --force` rebuilds it (data you imported: "
        "import it again with --force)"
    )


def open_cached(spec: DatasetSpec, *, progress: bool) -> EpisodeSet | None:
    """The cached dataset, or None when absent; re-derives episodes.npz from the Minari copy.

    The data is checked by the checksum of what was actually read (never a value stored beside
    it): against the file's own header, the dataset id it was written for, and the card's pin."""
    d = dataset_dir(spec.id)
    npz = d / EPISODES_FILE
    if npz.is_file():
        ep, checksum = EpisodeSet.load_npz_verified(npz, fix=rebuild_fix(spec.id))
    elif (d / MINARI_DIR / minari_io.METADATA_FILE).is_file():
        ep = minari_io.read_minari_data(d / MINARI_DIR, progress=progress)
        checksum = ep.checksum()
        stored = ep.metadata.get("checksum")
        if stored is not None and stored != checksum:
            raise DataError(
                f"{d / MINARI_DIR}: the Minari data does not match the checksum it was written "
                f"with (file corrupt or edited); rebuild with `pldt-bench datasets build {spec.id} "
                "--force`"
            )
        ep.save_npz(npz, compress=compress(ep))  # atomic (temp file + rename)
    else:
        return None
    check_identity(spec, npz if npz.is_file() else d, checksum, ep.metadata)
    check_pinned(spec, checksum, ep.metadata)
    return ep


def check_identity(spec: DatasetSpec, where: Path, checksum: str, meta: Mapping[str, Any]) -> None:
    """Cached data must say it is this dataset, and its recorded checksum must be its own."""
    fix = f"delete {dataset_dir(spec.id)} and rebuild (`pldt-bench datasets build {spec.id}`)"
    owner = meta.get("dataset_id")
    if owner is not None and owner != spec.id:
        raise DataError(f"{where} holds dataset {owner!r}, not {spec.id!r} (copied?); {fix}")
    recorded = meta.get("checksum")
    if recorded is not None and recorded != checksum:
        raise DataError(
            f"{where}: its data has checksum {checksum} but its provenance records {recorded} "
            f"(edited or mixed up); {fix}"
        )
    origin = meta.get("origin", "card")
    if not isinstance(origin, str) or not (origin == "card" or origin.startswith("import:")):
        raise DataError(f"{where}: unknown origin {origin!r} in its provenance; {fix}")


def check_pinned(spec: DatasetSpec, checksum: str, meta: Mapping[str, Any]) -> None:
    """A cached copy must hold the data its card pins (unless its build accepted another)."""
    if not spec.checksum or meta.get("origin", "card") != "card" or checksum == spec.checksum:
        return
    if meta.get("accepted_mismatch") and meta.get("card_checksum") == spec.checksum:
        return  # built with --accept-checksum against this very pin
    raise DataError(
        f"cached dataset {spec.id!r} has checksum {checksum} but its card "
        f"({spec.card_file}) pins {spec.checksum}; rebuild with `pldt-bench datasets build "
        f"{spec.id} --force`, or update the card if the recipe changed on purpose"
    )


def entry_info(dataset_id: str) -> dict[str, Any] | None:
    """Header of a cached dataset (checksum, metadata, sizes on disk) without reading arrays."""
    d = dataset_dir(dataset_id)
    npz = d / EPISODES_FILE
    info: dict[str, Any] | None = None
    bad = f"is truncated or corrupt; {rebuild_fix(dataset_id)}"
    if npz.is_file():
        try:
            with np.load(npz, allow_pickle=False) as z:
                header = json.loads(bytes(z["header"]).decode())
        except (OSError, ValueError, KeyError, EOFError, TypeError, zipfile.BadZipFile,
                RecursionError, SyntaxError, tokenize.TokenError) as exc:  # fmt: skip
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:120]
            raise DataError(f"{npz} {bad} ({first})") from None
        meta = header.get("metadata", {}) if isinstance(header, dict) else None
        if not isinstance(meta, dict):
            raise DataError(f"{npz} {bad} (no header)")
        info = {"checksum": header.get("checksum"), "metadata": meta}
    elif (d / MINARI_DIR / minari_io.METADATA_FILE).is_file():
        ours = minari_io.read_metadata(d / MINARI_DIR).get(minari_io.METADATA_KEY, {})
        meta = ours.get("metadata", {}) if isinstance(ours, dict) else None
        if not isinstance(meta, dict):
            raise DataError(f"{d / MINARI_DIR / minari_io.METADATA_FILE} {bad}")
        info = {"checksum": ours.get("checksum"), "metadata": meta}
    if info is not None:
        info["bytes"] = sum(p.stat().st_size for p in d.rglob("*") if p.is_file())
        info["has_minari"] = (d / MINARI_DIR).is_dir()
        info["path"] = str(d)
    return info


def build_record(dataset_id: str) -> dict[str, Any] | None:
    """What the last build of `dataset_id` in this cache took (``build.json``), or None."""
    path = dataset_dir(dataset_id) / BUILD_FILE
    try:
        return dict(json.loads(path.read_text()))
    except (OSError, ValueError):
        return None


# ---------------------------------------------------------------------------- writing, staged
def normalise(ep: EpisodeSet) -> EpisodeSet:
    """The stored form every reader gives back, so that a Minari copy reads back with the same
    checksum: float data as float32 (EpisodeSet's dtype for vectors), and an episode with
    neither flag marked truncated (it ended because collection stopped)."""
    changes: dict[str, Any] = {}
    for name in ("observations", "final_observations", "actions", "rewards"):
        arr = getattr(ep, name)
        if arr.dtype == np.float64:
            changes[name] = arr.astype(np.float32)
    neither = ~(ep.terminated | ep.truncated)
    if neither.any():
        changes["truncated"] = ep.truncated | neither
    return dataclasses.replace(ep, **changes) if changes else ep


def compress(ep: EpisodeSet) -> bool:
    # Frames compress ~10x and are read rarely; vectors barely compress and are read often.
    return ep.observations.dtype == np.uint8


def stage(
    spec: DatasetSpec, task: TaskSpec, ep: EpisodeSet, tmp: Path, final: Path, *, origin: str,
    force: bool, progress: bool, build: tuple[float, float | None] | None,
    spaces: tuple[Any, Any],
) -> EpisodeSet:  # fmt: skip
    """Write the dataset into `tmp` and rename it into place (the old copy moves into `tmp`,
    which the caller removes). `spaces`: the task's (observation, action) spaces, written into
    the Minari copy; `build`: (perf_counter at the start, load average then) for build.json."""
    obs_space, act_space = spaces
    staged = tmp / spec.id
    if origin == "card" and spec.generated:
        ref = task.reference
        minari_io.write_minari(
            ep, spec.id, tmp, observation_space=obs_space, action_space=act_space,
            ref_min_score=ref.min if ref.ready else None,
            ref_max_score=ref.max if ref.ready else None,
            description=spec.description,
            algorithm_name=f"pldt-bench {spec.recipe}: {', '.join(spec.policies) or '-'}",
            code_permalink=ep.metadata.get("git_revision") or "",
        )  # fmt: skip
    staged.mkdir(exist_ok=True)
    ep.save_npz(staged / EPISODES_FILE, compress=compress(ep))
    if build is not None:  # inside the staging folder: the data never appears without it
        write_build_record(spec, ep, time.perf_counter() - build[0], build[1], staged)
    if final.exists():
        if not force:  # another process finished the same build first: keep theirs
            return open_cached(spec, progress=progress) or ep
        os.replace(final, tmp / "replaced")
    os.replace(staged, final)
    return ep


def write_build_record(
    spec: DatasetSpec, ep: EpisodeSet, wall_s: float, load: float | None, d: Path | None = None
) -> None:
    """Record the end-to-end wall time of a build beside it (recipe, Minari copy and npz), and
    the machine it ran on: the one-minute load average at the start says whether it shared the
    CPUs."""
    d = dataset_dir(spec.id) if d is None else d
    if not d.is_dir():  # pragma: no cover - another process replaced it meanwhile
        return
    record = {
        "format": "pldt-bench-build", "format_version": 1, "dataset_id": spec.id,
        "checksum": ep.metadata.get("checksum") or ep.checksum(), "wall_s": round(wall_s, 1),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "cpu": provenance.cpu_model(), "cpu_count": provenance.cpu_count(),
        "loadavg_1min_at_start": load,
    }  # fmt: skip
    atomic_write_text(d / BUILD_FILE, json.dumps(record, indent=1) + "\n")


# ---------------------------------------------------------------------------- one build at a time
def lock_path(dataset_id: str) -> Path:
    return cache_root() / f".lock-{dataset_id}"


@contextlib.contextmanager
def build_lock(dataset_id: str) -> Iterator[None]:
    """One build of a dataset at a time (across processes): a second one waits, saying so in
    one line, then finds the data built. A lock of a killed process is free again at once
    (flock), and its staging folder is swept."""
    path = lock_path(dataset_id)
    try:
        with file_lock(path, f"dataset {dataset_id!r}"):
            sweep_stale(cache_root(), dataset_id)
            yield
            return
    except LockHeld as exc:
        print(f"pldt-bench: dataset {dataset_id!r} is being built by {exc.owner}; waiting for it",
              file=sys.stderr, flush=True)  # fmt: skip
    with file_lock(path, f"dataset {dataset_id!r}", wait=True):
        sweep_stale(cache_root(), dataset_id)
        yield


def sweep_stale(root: Path, dataset_id: str) -> None:
    """Remove the temporary build folders of `dataset_id` (with any ``replaced/`` copy inside)
    left by processes that died (their pid is in the name; a live process's stays)."""
    prefix = f".tmp-{dataset_id}-"
    for tmp in root.glob(f"{prefix}*"):
        pid, _, tag = tmp.name[len(prefix) :].partition("-")
        if not pid.isdigit() or not tag or "-" in tag:
            continue  # another dataset's (an id that extends this one)
        try:
            os.kill(int(pid), 0)  # raises when no such process
        except ProcessLookupError:
            shutil.rmtree(tmp, ignore_errors=True)
        except (OverflowError, PermissionError):
            continue


def sweep_if_free(dataset_id: str) -> None:
    """Sweep a dataset's orphans when no other process is building it (also when it is
    already built: an interrupted `build --force` leaves its old copy in a staging folder)."""
    if not any(cache_root().glob(f".tmp-{dataset_id}-*")):
        return
    try:
        with file_lock(lock_path(dataset_id), f"dataset {dataset_id!r}"):
            sweep_stale(cache_root(), dataset_id)
    except (LockHeld, OSError):
        pass  # being built, or a read-only cache: nothing to sweep now


__all__ = [
    "BUILD_FILE",
    "CACHE_FORMAT",
    "EPISODES_FILE",
    "MINARI_DIR",
    "build_lock",
    "build_record",
    "cache_root",
    "check_identity",
    "check_pinned",
    "compress",
    "dataset_dir",
    "entry_info",
    "is_built",
    "lock_path",
    "normalise",
    "open_cached",
    "stage",
    "sweep_if_free",
    "sweep_stale",
    "write_build_record",
]

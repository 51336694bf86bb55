"""Whether a stored run was trained on the data its task trains on now.

A run records the checksum of its training set (``dataset_checksum``). The data a task trains
on now is what its dataset card pins — or, where this cache holds data the user imported for
that card, or a build accepted against that very pin (``datasets build --accept-checksum``),
that data: a run on it is current here, or every run would be redone forever.

A run that moves the rewards of its dataset (a delayed task; a suite's ``reward_intervals``
above 1) trains on data with its own checksum, never the pin; its results state the data it
transformed (``source_checksum``), and that is what is compared. Lines written before runs
stated it are judged by whether their checksum is what the current data gives transformed
now, computed from the cache; with the data not built there is nothing to compare with, and
the run is kept as it is (never moved aside on a guess).

The runner (:func:`pldt_bench.runner.driver.plan`) and the reports use these functions alone,
so that what a table marks † is what ``pldt-bench run`` redoes.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping
from typing import Any

from pldt_bench.catalog import get_task
from pldt_bench.data.cache import is_built, load_dataset, resolve
from pldt_bench.data.store import entry_info
from pldt_bench.data.transforms import interval_rewards
from pldt_bench.errors import BenchError
from pldt_bench.results import RunRecords


def current_checksum(task_id: str) -> str:
    """The checksum of the data a run of the task trains on now, before any reward move: its
    card's pin, or the cache's imported / accepted data for that pin ('' where there is none
    to compare a run with: no pin, or an unknown task, reported where the run needs its data).
    A delayed task shares its dense parent's dataset, so its parent's data."""
    try:
        spec = resolve(task_id)[0]
    except BenchError:
        return ""
    if not spec.checksum:
        return ""
    held = _cache_header(spec.id)
    if held is not None and held[0] != spec.checksum:
        meta = held[1]
        origin = meta.get("origin", "card")
        imported = isinstance(origin, str) and origin.startswith("import:")
        accepted = (
            bool(meta.get("accepted_mismatch")) and meta.get("card_checksum") == spec.checksum
        )
        if imported or accepted:
            return held[0]
    return spec.checksum


def moves_rewards(task_id: str, reward_interval: int | None) -> bool:
    """Whether a run trains on its dataset with the rewards moved: a delayed task, or a reward
    interval above 1 (interval 1 releases every reward where it is: the same data)."""
    if reward_interval is not None and reward_interval != 1:
        return True
    try:
        return get_task(task_id).reward_transform is not None
    except BenchError:
        return False


def source_checksums(
    task_id: str, reward_interval: int | None, lines: Iterable[Mapping[str, Any]]
) -> set[str]:
    """Checksums of the data a run's results lines (header, evaluations) say its training set
    was made from, each line judged on its own (a run resumed after an upgrade mixes both
    kinds): its ``dataset_checksum``; for a run that moves the rewards, its stated
    ``source_checksum``, else — older lines — the current data's checksum where its training
    set is what that data gives transformed now, or where that cannot be computed here."""
    moved = moves_rewards(task_id, reward_interval)
    out: set[str] = set()
    legacy: list[str] = []  # moved-reward lines that state no source: compared once, below
    for x in lines:
        trained = x.get("dataset_checksum")
        if not trained:
            continue
        if not moved:
            out.add(str(trained))
        elif x.get("source_checksum"):
            out.add(str(x["source_checksum"]))
        else:
            legacy.append(str(trained))
    if legacy:
        now = transformed_checksum(task_id, reward_interval)
        current = current_checksum(task_id)
        out.update(current if now in (None, c) else c for c in legacy)
    return out


def stale_data(task_id: str, reward_interval: int | None, records: RunRecords) -> str:
    """The checksum of the data a run's records say it was made from, when the task trains on
    other data now (its card re-pinned: the data was rebuilt since); '' when they agree or the
    card pins nothing."""
    current = current_checksum(task_id)
    if not current:
        return ""
    lines = (records.header or {}, *records.evals)
    old = sorted(c for c in source_checksums(task_id, reward_interval, lines) if c != current)
    return old[0] if old else ""


def transformed_checksum(task_id: str, reward_interval: int | None) -> str | None:
    """The checksum of the task's current data with its reward transform (and the interval)
    applied, as a run trains on it now; None when the cache does not hold that data (not
    built, or other data) or cannot be read."""
    try:
        spec = resolve(task_id)[0]
        held = _cache_header(spec.id)
        if held is None or held[0] != current_checksum(task_id):
            return None
        return _transformed(task_id, reward_interval, held[0])
    except BenchError:
        return None


@functools.lru_cache(maxsize=64)
def _transformed(task_id: str, reward_interval: int | None, raw_checksum: str) -> str:
    """Keyed by the cached data's checksum: a rebuild or another cache is another entry."""
    episodes = load_dataset(task_id, build=False, progress=False)
    if reward_interval is not None:
        episodes = interval_rewards(episodes, reward_interval)
    return episodes.checksum()


def _cache_header(dataset_id: str) -> tuple[str, Mapping[str, Any]] | None:
    """(checksum, metadata) of the cache's copy, read from its header alone; None when absent
    or unreadable (a corrupt copy is reported where a run loads it)."""
    if not is_built(dataset_id):
        return None
    try:
        info = entry_info(dataset_id)
    except BenchError:
        return None
    if info is None or not isinstance(info.get("checksum"), str):
        return None
    return info["checksum"], info["metadata"]

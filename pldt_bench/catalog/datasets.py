"""Dataset cards: read and validate ``datasets/*.toml`` into frozen :class:`DatasetSpec` s.

A card says where a task's data comes from: generated here by a recipe (behaviour policies,
a replay buffer, a mixture of other cards, the Maze2D waypoint controller, DQN stage
snapshots), or read from files the user already has (a Minari dataset, a D4RL hdf5 file, a
DQN-replay folder). One TOML file per task family; each file may hold a ``[defaults]`` table
merged into every ``[[dataset]]`` entry (``params`` merged key by key) and one ``[[dataset]]``
entry per card.

Errors name the file, the dataset and the field, as the task catalogue's do
(``datasets/mujoco.toml: dataset 'hopper-medium-v0': field 'n_steps' must be a positive
integer, got -5``). Cards are checked against the task registry: the task must exist, mixture
components must be cards of the same environment, and their sizes must add up.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar

from pldt_bench.catalog.tasks import (
    MAX_COUNT,
    Fields,
    IdLookup,
    TaskRegistry,
    display_path,
    is_finite_number,
    read_toml,
    registry,
)
from pldt_bench.errors import CatalogError, UnknownIdError
from pldt_bench.paths import catalog_dir

SOURCES = ("generated", "minari", "d4rl_hdf5", "dqn_replay")
RECIPES = ("random", "policy", "replay", "mixture", "waypoint", "dqn_mixture")
# How many behaviour policies each recipe takes: (min, max); None = no upper bound.
_POLICY_COUNT: dict[str, tuple[int, int | None]] = {
    "random": (0, 0),
    "policy": (1, 1),
    "replay": (1, 1),  # the training run whose replay buffer is the dataset
    "mixture": (0, 0),
    "waypoint": (0, 0),
    "dqn_mixture": (2, None),  # DQN snapshots from several stages of one training run
}
# Versioned ids, Gymnasium style: a changed recipe gets a new version (STYLE.md rule 7).
_ID_RE = re.compile(r"^[a-z0-9][a-z0-9_-]*-v\d+$")
# Minari's id grammar: (namespace/)name-vN (minari.dataset.minari_dataset.DATASET_ID_RE).
_MINARI_ID_RE = re.compile(r"^(?:[-_\w][-_\w/]*[-_\w]+/)?[-_\w]+?-v\d+$")
_CHECKSUM_RE = re.compile(r"^sha256:[0-9a-f]{64}$")


@dataclass(frozen=True)
class DatasetSpec:
    """One dataset card: where a task's offline data comes from and what it must look like."""

    id: str
    """Versioned dataset id ('hopper-medium-v0'); a changed recipe gets a new version."""
    task: str
    """Task id whose evaluation environment collects / validates the data ('hopper-medium')."""
    source: str
    """'generated' | 'minari' | 'd4rl_hdf5' | 'dqn_replay' (one of SOURCES)."""
    recipe: str | None
    """Generated only: 'random' | 'policy' | 'replay' | 'mixture' | 'waypoint' | 'dqn_mixture'."""
    policies: tuple[str, ...]
    """Behaviour policy names in datasets/policies/ ('policy': one; 'dqn_mixture': several)."""
    components: tuple[str, ...]
    """'mixture' only: dataset ids concatenated in order (medium-expert = medium, expert)."""
    n_steps: int
    """Transitions to collect (generated, dqn_replay); 0 = all the source holds (minari, d4rl)."""
    seed: int
    """Collection seed (generated) or sampling seed (dqn_replay)."""
    params: Mapping[str, Any]
    """Recipe knobs (e.g. deterministic = false, epsilon = 0.01, n_envs = 8)."""
    minari_id: str | None
    """The real dataset users may already have ('mujoco/hopper/medium-v0', 'D4RL/pen/human-v2')."""
    d4rl_file: str | None
    """D4RL hdf5 file name users may already have ('hopper_medium-v2.hdf5')."""
    checksum: str | None
    """Expected EpisodeSet checksum once measured ('sha256:…'); None = not yet pinned."""
    description: str
    """One line for `pldt-bench datasets list`."""
    differences: str
    """How it differs from D4RL's dataset of the same name (env version, size, budget)."""
    slice_steps: int = 0
    """Size of the quick determinism check: the recipe run for this many steps (0 = none)."""
    slice_checksum: str | None = None
    """EpisodeSet checksum of that slice (card's seed and params, n_steps = slice_steps)."""
    card_file: str = ""
    """Catalogue file the card came from (for error messages: where to change it)."""

    @property
    def generated(self) -> bool:
        """True when the benchmark makes this dataset itself (no user files needed)."""
        return self.source == "generated"


_CARD_FIELDS = {
    "id", "task", "source", "recipe", "policies", "components", "n_steps", "seed", "params",
    "minari_id", "d4rl_file", "checksum", "slice_steps", "slice_checksum", "description",
    "differences",
}  # fmt: skip
# Recipes whose output depends only on the card (seed, params, shipped files): they can be
# regenerated in a small slice. A replay file is checked whole (reading it takes a second), and a
# mixture is as deterministic as its components.
SLICE_RECIPES = ("random", "policy", "waypoint", "dqn_mixture")
_FILE_FIELDS = {"family", "description", "defaults", "dataset"}


def _nonneg_int(f: Fields, name: str, default: int) -> int:
    value = f.table.get(name, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise f._bad(name, "a non-negative integer", value)
    if value > MAX_COUNT:
        raise f._bad(name, f"a non-negative integer of at most {MAX_COUNT}", value)
    return value


def _check_finite(value: Any, where: str, name: str) -> None:
    """Every number inside a card's ``params`` (nested tables and lists too) must be finite."""
    if isinstance(value, dict):
        for k, v in value.items():
            _check_finite(v, where, f"{name}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _check_finite(v, where, f"{name}[{i}]")
    elif isinstance(value, float) and not is_finite_number(value):
        raise CatalogError(f"{where}: field {name!r} must be a finite number, got {value!r}")
    elif isinstance(value, int) and not isinstance(value, bool) and abs(value) > MAX_COUNT:
        raise CatalogError(f"{where}: field {name!r} must be at most {MAX_COUNT}, got {value!r}")


def _merge(defaults: Mapping[str, Any], raw: Mapping[str, Any]) -> dict[str, Any]:
    """Card entry over file defaults; ``params`` tables are merged key by key."""
    merged = {**defaults, **raw}
    if isinstance(defaults.get("params"), dict) and isinstance(raw.get("params"), dict):
        merged["params"] = {**defaults["params"], **raw["params"]}
    return merged


def _card(raw: Mapping[str, Any], where_file: str) -> DatasetSpec:
    card_id = raw.get("id", "?")
    where = f"{where_file}: dataset {card_id!r}"
    f = Fields(raw, where, _CARD_FIELDS)
    card_id = f.text("id")
    if not _ID_RE.match(card_id):
        raise CatalogError(
            f"{where}: field 'id' must be lower-case and versioned like 'hopper-medium-v0'"
        )
    source = f.text("source")
    if source not in SOURCES:
        raise UnknownIdError(
            "dataset source", source, SOURCES, hint=f"(in {where}; known: {', '.join(SOURCES)})"
        )
    recipe = f.opt_text("recipe")
    if source == "generated":
        if recipe is None:
            raise CatalogError(
                f"{where}: a generated dataset needs field 'recipe' (one of {', '.join(RECIPES)})"
            )
        if recipe not in RECIPES:
            raise UnknownIdError(
                "recipe", recipe, RECIPES, hint=f"(in {where}; known: {', '.join(RECIPES)})"
            )
    elif recipe is not None:
        raise CatalogError(
            f"{where}: field 'recipe' is only for source = 'generated' (this one is {source!r})"
        )
    policies, components = f.strings("policies"), f.strings("components")
    lo, hi = _POLICY_COUNT.get(recipe or "", (0, 0))
    if not lo <= len(policies) <= (hi if hi is not None else len(policies)):
        want = f"exactly {lo}" if lo == hi else f"at least {lo}"
        raise CatalogError(
            f"{where}: recipe {recipe!r} takes {want} behaviour policies in field 'policies', "
            f"got {len(policies)}"
        )
    if (recipe == "mixture") != bool(components):
        raise CatalogError(
            f"{where}: field 'components' is required for recipe 'mixture' (at least two "
            "dataset ids) and not allowed otherwise"
        )
    if recipe == "mixture" and len(components) < 2:
        raise CatalogError(f"{where}: a mixture needs at least two components")
    if card_id in components:
        raise CatalogError(f"{where}: a mixture cannot contain itself")
    if source in ("generated", "dqn_replay"):
        n_steps = f.positive_int("n_steps")
        if "seed" not in raw:
            raise CatalogError(f"{where}: missing required field 'seed'")
        seed = _nonneg_int(f, "seed", 0)
    else:
        n_steps, seed = _nonneg_int(f, "n_steps", 0), _nonneg_int(f, "seed", 0)
    minari_id, d4rl_file = f.opt_text("minari_id"), f.opt_text("d4rl_file")
    if source == "minari" and minari_id is None:
        raise CatalogError(f"{where}: source 'minari' needs field 'minari_id'")
    if minari_id is not None and not _MINARI_ID_RE.match(minari_id):
        raise CatalogError(
            f"{where}: field 'minari_id' must look like 'namespace/name-v0', got {minari_id!r}"
        )
    if source == "d4rl_hdf5" and d4rl_file is None:
        raise CatalogError(f"{where}: source 'd4rl_hdf5' needs field 'd4rl_file'")
    checksum = f.opt_text("checksum") or None
    if checksum is not None and not _CHECKSUM_RE.match(checksum):
        raise CatalogError(
            f"{where}: field 'checksum' must be 'sha256:' and 64 hex digits (what "
            "`pldt-bench datasets show` prints), got {checksum!r}"
        )
    slice_steps = _nonneg_int(f, "slice_steps", 0)
    slice_checksum = f.opt_text("slice_checksum") or None
    if slice_checksum is not None and not _CHECKSUM_RE.match(slice_checksum):
        raise CatalogError(
            f"{where}: field 'slice_checksum' must be 'sha256:' and 64 hex digits (what "
            f"`pldt-bench datasets record --pin` writes), got {slice_checksum!r}"
        )
    if bool(slice_steps) != (slice_checksum is not None):
        raise CatalogError(
            f"{where}: fields 'slice_steps' and 'slice_checksum' go together (set both, or "
            "neither); `pldt-bench datasets record ID --pin` writes them"
        )
    if slice_steps and recipe not in SLICE_RECIPES:
        raise CatalogError(
            f"{where}: recipe {recipe!r} has no slice check (only {', '.join(SLICE_RECIPES)}); "
            "remove 'slice_steps' and 'slice_checksum'"
        )
    if slice_steps and slice_steps > n_steps:
        raise CatalogError(f"{where}: field 'slice_steps' must not exceed n_steps ({n_steps})")
    description, differences = f.text("description"), f.text("differences")
    if not description.strip() or not differences.strip():
        raise CatalogError(f"{where}: fields 'description' and 'differences' must not be empty")
    return DatasetSpec(
        id=card_id,
        task=f.text("task"),
        source=source,
        recipe=recipe,
        policies=policies,
        components=components,
        n_steps=n_steps,
        seed=seed,
        params=MappingProxyType(_finite_params(f.table_of("params"), where)),
        minari_id=minari_id,
        d4rl_file=d4rl_file,
        checksum=checksum,
        slice_steps=slice_steps,
        slice_checksum=slice_checksum,
        description=description,
        differences=differences,
        card_file=where_file,
    )


def _finite_params(params: Mapping[str, Any], where: str) -> dict[str, Any]:
    _check_finite(dict(params), where, "params")
    return dict(params)


def load_card_file(path: Path) -> list[DatasetSpec]:
    """Read one ``datasets/<family>.toml`` into its cards (not yet checked against tasks)."""
    where = display_path(path)
    doc = read_toml(path)
    top = Fields(doc, where, _FILE_FIELDS)
    defaults = top.table_of("defaults")
    unknown = sorted(set(defaults) - _CARD_FIELDS)
    if unknown:
        raise CatalogError(f"{where}: [defaults]: unknown field {unknown[0]!r}")
    raw_cards = doc.get("dataset", [])
    if not isinstance(raw_cards, list) or not raw_cards:
        raise CatalogError(f"{where}: needs at least one [[dataset]] entry")
    cards = []
    for raw in raw_cards:
        if not isinstance(raw, dict):
            raise CatalogError(f"{where}: each [[dataset]] must be a table")
        cards.append(_card(_merge(defaults, raw), where))
    return cards


@dataclass(frozen=True)
class DatasetRegistry(IdLookup[DatasetSpec]):
    """All dataset cards, by id, checked against the task registry."""

    kind: ClassVar[str] = "dataset"
    hint: ClassVar[str] = "`pldt-bench datasets list` lists them."
    cards: Mapping[str, DatasetSpec] = field(default_factory=lambda: MappingProxyType({}))

    def _entries(self) -> Mapping[str, DatasetSpec]:
        return self.cards


def _check_against_tasks(cards: Mapping[str, DatasetSpec], tasks: TaskRegistry) -> None:
    for card in cards.values():
        where = f"{card.card_file}: dataset {card.id!r}"
        if card.task not in tasks:
            raise UnknownIdError("task", card.task, tasks.tasks, hint=f"(field 'task' in {where})")
        task = tasks[card.task]
        if task.variant is not None:
            raise CatalogError(
                f"{where}: field 'task' must be a dense task, not the variant {task.id!r} "
                f"(variants reuse their parent's dataset; use {task.parent!r})"
            )
        total = 0
        for comp in card.components:
            if comp not in cards:
                raise UnknownIdError(
                    "dataset", comp, cards, hint=f"(field 'components' in {where})"
                )
            other = cards[comp]
            if other.recipe == "mixture":
                raise CatalogError(
                    f"{where}: component {comp!r} is itself a mixture; list its parts instead"
                )
            if tasks[other.task].env_id != task.env_id:
                raise CatalogError(
                    f"{where}: component {comp!r} comes from {tasks[other.task].env_id}, "
                    f"not {task.env_id}; a mixture mixes data of one environment"
                )
            total += other.n_steps
        if card.components and total != card.n_steps:
            raise CatalogError(
                f"{where}: field 'n_steps' is {card.n_steps} but its components hold {total}; "
                "set n_steps to their sum"
            )


def load_cards(directory: Path | None = None, tasks: TaskRegistry | None = None) -> DatasetRegistry:
    """Read every ``*.toml`` of the datasets catalogue; duplicate ids are an error."""
    directory = catalog_dir("datasets") if directory is None else Path(directory)
    files = sorted(directory.glob("*.toml"))
    if not files:
        raise CatalogError(f"no dataset cards (*.toml) found in {directory}")
    cards: dict[str, DatasetSpec] = {}
    for path in files:
        for card in load_card_file(path):
            if card.id in cards:
                raise CatalogError(
                    f"{card.card_file}: duplicate dataset id {card.id!r} (first defined in "
                    f"{cards[card.id].card_file}); rename one of them"
                )
            cards[card.id] = card
    _check_against_tasks(cards, registry() if tasks is None else tasks)
    return DatasetRegistry(MappingProxyType(cards))


@lru_cache(maxsize=1)
def dataset_registry() -> DatasetRegistry:
    """The package's dataset cards (read once)."""
    return load_cards()


def get_dataset(dataset_id: str) -> DatasetSpec:
    """Look a card up by id; unknown ids raise with the closest matches."""
    return dataset_registry()[dataset_id]

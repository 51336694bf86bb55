"""The task catalogue: read and validate the TOML files under ``envs/`` into frozen specs.

One TOML file per task family. A file declares the family's defaults, one ``[env.NAME]`` table
per environment (Gymnasium id, kwargs, wrappers, episode length, return-to-go convention,
reference scores with their source, variants) and one ``[[task]]`` entry per dataset of that
environment (task id, dataset id, the seed paper's reported scores). Variants such as
``delayed`` are expanded here into their own tasks (``hopper-medium`` → ``hopper-medium-delayed``)
so that every id a user can type is a concrete :class:`TaskSpec`.

Errors name the file, the task and the field (``envs/mujoco.toml: task 'hopper-medium':
field 'max_episode_steps' must be a positive integer, got -5``).
"""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar, Generic, TypeVar

from pldt_bench.errors import CatalogError, UnknownIdError
from pldt_bench.paths import catalog_dir

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

T = TypeVar("T")
FAMILIES = ("mujoco", "cheetah_dir", "maze2d", "adroit", "atari")
DISCRETE_FAMILIES = ("atari",)  # families whose action space is Discrete (the others: Box)
SCORE_KINDS = ("d4rl", "atari_gamer", "measured")
VARIANTS = ("delayed",)
# Wrapper names a catalogue may use; the classes live in pldt_bench.environments.wrappers.
WRAPPER_NAMES = ("delayed_reward", "interval_reward", "flatten_goal", "atari_dt")
REFERENCE_STATUSES = ("published", "placeholder", "measured")
# The one pattern every id a user types must match (tasks, datasets, agents, suites, policies):
# lower-case letters, digits, '-', '_' and '.', starting with a letter or digit, at most 100
# characters, never '..'. Ids become folder and file names (results, run dirs, the cache), so
# this is what keeps them inside their folder and under the file system's name limit.
ID_PATTERN = re.compile(r"[a-z0-9][a-z0-9_.-]{0,99}\Z")
ID_RULE = "lower-case letters, digits, '-', '_' or '.' (at most 100, starting with a letter or digit, no '..')"
# Counts (steps, budgets, sizes) beyond this are mistakes, not plans (2**31: ~2e9).
MAX_COUNT = 2**31 - 1


def valid_id(value: object) -> bool:
    """True when `value` is an id of the documented pattern (:data:`ID_PATTERN`)."""
    return isinstance(value, str) and bool(ID_PATTERN.match(value)) and ".." not in value


def check_id(value: object, kind: str, where: str) -> str:
    """`value` when it is a valid id, else a CatalogError naming the rule."""
    if not valid_id(value):
        shown = value if not isinstance(value, str) or len(value) <= 60 else value[:57] + "..."
        raise CatalogError(f"{where}: {kind} id {shown!r} is not a valid id; use {ID_RULE}")
    return str(value)


@dataclass(frozen=True)
class WrapperSpec:
    """One wrapper applied (in catalogue order) on top of the task's Gymnasium environment."""

    name: str
    kwargs: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class Reference:
    """The two returns a normalised score is measured against, and where they come from."""

    min: float | None
    """Return scored 0 (D4RL: a uniform-random policy; Atari: the random agent)."""
    max: float | None
    """Return scored 100 (D4RL: the expert policy; Atari: the human gamer)."""
    source: str
    """Citation of the numbers, or how they will be measured when still a placeholder."""
    status: str = "published"
    """'published' (from a paper/repo), 'measured' (by our code) or 'placeholder' (not yet)."""

    @property
    def ready(self) -> bool:
        """True when both numbers exist, so scores can be normalised."""
        return self.min is not None and self.max is not None


@dataclass(frozen=True)
class TaskSpec:
    """Everything the benchmark needs to know about one task (environment + dataset)."""

    id: str
    """Task id as users type it, D4RL style: 'hopper-medium', 'hopper-medium-delayed'."""
    family: str
    """One of FAMILIES."""
    env_name: str
    """Key of the ``[env.NAME]`` table the task came from ('hopper')."""
    env_id: str
    """Gymnasium id of the underlying environment ('Hopper-v5')."""
    env_kwargs: Mapping[str, Any]
    """Keyword arguments for ``gymnasium.make(env_id, ...)``."""
    wrappers: tuple[WrapperSpec, ...]
    """Wrappers applied in order to build the evaluation environment."""
    max_episode_steps: int
    """Time limit of one evaluation episode (agent steps)."""
    dataset_id: str
    """Dataset card id in ``datasets/`` that the task trains on."""
    quality: str
    """Dataset quality name ('medium', 'expert', 'dqn-replay', ...)."""
    rtg_targets: tuple[float, ...]
    """Return-to-go targets used to condition DT/PLDT/GDT at evaluation (first = main one)."""
    rtg_scale: float
    """Divisor applied to returns-to-go before they enter a sequence model."""
    reference: Reference
    """Normalisation reference returns and their source."""
    score_kind: str
    """How the score is normalised: 'd4rl', 'atari_gamer' or 'measured' (our own references)."""
    paper_scores: Mapping[str, float]
    """Scores the seed paper reports for this task, by agent name (normalised)."""
    paper_source: str
    """Where the paper scores come from ('' when there are none)."""
    description: str
    """One line for `pldt-bench tasks`."""
    variant: str | None = None
    """'delayed' for a delayed-reward variant, None for the dense task."""
    parent: str | None = None
    """Id of the dense task a variant derives from."""
    reward_transform: str | None = None
    """Transform the data layer applies to the dataset's rewards ('delayed') or None."""
    directions: tuple[float, ...] = ()
    """Cheetah-dir only: the directions whose data the task holds (multi-task: several)."""

    @property
    def gym_id(self) -> str:
        """The id registered with Gymnasium: ``pldt_bench/<task id>``."""
        return f"pldt_bench/{self.id}"

    @property
    def discrete_actions(self) -> bool:
        """True when the task's action space is Discrete (the Atari family; every other family
        is a Box): known without making the environment, for the cheap checks."""
        return self.family in DISCRETE_FAMILIES

    @property
    def delayed(self) -> bool:
        """True for a delayed-reward task: DT-style agents do not decrement the return-to-go."""
        return self.variant == "delayed"


def display_path(path: Path) -> str:
    """A catalogue path as error messages name it (relative to the catalogue root)."""
    try:
        return str(path.relative_to(catalog_dir("envs").parent))
    except ValueError:
        return str(path)


_REQUIRED: Any = object()


def is_finite_number(value: object) -> bool:
    """True for an int or float (not a bool) that is finite and fits a float64 (|x| < 1e300)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(float(value)) and abs(float(value)) < 1e300
    except OverflowError:  # an int too large for a float
        return False


class Fields:
    """Typed access to one TOML table, raising errors that name file, entry and field
    (shared by the task and dataset catalogues)."""

    def __init__(self, table: Mapping[str, Any], where: str, allowed: set[str]) -> None:
        self.table, self.where = table, where
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise CatalogError(
                f"{where}: unknown field {unknown[0]!r}; allowed fields are "
                f"{', '.join(sorted(allowed))}"
            )

    def _get(self, name: str, default: Any) -> Any:
        if name in self.table:
            return self.table[name]
        if default is _REQUIRED:
            raise CatalogError(f"{self.where}: missing required field {name!r}")
        return default

    def _bad(self, name: str, want: str, got: Any) -> CatalogError:
        return CatalogError(f"{self.where}: field {name!r} must be {want}, got {got!r}")

    def text(self, name: str, default: Any = _REQUIRED) -> Any:
        value = self._get(name, default)
        if not isinstance(value, str):
            raise self._bad(name, "a string", value)
        return value

    def opt_text(self, name: str) -> str | None:
        value = self._get(name, None)
        if value is not None and not isinstance(value, str):
            raise self._bad(name, "a string", value)
        return value

    def number(self, name: str, default: Any = _REQUIRED) -> Any:
        value = self._get(name, default)
        if value is None:
            return None
        if not is_finite_number(value):
            raise self._bad(name, "a finite number", value)
        return float(value)

    def positive_int(self, name: str) -> int:
        value = self._get(name, _REQUIRED)
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise self._bad(name, "a positive integer", value)
        if value > MAX_COUNT:
            raise self._bad(name, f"a positive integer of at most {MAX_COUNT}", value)
        return value

    def numbers(self, name: str, default: Any = _REQUIRED) -> tuple[float, ...]:
        value = self._get(name, default)
        if not isinstance(value, list) or not all(is_finite_number(v) for v in value):
            raise self._bad(name, "a list of finite numbers", value)
        return tuple(float(v) for v in value)

    def table_of(self, name: str) -> Mapping[str, Any]:
        value = self._get(name, {})
        if not isinstance(value, dict):
            raise self._bad(name, "a table", value)
        return value

    def strings(self, name: str) -> tuple[str, ...]:
        value = self._get(name, [])
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise self._bad(name, "a list of strings", value)
        return tuple(value)


_ENV_FIELDS = {
    "env_id", "env_kwargs", "wrappers", "max_episode_steps", "rtg_targets", "rtg_scale",
    "ref_min", "ref_max", "ref_source", "ref_status", "score", "variants", "directions",
    "description",
}  # fmt: skip
_TASK_FIELDS = {"id", "env", "dataset", "quality", "paper", "paper_source", "description"}
_FILE_FIELDS = {"family", "score", "env", "task", "description"}


def _wrappers(raw: Any, where: str) -> tuple[WrapperSpec, ...]:
    if not isinstance(raw, list):
        raise CatalogError(f"{where}: field 'wrappers' must be a list of tables, got {raw!r}")
    out = []
    for item in raw:
        if not isinstance(item, dict) or not isinstance(item.get("name"), str):
            raise CatalogError(f"{where}: each wrapper must be a table with a 'name', got {item!r}")
        name = item["name"]
        if name not in WRAPPER_NAMES:
            raise UnknownIdError(
                "wrapper",
                name,
                WRAPPER_NAMES,
                hint=f"(in {where}; known: {', '.join(WRAPPER_NAMES)})",
            )
        kwargs = {k: v for k, v in item.items() if k != "name"}
        out.append(WrapperSpec(name, MappingProxyType(kwargs)))
    return tuple(out)


def _choice(value: str, allowed: tuple[str, ...], what: str, where: str) -> str:
    if value not in allowed:
        raise UnknownIdError(
            what, value, allowed, hint=f"(in {where}; known: {', '.join(allowed)})"
        )
    return value


def read_toml(path: Path) -> dict[str, Any]:
    """Parse one catalogue file (tasks, dataset or agent cards, suites); a syntax error is one
    line naming the file and the position."""
    where = display_path(Path(path))
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise CatalogError(
            f"{where} cannot be read ({exc.strerror or exc}); check the path"
        ) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise CatalogError(
            f"{where}: line {line} is not valid UTF-8 text; save the file as UTF-8"
        ) from None
    try:  # a byte-order mark (some Windows editors write one) is not TOML: it is dropped
        return tomllib.loads(text.removeprefix("\ufeff"))
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else "syntax error"
        raise CatalogError(
            f"{where}: malformed TOML ({msg}); fix the syntax at that line"
        ) from None
    except RecursionError:  # deeply nested arrays/tables
        raise CatalogError(f"{where}: malformed TOML (nested too deeply); fix the file") from None


class IdLookup(Generic[T]):
    """Read-only id → spec mapping whose unknown ids fail with the closest matches."""

    kind: ClassVar[str]
    """What an id names ('task', 'dataset'), for the error message."""
    hint: ClassVar[str]
    """Where to list the known ids ('`pldt-bench tasks` lists them.')."""

    def _entries(self) -> Mapping[str, T]:
        raise NotImplementedError

    def __getitem__(self, key: str) -> T:
        try:
            return self._entries()[key]
        except KeyError:
            raise UnknownIdError(self.kind, key, self._entries(), hint=self.hint) from None

    def __iter__(self) -> Iterator[T]:
        return iter(self._entries().values())

    def __len__(self) -> int:
        return len(self._entries())

    def __contains__(self, key: object) -> bool:
        return key in self._entries()


def load_family_file(path: Path) -> list[TaskSpec]:
    """Read one ``envs/<family>.toml`` file into its tasks (variants expanded)."""
    where = display_path(path)
    doc = read_toml(path)
    top = Fields(doc, where, _FILE_FIELDS)
    family = _choice(top.text("family"), FAMILIES, "family", where)
    default_score = top.text("score", "d4rl")
    envs = top.table_of("env")
    tasks_raw = doc.get("task", [])
    if not isinstance(tasks_raw, list) or not tasks_raw:
        raise CatalogError(f"{where}: needs at least one [[task]] entry")

    tasks: list[TaskSpec] = []
    for raw in tasks_raw:
        if not isinstance(raw, dict):
            raise CatalogError(f"{where}: each [[task]] must be a table")
        task_id = raw.get("id", "?")
        t = Fields(raw, f"{where}: task {task_id!r}", _TASK_FIELDS)
        task_id = t.text("id")
        env_name = t.text("env")
        if env_name not in envs:
            raise UnknownIdError(
                "env table",
                env_name,
                envs,
                hint=f"(task {task_id!r} in {where}; add [env.{env_name}])",
            )
        e = Fields(envs[env_name], f"{where}: task {task_id!r} (env.{env_name})", _ENV_FIELDS)
        paper = t.table_of("paper")
        check_id(task_id, "task", where)
        for agent, score in paper.items():
            if not is_finite_number(score):
                raise CatalogError(
                    f"{where}: task {task_id!r}: paper score of {agent!r} must be a finite "
                    f"number, got {score!r}"
                )
        ref = Reference(
            min=e.number("ref_min", None),
            max=e.number("ref_max", None),
            source=e.text("ref_source"),
            status=_choice(
                e.text("ref_status", "published"), REFERENCE_STATUSES, "reference status", where
            ),
        )
        if ref.status != "placeholder" and not ref.ready:
            raise CatalogError(
                f"{where}: env.{env_name}: ref_min and ref_max are required unless "
                "ref_status = 'placeholder'"
            )
        if ref.ready and ref.max <= ref.min:  # type: ignore[operator]
            raise CatalogError(f"{where}: env.{env_name}: ref_max must be greater than ref_min")
        rtg_scale = e.number("rtg_scale")
        if rtg_scale <= 0:
            raise CatalogError(f"{where}: env.{env_name}: field 'rtg_scale' must be positive")
        spec = TaskSpec(
            id=task_id,
            family=family,
            env_name=env_name,
            env_id=e.text("env_id"),
            env_kwargs=MappingProxyType(dict(e.table_of("env_kwargs"))),
            wrappers=_wrappers(envs[env_name].get("wrappers", []), f"{where}: env.{env_name}"),
            max_episode_steps=e.positive_int("max_episode_steps"),
            dataset_id=t.text("dataset"),
            quality=t.text("quality"),
            rtg_targets=e.numbers("rtg_targets"),
            rtg_scale=rtg_scale,
            reference=ref,
            score_kind=_choice(e.text("score", default_score), SCORE_KINDS, "score kind", where),
            paper_scores=MappingProxyType({k: float(v) for k, v in paper.items()}),
            paper_source=t.text("paper_source", "") if paper else "",
            description=t.text("description", "") or e.text("description", ""),
            directions=e.numbers("directions", []),
        )
        if not spec.rtg_targets:
            raise CatalogError(f"{where}: env.{env_name}: field 'rtg_targets' must not be empty")
        tasks.append(spec)
        for variant in e.strings("variants"):
            tasks.append(_variant(spec, _choice(variant, VARIANTS, "variant", where)))
    return tasks


def _variant(spec: TaskSpec, variant: str) -> TaskSpec:
    """Derive a variant task. Delayed: reward only at the episode's end (DT, Chen et al. 2021)."""
    assert variant == "delayed"
    return replace(
        spec,
        id=f"{spec.id}-delayed",
        wrappers=(*spec.wrappers, WrapperSpec("delayed_reward")),
        variant="delayed",
        parent=spec.id,
        reward_transform="delayed",
        # The seed paper reports no delayed-reward scores; never carry the dense ones over.
        paper_scores=MappingProxyType({}),
        paper_source="",
        description=f"{spec.description} (delayed reward: all of it at the episode's end)",
    )


@dataclass(frozen=True)
class TaskRegistry(IdLookup[TaskSpec]):
    """All tasks of all catalogue files, by id."""

    kind: ClassVar[str] = "task"
    hint: ClassVar[str] = "`pldt-bench tasks` lists them."
    tasks: Mapping[str, TaskSpec]

    def _entries(self) -> Mapping[str, TaskSpec]:
        return self.tasks

    def family(self, family: str) -> list[TaskSpec]:
        """Tasks of one family, in catalogue order."""
        _choice(family, FAMILIES, "family", "the task registry")
        return [t for t in self.tasks.values() if t.family == family]


def load_tasks(directory: Path | None = None) -> TaskRegistry:
    """Read every ``*.toml`` of the envs catalogue; duplicate ids across files are an error."""
    directory = catalog_dir("envs") if directory is None else Path(directory)
    # Families in FAMILIES order (mujoco first), then any user-added files by name.
    rank = {f: i for i, f in enumerate(FAMILIES)}
    files = sorted(directory.glob("*.toml"), key=lambda p: (rank.get(p.stem, len(rank)), p.name))
    if not files:
        raise CatalogError(f"no task catalogue (*.toml) found in {directory}")
    tasks: dict[str, TaskSpec] = {}
    origin: dict[str, str] = {}
    for path in files:
        for spec in load_family_file(path):
            if spec.id in tasks:
                raise CatalogError(
                    f"{display_path(path)}: duplicate task id {spec.id!r} (first defined in "
                    f"{origin[spec.id]}); rename one of them"
                )
            tasks[spec.id] = spec
            origin[spec.id] = display_path(path)
    return TaskRegistry(MappingProxyType(tasks))


@lru_cache(maxsize=1)
def registry() -> TaskRegistry:
    """The package's task registry (read once)."""
    return load_tasks()


def get_task(task_id: str) -> TaskSpec:
    """Look a task up by id; unknown ids raise with the closest matches."""
    return registry()[task_id]

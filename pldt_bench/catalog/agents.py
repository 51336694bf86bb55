"""Agent cards: one TOML per agent (``agents/<name>.toml``) naming its implementation, its
hyperparameters per task family, where it comes from and what its authors report.

A card is data, read into a frozen :class:`AgentCard`; the implementation is any importable
``module:Class`` subclassing :class:`~pldt_bench.algos.base.Agent`, which
:mod:`pldt_bench.algos.registry` resolves (this module imports no agent code). A user's card may sit
anywhere and carry ``path = "dir"`` (relative to the card file), which is put on ``sys.path``
when the class is resolved, so the user's module needs no install and nothing in the package
is edited. Fields (``docs/agents.md`` walks through them)::

    name = "dt"
    class = "pldt_bench.algos.dt:DT"
    path = "."                          # optional, user cards: import root relative to the card
    citation = "Chen et al., Decision Transformer, NeurIPS 2021"
    description = "one line"
    families = ["mujoco", "atari"]      # task families the card has settings for
    paper_scores_key = "DT"             # column of the task registry's paper scores, if any
    variant_fields = ["use_prompt"]     # settings that make another method (an ablation)
    notes = ["how this differs from the authors' code", ...]

    [hyperparameters.default]           # Config field names
    context = 20
    [hyperparameters.atari]             # merged over default for atari tasks
    context = 30
    [hyperparameters.task.pong-mixed]   # merged last for one task (and its -delayed variant)
    context = 50

    [training.default]                  # the authors' budget; `pldt-bench train` defaults
    steps = 100000

    [[paper_scores]]                    # numbers the task registry does not hold
    source = "Chen et al. 2021, Table 5"
    scores = { "hopper-medium-delayed" = 60.7 }

The seed paper's per-task scores for every agent already live in the task registry
(``TaskSpec.paper_scores``, from ``envs/*.toml``); a card points into them with
``paper_scores_key`` instead of copying them, and lists only other sources under
``[[paper_scores]]``. Those numbers are the agent's as its authors ran it, at any size or
budget; a suite entry that sets one of ``variant_fields`` to another value than the card's
(PLDT without its prompt, with random prompts) is another method, and none of them is its own.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from pldt_bench.catalog.tasks import FAMILIES, TaskSpec, read_toml, registry
from pldt_bench.errors import BenchError, CatalogError, UnknownIdError
from pldt_bench.paths import catalog_dir

_FIELDS = {
    "name", "class", "path", "citation", "description", "families", "paper_scores_key",
    "paper_scores", "hyperparameters", "training", "notes", "variant_fields",
}  # fmt: skip
TRAINING_FIELDS = ("steps", "eval_every", "eval_episodes")
"""Keys a card's ``[training.*]`` tables may set (defaults of ``pldt-bench train``)."""
TRAINING_MINIMUM = {"steps": 1, "eval_every": 0, "eval_episodes": 1}
"""Their smallest values (``eval_every = 0``: evaluate once, at the end)."""


@dataclass(frozen=True)
class ReportedScores:
    """Scores an agent's authors (or a reproduction) report, with their source."""

    source: str
    """Citation: paper and table, or repository and commit."""
    scores: Mapping[str, float]
    """Task id → reported normalised score."""


@dataclass(frozen=True)
class AgentCard:
    """One agent card (see the module docstring for the TOML it is read from)."""

    name: str
    """Card name ('dt'); a shipped card's name is its file name."""
    class_path: str
    """Implementation as 'module:Class'."""
    citation: str
    """Where the method comes from."""
    description: str
    """One line for `pldt-bench agents`."""
    families: tuple[str, ...]
    """Task families the card has settings for (others are refused)."""
    hyperparameters: Mapping[str, Mapping[str, Any]]
    """'default' and per-family tables of Config values."""
    task_hyperparameters: Mapping[str, Mapping[str, Any]] = field(
        default_factory=lambda: MappingProxyType({})
    )
    """Per-task tables, merged after the family's (a -delayed task uses its parent's too)."""
    training: Mapping[str, Mapping[str, Any]] = field(default_factory=lambda: MappingProxyType({}))
    """'default' and per-family budgets (steps, eval_every, eval_episodes)."""
    paper_scores_key: str | None = None
    """Agent column of ``TaskSpec.paper_scores`` (the seed paper's tables), if it has one."""
    reported: tuple[ReportedScores, ...] = ()
    """Further reported scores, each with its source."""
    notes: tuple[str, ...] = ()
    """Deviations from the authors' code and other things a user should know."""
    variant_fields: tuple[str, ...] = ()
    """Config fields that change the method rather than its size or budget (PLDT's prompt and
    extractor settings): a suite entry that sets one to another value than the card's is a
    variant of the agent (an ablation), and the agent's reported scores are not its own."""
    import_dir: Path | None = None
    """Folder put on sys.path before importing the class (a user card's ``path``)."""
    file: Path | None = None
    """The TOML file the card was read from."""

    # ------------------------------------------------------------------ task settings
    def check_family(self, task: TaskSpec) -> None:
        """Refuse a task of a family the card has no settings for."""
        if task.family not in self.families:
            raise BenchError(
                f"agent card {self.name!r} does not support the {task.family} family (task "
                f"{task.id!r}; it lists {', '.join(self.families)}); add {task.family!r} to "
                f"`families` and a [hyperparameters.{task.family}] table in {self.where}"
            )

    def hyperparameter_layers(self, task: TaskSpec) -> list[tuple[str, Mapping[str, Any]]]:
        """The tables that apply to ``task``, in merge order, each with its TOML name."""
        self.check_family(task)
        out = []
        for key in ("default", task.family):
            if self.hyperparameters.get(key):
                out.append((f"[hyperparameters.{key}]", self.hyperparameters[key]))
        for tid in (task.parent, task.id):
            if tid and self.task_hyperparameters.get(tid):
                out.append((f"[hyperparameters.task.{tid}]", self.task_hyperparameters[tid]))
        return out

    def hyperparameters_for(self, task: TaskSpec) -> dict[str, Any]:
        """default, then the family's table, then the task's (parent's first), merged."""
        merged: dict[str, Any] = {}
        for _, table in self.hyperparameter_layers(task):
            merged.update(table)
        return merged

    def training_for(self, task: TaskSpec) -> dict[str, Any]:
        """The card's training budget for ``task`` (default merged with the family's)."""
        self.check_family(task)
        return {**self.training.get("default", {}), **self.training.get(task.family, {})}

    # ------------------------------------------------------------------ reported scores
    def variant_settings(self, task: TaskSpec, overrides: Mapping[str, Any]) -> list[str]:
        """The ``overrides`` (a suite entry's ``set``) that make it a variant of this agent on
        ``task``: fields of ``variant_fields`` set to another value than the card states (or to
        any value, where the card states none)."""
        stated: dict[str, Any] = {}
        for _, table in self.hyperparameter_layers(task):
            stated.update(table)
        return [
            k for k in self.variant_fields
            if k in overrides and (k not in stated or stated[k] != overrides[k])
        ]  # fmt: skip

    def paper_scores(
        self, task: TaskSpec, overrides: Mapping[str, Any] | None = None
    ) -> list[tuple[float, str]]:
        """Every reported score of this agent on ``task``: (score, source), the task
        registry's seed-paper column first; none for a variant of it (``overrides`` that set a
        field of ``variant_fields``: :meth:`variant_settings`)."""
        if overrides and self.variant_settings(task, overrides):
            return []
        out = []
        if self.paper_scores_key and self.paper_scores_key in task.paper_scores:
            out.append((float(task.paper_scores[self.paper_scores_key]), task.paper_source))
        for rep in self.reported:
            if task.id in rep.scores:
                out.append((float(rep.scores[task.id]), rep.source))
        return out

    @property
    def where(self) -> str:
        """The card as error messages name it."""
        return (
            f"agent card {self.name!r} ({self.file})" if self.file else f"agent card {self.name!r}"
        )


# ---------------------------------------------------------------------------- loading
_LABEL_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,99}$")


class _FolderLabel:
    """Labels that name results and run folders (card names, suite and agent ids): letters,
    digits, '_', '.', '+', '-' (at most 100, starting with a letter or digit), never '..' (it
    would leave the folder)."""

    def match(self, text: str) -> bool:
        return bool(_LABEL_RE.match(text)) and ".." not in text


FOLDER_LABEL = _FolderLabel()


def _bad(where: str, name: str, want: str, got: Any) -> CatalogError:
    return CatalogError(f"{where}: field {name!r} must be {want}, got {got!r}")


def _str(doc: Mapping[str, Any], name: str, where: str, required: bool = True) -> str:
    if name not in doc:
        if required:
            raise CatalogError(f"{where}: missing required field {name!r}")
        return ""
    if not isinstance(doc[name], str):
        raise _bad(where, name, "a string", doc[name])
    return doc[name]


def _strings(doc: Mapping[str, Any], name: str, where: str) -> tuple[str, ...]:
    value = doc.get(name, [])
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise _bad(where, name, "a list of strings", value)
    return tuple(value)


def _table(value: Any, where: str, name: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise _bad(where, name, "a table", value)
    return value


def _values_table(value: Any, where: str, name: str) -> Mapping[str, Any]:
    """A table of hyperparameter values: scalars or lists, no nested tables."""
    table = _table(value, where, name)
    for k, v in table.items():
        if isinstance(v, dict):
            raise CatalogError(
                f"{where}: [{name}] holds a nested table {k!r}; only values go there"
            )
    return MappingProxyType(dict(table))


def parse_card(doc: Mapping[str, Any], where: str, file: Path | None = None) -> AgentCard:
    """Validate a card's parsed TOML (``where`` names it in errors)."""
    unknown = sorted(set(doc) - _FIELDS)
    if unknown:
        raise CatalogError(
            f"{where}: unknown field {unknown[0]!r}; allowed fields are {', '.join(sorted(_FIELDS))}"
        )
    name = _str(doc, "name", where)
    if not FOLDER_LABEL.match(name):  # it names the run's folders
        raise CatalogError(
            f"{where}: name {name!r} cannot name a run folder; use letters, digits, '-', '_', "
            "'.', '+' (at most 100, starting with a letter or digit)"
        )
    class_path = _str(doc, "class", where)
    if class_path.count(":") != 1 or not all(class_path.split(":")):
        raise CatalogError(
            f"{where}: field 'class' must be 'module:Class' (e.g. 'pldt_bench.algos.dt:DT'), "
            f"got {class_path!r}"
        )
    families = _strings(doc, "families", where)
    if not families:
        raise CatalogError(
            f"{where}: field 'families' must list at least one of {', '.join(FAMILIES)}"
        )
    for fam in families:
        if fam not in FAMILIES:
            raise UnknownIdError(
                "family", fam, FAMILIES, hint=f"(in {where}; known: {', '.join(FAMILIES)})"
            )

    hp = _table(doc.get("hyperparameters", {}), where, "hyperparameters")
    tables: dict[str, Mapping[str, Any]] = {}
    task_tables: dict[str, Mapping[str, Any]] = {}
    for key, value in hp.items():
        if key == "task":
            known_tasks = registry().tasks
            for tid, t in _table(value, where, "hyperparameters.task").items():
                if tid not in known_tasks:
                    raise UnknownIdError(
                        "task", tid, known_tasks, hint=f"(in {where} [hyperparameters.task.{tid}])"
                    )
                task_tables[tid] = _values_table(t, where, f"hyperparameters.task.{tid}")
        elif key == "default" or key in FAMILIES:
            tables[key] = _values_table(value, where, f"hyperparameters.{key}")
        else:
            raise CatalogError(
                f"{where}: unknown table [hyperparameters.{key}]; use default, task.<id> or a "
                f"family ({', '.join(FAMILIES)})"
            )

    training: dict[str, Mapping[str, Any]] = {}
    for key, value in _table(doc.get("training", {}), where, "training").items():
        if key != "default" and key not in FAMILIES:
            raise CatalogError(f"{where}: unknown table [training.{key}]; use default or a family")
        t = _values_table(value, where, f"training.{key}")
        for k, v in t.items():
            if k not in TRAINING_FIELDS:
                raise CatalogError(
                    f"{where}: [training.{key}] field {k!r} unknown; allowed: {', '.join(TRAINING_FIELDS)}"
                )
            least = TRAINING_MINIMUM[k]
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                want = "a positive integer" if least else "a non-negative integer"
                raise _bad(where, f"training.{key}.{k}", want, v)
        training[key] = t

    reported = []
    raw_scores = doc.get("paper_scores", [])
    if not isinstance(raw_scores, list):
        raise _bad(where, "paper_scores", "an array of tables ([[paper_scores]])", raw_scores)
    for entry in raw_scores:
        e = _table(entry, where, "paper_scores")
        if set(e) != {"source", "scores"}:
            raise CatalogError(
                f"{where}: each [[paper_scores]] needs exactly 'source' and 'scores'"
            )
        src = _str(e, "source", where)
        scores = _table(e["scores"], where, "paper_scores.scores")
        for tid, v in scores.items():
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise _bad(where, f"paper_scores.scores.{tid}", "a number", v)
            if tid not in registry().tasks:
                raise UnknownIdError(
                    "task", tid, registry().tasks, hint=f"(in {where} [[paper_scores]])"
                )
        reported.append(
            ReportedScores(src, MappingProxyType({k: float(v) for k, v in scores.items()}))
        )

    import_dir = None
    if "path" in doc:
        rel = _str(doc, "path", where)
        base = file.parent if file is not None else Path.cwd()
        import_dir = (base / rel).resolve()
        if not import_dir.is_dir():
            raise CatalogError(
                f"{where}: field 'path' = {rel!r} is not a folder (relative to the card)"
            )
    scores_key = doc.get("paper_scores_key")
    if scores_key is not None and not isinstance(scores_key, str):
        raise _bad(where, "paper_scores_key", "a string", scores_key)
    variant_fields = _strings(doc, "variant_fields", where)
    return AgentCard(
        name=name,
        class_path=class_path,
        citation=_str(doc, "citation", where, required=False),
        description=_str(doc, "description", where, required=False),
        families=families,
        hyperparameters=MappingProxyType(tables),
        task_hyperparameters=MappingProxyType(task_tables),
        training=MappingProxyType(training),
        paper_scores_key=scores_key,
        reported=tuple(reported),
        notes=_strings(doc, "notes", where),
        variant_fields=variant_fields,
        import_dir=import_dir,
        file=file,
    )


def _where(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(catalog_dir("agents").parent.resolve()))
    except ValueError:
        return str(path)


def read_card(path: str | Path) -> AgentCard:
    """Read one card file (a shipped one or a user's)."""
    path = Path(path)
    where = _where(path)
    if not path.is_file():
        raise CatalogError(
            f"no agent card at {path}; check the path (`pldt-bench agents` lists the shipped ones)"
        )
    return parse_card(read_toml(path), where, path.resolve())


def list_cards() -> list[str]:
    """Names of the shipped cards (``agents/*.toml``)."""
    return sorted(p.stem for p in catalog_dir("agents").glob("*.toml"))


def load_card(name_or_path: str | Path) -> AgentCard:
    """A shipped card by name ('dt') or any card by path ('examples/my_agent/my_agent.toml')."""
    text = str(name_or_path)
    if text.endswith(".toml") or "/" in text or "\\" in text or Path(text).is_file():
        return read_card(text)
    path = catalog_dir("agents") / f"{text}.toml"
    if not path.is_file():
        raise UnknownIdError(
            "agent",
            text,
            list_cards(),
            hint="`pldt-bench agents` lists them; or give the path of a card .toml.",
        )
    card = read_card(path)
    if card.name != text:
        raise CatalogError(
            f"{_where(path)}: name = {card.name!r} must match the file name {text!r}"
        )
    return card

"""Suites: which agents × tasks × seeds × budget a benchmark runs (``suites/<name>.toml``).

A suite is data, read into a frozen :class:`Suite` and expanded into one :class:`RunSpec` per
(agent, task, reward interval, seed). Fields (``docs/runner.md`` walks through them)::

    name = "quick"                       # must match the file name
    description = "one line"
    tasks = ["hopper-medium"]            # task ids (`pldt-bench tasks`)
    seeds = [0, 1, 2]
    reward_intervals = [1, 10, 100]      # optional axis: interval-reward variants of each task
    reference_agent = "pldt"             # whose probability of improvement the report gives
    notes = ["why the budget is what it is", ...]

    [budget]                             # every agent (over its card's [training] budget)
    steps = 2500                         # updates
    eval_every = 500                     # evaluate every N updates (0: only at the end)
    eval_episodes = 10
    eval_max_episode_steps = 1000        # optional: shorter evaluation episodes
    checkpoint_every = 500               # and checkpoint_every_s, log_every, eval_n_envs

    [[agent]]
    id = "dt"                            # row / column name and results folder (default: card)
    card = "dt"                          # shipped card name, or a card .toml relative to the suite
    set = { n_embd = 64, n_layer = 2 }   # hyperparameter overrides (the agent's Config fields)
    budget = { steps = 2500 }            # this agent's budget over [budget]
    ms_per_step = 60.0                   # optional: measured cost, for --dry-run's estimate
    eval_s = 5.0                         # optional: measured seconds per evaluation

    [task.hopper-medium]                 # optional per-task settings
    dataset_file = "tiny.npz"            # an EpisodeSet .npz (relative to the suite) instead of
                                         # the task's cached dataset
    target_return = 3600.0               # conditioning return (default: the task's first)

Budgets merge in this order: the agent card's ``[training]`` table for the task's family (the
authors' protocol), the suite's ``[budget]``, the agent entry's ``budget``. A suite without a
``[budget]`` therefore runs every agent at its authors' budget (``paper-table2``).

``reward_interval = k`` turns a dense task into its interval-reward variant at run time: the
data's rewards are released every k steps (``pldt_bench.data.transforms.interval_rewards``) and
the evaluation env gets the matching ``IntervalReward(k)`` wrapper; the score stays the true
return, which the wrapper keeps in ``info["dense_reward"]``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from pldt_bench.catalog import (
    MAX_COUNT,
    TaskSpec,
    WrapperSpec,
    display_path,
    get_task,
    is_finite_number,
    read_toml,
    registry,
)
from pldt_bench.errors import BenchError, CatalogError, UnknownIdError
from pldt_bench.paths import catalog_dir
from pldt_bench.training.trainer import TrainConfig

SUITE_FIELDS = {
    "name", "description", "tasks", "seeds", "reward_intervals", "reference_agent", "notes",
    "budget", "agent", "task",
}  # fmt: skip
AGENT_FIELDS = {"id", "card", "set", "budget", "ms_per_step", "eval_s", "note"}
TASK_FIELDS = {"dataset_file", "target_return"}
BUDGET_INT_FIELDS = {
    # name: minimum
    "steps": 1, "eval_every": 0, "eval_episodes": 1, "eval_max_episode_steps": 1,
    "eval_n_envs": 1, "checkpoint_every": 0, "log_every": 1,
}  # fmt: skip
BUDGET_FIELDS = {*BUDGET_INT_FIELDS, "checkpoint_every_s"}
CONFIG_HASH_VERSION = 1
"""Bumped when what the config hash covers changes (old results then read as another config)."""
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,99}$")


class _IdPattern:
    """Labels that name results folders: letters, digits, '_', '.', '+', '-' (at most 100,
    starting with a letter or digit), never '..' (it would leave the folder)."""

    def match(self, text: str) -> bool:
        return bool(_ID_RE.match(text)) and ".." not in text


_ID = _IdPattern()
_MAX_REF = 1024  # a card reference longer than this is a mistake (and beyond a file name's limit)


@dataclass(frozen=True)
class AgentEntry:
    """One agent of a suite: a card with overrides, under a label."""

    id: str
    """Label in tables and the results folder name ('pldt-no-prompt')."""
    card: str
    """Shipped card name ('pldt') or the absolute path of a card .toml."""
    overrides: Mapping[str, Any]
    """Hyperparameter overrides (Config field → value)."""
    budget: Mapping[str, Any]
    """This agent's budget fields, over the suite's [budget]."""
    ms_per_step: float | None = None
    """Measured milliseconds per update (for --dry-run's estimate), if stated."""
    eval_s: float | None = None
    """Measured seconds per evaluation, if stated."""
    note: str = ""
    """Why this entry is configured as it is (shown by --dry-run and in reports)."""


@dataclass(frozen=True)
class TaskEntry:
    """One task of a suite with its run-time settings."""

    id: str
    """Task id of the registry."""
    dataset_file: str | None = None
    """Absolute path of an EpisodeSet .npz to train on instead of the task's dataset."""
    target_return: float | None = None
    """Conditioning return at evaluation (None: the task's first rtg target)."""


@dataclass(frozen=True)
class Suite:
    """A benchmark suite (see the module docstring for the TOML it is read from)."""

    name: str
    """Suite name (its file name)."""
    description: str
    """One line."""
    agents: tuple[AgentEntry, ...]
    """Agents in table order."""
    tasks: tuple[TaskEntry, ...]
    """Tasks in table order."""
    seeds: tuple[int, ...]
    """Training seeds."""
    budget: Mapping[str, Any]
    """Budget fields every agent gets (over its card's [training])."""
    reward_intervals: tuple[int | None, ...] = (None,)
    """Interval-reward variants of every task (None: the task as the registry defines it)."""
    reference_agent: str | None = None
    """Agent id whose probability of improvement over each other agent is reported."""
    notes: tuple[str, ...] = ()
    """Budget reasoning and caveats, printed with the report."""
    file: Path | None = None
    """The TOML file the suite was read from."""

    def agent(self, agent_id: str) -> AgentEntry:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise UnknownIdError(
            "agent", agent_id, [a.id for a in self.agents], hint=f"(suite {self.name!r})"
        )

    def with_agents(self, extra: Sequence[AgentEntry]) -> Suite:
        """The suite with more agents (``pldt-bench run SUITE --agent my_card.toml``)."""
        known = {a.id for a in self.agents}
        for a in extra:
            if a.id in known:
                raise BenchError(
                    f"agent id {a.id!r} is already in suite {self.name!r}; give your card another "
                    "`name` (the id is the card's name)"
                )
            known.add(a.id)
        return dataclasses.replace(self, agents=(*self.agents, *extra))

    def filtered(
        self, agents: Sequence[str] = (), tasks: Sequence[str] = (), seeds: Sequence[int] = ()
    ) -> Suite:
        """Only these agent ids / task ids / seeds (``--only-agent``, ``--only-task``,
        ``--only-seed``); unknown ones fail. A report of the whole suite still asks for all of
        its seeds, and says how many each cell has."""
        keep_a = self.agents
        if agents:
            for a in agents:
                self.agent(a)
            keep_a = tuple(a for a in self.agents if a.id in agents)
        keep_t = self.tasks
        if tasks:
            ids = [t.id for t in self.tasks]
            for t in tasks:
                if t not in ids:
                    raise UnknownIdError(
                        "task", t, ids, hint=f"(suite {self.name!r} has {', '.join(ids)})"
                    )
            keep_t = tuple(t for t in self.tasks if t.id in tasks)
        keep_s = self.seeds
        if seeds:
            bad = [x for x in seeds if x not in self.seeds]
            if bad:
                raise BenchError(
                    f"seed {bad[0]} is not in suite {self.name!r} (seeds {list(self.seeds)})"
                )
            keep_s = tuple(x for x in self.seeds if x in seeds)
        return dataclasses.replace(self, agents=keep_a, tasks=keep_t, seeds=keep_s)

    @property
    def where(self) -> str:
        return display_path(self.file) if self.file else f"suite {self.name!r}"


@dataclass(frozen=True)
class RunSpec:
    """One run of a suite: everything a worker needs, as plain picklable data."""

    suite: str
    """Suite name (the results folder)."""
    agent_id: str
    """Agent entry label."""
    card: str
    """Shipped card name or card file path."""
    agent_class: str
    """The card's implementation, 'module:Class' (recorded with the results)."""
    overrides: dict[str, Any] = field(hash=False)
    """Hyperparameter overrides on top of the card."""
    config: dict[str, Any] = field(hash=False)
    """The agent's resolved Config (card tables + overrides) as plain data."""
    task_id: str = ""
    """Registry task id."""
    reward_interval: int | None = None
    """Interval-reward variant (None: the task as registered)."""
    seed: int = 0
    """Training seed (also the agent's)."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Budget and bookkeeping for the trainer."""
    dataset_file: str | None = None
    """EpisodeSet .npz to train on instead of the task's dataset."""
    config_hash: str = ""
    """Hash of everything that decides the results (see :func:`config_hash`)."""

    @property
    def task_label(self) -> str:
        """Task column / folder: the task id, with '@interval<k>' for an interval variant."""
        return task_label(self.task_id, self.reward_interval)

    @property
    def key(self) -> str:
        """Run key, also its path under ``results/<suite>/``: 'dt/hopper-medium/seed0'."""
        return f"{self.agent_id}/{self.task_label}/seed{self.seed}"

    def task(self) -> TaskSpec:
        """The TaskSpec the run trains and evaluates on (the interval variant, if any)."""
        return with_reward_interval(get_task(self.task_id), self.reward_interval)


def task_label(task_id: str, reward_interval: int | None) -> str:
    return task_id if reward_interval is None else f"{task_id}@interval{reward_interval}"


def with_reward_interval(task: TaskSpec, interval: int | None) -> TaskSpec:
    """The task with its reward released every ``interval`` steps (None: unchanged).

    The id stays the registry's (the env's spaces, checkpoints and normalisation are the dense
    task's); the interval-reward wrapper goes last so that it sees the time limit. The seed
    paper's scores are dropped: they were measured with dense rewards."""
    if interval is None:
        return task
    if task.reward_transform is not None:
        raise BenchError(
            f"task {task.id!r} already transforms its rewards ({task.reward_transform}); use "
            f"reward_intervals with a dense task such as {task.parent!r}"
        )
    return dataclasses.replace(
        task,
        wrappers=(
            *task.wrappers,
            WrapperSpec("interval_reward", MappingProxyType({"interval": interval})),
        ),
        paper_scores=MappingProxyType({}),
        paper_source="",
        description=f"{task.description} (reward released every {interval} steps)",
    )


HASH_OMIT_AT_DEFAULT = "omit_at_default"
"""Agent Config field metadata ``{"hash": HASH_OMIT_AT_DEFAULT}``: the field is left out of the
config hash while it holds its default. Mark a field with it when you *add* it with a default
that keeps the old behaviour, so results stored before it existed stay valid (an unmarked new
field changes every hash and the runner retrains those runs). Never mark an existing field:
its value is already in stored hashes. Changing a marked field's default is a behaviour change
the hash cannot see: give the new behaviour a new value instead."""


def hashed_config(config: Any) -> dict[str, Any]:
    """An agent Config (dataclass) as the mapping its hash covers: every field, except fields
    marked ``HASH_OMIT_AT_DEFAULT`` that hold their default."""
    out = dataclasses.asdict(config)
    for f in dataclasses.fields(config):
        if f.metadata.get("hash") != HASH_OMIT_AT_DEFAULT:
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            raise TypeError(
                f"{type(config).__name__}.{f.name}: {HASH_OMIT_AT_DEFAULT} needs a default"
            )
        if (
            getattr(config, f.name) == default
        ):  # the value itself: asdict turns dataclasses into dicts
            del out[f.name]
    return out


def config_hash(
    agent_class: str, config: Mapping[str, Any], task_id: str, reward_interval: int | None,
    seed: int, train: TrainConfig, dataset: str,
) -> str:  # fmt: skip
    """sha256 of what decides a run's numbers: agent class and Config, task, reward interval,
    seed, dataset, and the budget fields that change training or evaluation (steps, evaluation
    steps, episodes, seeds, episode cap, target). Bookkeeping (checkpoint and log intervals,
    evaluation batch size, device) is left out, so changing it keeps the results valid."""
    payload = {
        "v": CONFIG_HASH_VERSION, "class": agent_class, "config": dict(config), "task": task_id,
        "reward_interval": reward_interval, "seed": seed, "dataset": dataset,
        "steps": train.steps, "eval_every": train.eval_every, "eval_episodes": train.eval_episodes,
        "eval_seed": train.first_eval_seed, "eval_max_episode_steps": train.eval_max_episode_steps,
        "target_return": train.target_return,
    }  # fmt: skip
    text = json.dumps(payload, sort_keys=True, default=str)
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------- loading
def _bad(where: str, name: str, want: str, got: Any) -> CatalogError:
    return CatalogError(f"{where}: field {name!r} must be {want}, got {got!r}")


def _check_budget(table: Any, where: str, name: str) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise _bad(where, name, "a table", table)
    for k, v in table.items():
        if k not in BUDGET_FIELDS:
            raise CatalogError(
                f"{where}: [{name}] field {k!r} unknown; allowed: {', '.join(sorted(BUDGET_FIELDS))}"
            )
        if k == "checkpoint_every_s":
            if not is_finite_number(v) or v < 0:
                raise _bad(where, f"{name}.{k}", "a number of seconds >= 0", v)
            continue
        low = BUDGET_INT_FIELDS[k]
        if isinstance(v, bool) or not isinstance(v, int) or v < low or v > MAX_COUNT:
            raise CatalogError(
                f"{where}: [{name}] {k} = {v!r} is impossible; it must be an integer >= {low} "
                f"and <= {MAX_COUNT}"
            )
    return dict(table)


def _suite_path(name_or_path: str | Path) -> Path:
    text = str(name_or_path)
    if text.endswith(".toml") or "/" in text or "\\" in text:
        path = Path(text)
        if not path.is_file():
            raise CatalogError(f"no suite file at {path}; check the path (`pldt-bench run --list`)")
        return path
    path = catalog_dir("suites") / f"{text}.toml"
    if not path.is_file():
        raise UnknownIdError(
            "suite",
            text,
            list_suites(),
            hint="`pldt-bench run --list` lists them; or give a suite .toml path.",
        )
    return path


def list_suites() -> list[str]:
    """Names of the shipped suites (``suites/*.toml``)."""
    return sorted(p.stem for p in catalog_dir("suites").glob("*.toml"))


def load_suite(name_or_path: str | Path) -> Suite:
    """A shipped suite by name ('quick') or any suite file by path."""
    path = _suite_path(name_or_path)
    return parse_suite(read_toml(path), display_path(path), path.resolve())


def _card_ref(ref: str, base: Path | None) -> str:
    """A card name stays a name; a card path becomes absolute (relative to the suite file)."""
    if ref.endswith(".toml") or "/" in ref or "\\" in ref:
        p = Path(ref).expanduser()
        if not p.is_absolute() and base is not None:
            p = base / p
        return str(p.resolve())
    return ref


def agent_entry(card_ref: str, where: str = "--agent") -> AgentEntry:
    """An agent entry for a card given on the command line (id = the card's name)."""
    from pldt_bench.algos.cards import load_card

    ref = _card_ref(card_ref, Path.cwd())
    card = load_card(ref)
    if not _ID.match(card.name):
        raise BenchError(
            f"{where}: card name {card.name!r} cannot name a results folder; use letters, digits, '-', '_', '.'"
        )
    return AgentEntry(
        id=card.name, card=ref, overrides=MappingProxyType({}), budget=MappingProxyType({})
    )


def parse_suite(doc: Mapping[str, Any], where: str, file: Path | None = None) -> Suite:
    """Validate a suite's parsed TOML (``where`` names it in errors); ids are checked against
    the task registry and the agent cards."""
    from pldt_bench.algos.cards import load_card

    unknown = sorted(set(doc) - SUITE_FIELDS)
    if unknown:
        raise CatalogError(
            f"{where}: unknown field {unknown[0]!r}; allowed fields are {', '.join(sorted(SUITE_FIELDS))}"
        )
    name = doc.get("name")
    if not isinstance(name, str) or not _ID.match(name):
        raise _bad(where, "name", "a name of letters, digits, '-', '_'", name)
    if file is not None and file.stem != name:
        raise CatalogError(f"{where}: name = {name!r} must match the file name {file.stem!r}")
    base = file.parent if file is not None else None

    tasks_raw = doc.get("tasks")
    if (
        not isinstance(tasks_raw, list)
        or not tasks_raw
        or not all(isinstance(t, str) for t in tasks_raw)
    ):
        raise _bad(where, "tasks", "a non-empty list of task ids", tasks_raw)
    if len(set(tasks_raw)) != len(tasks_raw):
        raise CatalogError(f"{where}: field 'tasks' lists a task twice; list each once")
    reg = registry()
    for t in tasks_raw:
        if t not in reg:
            raise UnknownIdError(
                "task", t, reg.tasks, hint=f"(in {where}; `pldt-bench tasks` lists them)"
            )
    per_task = doc.get("task", {})
    if not isinstance(per_task, dict):
        raise _bad(where, "task", "tables [task.<id>]", per_task)
    for tid in per_task:
        if tid not in tasks_raw:
            raise CatalogError(
                f"{where}: [task.{tid}] names a task not in `tasks`; add it there or remove the table"
            )
    tasks = []
    for tid in tasks_raw:
        t = per_task.get(tid, {})
        if not isinstance(t, dict):
            raise _bad(where, f"task.{tid}", "a table", t)
        bad = sorted(set(t) - TASK_FIELDS)
        if bad:
            raise CatalogError(
                f"{where}: [task.{tid}] field {bad[0]!r} unknown; allowed: {', '.join(sorted(TASK_FIELDS))}"
            )
        dataset_file = t.get("dataset_file")
        if dataset_file is not None:
            if not isinstance(dataset_file, str):
                raise _bad(where, f"task.{tid}.dataset_file", "a path", dataset_file)
            p = Path(dataset_file).expanduser()
            p = p if p.is_absolute() or base is None else base / p
            if not p.is_file():
                raise CatalogError(
                    f"{where}: [task.{tid}] dataset_file {dataset_file!r} does not exist (paths are relative to the suite file)"
                )
            dataset_file = str(p.resolve())
        target = t.get("target_return")
        if target is not None and not is_finite_number(target):
            raise _bad(where, f"task.{tid}.target_return", "a finite number", target)
        tasks.append(TaskEntry(tid, dataset_file, None if target is None else float(target)))

    seeds = doc.get("seeds", [0])
    if (
        not isinstance(seeds, list) or not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 1000 for s in seeds)
    ):  # fmt: skip
        raise _bad(where, "seeds", "a non-empty list of integers in [0, 1000)", seeds)
    if len(set(seeds)) != len(seeds):
        raise CatalogError(f"{where}: field 'seeds' lists a seed twice")

    intervals_raw = doc.get("reward_intervals")
    intervals: tuple[int | None, ...] = (None,)
    if intervals_raw is not None:
        if (
            not isinstance(intervals_raw, list) or not intervals_raw
            or not all(isinstance(k, int) and not isinstance(k, bool) and k >= 1 for k in intervals_raw)
        ):  # fmt: skip
            raise _bad(
                where,
                "reward_intervals",
                "a non-empty list of integers >= 1 (steps)",
                intervals_raw,
            )
        intervals = tuple(intervals_raw)
        for tid in tasks_raw:
            if reg[tid].reward_transform is not None:
                raise CatalogError(
                    f"{where}: task {tid!r} already transforms its rewards; reward_intervals needs dense tasks (use {reg[tid].parent!r})"
                )

    budget = _check_budget(doc.get("budget", {}), where, "budget")

    agents_raw = doc.get("agent")
    if not isinstance(agents_raw, list) or not agents_raw:
        raise CatalogError(f'{where}: needs at least one [[agent]] entry (card = "dt")')
    agents: list[AgentEntry] = []
    for i, a in enumerate(agents_raw):
        if not isinstance(a, dict):
            raise CatalogError(f"{where}: each [[agent]] must be a table")
        aw = f"{where}: [[agent]] #{i + 1}"
        bad = sorted(set(a) - AGENT_FIELDS)
        if bad:
            raise CatalogError(
                f"{aw}: unknown field {bad[0]!r}; allowed: {', '.join(sorted(AGENT_FIELDS))}"
            )
        card_ref = a.get("card")
        if not isinstance(card_ref, str) or not card_ref or len(card_ref) > _MAX_REF:
            shown = card_ref if not isinstance(card_ref, str) else card_ref[:60]
            raise _bad(
                aw, "card", f"a card name or .toml path (at most {_MAX_REF} characters)", shown
            )
        ref = _card_ref(card_ref, base)
        card = load_card(ref)
        aid = a.get("id", card.name)
        if not isinstance(aid, str) or not _ID.match(aid):
            raise _bad(aw, "id", "a label of letters, digits, '-', '_', '.', '+'", aid)
        if any(x.id == aid for x in agents):
            raise CatalogError(f"{aw}: id {aid!r} is used twice; give each [[agent]] its own id")
        overrides = a.get("set", {})
        if not isinstance(overrides, dict):
            raise _bad(aw, "set", "a table of hyperparameters", overrides)
        for tid in tasks_raw:  # unknown hyperparameters, wrong types, unsupported families
            card.config_for(reg[tid], overrides)
        for k in ("ms_per_step", "eval_s"):
            v = a.get(k)
            if v is not None and (not is_finite_number(v) or v < 0):
                raise _bad(aw, k, "a finite number >= 0", v)
        note = a.get("note", "")
        if not isinstance(note, str):
            raise _bad(aw, "note", "a string", note)
        agents.append(
            AgentEntry(
                id=aid, card=ref, overrides=MappingProxyType(dict(overrides)),
                budget=MappingProxyType(_check_budget(a.get("budget", {}), aw, "budget")),
                ms_per_step=None if a.get("ms_per_step") is None else float(a["ms_per_step"]),
                eval_s=None if a.get("eval_s") is None else float(a["eval_s"]), note=note,
            )
        )  # fmt: skip

    ref_agent = doc.get("reference_agent")
    if ref_agent is not None and ref_agent not in [a.id for a in agents]:
        raise UnknownIdError(
            "agent", str(ref_agent), [a.id for a in agents], hint=f"(reference_agent in {where})"
        )
    if ref_agent is None and any(a.id == "pldt" for a in agents):
        ref_agent = "pldt"
    notes = doc.get("notes", [])
    if not isinstance(notes, list) or not all(isinstance(n, str) for n in notes):
        raise _bad(where, "notes", "a list of strings", notes)
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise _bad(where, "description", "a string", description)
    suite = Suite(
        name=name, description=description, agents=tuple(agents), tasks=tuple(tasks),
        seeds=tuple(seeds), budget=MappingProxyType(budget), reward_intervals=intervals,
        reference_agent=ref_agent, notes=tuple(notes), file=file,
    )  # fmt: skip
    expand(suite)  # every budget resolvable and possible
    return suite


# ---------------------------------------------------------------------------- the grid
def _train_config(
    suite: Suite, agent: AgentEntry, card: Any, task: TaskSpec, entry: TaskEntry, seed: int
) -> TrainConfig:
    return TrainConfig.from_budget(
        card.training_for(task), {**suite.budget, **agent.budget}, seed=seed,
        target_return=entry.target_return,
        where=f"{suite.where}: agent {agent.id!r} on {task.id!r}",
        fix_steps="set [budget] steps or the agent's budget = { steps = N }",
    )  # fmt: skip


def expand(suite: Suite) -> list[RunSpec]:
    """Every run of the suite, in table order: agent, task, reward interval, seed."""
    from pldt_bench.algos.cards import load_card

    runs = []
    for agent in suite.agents:
        card = load_card(agent.card)
        cls_path = card.class_path
        for entry in suite.tasks:
            base_task = get_task(entry.id)
            cfg_obj = card.config_for(base_task, agent.overrides)
            config = dataclasses.asdict(cfg_obj)
            for interval in suite.reward_intervals:
                task = with_reward_interval(base_task, interval)
                dataset = entry.dataset_file or task.dataset_id
                for seed in suite.seeds:
                    train = _train_config(suite, agent, card, task, entry, seed)
                    runs.append(
                        RunSpec(
                            suite=suite.name, agent_id=agent.id, card=agent.card,
                            agent_class=cls_path, overrides=dict(agent.overrides), config=config,
                            task_id=entry.id, reward_interval=interval, seed=seed, train=train,
                            dataset_file=entry.dataset_file,
                            config_hash=config_hash(
                                cls_path, hashed_config(cfg_obj), entry.id, interval, seed, train,
                                Path(dataset).name if entry.dataset_file else dataset,
                            ),
                        )
                    )  # fmt: skip
    return runs


def estimate_seconds(suite: Suite, runs: Sequence[RunSpec]) -> float | None:
    """CPU seconds the runs need by the agents' stated ms_per_step and eval_s (None when an
    agent states no cost)."""
    total = 0.0
    by_id = {a.id: a for a in suite.agents}
    for r in runs:
        a = by_id.get(r.agent_id)
        if a is None or a.ms_per_step is None:
            return None
        n_evals = (r.train.steps // r.train.eval_every if r.train.eval_every else 0) + (
            0 if r.train.eval_every and r.train.steps % r.train.eval_every == 0 else 1
        )
        total += r.train.steps * a.ms_per_step / 1000 + n_evals * (a.eval_s or 0.0)
    return total

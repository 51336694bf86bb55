"""Suites: which agents × tasks × seeds × budget a benchmark runs (``suites/<name>.toml``).

A suite is data, read into a frozen :class:`Suite`; :mod:`pldt_bench.runner.runs` expands it
into one ``RunSpec`` per (agent, task, reward interval, seed) and checks each run's
hyperparameters against its agent's Config. Fields (``docs/runner.md`` walks through them)::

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

    [[agent]]                            # a shared arm: this agent as suite cpu-leaderboard
    id = "pldt"                          # defines it (card, set, budget, costs), and its runs
    runs_from = "cpu-leaderboard"        # on that suite's tasks are that suite's stored runs

    [task.hopper-medium]                 # optional per-task settings
    dataset_file = "tiny.npz"            # an EpisodeSet .npz (relative to the suite) instead of
                                         # the task's cached dataset
    target_return = 3600.0               # conditioning return (default: the task's first)
    seeds = [0, 1, 2, 3, 4]              # this task's seeds instead of the suite's

    [[claim]]                            # optional: a claim of the seed paper this suite tests
    claim = "PLDT beats DT"              # one sentence; leaderboard.md gives its verdict
    source = "seed paper Table 2"
    better = "pldt"                      # agent ids of this suite
    worse = "dt"
    tasks = ["hopper-medium"]            # optional: the tasks it is judged on (default: all)

Budgets merge in this order: the agent card's ``[training]`` table for the task's family (the
authors' protocol), the suite's ``[budget]``, the agent entry's ``budget``. A suite without a
``[budget]`` therefore runs every agent at its authors' budget (``paper-table2``).

``reward_interval = k`` turns a dense task into its interval-reward variant at run time: the
data's rewards are released every k steps (``pldt_bench.data.transforms.interval_rewards``) and
the evaluation env gets the matching ``IntervalReward(k)`` wrapper; the score stays the true
return, which the wrapper keeps in ``info["dense_reward"]``. ``k = 1`` is the dense task itself
(``reward_intervals`` holds None for it): its runs are the dense task's, shared with the
defining suite where the agent is a shared arm.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from pldt_bench.catalog.agents import FOLDER_LABEL, load_card
from pldt_bench.catalog.suite_fields import (
    TaskEntry,
    check_budget,
    read_intervals,
    read_seeds,
    read_tasks,
)
from pldt_bench.catalog.suite_fields import bad_field as _bad
from pldt_bench.catalog.tasks import (
    TaskSpec,
    display_path,
    is_finite_number,
    read_toml,
    registry,
)
from pldt_bench.errors import BenchError, CatalogError, UnknownIdError
from pldt_bench.paths import catalog_dir

SUITE_FIELDS = {
    "name", "description", "tasks", "seeds", "reward_intervals", "reference_agent", "notes",
    "budget", "agent", "task", "claim",
}  # fmt: skip
CLAIM_FIELDS = {"claim", "source", "better", "worse", "tasks"}
AGENT_FIELDS = {
    "id", "card", "set", "budget", "ms_per_step", "eval_s", "note", "runs_from", "tasks",
}  # fmt: skip
SHARED_AGENT_FIELDS = {"id", "runs_from", "note", "tasks"}
_READING: set[Path] = set()  # suite files being read (a runs_from circle is refused)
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
    runs_from: Suite | None = field(default=None, compare=False, repr=False)
    """A shared arm (``runs_from = "SUITE"``): the suite that defines this agent. Its runs on
    that suite's tasks and seeds are that suite's stored runs (``runner.runs.expand`` stores
    them there and checks that the two suites configure them alike); the others are this
    suite's own."""
    tasks: tuple[str, ...] = ()
    """The suite's tasks this agent runs on (``tasks = [...]`` in its entry: an arm too costly
    for every task); empty: all of them."""

    def runs_on(self, task_id: str) -> bool:
        """Whether the suite runs this agent on ``task_id`` (a task id, not an interval label)."""
        return not self.tasks or task_id in self.tasks


@dataclass(frozen=True)
class Claim:
    """A claim of the seed paper that a suite tests: ``better`` scores above ``worse``."""

    claim: str
    """The claim as a sentence ('expert prompts beat random prompts')."""
    source: str
    """Where the paper makes it ('seed paper Fig. 8')."""
    better: str
    """Agent id the claim says scores higher."""
    worse: str
    """Agent id it says scores lower."""
    tasks: tuple[str, ...] = ()
    """Task labels it is judged on (empty: every normalised task of the suite)."""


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
    claims: tuple[Claim, ...] = ()
    """The seed paper's claims this suite tests (``[[claim]]``), each judged in leaderboard.md."""
    file: Path | None = None
    """The TOML file the suite was read from."""

    def seeds_for(self, task: str) -> tuple[int, ...]:
        """The seeds the suite runs on ``task`` (a task id or an interval label
        ``task@k``): its ``[task.<id>]`` table's ``seeds``, else the suite's."""
        tid = task.split("@")[0]
        for t in self.tasks:
            if t.id == tid and t.seeds is not None:
                return t.seeds
        return self.seeds

    def shared_seeds(self, tasks: Sequence[str]) -> tuple[int, ...]:
        """The seeds every one of ``tasks`` runs (what a comparison over them is judged on)."""
        common = set.intersection(*(set(self.seeds_for(t)) for t in tasks)) if tasks else set()
        return tuple(x for x in self.all_seeds if x in common)

    @property
    def all_seeds(self) -> tuple[int, ...]:
        """Every seed some task runs, in order."""
        extra = sorted({s for t in self.tasks for s in (t.seeds or ())} - set(self.seeds))
        return (*self.seeds, *extra)

    def seeds_text(self) -> str:
        """The seeds as reports name them: '0, 1, 2', and each task with its own in brackets."""
        own = [f"{t.id}: {', '.join(map(str, t.seeds))}" for t in self.tasks
               if t.seeds is not None and t.seeds != self.seeds]  # fmt: skip
        text = ", ".join(map(str, self.seeds))
        return f"{text} ({'; '.join(own)})" if own else text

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
            for entry in keep_a:
                if agents and not any(entry.runs_on(t.id) for t in keep_t):
                    raise BenchError(
                        f"agent {entry.id!r} of suite {self.name!r} runs on "
                        f"{', '.join(entry.tasks)} only (its entry's tasks); --only-task leaves "
                        "it nothing to run: name one of those"
                    )
        keep_s = self.seeds
        if seeds:
            bad = [x for x in seeds if x not in self.all_seeds]
            if bad:
                raise BenchError(
                    f"seed {bad[0]} is not in suite {self.name!r} (seeds {list(self.all_seeds)})"
                )
            keep_s = tuple(x for x in self.seeds if x in seeds)
            keep_t = tuple(
                t if t.seeds is None else dataclasses.replace(t, seeds=tuple(x for x in t.seeds if x in seeds))
                for t in keep_t
            )  # fmt: skip
        out = dataclasses.replace(self, agents=keep_a, tasks=keep_t, seeds=keep_s)
        if seeds and not any(out.seeds_for(t.id) for t in keep_t):
            raise BenchError(
                f"--only-seed {', '.join(map(str, seeds))} leaves suite {self.name!r} nothing to "
                f"run on {', '.join(t.id for t in keep_t)} (their seeds: "
                f"{'; '.join(f'{t.id} {list(self.seeds_for(t.id))}' for t in keep_t)})"
            )
        return out

    @property
    def where(self) -> str:
        return display_path(self.file) if self.file else f"suite {self.name!r}"


# ---------------------------------------------------------------------------- loading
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


def read_suite(name_or_path: str | Path) -> Suite:
    """A shipped suite by name ('quick') or any suite file by path, as the file says it (the
    runner's ``load_suite`` also checks that every run can be built)."""
    path = _suite_path(name_or_path)
    own = path.resolve()
    _READING.add(own)
    try:
        return suite_from_doc(read_toml(path), display_path(path), own)
    finally:
        _READING.discard(own)


def _card_ref(ref: str, base: Path | None) -> str:
    """A card name stays a name; a card path becomes absolute (relative to the suite file)."""
    if ref.endswith(".toml") or "/" in ref or "\\" in ref:
        p = Path(ref).expanduser()
        if not p.is_absolute() and base is not None:
            p = base / p
        return str(p.resolve())
    return ref


def agent_entry(card_ref: str) -> AgentEntry:
    """An agent entry for a card given on the command line (id = the card's name)."""
    ref = _card_ref(card_ref, Path.cwd())
    card = load_card(ref)  # its name names results folders: parse_card checked it
    return AgentEntry(
        id=card.name, card=ref, overrides=MappingProxyType({}), budget=MappingProxyType({})
    )


def suite_from_doc(doc: Mapping[str, Any], where: str, file: Path | None = None) -> Suite:
    """Validate a suite's parsed TOML (``where`` names it in errors); ids are checked against
    the task registry and the agent cards. Sections are read in the file's order of meaning:
    name, tasks (with their ``[task.<id>]`` tables), seeds, reward intervals, budget, agents."""
    unknown = sorted(set(doc) - SUITE_FIELDS)
    if unknown:
        raise CatalogError(
            f"{where}: unknown field {unknown[0]!r}; allowed fields are {', '.join(sorted(SUITE_FIELDS))}"
        )
    name = doc.get("name")
    if not isinstance(name, str) or not FOLDER_LABEL.match(name):
        raise _bad(where, "name", "a name of letters, digits, '-', '_'", name)
    if file is not None and file.stem != name:
        raise CatalogError(f"{where}: name = {name!r} must match the file name {file.stem!r}")
    base = file.parent if file is not None else None
    reg = registry()
    tasks = read_tasks(doc, where, base, reg)
    task_ids = [t.id for t in tasks]
    seeds = read_seeds(doc, where)
    intervals = read_intervals(doc, where, task_ids, reg)
    budget = check_budget(doc.get("budget", {}), where, "budget")
    agents = _read_agents(doc, where, base, [reg[tid] for tid in task_ids])

    ref_agent = doc.get("reference_agent")
    if ref_agent is not None and ref_agent not in [a.id for a in agents]:
        raise UnknownIdError(
            "agent", str(ref_agent), [a.id for a in agents], hint=f"(reference_agent in {where})"
        )
    everywhere = [a.id for a in agents if not a.tasks]
    if ref_agent is not None and ref_agent not in everywhere:
        raise CatalogError(
            f"{where}: reference_agent = {ref_agent!r} runs on some of the tasks only (its "
            "entry's tasks), and the aggregates compare agents over all of them; name an agent "
            "that runs on every task"
        )
    if ref_agent is None and "pldt" in everywhere:
        ref_agent = "pldt"
    notes = doc.get("notes", [])
    if not isinstance(notes, list) or not all(isinstance(n, str) for n in notes):
        raise _bad(where, "notes", "a list of strings", notes)
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise _bad(where, "description", "a string", description)
    claims = _read_claims(doc, where, agents, task_ids, intervals)
    suite = Suite(
        name=name, description=description, agents=tuple(agents), tasks=tuple(tasks),
        seeds=tuple(seeds), budget=MappingProxyType(budget), reward_intervals=intervals,
        reference_agent=ref_agent, notes=tuple(notes), claims=claims, file=file,
    )  # fmt: skip
    for i, c in enumerate(claims):  # judged on the seeds its tasks share: 3 at least
        shared = suite.shared_seeds(c.tasks or task_ids)
        if len(shared) < MIN_CLAIM_SEEDS:
            raise CatalogError(
                f"{where}: [[claim]] #{i + 1} is judged on the seeds its tasks share, "
                f"{list(shared)}; give its tasks {MIN_CLAIM_SEEDS} or more seeds in common"
            )
    return suite


def _shared_entry(
    a: Mapping[str, Any], aw: str, base: Path | None, task_specs: Sequence[TaskSpec]
) -> AgentEntry:
    """``runs_from = "SUITE"``: the agent entry ``id`` of that suite, its budget folded in (the
    suite's ``[budget]`` under the entry's own), so that this suite trains it alike."""
    bad = sorted(set(a) - SHARED_AGENT_FIELDS)
    if bad:
        raise CatalogError(
            f"{aw}: {bad[0]!r} cannot go with runs_from (the agent is configured where its runs "
            f"are); keep only {', '.join(sorted(SHARED_AGENT_FIELDS))}"
        )
    ref = a["runs_from"]
    if not isinstance(ref, str) or not ref or len(ref) > _MAX_REF:
        raise _bad(aw, "runs_from", "a suite name or .toml path", ref)
    aid = a.get("id")
    if not isinstance(aid, str) or not FOLDER_LABEL.match(aid):
        raise _bad(aw, "id", "the agent id it has in the runs_from suite", aid)
    path = _suite_path(_card_ref(ref, base)).resolve()  # a name stays a shipped suite's
    if path in _READING:
        raise CatalogError(
            f"{aw}: runs_from = {ref!r} leads back to a suite being read (a suite cannot share "
            "runs with itself, nor two suites with each other); define the agent in one of them"
        )
    other = read_suite(path)
    source = other.agent(aid)
    if source.runs_from is not None:
        raise CatalogError(
            f"{aw}: agent {aid!r} of suite {other.name!r} is itself shared from suite "
            f"{source.runs_from.name!r}; point runs_from at {source.runs_from.name!r}"
        )
    own_tasks = _agent_tasks(a, aw, [t.id for t in task_specs])
    card = load_card(source.card)
    for spec in task_specs:
        if not own_tasks or spec.id in own_tasks:
            card.check_family(spec)
    note = a.get("note", source.note)
    if not isinstance(note, str):
        raise _bad(aw, "note", "a string", note)
    return dataclasses.replace(
        source, budget=MappingProxyType({**other.budget, **source.budget}), note=note,
        runs_from=other, tasks=own_tasks,  # (this suite's tasks, not the entry's there)
    )  # fmt: skip


MIN_CLAIM_SEEDS = 3
"""Seeds a claim's tasks must share: fewer can never be judged (the reports' minimum)."""


def _read_claims(
    doc: Mapping[str, Any], where: str, agents: Sequence[AgentEntry], task_ids: Sequence[str],
    intervals: tuple[int | None, ...],
) -> tuple[Claim, ...]:  # fmt: skip
    """``[[claim]]`` tables: a sentence, its source, two of the suite's agents, its tasks."""
    raw = doc.get("claim", [])
    if not isinstance(raw, list):
        raise _bad(where, "claim", "[[claim]] tables", raw)
    labels = [tid if k is None else f"{tid}@interval{k}" for tid in task_ids for k in intervals]
    agent_ids = [a.id for a in agents]
    claims = []
    for i, c in enumerate(raw):
        cw = f"{where}: [[claim]] #{i + 1}"
        if not isinstance(c, dict):
            raise CatalogError(f"{cw}: must be a table")
        bad = sorted(set(c) - CLAIM_FIELDS)
        if bad:
            raise CatalogError(
                f"{cw}: unknown field {bad[0]!r}; allowed: {', '.join(sorted(CLAIM_FIELDS))}"
            )
        for k in ("claim", "source"):
            if not isinstance(c.get(k), str) or not c[k].strip():
                raise _bad(cw, k, "a non-empty string", c.get(k))
        for k in ("better", "worse"):
            if c.get(k) not in agent_ids:
                raise UnknownIdError("agent", str(c.get(k)), list(agent_ids), hint=f"({k} in {cw})")
        if c["better"] == c["worse"]:
            raise CatalogError(f"{cw}: better and worse name the same agent; name two")
        tasks = c.get("tasks", [])
        if not isinstance(tasks, list) or not all(isinstance(x, str) for x in tasks):
            raise _bad(cw, "tasks", "a list of the suite's task labels", tasks)
        for x in tasks:
            if x not in labels:
                raise UnknownIdError("task", x, labels, hint=f"(tasks in {cw}: the suite's own)")
        for k in ("better", "worse"):
            entry = agents[agent_ids.index(c[k])]
            off = [x for x in (tasks or labels) if not entry.runs_on(x.split("@")[0])]
            if off:
                raise CatalogError(
                    f"{cw}: {k} = {entry.id!r} does not run on {', '.join(off)} (its tasks = "
                    f"{list(entry.tasks)}); give the claim tasks = [...] that both agents run"
                )
        claims.append(Claim(c["claim"], c["source"], c["better"], c["worse"], tuple(tasks)))
    return tuple(claims)


def _read_agents(
    doc: Mapping[str, Any], where: str, base: Path | None, task_specs: Sequence[TaskSpec]
) -> list[AgentEntry]:
    """The ``[[agent]]`` entries: each card found, each id unique, each family supported."""
    agents_raw = doc.get("agent")
    if not isinstance(agents_raw, list) or not agents_raw:
        raise CatalogError(f'{where}: needs at least one [[agent]] entry (card = "dt")')
    agents: list[AgentEntry] = []
    for i, a in enumerate(agents_raw):
        if not isinstance(a, dict):
            raise CatalogError(f"{where}: each [[agent]] must be a table")
        entry = _agent_entry(a, f"{where}: [[agent]] #{i + 1}", base, task_specs)
        if any(x.id == entry.id for x in agents):
            raise CatalogError(
                f"{where}: [[agent]] #{i + 1}: id {entry.id!r} is used twice; give each "
                "[[agent]] its own id"
            )
        agents.append(entry)
    return agents


def _agent_entry(
    a: Mapping[str, Any], aw: str, base: Path | None, task_specs: Sequence[TaskSpec]
) -> AgentEntry:
    bad = sorted(set(a) - AGENT_FIELDS)
    if bad:
        raise CatalogError(
            f"{aw}: unknown field {bad[0]!r}; allowed: {', '.join(sorted(AGENT_FIELDS))}"
        )
    if "runs_from" in a:
        return _shared_entry(a, aw, base, task_specs)
    own_tasks = _agent_tasks(a, aw, [t.id for t in task_specs])
    task_specs = [t for t in task_specs if not own_tasks or t.id in own_tasks]
    card_ref = a.get("card")
    if not isinstance(card_ref, str) or not card_ref or len(card_ref) > _MAX_REF:
        shown = card_ref if not isinstance(card_ref, str) else card_ref[:60]
        raise _bad(aw, "card", f"a card name or .toml path (at most {_MAX_REF} characters)", shown)
    ref = _card_ref(card_ref, base)
    card = load_card(ref)
    aid = a.get("id", card.name)
    if not isinstance(aid, str) or not FOLDER_LABEL.match(aid):
        raise _bad(aw, "id", "a label of letters, digits, '-', '_', '.', '+'", aid)
    overrides = a.get("set", {})
    if not isinstance(overrides, dict):
        raise _bad(aw, "set", "a table of hyperparameters", overrides)
    for spec in task_specs:  # hyperparameter names and types: runner.runs.expand
        card.check_family(spec)
    for k in ("ms_per_step", "eval_s"):
        v = a.get(k)
        if v is not None and (not is_finite_number(v) or v < 0):
            raise _bad(aw, k, "a finite number >= 0", v)
    note = a.get("note", "")
    if not isinstance(note, str):
        raise _bad(aw, "note", "a string", note)
    return AgentEntry(
        id=aid, card=ref, overrides=MappingProxyType(dict(overrides)),
        budget=MappingProxyType(check_budget(a.get("budget", {}), aw, "budget")),
        ms_per_step=None if a.get("ms_per_step") is None else float(a["ms_per_step"]),
        eval_s=None if a.get("eval_s") is None else float(a["eval_s"]), note=note,
        tasks=own_tasks,
    )  # fmt: skip


def _agent_tasks(a: Mapping[str, Any], aw: str, task_ids: Sequence[str]) -> tuple[str, ...]:
    """An entry's ``tasks``: a non-empty list of the suite's task ids, each once."""
    if "tasks" not in a:
        return ()
    raw = a["tasks"]
    if not isinstance(raw, list) or not raw or not all(isinstance(t, str) for t in raw):
        raise _bad(aw, "tasks", "a non-empty list of the suite's task ids", raw)
    if len(set(raw)) != len(raw):
        raise CatalogError(f"{aw}: field 'tasks' lists a task twice; list each once")
    for t in raw:
        if t not in task_ids:
            raise UnknownIdError(
                "task", t, list(task_ids), hint=f"(tasks in {aw}: a subset of the suite's tasks)"
            )
    return tuple(t for t in task_ids if t in raw)  # the suite's order

"""The run grid: a suite expanded into one :class:`RunSpec` per (agent, task, reward
interval, seed), each with its training budget and the config hash that names its results.

The suite model itself (what a suite file says) is :mod:`pldt_bench.catalog.suites`; this module
binds it to the agents' implementations (their Config dataclasses) and to the trainer's
:class:`~pldt_bench.training.trainer.TrainConfig`. :func:`load_suite` and :func:`parse_suite`
read a suite *and* check that every run of it can be built (every card resolvable, every budget
possible), so a mistake is found before any run starts.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from pldt_bench.algos.registry import config_for
from pldt_bench.catalog import TaskSpec, WrapperSpec, get_task
from pldt_bench.catalog.agents import load_card
from pldt_bench.catalog.suites import AgentEntry, Suite, TaskEntry, read_suite, suite_from_doc
from pldt_bench.errors import BenchError
from pldt_bench.results import ResultsStore, RunRecords
from pldt_bench.training.trainer import TrainConfig

CONFIG_HASH_VERSION = 1
"""Bumped when what the config hash covers changes (old results then read as another config)."""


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


def _shared_hashes(agent: AgentEntry) -> dict[str, str]:
    """A shared arm's runs in the suite that defines it: run key → config hash."""
    if agent.runs_from is None:
        return {}
    return {r.key: r.config_hash for r in expand(agent.runs_from.filtered(agents=[agent.id]))}


def expand(suite: Suite) -> list[RunSpec]:
    """Every run of the suite, in table order: agent, task, reward interval, seed.

    A shared arm's run (``runs_from``) that the defining suite also has is that suite's run:
    its ``RunSpec.suite`` names the defining suite, so it is trained, stored and resumed once,
    there. Its config hash must equal the defining suite's, or the two suites would disagree on
    what the stored numbers are."""

    runs = []
    for agent in suite.agents:
        shared = _shared_hashes(agent)
        card = load_card(agent.card)
        cls_path = card.class_path
        for entry in suite.tasks:
            if not agent.runs_on(entry.id):
                continue
            base_task = get_task(entry.id)
            cfg_obj = config_for(card, base_task, agent.overrides)
            config = dataclasses.asdict(cfg_obj)
            for interval in suite.reward_intervals:
                task = with_reward_interval(base_task, interval)
                dataset = entry.dataset_file or task.dataset_id
                for seed in suite.seeds_for(entry.id):
                    train = _train_config(suite, agent, card, task, entry, seed)
                    spec = RunSpec(
                        suite=suite.name, agent_id=agent.id, card=agent.card,
                        agent_class=cls_path, overrides=dict(agent.overrides), config=config,
                        task_id=entry.id, reward_interval=interval, seed=seed, train=train,
                        dataset_file=entry.dataset_file,
                        config_hash=config_hash(
                            cls_path, hashed_config(cfg_obj), entry.id, interval, seed, train,
                            Path(dataset).name if entry.dataset_file else dataset,
                        ),
                    )  # fmt: skip
                    runs.append(_placed(spec, agent, shared, suite))
    return runs


def _placed(spec: RunSpec, agent: AgentEntry, shared: Mapping[str, str], suite: Suite) -> RunSpec:
    """The run stored where it lives: in the defining suite when the arm shares it."""
    theirs = shared.get(spec.key)
    if theirs is None or agent.runs_from is None:
        return spec
    if theirs != spec.config_hash:
        raise BenchError(
            f"{suite.where}: agent {agent.id!r} shares its runs with suite "
            f"{agent.runs_from.name!r}, but run {spec.key} is configured differently here "
            f"({spec.config_hash} vs {theirs}); a budget field of this suite's [budget] "
            "(evaluation steps or episodes, target_return, dataset_file) differs from that "
            "suite's: make them equal, or give this agent its own [[agent]] entry"
        )
    return dataclasses.replace(spec, suite=agent.runs_from.name)


def stored_runs(
    store: ResultsStore, suite_name: str, grid: Sequence[RunSpec]
) -> dict[str, RunRecords]:
    """A suite's stored runs by key: its own folder's, and its shared arms' where they live."""
    out = store.runs(suite_name)
    for spec in grid:
        if spec.suite != suite_name:
            out.pop(spec.key, None)  # a copy in this suite's folder is not the shared run
            if store.run_path(spec.suite, spec.key).is_file():
                out[spec.key] = store.read(spec.suite, spec.key)
    return out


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


def parse_suite(doc: Mapping[str, Any], where: str, file: Path | None = None) -> Suite:
    """A suite's parsed TOML, validated (``where`` names it in errors) and checked runnable:
    every card resolves and every run's budget is possible."""
    suite = suite_from_doc(doc, where, file)
    expand(suite)
    return suite


def load_suite(name_or_path: str | Path) -> Suite:
    """A shipped suite by name ('quick') or any suite file by path, checked runnable."""
    suite = read_suite(name_or_path)
    expand(suite)
    return suite

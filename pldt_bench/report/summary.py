"""From stored evaluations to the numbers a report prints: per (agent, task) final and best
scores over seeds, learning curves, and rliable aggregates.

Definitions (CORL's, tinkoff-ai/CORL: it reports both):

- **final**: a run's score at its last evaluation (the step its budget ends at);
- **best**: a run's highest mean score over all its evaluations — optimistic, since picking the
  best evaluation uses the evaluation episodes to choose.

A run counts only once complete (its final evaluation stored). Scores are D4RL / gamer
normalised where the task has references; a task without them is reported in raw returns and
left out of the aggregates (raw returns of different tasks cannot be averaged).
Aggregates (IQM, mean, median with 95 % stratified-bootstrap CIs, probability of improvement)
come from :mod:`pldt_bench.scoring`, i.e. rliable; their matrix is runs × tasks, so an agent
enters them over the seeds it completed on every task.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pldt_bench.catalog import get_task
from pldt_bench.catalog.suites import Claim, Suite
from pldt_bench.results import ResultsStore, RunRecords
from pldt_bench.runner.currency import stale_data
from pldt_bench.runner.runs import RunSpec, expand, stored_runs, task_label
from pldt_bench.scoring import (
    RANK_TEST_MAX_SPLITS,
    Interval,
    aggregate_intervals,
    probability_of_improvement,
    rank_test_is_exact,
    rank_test_p_value,
    separation_p_value,
    summarize_seeds,
)


def eval_score(e: Mapping[str, Any]) -> float:
    """An evaluation's mean normalised score, or its mean return when the task has none."""
    return float(e["score"]) if e.get("score") is not None else float(e["return_mean"])


@dataclass(frozen=True)
class Provenance:
    """Where one cell's numbers come from, read off its own runs only: a cell whose runs did
    not change renders the same, whatever else is added to the store."""

    seeds: tuple[int, ...] = ()
    """Seeds with stored evaluations."""
    dataset_checksums: tuple[str, ...] = ()
    """Checksums of the data the runs trained on."""
    config_hashes: tuple[str, ...] = ()
    """Config hashes the runs were stored with."""
    revisions: tuple[str, ...] = ()
    """Code revisions (git, ``-dirty`` when uncommitted changes) the runs ran."""
    dates: tuple[str, ...] = ()
    """Distinct UTC dates (YYYY-MM-DD) of the runs' evaluations."""
    stale_checksums: tuple[str, ...] = ()
    """Of ``dataset_checksums``, those of runs trained on data the task's card no longer pins
    (:func:`~pldt_bench.runner.currency.stale_data`): marked † where shown."""

    def text(self) -> str:
        """One line: seeds, dates, data checksum, config hash, code revision."""

        def short(xs: tuple[str, ...], n: int = 12) -> str:
            return ", ".join(_short_hash(x, n) for x in xs) or "—"

        dates = self.dates[0] if len(self.dates) == 1 else (
            f"{self.dates[0]} to {self.dates[-1]}" if self.dates else "—")  # fmt: skip
        return (f"seeds {', '.join(map(str, self.seeds)) or '—'}; measured {dates}; "
                f"data {short(self.dataset_checksums)}; config {short(self.config_hashes)}; "
                f"code {short(self.revisions)}")  # fmt: skip


def _short_hash(x: str, n: int = 12) -> str:
    """'sha256:e02aa02ddd43…' → 'e02aa02ddd43'; a git revision keeps its -dirty mark."""
    dirty = x.endswith("-dirty")
    core = x.split(":")[-1].removesuffix("-dirty")[:n]
    return core + ("-dirty" if dirty else "")


@dataclass(frozen=True)
class Cell:
    """One agent on one task: its complete runs' scores and curves."""

    agent: str
    task: str
    """Task label (id, or id@interval<k>)."""
    seeds_asked: int
    """Seeds the suite asks for."""
    final: Mapping[int, float]
    """Seed → score at the final evaluation (complete runs only)."""
    best: Mapping[int, float]
    """Seed → best mean score over the run's evaluations (complete runs only)."""
    curves: Mapping[int, tuple[tuple[int, float], ...]]
    """Seed → (step, score) of every stored evaluation (incomplete runs too)."""
    raw: bool
    """True when the scores are raw returns (the task has no normalisation reference)."""
    stale: bool = False
    """True when a run was stored with another configuration than the suite now gives."""
    train_seconds: Mapping[int, float] = field(default_factory=dict)
    """Seed → training wall time of the complete run (seconds)."""
    provenance: Provenance = Provenance()
    """Seeds, dates, data, configuration and code of the cell's own runs."""
    rebuilt: bool = False
    """True when a complete run trained on data other than what the task's dataset card pins
    now (the data was rebuilt since): ``pldt-bench run`` counts it stale and redoes it."""
    by_direction: Mapping[float, Mapping[int, float]] = field(default_factory=dict)
    """Multi-direction Cheetah-dir: direction → seed → final score over that direction's
    episodes alone (empty for other tasks; see :func:`direction_scores`)."""

    @property
    def n(self) -> int:
        return len(self.final)

    def outdated(self) -> str:
        """Why the cell is marked †: not what ``pldt-bench run`` would train now ('' if it is)."""
        why = [w for w, on in (
            ("stored with another configuration than the suite now gives", self.stale),
            ("trained on data its card no longer pins (rebuilt since; run reruns it)",
             self.rebuilt),
        ) if on]  # fmt: skip
        return "; ".join(why)

    def stats(self, which: str = "final") -> tuple[float, float] | None:
        """(mean, population std) over seeds, or None without a complete run."""
        vals = self.final if which == "final" else self.best
        if not vals:
            return None
        s = summarize_seeds(np.array(list(vals.values())))
        return s.mean, s.std


@dataclass
class SuiteResults:
    """Everything a report of one suite needs."""

    suite: Suite
    agents: list[str]
    """Suite agents in order, then agents found only in the store (user cards)."""
    tasks: list[str]
    """Task labels in suite order."""
    cells: dict[tuple[str, str], Cell]
    headers: dict[str, Mapping[str, Any]]
    """Run key → the run's header line."""
    n_evals: int
    """Evaluations stored for the suite."""
    latest: str | None
    """UTC time of the newest stored evaluation."""
    not_run: list[str] = field(default_factory=list)
    """Suite tasks left out because nothing of them is stored (``collect(only_stored=True)``)."""
    dates: Mapping[str, int] = field(default_factory=dict)
    """UTC date (YYYY-MM-DD) → evaluations stored that day, oldest first."""
    homes: Mapping[str, int] = field(default_factory=dict)
    """Suite folder → evaluations read from it: the suite's own first, then the folders of its
    shared arms' runs."""

    def stored_in(self, results_label: str = "results/") -> str:
        """Where the evaluations were read from, e.g. "`results/sparse-sweep/`" or, with shared
        arms, "`results/sparse-sweep/` (144) and `results/cpu-leaderboard/` (72, shared runs)"
        (Markdown; plain folder names, so the HTML page can escape them itself)."""
        own = self.suite.name
        others = [(h, n) for h, n in self.homes.items() if h != own]
        if not others:
            return f"`{results_label}{own}/`"
        parts = [f"`{results_label}{own}/` ({self.homes.get(own, 0)})"]
        parts += [f"`{results_label}{h}/` ({n}, shared runs)" for h, n in others]
        return ", ".join(parts[:-1]) + " and " + parts[-1]

    def measured(self) -> str:
        """When the evaluations were made: one date, or the range with the count per date
        (so a board where one agent was added today does not read as measured today)."""
        days = list(self.dates)
        if not days:
            return "?"
        if len(days) == 1:
            return days[0]
        span = f"{days[0]} to {days[-1]}"
        if len(days) > 3:
            return f"{span} (on {len(days)} days)"
        counts = ", ".join(f"{n} on {d}" for d, n in self.dates.items())
        return f"{span} ({counts})"

    def cell(self, agent: str, task: str) -> Cell | None:
        return self.cells.get((agent, task))

    def in_grid(self, agent: str, task: str) -> bool:
        """Whether the suite runs ``agent`` on the task labelled ``task`` (False for an entry
        whose ``tasks`` leave it out; agents added from the store run on every task)."""
        entry = next((e for e in self.suite.agents if e.id == agent), None)
        return entry is None or entry.runs_on(task.split("@")[0])

    @property
    def normalised_tasks(self) -> list[str]:
        """Tasks whose scores are normalised (the ones aggregates use)."""
        return [
            t
            for t in self.tasks
            if not any(c.raw for (a, tt), c in self.cells.items() if tt == t and c.n)
        ]


def direction_scores(
    e: Mapping[str, Any], directions: Sequence[float], episodes: int | None = None
) -> dict[float, float]:
    """One evaluation's mean score per direction of a multi-direction task: the evaluator runs
    ``episodes`` episodes for each direction, in the task's ``directions`` order, and stores
    them concatenated (:func:`pldt_bench.evaluation.evaluate`; a test pins that layout), each
    normalised by its own direction's references (raw returns where the task has none). Empty
    when the stored episodes are not ``episodes`` × directions (one direction evaluated alone),
    or, with ``episodes`` unknown, do not split evenly."""
    per = e.get("normalized") if e.get("score") is not None else e.get("returns")
    if len(directions) < 2 or not per or len(per) % len(directions):
        return {}
    if episodes is not None and len(per) != episodes * len(directions):
        return {}
    chunks = np.split(np.asarray(per, dtype=np.float64), len(directions))
    return {float(d): float(c.mean()) for d, c in zip(directions, chunks, strict=True)}


def _cell(agent: str, task: str, seeds: Sequence[int], runs: Mapping[str, RunRecords],
          expected: Mapping[str, str], directions: Sequence[float] = (),
          stale_of: Callable[[RunRecords], str] | None = None) -> Cell:  # fmt: skip
    """``stale_of``: a run's records → the checksum of data its card no longer pins, or ''
    (:func:`~pldt_bench.runner.currency.stale_data`; None: the suite's own data file)."""
    final, best, curves, walls = {}, {}, {}, {}
    rebuilt = False
    stale_data_seen: set[str] = set()
    by_direction: dict[float, dict[int, float]] = {}
    raw, stale = False, False
    checksums: set[str] = set()
    hashes: set[str] = set()
    revisions: set[str] = set()
    dates: set[str] = set()
    for seed in seeds:
        key = f"{agent}/{task}/seed{seed}"
        rec = runs.get(key)
        if rec is None or not rec.evals:
            continue
        for rec_line in (rec.header or {}, *rec.evals):
            for name, into in (("dataset_checksum", checksums), ("config_hash", hashes),
                               ("git_revision", revisions)):  # fmt: skip
                if rec_line.get(name):
                    into.add(str(rec_line[name]))
        dates.update(str(e["time"])[:10] for e in rec.evals if e.get("time"))
        if key in expected and rec.config_hash not in (None, expected[key]):
            stale = True
        old = stale_of(rec) if stale_of is not None else ""
        if old:
            stale_data_seen.update(rec.dataset_checksums)
        raw = raw or any(e.get("score") is None for e in rec.evals)
        curves[seed] = tuple((int(e["step"]), eval_score(e)) for e in rec.evals)
        fin = rec.final()
        if fin is not None:
            final[seed] = eval_score(fin)
            rebuilt = rebuilt or bool(old)
            train = (rec.header or {}).get("train") or {}
            per_direction = train.get("eval_episodes") if isinstance(train, Mapping) else None
            for d, v in direction_scores(fin, directions, per_direction).items():
                by_direction.setdefault(d, {})[seed] = v
            best[seed] = max(eval_score(e) for e in rec.evals)
            if fin.get("train_wall_time") is not None:
                walls[seed] = float(fin["train_wall_time"])
    prov = Provenance(tuple(sorted(curves)), tuple(sorted(checksums)), tuple(sorted(hashes)),
                      tuple(sorted(revisions)), tuple(sorted(dates)),
                      tuple(sorted(stale_data_seen)))  # fmt: skip
    return Cell(agent, task, len(seeds), final, best, curves, raw, stale, walls, prov,
                rebuilt, by_direction)  # fmt: skip


def collect(
    suite: Suite, store: ResultsStore, runs: Sequence[RunSpec] | None = None,
    only_stored: bool = False,
) -> SuiteResults:  # fmt: skip
    """Read a suite's stored results; agents in the store but not in the suite (added with
    ``--agent``) are included over the suite's tasks and seeds. ``only_stored`` keeps only the
    tasks something is stored for (the leaderboard's sections of partly run suites)."""
    grid = list(runs) if runs is not None else expand(suite)
    stored = stored_runs(store, suite.name, grid)
    expected = {r.key: r.config_hash for r in grid}
    agents = [a.id for a in suite.agents]
    for key in stored:
        aid = key.split("/")[0]
        if aid not in agents:
            agents.append(aid)
    variants = {task_label(t.id, k): (t, k) for t in suite.tasks for k in suite.reward_intervals}
    labels = {label: t.id for label, (t, _) in variants.items()}
    tasks = list(labels)
    directions = {t: get_task(labels[t]).directions for t in tasks}
    stale_of = {label: None if t.dataset_file else functools.partial(stale_data, t.id, k)
                for label, (t, k) in variants.items()}  # fmt: skip
    entries = {e.id: e for e in suite.agents}
    cells = {(a, t): _cell(a, t, suite.seeds_for(t), stored, expected, directions[t],
                           stale_of[t])
             for a in agents for t in tasks
             if a not in entries or entries[a].runs_on(labels[t])}  # fmt: skip
    # (a run stored on a task its entry no longer lists is not part of the suite's results)
    not_run: list[str] = []
    if only_stored:
        not_run = [t for t in tasks if not any(c.curves for (_, tt), c in cells.items() if tt == t)]
        tasks = [t for t in tasks if t not in not_run]
        cells = {k: c for k, c in cells.items() if k[1] in tasks}
    headers = {k: r.header for k, r in stored.items() if r.header is not None}
    times = [str(e.get("time")) for r in stored.values() for e in r.evals if e.get("time")]
    n = sum(len(r.evals) for r in stored.values())
    latest = max(times) if times else None
    days: dict[str, int] = {}
    for t in sorted(times):
        days[t[:10]] = days.get(t[:10], 0) + 1
    home_of = {spec.key: spec.suite for spec in grid}
    homes: dict[str, int] = {suite.name: 0}
    for key, r in stored.items():
        h = home_of.get(key, suite.name)
        homes[h] = homes.get(h, 0) + len(r.evals)
    return SuiteResults(suite, agents, tasks, cells, headers, n, latest, not_run, days, homes)


# ---------------------------------------------------------------------------- aggregates
def score_matrix(
    res: SuiteResults, agent: str, tasks: Sequence[str], which: str = "final"
) -> np.ndarray | None:
    """(n_runs, n_tasks) of an agent's scores over the seeds it completed on every task."""
    cells = [res.cell(agent, t) for t in tasks]
    if not tasks or any(c is None or c.n == 0 for c in cells):
        return None
    pick = [c.final if which == "final" else c.best for c in cells]  # type: ignore[union-attr]
    common = sorted(set.intersection(*(set(p) for p in pick)))
    if not common:
        return None
    return np.array([[p[s] for p in pick] for s in common], dtype=np.float64)


def missing_runs(res: SuiteResults, agents: Sequence[str], tasks: Sequence[str]) -> str:
    """Why :func:`score_matrix` has nothing for one of ``agents``: the tasks where it has no
    complete run yet, or, where it has some on every task, that no seed is complete on all."""
    lacking = []
    for agent in agents:
        tasks_without = [t for t in tasks if (c := res.cell(agent, t)) is None or c.n == 0]
        done = sum(c.n for t in tasks if (c := res.cell(agent, t)) is not None)
        asked = sum(len(res.suite.seeds_for(t)) for t in tasks)
        if tasks_without:
            so_far = f" ({done} of its {asked} runs complete)" if done else ""
            lacking.append(f"{agent} on {', '.join(tasks_without)}{so_far}")
        elif score_matrix(res, agent, tasks) is None:
            lacking.append(f"{agent}: no seed complete on every task")
    return "no complete runs yet of " + "; ".join(lacking) if lacking else "no complete runs yet"


@dataclass(frozen=True)
class Aggregates:
    """rliable aggregates of one suite (final evaluation)."""

    tasks: tuple[str, ...]
    """The normalised tasks they are over."""
    intervals: Mapping[str, Mapping[str, Interval]]
    """agent → {'iqm' | 'mean' | 'median': Interval}."""
    runs: Mapping[str, int]
    """agent → runs per task in its matrix."""
    reference: str | None
    """Agent whose probability of improvement is given."""
    improvement: Mapping[str, Interval]
    """other agent → P(reference > other)."""
    left_out: Mapping[str, str]
    """agent → why it is not aggregated."""
    p_values: Mapping[str, float] = field(default_factory=dict)
    """other agent → the exact stratified rank test's p of P(reference > other)."""
    reps: int = 2000
    """Bootstrap resamples behind the intervals (the report's other intervals use as many)."""

    def verdict(self, other: str, names: tuple[str, str] | None = None) -> str:
        """:func:`verdict` of the reference against ``other`` (``names`` to print instead)."""
        ref = str(self.reference)
        a, b = names or (ref, other)
        runs = (self.runs[ref], self.runs[other])
        return verdict(a, b, self.improvement[other], runs, self.p_values[other], len(self.tasks))


def aggregates(
    res: SuiteResults, *, which: str = "final", reps: int = 2000, seed: int = 0
) -> Aggregates:
    tasks = res.normalised_tasks
    mats: dict[str, np.ndarray] = {}
    left: dict[str, str] = {}
    entries = {e.id: e for e in res.suite.agents}
    for a in res.agents:
        m = score_matrix(res, a, tasks, which)
        off = [t for t in tasks if a in entries and not entries[a].runs_on(t.split("@")[0])]
        if off:
            left[a] = f"not run on {', '.join(off)} (its entry's tasks = {list(entries[a].tasks)})"
        elif m is None:
            left[a] = "no complete run on some task"
        else:
            mats[a] = m
    intervals = aggregate_intervals(mats, reps=reps, seed=seed) if mats else {}
    ref = res.suite.reference_agent
    improvement: dict[str, Interval] = {}
    p_values: dict[str, float] = {}
    if ref in mats:
        for a, m in mats.items():
            if a != ref:
                improvement[a] = probability_of_improvement(mats[ref], m, reps=reps, seed=seed)
                p_values[a] = rank_test_p_value(mats[ref], m, seed=seed)
    return Aggregates(
        tasks=tuple(tasks), intervals=intervals, runs={a: m.shape[0] for a, m in mats.items()},
        reference=ref, improvement=improvement, left_out=left, p_values=p_values, reps=reps,
    )  # fmt: skip


MIN_RUNS_TO_COMPARE = 3
"""Runs (seeds) per task both agents need before a verdict says one beats the other: with 2
the stratified bootstrap draws from 4 arrangements per task, and its interval says little."""


RANK_TEST_ALPHA = 0.05
"""A verdict needs the exact stratified rank test (:func:`~pldt_bench.scoring.rank_test_p_value`)
at most this, as well as the interval off 0.5: the 95 % of the intervals."""


def seed_floor(n: int, m: int, tasks: int) -> str | None:
    """Why n vs m runs per task on ``tasks`` tasks can never give a verdict, or None when they
    can: the smallest p they allow (complete separation, :func:`~pldt_bench.scoring.
    separation_p_value`) is above :data:`RANK_TEST_ALPHA`, whatever the scores. The sentence
    names the fewest equal seeds that would allow one."""
    floor = separation_p_value(n, m, tasks)
    if floor <= RANK_TEST_ALPHA:
        return None
    need = next(
        k for k in range(max(n, m), 1000) if separation_p_value(k, k, tasks) <= RANK_TEST_ALPHA
    )
    where = "1 task" if tasks == 1 else f"{tasks} tasks"
    return (
        f"{n} vs {m} runs per task on {where} allow no p below {floor:.2g}, even with every "
        f"run of one above every run of the other; {need} vs {need} could allow one (p "
        f"{separation_p_value(need, need, tasks):.2g})"
    )


def rank_text(p_value: float, n: int, m: int) -> str:
    """How a rank-test p reads: "exact rank test p = …", or "≈ …" when it was estimated from
    random splits (:func:`~pldt_bench.scoring.rank_test_is_exact`)."""
    if rank_test_is_exact(n, m):
        return f"exact rank test p = {p_value:.3g}"
    return f"rank test p ≈ {p_value:.3g} ({RANK_TEST_MAX_SPLITS:,} random splits per task)"


def _winner(p: Interval) -> bool | None:
    """True when the interval says the first agent is better, False the second, None neither:
    off 0.5 on one side, or complete separation (P = 1 or 0, a zero-width interval)."""
    if p.estimate == 1.0 or p.low > 0.5:
        return True
    if p.estimate == 0.0 or p.high < 0.5:
        return False
    return None


def verdict(
    ref: str, other: str, p: Interval, runs: tuple[int, int], p_value: float, tasks: int = 1
) -> str:
    """One sentence on whether ``ref`` beats ``other``: ``p`` is the bootstrap CI of
    P(ref > other), ``runs`` the two agents' runs per task on ``tasks`` tasks, ``p_value`` the
    stratified rank test's (:func:`~pldt_bench.scoring.rank_test_p_value`). Where the runs are
    too few for any p to reach :data:`RANK_TEST_ALPHA` (:func:`seed_floor`), it says so. "beats" needs both the interval off
    0.5 and ``p_value`` at most :data:`RANK_TEST_ALPHA`: at 3 seeds the bootstrap alone is
    lenient (8 of 9 pairs ordered can put its interval above 0.5, at a p of 0.2). Complete
    separation (P = 1 or 0) has a zero-width interval, so the p-value alone decides it. Below
    :data:`MIN_RUNS_TO_COMPARE` runs per task it never says "beats"; where the two disagree
    (p small, the interval across 0.5) it says "undecided"."""
    stat = f"P({ref} > {other}) = {p.estimate:.2f}, 95 % CI [{p.low:.2f}, {p.high:.2f}]"
    n = min(runs)
    if n < 2:
        return (f"too few runs to compare {ref} and {other}: with one run per task the bootstrap "
                f"has nothing to resample (P({ref} > {other}) = {p.estimate:.2f}, no CI).")  # fmt: skip
    if n < MIN_RUNS_TO_COMPARE:
        return (f"too few runs to compare {ref} and {other}: {n} runs per task, a verdict needs "
                f"{MIN_RUNS_TO_COMPARE} ({stat}).")  # fmt: skip
    stat += f"; {rank_text(p_value, *runs)}"
    if p.estimate in (0.0, 1.0):
        top, low = (ref, other) if p.estimate == 1.0 else (other, ref)
        stat = f"every run of {top} above every run of {low} on every task ({stat})"
    if p_value > RANK_TEST_ALPHA:
        if (floor := seed_floor(*runs, tasks)) is not None:
            return f"too few runs to tell {ref} and {other} apart: {stat}; {floor}."
        return (f"{ref} and {other} not distinguishable: {stat}, above {RANK_TEST_ALPHA}; more "
                "runs might decide.")  # fmt: skip
    first = _winner(p)
    if first is None:
        return (f"undecided between {ref} and {other}: {stat}, at most {RANK_TEST_ALPHA}, but "
                "the bootstrap interval includes 0.5.")  # fmt: skip
    top, low = (ref, other) if first else (other, ref)
    return f"{top} beats {low}: {stat}."


def claim_verdict(res: SuiteResults, claim: Claim, *, reps: int = 2000, seed: int = 0) -> str:
    """One line judging a seed-paper claim from the stored final evaluations over the claim's
    tasks and seeds: "holds" or "does not hold" when the 95 % CI of P(better > worse) is off 0.5
    *and* the exact stratified rank test (:func:`~pldt_bench.scoring.rank_test_p_value`) gives
    at most :data:`RANK_TEST_ALPHA`; "not distinguishable with these seeds" when the seeds are
    too few for any p to get there (:func:`seed_floor`: 3 vs 3 seeds on one task allow no p
    below 0.10), "not distinguishable at this budget" otherwise; and "undecided" while either
    agent lacks :data:`MIN_RUNS_TO_COMPARE` complete runs on every task, or any of the seeds the
    suite asks for there (a claim is judged once, on all of them, not as seeds arrive). Complete separation
    (P = 1 or 0, a zero-width interval) is decided by the p-value alone: 5 vs 5 seeds on one
    task give 0.008, 3 vs 3 on two tasks 0.005."""
    tasks = list(claim.tasks) or res.normalised_tasks
    head = f"{claim.claim} ({claim.source})"
    where = ", ".join(tasks)
    x, y = (score_matrix(res, a, tasks) for a in (claim.better, claim.worse))
    if x is None or y is None:
        why = missing_runs(res, (claim.better, claim.worse), tasks)
        return f"{head}: **undecided**: {why}; a verdict needs both agents' seeds on {where}."
    p = probability_of_improvement(x, y, reps=reps, seed=seed)
    n = min(len(x), len(y))
    stat = (f"P({claim.better} > {claim.worse}) = {p.estimate:.2f}, 95 % CI [{p.low:.2f}, "
            f"{p.high:.2f}]; final score {x.mean():.1f} vs {y.mean():.1f}; {len(x)} vs {len(y)} "
            f"seeds on {where}")  # fmt: skip
    if n < MIN_RUNS_TO_COMPARE:
        seeds = "1 seed" if n == 1 else f"{n} seeds"
        return f"{head}: **undecided** ({seeds}, a verdict needs {MIN_RUNS_TO_COMPARE}): {stat}."
    asked = len(res.suite.shared_seeds(tasks))
    if min(len(x), len(y)) < asked:  # judged once, on every seed asked: no stopping early
        so_far = f"{len(x)} and {len(y)} of {asked} seeds complete; judged when all are"
        return f"{head}: **undecided** ({so_far}): {stat}."
    p_value = rank_test_p_value(x, y, seed=seed)
    stat += f"; {rank_text(p_value, len(x), len(y))}"
    if p.estimate in (0.0, 1.0):
        stat += ", every seed of one above every seed of the other"
    if p_value > RANK_TEST_ALPHA:
        if (floor := seed_floor(len(x), len(y), len(tasks))) is not None:
            return f"{head}: **not distinguishable with these seeds** ({floor}): {stat}."
        why = f"the rank test's p is above {RANK_TEST_ALPHA}; more seeds might decide"
        return f"{head}: **not distinguishable at this budget** ({why}): {stat}."
    first = _winner(p)
    if first is None:
        why = f"the rank test's p is at most {RANK_TEST_ALPHA}, but the interval includes 0.5"
        return f"{head}: **not distinguishable at this budget** ({why}): {stat}."
    if first:
        return f"{head}: **holds**: {stat}."
    return f"{head}: **does not hold** ({claim.worse} scores higher): {stat}."

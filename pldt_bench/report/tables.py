"""Comparison tables in Markdown, CSV and LaTeX, from :mod:`pldt_bench.report.summary`.

Layout (CORL's and the seed paper's): one row per task, one column per agent, mean ± std over
seeds, an average row, the best mean of each row in bold. Measured numbers and numbers other
people reported never share a table: reported ones (the agent cards' ``paper_scores``, the task
registry's seed-paper columns) get their own tables, one per source, labelled as such.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from pldt_bench.algos.registry import agent_class, config_for
from pldt_bench.catalog import get_task
from pldt_bench.catalog.agents import load_card
from pldt_bench.catalog.suites import AgentEntry
from pldt_bench.errors import BenchError
from pldt_bench.report.summary import MIN_RUNS_TO_COMPARE, Aggregates, SuiteResults
from pldt_bench.runner.runs import task_label
from pldt_bench.scoring import (
    Interval,
    probability_of_improvement,
    rank_test_p_value,
    summarize_seeds,
)

WHICH = {
    "final": "Final evaluation: score at the run's last step",
    "best": "Best evaluation: the run's highest mean score over its evaluations (optimistic)",
}


def _num(x: float) -> str:
    return f"{x:.1f}"


def _mean_std(mean: float, std: float, n: int) -> str:
    """'mean ± std' over n seeds; the mean alone for one seed."""
    return f"{_num(mean)} ± {_num(std)}" if n > 1 else _num(mean)


def row_values(res: SuiteResults, task: str, which: str) -> dict[str, tuple[float, float, int]]:
    """agent → (mean, std, n seeds) on one task (agents with a complete run only)."""
    out = {}
    for a in res.agents:
        c = res.cell(a, task)
        if c is not None and c.n:
            m, s = c.stats(which)  # type: ignore[misc]
            out[a] = (m, s, c.n)
    return out


def average_row(res: SuiteResults, which: str) -> dict[str, float]:
    """agent → mean over normalised tasks of its per-task means (agents with all of them)."""
    tasks = res.normalised_tasks
    out = {}
    for a in res.agents:
        vals = [row_values(res, t, which).get(a) for t in tasks]
        if tasks and all(v is not None for v in vals):
            out[a] = float(np.mean([v[0] for v in vals]))  # type: ignore[index]
    return out


def _best(values: dict[str, float]) -> set[str]:
    """The agents whose mean is the row's highest at the printed precision (ties all bold)."""
    if not values:
        return set()
    top = max(round(v, 1) for v in values.values())
    return {a for a, v in values.items() if round(v, 1) == top}


def row_best(res: SuiteResults, task: str, which: str = "final") -> set[str]:
    """The agents bold in ``task``'s row: the best of the cells with every seed the suite asks
    for (a one-seed number is not the row's best)."""
    asked = len(res.suite.seeds_for(task))
    return _best({a: v[0] for a, v in row_values(res, task, which).items() if v[2] >= asked})


def full_seeds(res: SuiteResults, agent: str) -> bool:
    """Whether the agent has every seed the suite asks for on every normalised task."""
    return all((c := res.cell(agent, t)) is not None and c.n >= c.seeds_asked
               for t in res.normalised_tasks)  # fmt: skip


def average_best(res: SuiteResults, which: str = "final") -> set[str]:
    """The agents bold in the average row: the best of those with every seed on every task."""
    return _best({a: v for a, v in average_row(res, which).items() if full_seeds(res, a)})


def score_table(res: SuiteResults, which: str = "final", fmt: str = "md") -> str:
    """The task × agent table of mean ± std (Markdown or LaTeX)."""
    agents = res.agents
    rows: list[list[str]] = []
    for t in res.tasks:
        asked = len(res.suite.seeds_for(t))
        vals = row_values(res, t, which)
        bold = row_best(res, t, which)
        cells = []
        for a in agents:
            c = res.cell(a, t)
            if a not in vals:
                partial = c is not None and c.curves
                cells.append("(incomplete)" if partial else "—" if res.in_grid(a, t) else "n/a")
                continue
            m, s, n = vals[a]
            text = _mean_std(m, s, n)
            if fmt == "md":
                text = f"**{text}**" if a in bold else text
            else:
                text = text.replace("±", r"$\pm$")
                text = rf"\textbf{{{text}}}" if a in bold else text
            if n < asked:
                text += f" ({n}/{asked} seeds)"
            if c is not None and c.outdated():
                text += " †"
            cells.append(text)
        raw = any(c.raw for a in agents if (c := res.cell(a, t)) is not None)
        label = t + (" (raw return)" if raw else "")
        rows.append([label, *cells])
    avg = average_row(res, which)
    if len(res.normalised_tasks) > 1:
        bold = average_best(res, which)
        cells = []
        for a in agents:
            if a not in avg:
                cells.append("—")
                continue
            text = _num(avg[a])
            if fmt == "md":
                text = f"**{text}**" if a in bold else text
            else:
                text = rf"\textbf{{{text}}}" if a in bold else text
            if not full_seeds(res, a):  # over some cells' first seeds: not the agent's average
                text += " (partial)"
            cells.append(text)
        rows.append(["average" if fmt != "md" else "**average**", *cells])
    if fmt == "latex":
        return latex_table(["task", *agents], rows)
    return md_table(["task", *agents], rows)


def md_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _tex(s: str) -> str:
    return s.replace("_", r"\_").replace("%", r"\%").replace("&", r"\&").replace("@", "@")


def latex_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A booktabs tabular (needs \\usepackage{booktabs})."""
    cols = "l" + "r" * (len(headers) - 1)
    out = [
        rf"\begin{{tabular}}{{{cols}}}",
        r"\toprule",
        " & ".join(_tex(h) for h in headers) + r" \\",
        r"\midrule",
    ]
    for i, r in enumerate(rows):
        if r[0] == "average" and i == len(rows) - 1:
            out.append(r"\midrule")
        out.append(" & ".join([_tex(r[0]), *r[1:]]) + r" \\")
    out += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(out)


def latex_from_md(md: str) -> str:
    """A Markdown table (as :func:`md_table` writes it) as a booktabs tabular: ``±`` as
    ``$\\pm$``, ``**bold**`` as ``\\textbf``, ``†`` as ``\\dag``; every cell escaped like
    :func:`latex_table`'s first column."""
    lines = [x for x in md.strip().splitlines() if x.startswith("|")]
    cells = [[c.strip() for c in x.strip().strip("|").split("|")] for x in lines]
    if len(cells) < 2:
        return ""

    def tex(c: str) -> str:
        c = re.sub(r"\*\*([^*]+)\*\*", r"\\textbf{\1}", _tex(c).replace("±", r"$\pm$"))
        return c.replace("†", r"\dag{}")

    head, rows = cells[0], cells[2:]
    return latex_table(head, [[r[0].strip("*"), *(tex(c) for c in r[1:])] for r in rows])


def _iv(iv: Interval, runs: int) -> str:
    if runs < 2:
        return f"{iv.estimate:.1f} (1 run: no CI)"
    return f"{iv.estimate:.1f} [{iv.low:.1f}, {iv.high:.1f}]"


def aggregates_table(agg: Aggregates) -> str:
    rows = []
    for a, iv in agg.intervals.items():
        rows.append([a, *(_iv(iv[k], agg.runs[a]) for k in ("iqm", "mean", "median")),
                     f"{agg.runs[a]} × {len(agg.tasks)}"])  # fmt: skip
    for a, why in agg.left_out.items():
        rows.append([a, "—", "—", "—", why])
    return md_table(
        ["agent", "IQM [95 % CI]", "mean [95 % CI]", "median [95 % CI]", "runs × tasks"], rows
    )


def improvement_table(agg: Aggregates) -> str:
    ref = str(agg.reference)
    rows = []
    for a, p in agg.improvement.items():
        runs = (agg.runs[ref], agg.runs[a])
        ci = f"[{p.low:.2f}, {p.high:.2f}]" if min(runs) > 1 else "no CI (1 run)"
        rows.append(
            [f"{ref} > {a}", f"{p.estimate:.2f}", ci,
             f"{agg.p_values[a]:.3g}" if min(runs) >= MIN_RUNS_TO_COMPARE else "—",
             agg.verdict(a).split(":")[0]]
        )  # fmt: skip
    headers = ["comparison", f"P({ref} > other)", "95 % CI", "rank test p", "reading"]
    return md_table(headers, rows)


SEED_PAPER_SOURCE = "Seed paper"
"""How a reported score's source names the seed paper (the task registry's paper scores)."""


def _changed(entry: AgentEntry, task: str) -> Mapping[str, Any]:
    """The entry's overrides that change its Config on ``task`` (one that spells out the
    default changes nothing); its raw overrides where the agent's class cannot be imported."""
    if not entry.overrides:
        return {}
    card = load_card(entry.card)
    try:
        base = dataclasses.asdict(config_for(card, get_task(task)))
        mine = dataclasses.asdict(config_for(card, get_task(task), entry.overrides))
    except BenchError:
        return entry.overrides
    return {k: v for k, v in entry.overrides.items() if base.get(k) != mine.get(k)}


def reported_table(
    res: SuiteResults, seed_paper: bool | None = None
) -> tuple[str, list[str]] | None:
    """Reported scores of the suite's agents on its tasks: a Markdown table whose cells cite
    their sources as [n], and the numbered sources; None when nothing is reported.
    ``seed_paper``: True keeps only the seed paper's own numbers (its Table 2 / 5), False only
    everyone else's, None all of them."""

    if res.suite.reward_intervals != (None,):
        return None  # interval variants have no reported numbers
    sources: list[str] = []
    cells: dict[tuple[str, str], list[str]] = {}
    cols: list[str] = []
    tasks = [t for t in res.suite.tasks if t.id in res.tasks]
    for entry in res.suite.agents:
        card = load_card(entry.card)
        for t in tasks:
            if not entry.runs_on(t.id):
                continue
            for score, source in card.paper_scores(get_task(t.id), _changed(entry, t.id)):
                if seed_paper is not None and source.startswith(SEED_PAPER_SOURCE) != seed_paper:
                    continue
                if source not in sources:
                    sources.append(source)
                cells.setdefault((entry.id, t.id), []).append(
                    f"{_num(score)} [{sources.index(source) + 1}]"
                )
                if entry.id not in cols:
                    cols.append(entry.id)
    if not cells:
        return None
    rows = [[t.id, *(", ".join(cells.get((a, t.id), ["—"])) for a in cols)] for t in tasks]
    return md_table(["task", *cols], rows), [f"[{i + 1}] {s}" for i, s in enumerate(sources)]


def summary_csv(res: SuiteResults) -> str:
    """One row per (agent, task): seeds done / asked, final and best mean ± std."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["suite", "agent", "task", "seeds_done", "seeds_asked", "final_mean", "final_std",
                "best_mean", "best_std", "raw_returns", "stale", "rebuilt"])  # fmt: skip
    for t in res.tasks:
        for a in res.agents:
            c = res.cell(a, t)
            if c is None:
                continue
            f = c.stats("final") or ("", "")
            b = c.stats("best") or ("", "")
            w.writerow([res.suite.name, a, t, c.n, c.seeds_asked, *f, *b, c.raw, c.stale,
                        c.rebuilt])  # fmt: skip
    return buf.getvalue()


# ---------------------------------------------------------------------------- variants
def variant_groups(res: SuiteResults) -> tuple[str, list[tuple[str, list[tuple[str, str]]]]]:
    """The suite's reward variants side by side: (kind, [(dense task, [(column, task label)])]).

    Interval suites give one group per task with a column per reward-release interval; a suite
    holding a task and its delayed variant (``<task>-delayed``) gives a dense / delayed pair.
    Groups with nothing stored are left out; ``kind`` is "" when the suite has no variants."""
    s = res.suite
    groups: list[tuple[str, list[tuple[str, str]]]] = []
    if s.reward_intervals != (None,):
        kind = "interval"
        for t in s.tasks:
            cols = [
                ("dense" if k is None else f"k = {k}", task_label(t.id, k))
                for k in s.reward_intervals
            ]
            groups.append((t.id, cols))
    else:
        kind = "delayed"
        ids = {t.id for t in s.tasks}
        for t in s.tasks:
            spec = get_task(t.id)
            if spec.reward_transform is not None and spec.parent in ids:
                groups.append((str(spec.parent), [("dense", str(spec.parent)), ("delayed", t.id)]))
    if not groups:
        return "", []
    stored = [
        g for g in groups
        if any((c := res.cell(a, lab)) is not None and c.curves for a in res.agents for _, lab in g[1])
    ]  # fmt: skip
    return kind, stored


def reward_timing_controls(res: SuiteResults, columns: Sequence[tuple[str, str]]) -> str:
    """A line naming the agents of a variant table that read no per-step reward (their class's
    ``reward_timing_blind``): a change in their rows is seed noise or a change of code between
    their runs, not the reward's timing. Empty when there are none."""
    labels = [lab for _, lab in columns]
    entries = {e.id: e for e in res.suite.agents}
    blind = [a for a in res.agents if a in entries
             and agent_class(load_card(entries[a].card)).reward_timing_blind
             and any((c := res.cell(a, lab)) is not None and c.curves for lab in labels)]  # fmt: skip
    if not blind:
        return ""
    who = ", ".join(blind) + (" reads" if len(blind) == 1 else " read")
    return (f"{who} no per-step reward, at most each trajectory's total return, which "
            "these variants keep: a control, whose change is seed noise or a change of code "
            "between runs (their revisions: Provenance), not the reward's timing.")  # fmt: skip


def variant_table(
    res: SuiteResults, columns: Sequence[tuple[str, str]], which: str = "final", reps: int = 2000
) -> str:
    """Agent × variant table of one task: mean ± std over seeds, each variant's change from the
    first column in brackets (normalised points), and the complete seeds per agent; ``reps``
    bootstrap resamples for the change's interval."""
    asks = [len(res.suite.seeds_for(lab)) for _, lab in columns]
    rows = []
    for a in res.agents:
        cells: list[str] = []
        base: float | None = None
        done: set[int] = set()
        per_column = [0 if (c := res.cell(a, lab)) is None else c.n for _, lab in columns]
        for i, (_, lab) in enumerate(columns):
            c = res.cell(a, lab)
            if c is None or not c.n:
                cells.append("(incomplete)" if c is not None and c.curves else "—")
                continue
            m, sd = c.stats(which) or (0.0, 0.0)
            text = _mean_std(m, sd, c.n)
            if i == 0:
                base = m
            elif base is not None:
                text += f" ({m - base:+.1f})"
            cells.append(text + (" †" if c.outdated() else ""))
            done.add(c.n)
        if done or any(x != "—" for x in cells):
            if len(set(per_column)) == 1 and len(set(asks)) == 1:
                seeds = f"{per_column[0]} of {asks[0]}"
            else:  # each column's own count (an empty column is 0 of its seeds, not left out)
                seeds = " / ".join(f"{n} of {k}" for n, k in zip(per_column, asks, strict=True))
            rows.append([a, *cells, seeds, variant_change(res, a, columns, which, reps)])
    first, last = columns[0][0], columns[-1][0]
    return md_table(["agent", *(col for col, _ in columns), "seeds",
                     f"P({last} > {first}) [95 % CI]; rank test p"], rows)  # fmt: skip


def variant_change(
    res: SuiteResults,
    agent: str,
    columns: Sequence[tuple[str, str]],
    which: str = "final",
    reps: int = 2000,
) -> str:
    """Whether the last variant changes the agent's score from the first (delayed vs dense, the
    sparsest interval vs the densest): P(last > first) over its complete seeds with the 95 %
    bootstrap CI and the exact rank test's p; '—' with fewer than MIN_RUNS_TO_COMPARE seeds in
    either (the runs of the two variants are trained apart: an unpaired comparison)."""
    cells = [res.cell(agent, lab) for _, lab in (columns[0], columns[-1])]
    vals = [c.final if which == "final" else c.best for c in cells if c is not None]
    if len(vals) < 2 or min(len(v) for v in vals) < MIN_RUNS_TO_COMPARE:
        return "—"
    y, x = (np.array(sorted(v.values()), dtype=np.float64)[:, None] for v in vals)
    p = probability_of_improvement(x, y, reps=reps, seed=0)
    return f"{p.estimate:.2f} [{p.low:.2f}, {p.high:.2f}]; p {rank_test_p_value(x, y):.3g}"


def direction_tasks(res: SuiteResults) -> list[str]:
    """The suite's multi-direction tasks with a complete run of some agent."""
    return [t for t in res.tasks
            if any((c := res.cell(a, t)) is not None and c.by_direction for a in res.agents)]  # fmt: skip


def _direction_name(d: float) -> str:
    return {1.0: "forward (+1)", -1.0: "backward (−1)"}.get(d, f"direction {d:+g}")


def direction_table(res: SuiteResults, task: str) -> str:
    """Agent × direction table of one multi-direction task (final evaluation): each direction's
    score over its own episodes, mean ± std over seeds, then both together (the task's cell)."""
    asked = len(res.suite.seeds_for(task))
    directions = sorted({d for a in res.agents if (c := res.cell(a, task)) is not None
                         for d in c.by_direction}, reverse=True)  # fmt: skip
    rows = []
    for a in res.agents:
        c = res.cell(a, task)
        if c is None or not c.by_direction:
            continue
        cells = []
        for d in directions:
            vals = np.array(list(c.by_direction.get(d, {}).values()))
            s = summarize_seeds(vals) if len(vals) else None
            cells.append("—" if s is None else _mean_std(s.mean, s.std, s.n))
        m, sd = c.stats() or (0.0, 0.0)
        both = _mean_std(m, sd, c.n)
        rows.append([a, *cells, both + (" †" if c.outdated() else ""), f"{c.n} of {asked}"])
    raw = any(c.raw for a in res.agents if (c := res.cell(a, task)) is not None)
    names = [_direction_name(d) + (" (raw return)" if raw else "") for d in directions]
    headers = ["agent", *names, "both", "seeds"]
    return md_table(headers, rows)

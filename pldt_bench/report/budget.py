"""Choosing a training budget from learning curves (the ``budget-study`` suite, issue 13 §1).

A budget is read off a suite whose runs are evaluated at regular steps (every 1k updates):

- a **curve** is, per (agent, task), the mean and spread over seeds of the normalised score at
  every evaluation step that every seed has reached;
- a curve has **flattened** at step s when its last three evaluations up to s agree within the
  seeds' spread: the range of the three means is no larger than the mean of their seed standard
  deviations (sample std, ddof 1). With 2 seeds that spread is small-sample noisy; the test is
  what the issue asks for, not a significance test;
- the **medium level** of a medium-expert task is the mean normalised return of its medium
  component's data (``datasets/builds.json``, measured when the data was built); DT *clearly
  exceeds* it at step s when its mean minus its seed spread is above it.

``python -m pldt_bench.report.budget budget-study [--results DIR]`` prints the tables that
``docs/runner.md`` reads the chosen budget from.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pldt_bench.catalog import get_task
from pldt_bench.errors import BenchError
from pldt_bench.paths import catalog_dir
from pldt_bench.report.plots import _plt, _save
from pldt_bench.report.summary import eval_score
from pldt_bench.results import ResultsStore, RunRecords
from pldt_bench.runner.driver import stale_checksum
from pldt_bench.runner.runs import expand, load_suite, stored_runs

WINDOW = 3
"""Evaluations that must agree for a curve to count as flat (the issue's "last three")."""


@dataclass(frozen=True)
class Curve:
    """One agent's learning curve on one task: seed means and spreads per evaluation step."""

    agent: str
    task: str
    steps: tuple[int, ...]
    """Evaluation steps every seed has reached, ascending."""
    mean: tuple[float, ...]
    """Mean normalised score over seeds at each step."""
    std: tuple[float, ...]
    """Sample standard deviation over seeds (ddof 1; nan for one seed)."""
    n_seeds: int
    budget: int
    """The runs' training budget (updates)."""
    wall_s: float = math.nan
    """Mean over seeds of the wall seconds spent up to the last common step (training plus
    every evaluation), as the runs recorded them."""

    def at(self, step: int) -> tuple[float, float] | None:
        """(mean, std) at ``step``, if evaluated there."""
        if step not in self.steps:
            return None
        i = self.steps.index(step)
        return self.mean[i], self.std[i]


def curves(runs: Mapping[str, RunRecords]) -> dict[tuple[str, str], Curve]:
    """Learning curves of a suite's runs (keys 'agent/task/seedK'), by (agent, task)."""
    by_cell: dict[tuple[str, str], list[RunRecords]] = {}
    for key, rec in runs.items():
        agent, task, _ = key.split("/")
        by_cell.setdefault((agent, task), []).append(rec)
    out = {}
    for (agent, task), recs in sorted(by_cell.items()):
        per_seed = [{int(e["step"]): eval_score(e) for e in r.evals} for r in recs]
        common = sorted(set.intersection(*(set(s) for s in per_seed)))
        if not common:
            continue
        values = np.array([[s[t] for t in common] for s in per_seed])  # (seeds, steps)
        std = values.std(axis=0, ddof=1) if len(recs) > 1 else np.full(len(common), math.nan)
        budget = max(int(e.get("steps", 0)) for r in recs for e in r.evals)
        wall = [_wall_s(r, common[-1]) for r in recs]
        out[(agent, task)] = Curve(
            agent, task, tuple(common), tuple(values.mean(axis=0)), tuple(std), len(recs), budget,
            float(np.mean(wall)),
        )  # fmt: skip
    return out


def suite_runs(store: ResultsStore, name: str | Path) -> tuple[dict[str, RunRecords], str]:
    """The suite's stored runs that are its runs now — in its grid, at its configuration,
    trained on the data the cards pin — and what else the store holds ('' if nothing): a
    curve must not mix a run of an old configuration into the seeds of the current one."""
    suite = load_suite(name)
    grid = {spec.key: spec for spec in expand(suite)}
    stored = stored_runs(store, suite.name, list(grid.values()))
    runs, why = {}, {}
    for key, rec in stored.items():
        spec = grid.get(key)
        if spec is None:
            why[key] = "not in the suite"
        elif rec.config_hash not in (None, spec.config_hash):
            why[key] = "another configuration"
        elif stale_checksum(store, spec, rec):
            why[key] = "data rebuilt since"
        else:
            runs[key] = rec
    return runs, "; ".join(f"{k} ({w})" for k, w in sorted(why.items()))


def _wall_s(rec: RunRecords, step: int) -> float:
    """Wall time of the run up to ``step``: its recorded ``train_wall_time`` there, which the
    trainer takes after that step's evaluation, so every evaluation up to it is in it (nan if
    not recorded)."""
    try:
        return float(next(e for e in rec.evals if int(e["step"]) == step)["train_wall_time"])
    except (StopIteration, KeyError, TypeError, ValueError):
        return math.nan


def flat_at(curve: Curve, i: int, window: int = WINDOW) -> bool:
    """Whether the ``window`` evaluations ending at index ``i`` agree within the seeds' spread."""
    if i + 1 < window or curve.n_seeds < 2:
        return False
    means = curve.mean[i + 1 - window : i + 1]
    spread = float(np.mean(curve.std[i + 1 - window : i + 1]))
    return max(means) - min(means) <= spread


def first_flat(curve: Curve, window: int = WINDOW) -> int | None:
    """The first evaluation step at which the curve has flattened, or None."""
    for i, step in enumerate(curve.steps):
        if flat_at(curve, i, window):
            return step
    return None


def medium_level(task_id: str, builds: Mapping[str, object] | None = None) -> float | None:
    """Mean normalised return of the medium data inside a medium-expert task's dataset (None for
    other tasks, or when its build was not recorded)."""
    if not task_id.endswith("-medium-expert"):
        return None
    medium = task_id.removesuffix("-expert")
    dataset = get_task(medium).dataset_id
    if builds is None:
        path = catalog_dir("datasets") / "builds.json"
        builds = json.loads(path.read_text(encoding="utf-8")).get("datasets", {})
    entry = builds.get(dataset) if builds else None
    value = entry.get("normalised_mean") if isinstance(entry, Mapping) else None
    return float(value) if isinstance(value, int | float) else None


def clearly_above(curve: Curve, level: float) -> int | None:
    """The first step at which mean − seed spread exceeds ``level``, or None."""
    for m, s, step in zip(curve.mean, curve.std, curve.steps, strict=True):
        if not math.isnan(s) and m - s > level:
            return step
    return None


def _cell(m: float, s: float) -> str:
    return f"{m:.1f}" if math.isnan(s) else f"{m:.1f} ± {s:.1f}"


def curve_table(cs: Mapping[tuple[str, str], Curve], task: str, agents: Sequence[str]) -> str:
    """Markdown: one row per evaluation step, one column per agent (mean ± seed std); a flat
    window's end is marked ▪."""
    rows = [c for a in agents if (c := cs.get((a, task))) is not None]
    steps = sorted({s for c in rows for s in c.steps})
    lines = [
        "| updates | " + " | ".join(c.agent for c in rows) + " |",
        "|---" * (len(rows) + 1) + "|",
    ]
    for step in steps:
        cells = []
        for c in rows:
            v = c.at(step)
            flat = v is not None and flat_at(c, c.steps.index(step))
            cells.append("" if v is None else _cell(*v) + (" ▪" if flat else ""))
        lines.append(f"| {step:,} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def summary_table(cs: Mapping[tuple[str, str], Curve], agents: Sequence[str]) -> str:
    """Markdown: per agent and task, seeds, evaluations stored / budget, first flat step, and
    (medium-expert tasks) the medium level and the first step clearly above it."""
    lines = [
        "| agent | task | seeds | evaluated to | wall s per run | first flat | medium level "
        "| first clearly above |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (agent, task), c in sorted(cs.items(), key=lambda kv: (agents.index(kv[0][0]), kv[0][1])):
        flat = first_flat(c)
        level = medium_level(task)
        above = clearly_above(c, level) if level is not None else None
        lines.append(
            f"| {agent} | {task} | {c.n_seeds} | {c.steps[-1]:,} / {c.budget:,} | "
            f"{c.wall_s:,.0f} | "
            f"{'—' if flat is None else f'{flat:,}'} | "
            f"{'' if level is None else f'{level:.1f}'} | "
            f"{'' if level is None else ('—' if above is None else f'{above:,}')} |"
        )
    return "\n".join(lines)


def budget_plot(cs: Mapping[tuple[str, str], Curve], agents: Sequence[str], path: Path) -> Path:
    """One panel per task: each agent's seed mean (line) with ± one seed std (band), the end of
    each flat window marked (filled marker), and the medium level of a medium-expert task
    (dashed). x is updates, so agents with longer budgets (BC) simply run further right."""

    plt = _plt()
    tasks = list(dict.fromkeys(t for _, t in cs))
    fig, axes = plt.subplots(
        1, len(tasks), figsize=(max(4.8 * len(tasks), 7.5), 4.2), squeeze=False, sharey=False
    )
    cmap = plt.get_cmap("tab10")
    styles = {a: ("-" if "2x" not in a else "--") for a in agents}
    for ax, task in zip(axes[0], tasks, strict=True):
        for i, agent in enumerate(agents):
            c = cs.get((agent, task))
            if c is None:
                continue
            x, m = np.array(c.steps), np.array(c.mean)
            sd = np.nan_to_num(np.array(c.std))
            color = cmap(i % 10)
            ax.plot(x, m, styles[agent], color=color, label=agent, lw=1.5)
            ax.fill_between(x, m - sd, m + sd, color=color, alpha=0.12, lw=0)
            flat = [j for j in range(len(x)) if flat_at(c, j)]
            ax.plot(x[flat], m[flat], "o", color=color, ms=4)
        level = medium_level(task)
        if level is not None:
            ax.axhline(level, color="grey", ls=":", lw=1.2, label="medium level (data)")
        ax.set_title(task)
        ax.set_xlabel("updates")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("normalised score (mean ± std over seeds)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    seen = dict(zip(labels, handles, strict=True))
    for ax in axes[0][1:]:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            seen.setdefault(lab, h)
    fig.legend(seen.values(), seen.keys(), loc="lower center", ncol=min(5, len(seen)),
               fontsize=8, frameon=False)  # fmt: skip
    fig.suptitle("budget study: a dot ends three evaluations that agree within the seeds' spread",
                 fontsize=10)  # fmt: skip
    fig.tight_layout(rect=(0, 0.1, 1, 0.95))
    path.parent.mkdir(parents=True, exist_ok=True)
    _save(fig, path)
    plt.close(fig)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m pldt_bench.report.budget",
        description="Learning-curve tables of a suite evaluated at regular steps: seed means and "
        "spreads, where each curve flattens, and where it clears the medium level.",
    )
    p.add_argument(
        "suite", help="suite name or TOML file whose results to read (e.g. budget-study)"
    )
    p.add_argument("--results", default="results", help="results root (default: results)")
    p.add_argument("--plot", help="also draw the curves into this PNG file")
    args = p.parse_args(argv)
    try:
        store = ResultsStore(Path(args.results))
        runs, left_out = suite_runs(store, args.suite)
        if not runs:
            raise BenchError(f"no results for suite {args.suite!r} under {args.results}")
        cs = curves(runs)
        agents = list(dict.fromkeys(a for a, _ in cs))
        n = sum(len(r.evals) for r in runs.values())
        print(
            f"Generated by `python -m pldt_bench.report.budget {args.suite}` from {n} stored "
            f"evaluations of {len(runs)} runs; normalised scores, mean ± std over seeds "
            "(ddof 1); ▪ ends three evaluations that agree within the seeds' spread."
            + (f" Left out: {left_out}." if left_out else "")
            + "\n"
        )
        print(summary_table(cs, agents))
        for task in dict.fromkeys(t for _, t in cs):
            print(f"\n### {task}\n")
            print(curve_table(cs, task, agents))
        if args.plot:
            print(f"\nplot: {budget_plot(cs, agents, Path(args.plot))}")
    except BenchError as e:
        print(f"pldt-bench: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `... | head`: the reader left; say nothing more
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

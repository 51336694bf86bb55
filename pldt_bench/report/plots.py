"""PNG plots of a suite's results (matplotlib, Agg backend: no display needed).

- ``learning_curves.png``: score vs update step (or fraction of each agent's budget when the
  budgets differ by more than 2x) per task, mean over seeds with a spread band;
- ``aggregates.png``: IQM / mean / median with their 95 % bootstrap CIs per agent (rliable's
  interval-estimate plot);
- ``performance_profile.png``: fraction of runs × tasks scoring above each threshold (rliable's
  run-score profile, computed by :func:`pldt_bench.scoring.performance_profile`), τ up to the
  best run's score.

An agent a summary figure cannot show (no complete run on some task) is named under it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from pldt_bench.report.summary import Aggregates, SuiteResults, score_matrix
from pldt_bench.scoring import performance_profile


def _plt():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> None:
    """PNG into a temporary file, then renamed over `path`: a reader never sees half a figure."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        fig.savefig(tmp, dpi=110, format="png")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


_STYLES = ("-", "--", "-.", ":")


def _colors(agents: list[str]) -> dict[str, object]:
    plt = _plt()
    cmap = plt.get_cmap("tab10")
    return {a: cmap(i % 10) for i, a in enumerate(agents)}


def _budgets(res: SuiteResults) -> dict[str, int]:
    """agent → its update budget: the last evaluated step of its longest stored curve."""
    out: dict[str, int] = {}
    for (a, _), c in res.cells.items():
        for cur in c.curves.values():
            if cur:
                out[a] = max(out.get(a, 0), max(s for s, _ in cur))
    return out


def _k(n: int) -> str:
    """2500 → '2.5k', 20000 → '20k', 300 → '300'."""
    return f"{n / 1000:g}k" if n >= 1000 and n % 100 == 0 else str(n)


def learning_curves(res: SuiteResults, path: Path) -> Path | None:
    """One panel per task: every agent's mean score over the seeds evaluated at each step (line)
    and its spread (band: ±1 std over seeds; min-max with 2 seeds). When the agents' update budgets differ by more
    than 2x, x is the fraction of each agent's own budget (so a 10k-update agent does not
    squeeze 2.5k-update agents into a quarter of the axis); otherwise x is the update step.
    An agent with no curve on any task is named in a note under the figure."""
    plt = _plt()
    from matplotlib.ticker import FuncFormatter

    tasks = [t for t in res.tasks if any(c.curves for (a, tt), c in res.cells.items() if tt == t)]
    if not tasks:
        return None
    budgets = _budgets(res)
    relative = bool(budgets) and max(budgets.values()) > 2 * min(budgets.values())
    ncols = min(3, len(tasks))
    nrows = -(-len(tasks) // ncols)
    many = len(res.agents) > 5
    fig, axes = plt.subplots(nrows, ncols, figsize=((6.0 if many else 4.6) * ncols, (4.4 if many else 3.2) * nrows),
                             squeeze=False)  # fmt: skip
    colors = _colors(res.agents)
    styles = {a: _STYLES[(i // 10 + i) % len(_STYLES)] if many else "-"
              for i, a in enumerate(res.agents)}  # fmt: skip
    drawn: set[str] = set()
    for ax, t in zip(axes.flat, tasks, strict=False):
        for a in res.agents:
            c = res.cell(a, t)
            if c is None or not c.curves:
                continue
            # Every evaluated step, over the seeds evaluated there (a seed still running
            # shortens no other seed's curve).
            steps = sorted(set().union(*(set(s for s, _ in cur) for cur in c.curves.values())))
            if not steps:
                continue
            per = [[dict(cur)[s] for cur in c.curves.values() if s in dict(cur)] for s in steps]
            m = np.array([np.mean(v) for v in per])
            if len(c.curves) == 2:
                lo, hi = np.array([min(v) for v in per]), np.array([max(v) for v in per])
            else:
                sd = np.array([np.std(v) for v in per])
                lo, hi = m - sd, m + sd
            x = np.array(steps, dtype=float) / (budgets[a] if relative else 1)
            ax.plot(
                x, m, label=a, color=colors[a], ls=styles[a], marker="o", markersize=2.5, lw=1.4
            )
            ax.fill_between(x, lo, hi, color=colors[a], alpha=0.1 if many else 0.15, lw=0)
            drawn.add(a)
        raw = any(c.raw for (a, tt), c in res.cells.items() if tt == t)
        ax.set_title(t, fontsize=10)
        ax.set_xlabel("fraction of the agent's update budget" if relative else "update step")
        ax.set_ylabel("return" if raw else "normalised score")
        ax.grid(alpha=0.3)
        if not relative:  # 10000 12500 15000 run into each other; 10k 12.5k 15k do not
            ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: _k(int(v)) if v else "0"))
    for ax in list(axes.flat)[len(tasks) :]:
        ax.axis("off")
    seen: dict[str, object] = {}  # every agent drawn anywhere, not only in the first panel
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            seen.setdefault(label, handle)
    labels = [a for a in res.agents if a in seen]
    names = [f"{a} ({_k(budgets[a])} updates)" if relative else a for a in labels]
    ncol = min(len(labels), 4 if many else 6)
    fig.legend([seen[a] for a in labels], names, loc="lower center", ncol=ncol, frameon=False,
               fontsize=9)  # fmt: skip
    missing = [a for a in res.agents if a not in drawn]
    note = f"no stored evaluation, not drawn: {', '.join(missing)}" if missing else ""
    if note:
        fig.text(0.5, 0.005, note, ha="center", va="bottom", fontsize=8, color="0.3")
    seeds = {len(c.curves) for c in res.cells.values() if c.curves}
    band = "min-max over 2 seeds" if seeds == {2} else "±1 std over seeds"
    fig.suptitle(f"{res.suite.name}: learning curves (mean over seeds, band {band})", fontsize=11)
    rows_legend = -(-len(labels) // max(ncol, 1))
    bottom = (0.035 * rows_legend + (0.03 if note else 0.0) + 0.02) * (2 / (nrows + 1))
    fig.tight_layout(rect=(0, min(bottom * 1.6, 0.3), 1, 0.95))
    _save(fig, path)
    plt.close(fig)
    return path


def _left_out_note(fig: Any, agg: Aggregates, drawn: list[str]) -> None:
    """Name every agent of the suite that a summary figure leaves out, and why."""
    left = {a: why for a, why in agg.left_out.items() if a not in drawn}
    if left:
        text = "not shown: " + "; ".join(f"{a} ({why})" for a, why in left.items())
        fig.text(0.5, 0.005, text, ha="center", va="bottom", fontsize=8, color="0.3", wrap=True)


def aggregate_plot(agg: Aggregates, path: Path) -> Path | None:
    """IQM / mean / median per agent: the 95 % CI as a bar, the estimate as a black tick, and
    the estimate with its interval written beside each bar."""
    plt = _plt()
    agents = list(agg.intervals)
    if not agents:
        return None
    colors = _colors(agents)
    extra = 0.35 if agg.left_out else 0.0
    fig, axes = plt.subplots(1, 3, figsize=(12, 0.6 * len(agents) + 1.5 + extra), sharey=True)
    right = max(iv[m].high for iv in agg.intervals.values() for m in ("iqm", "mean", "median"))
    left = min(iv[m].low for iv in agg.intervals.values() for m in ("iqm", "mean", "median"))
    span = max(right - left, 1.0)
    for ax, metric in zip(axes, ("iqm", "mean", "median"), strict=True):
        for i, a in enumerate(agents):
            iv = agg.intervals[a][metric]
            ax.barh(i, max(iv.high - iv.low, span * 0.004), left=iv.low, height=0.6,
                    color=colors[a], alpha=0.75)  # fmt: skip
            ax.plot([iv.estimate, iv.estimate], [i - 0.3, i + 0.3], color="black", lw=1.5)
            label = (f"{iv.estimate:.1f}" if agg.runs.get(a, 0) < 2
                     else f"{iv.estimate:.1f} [{iv.low:.1f}, {iv.high:.1f}]")  # fmt: skip
            ax.text(iv.high + span * 0.02, i, label, va="center", fontsize=7.5)
        ax.set_xlim(left - span * 0.05, right + span * 0.55)
        ax.set_title(metric.upper() if metric == "iqm" else metric.capitalize())
        ax.set_xlabel("normalised score")
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(range(len(agents)), agents)
    axes[0].invert_yaxis()  # the suite's first agent on top, as in the tables
    fig.suptitle(
        f"95 % stratified-bootstrap CIs over {len(agg.tasks)} tasks (rliable)", fontsize=10
    )
    _left_out_note(fig, agg, agents)
    fig.tight_layout(rect=(0, 0.06 if agg.left_out else 0, 1, 1))
    _save(fig, path)
    plt.close(fig)
    return path


def profile_plot(res: SuiteResults, agg: Aggregates, path: Path) -> Path | None:
    """Fraction of runs × tasks scoring above τ, for τ from the lowest to the best score of any
    run (not to 100 when every score is far below it)."""
    plt = _plt()
    mats = {a: m for a in agg.intervals if (m := score_matrix(res, a, list(agg.tasks))) is not None}
    if not mats:
        return None
    hi = max(float(m.max()) for m in mats.values())
    lo = min(0.0, min(float(m.min()) for m in mats.values()))
    hi = hi + 0.02 * max(hi - lo, 1.0)  # the best run's step down stays visible
    thresholds = np.linspace(lo, hi, 201)
    colors = _colors(list(mats))
    fig, ax = plt.subplots(figsize=(6, 3.9 if agg.left_out else 3.6))
    for i, (a, m) in enumerate(mats.items()):
        ax.plot(thresholds, performance_profile(m, thresholds), label=a, color=colors[a],
                ls=_STYLES[i // 10 % len(_STYLES)] if len(mats) <= 10 else _STYLES[i % 4])  # fmt: skip
    ax.set_xlim(lo, hi)
    ax.set_xlabel("normalised score τ")
    ax.set_ylabel("fraction of runs with score > τ")
    ax.set_title("performance profile (final evaluation)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(frameon=False, fontsize=8)
    _left_out_note(fig, agg, list(mats))
    fig.tight_layout(rect=(0, 0.07 if agg.left_out else 0, 1, 1))
    _save(fig, path)
    plt.close(fig)
    return path


FIGURES = ("learning_curves", "aggregates", "performance_profile")
"""The figures of a suite's results, by file stem."""


def draw_figures(
    res: SuiteResults, agg: Aggregates, folder: Path, prefix: str = ""
) -> dict[str, Path | None]:
    """Every figure of :data:`FIGURES` as ``folder/<prefix><stem>.png``; None for a figure the
    results cannot draw (no curves, no intervals)."""
    draw = {
        "learning_curves": lambda p: learning_curves(res, p),
        "aggregates": lambda p: aggregate_plot(agg, p),
        "performance_profile": lambda p: profile_plot(res, agg, p),
    }
    return {stem: draw[stem](folder / f"{prefix}{stem}.png") for stem in FIGURES}

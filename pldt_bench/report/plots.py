"""PNG plots of a suite's results (matplotlib, Agg backend: no display needed).

- ``learning_curves.png``: score vs update step per task, mean over seeds with a ±1 std band;
- ``aggregates.png``: IQM / mean / median with their 95 % bootstrap CIs per agent (rliable's
  interval-estimate plot);
- ``performance_profile.png``: fraction of runs × tasks scoring above each threshold (rliable's
  run-score profile, computed by :func:`pldt_bench.scoring.performance_profile`).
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


def _colors(agents: list[str]) -> dict[str, object]:
    plt = _plt()
    cmap = plt.get_cmap("tab10")
    return {a: cmap(i % 10) for i, a in enumerate(agents)}


def learning_curves(res: SuiteResults, path: Path) -> Path | None:
    plt = _plt()
    tasks = [t for t in res.tasks if any(c.curves for (a, tt), c in res.cells.items() if tt == t)]
    if not tasks:
        return None
    ncols = min(3, len(tasks))
    nrows = -(-len(tasks) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 3.2 * nrows), squeeze=False)
    colors = _colors(res.agents)
    for ax, t in zip(axes.flat, tasks, strict=False):
        for a in res.agents:
            c = res.cell(a, t)
            if c is None or not c.curves:
                continue
            steps = sorted(set.intersection(*(set(s for s, _ in cur) for cur in c.curves.values())))
            if not steps:
                continue
            vals = np.array(
                [[dict(cur)[s] for s in steps] for cur in c.curves.values()]
            )  # (seeds, steps)
            m, sd = vals.mean(0), vals.std(0)
            ax.plot(steps, m, label=a, color=colors[a], marker="o", markersize=3)
            ax.fill_between(steps, m - sd, m + sd, color=colors[a], alpha=0.2)
        raw = any(c.raw for (a, tt), c in res.cells.items() if tt == t)
        ax.set_title(t, fontsize=10)
        ax.set_xlabel("update step")
        ax.set_ylabel("return" if raw else "normalised score")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(tasks) :]:
        ax.axis("off")
    seen: dict[str, object] = {}  # every agent drawn anywhere, not only in the first panel
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            seen.setdefault(label, handle)
    labels = [a for a in res.agents if a in seen]
    fig.legend([seen[a] for a in labels], labels, loc="lower center",
               ncol=min(len(labels), 6), frameon=False)  # fmt: skip
    fig.suptitle(f"{res.suite.name}: learning curves (mean ± std over seeds)", fontsize=11)
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    _save(fig, path)
    plt.close(fig)
    return path


def aggregate_plot(agg: Aggregates, path: Path) -> Path | None:
    plt = _plt()
    agents = list(agg.intervals)
    if not agents:
        return None
    colors = _colors(agents)
    fig, axes = plt.subplots(1, 3, figsize=(11, 0.6 * len(agents) + 1.4), sharey=True)
    for ax, metric in zip(axes, ("iqm", "mean", "median"), strict=True):
        for i, a in enumerate(agents):
            iv = agg.intervals[a][metric]
            ax.barh(i, iv.high - iv.low, left=iv.low, height=0.6, color=colors[a], alpha=0.75)
            ax.plot([iv.estimate, iv.estimate], [i - 0.3, i + 0.3], color="black", lw=1.5)
        ax.set_title(metric.upper() if metric == "iqm" else metric.capitalize())
        ax.set_xlabel("normalised score")
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(range(len(agents)), agents)
    fig.suptitle(
        f"95 % stratified-bootstrap CIs over {len(agg.tasks)} tasks (rliable)", fontsize=10
    )
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return path


def profile_plot(res: SuiteResults, agg: Aggregates, path: Path) -> Path | None:
    plt = _plt()
    mats = {a: m for a in agg.intervals if (m := score_matrix(res, a, list(agg.tasks))) is not None}
    if not mats:
        return None
    hi = max(100.0, max(float(m.max()) for m in mats.values()))
    lo = min(0.0, min(float(m.min()) for m in mats.values()))
    thresholds = np.linspace(lo, hi, 101)
    colors = _colors(list(mats))
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for a, m in mats.items():
        ax.plot(thresholds, performance_profile(m, thresholds), label=a, color=colors[a])
    ax.set_xlabel("normalised score τ")
    ax.set_ylabel("fraction of runs with score > τ")
    ax.set_title("performance profile (final evaluation)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(frameon=False, fontsize=8)
    fig.tight_layout()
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

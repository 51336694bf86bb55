"""Reports: a suite's stored results as comparison tables (Markdown, CSV, LaTeX), rliable
statistics and plots; ``leaderboard.md`` from the committed results.

Everything here reads the results store only, so any report can be rebuilt from a clean
clone: ``pldt-bench report SUITE`` and ``pldt-bench leaderboard``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from pldt_bench.catalog import get_task
from pldt_bench.catalog.agents import load_card
from pldt_bench.catalog.suites import Suite
from pldt_bench.errors import BenchError
from pldt_bench.io import atomic_write_text
from pldt_bench.report.plots import draw_figures
from pldt_bench.report.summary import Aggregates, SuiteResults, aggregates, collect
from pldt_bench.report.tables import (
    WHICH,
    aggregates_table,
    direction_table,
    direction_tasks,
    improvement_table,
    latex_from_md,
    md_table,
    reported_table,
    reward_timing_controls,
    score_table,
    summary_csv,
    variant_groups,
    variant_table,
)
from pldt_bench.results import ResultsStore
from pldt_bench.runner.progress import fmt_seconds
from pldt_bench.runner.runs import RunSpec, expand, stored_runs

FORMATS = ("md", "csv", "latex")


def model_summary(config: Mapping[str, Any]) -> str:
    """'K 20, 2 × 64-d, 1 head, K′ 5, batch 32, lr 3e-4' from an agent's resolved Config."""
    parts = []
    if "n_embd" in config:
        parts.append(
            f"K {config.get('context')}, {config.get('n_layer')} × {config.get('n_embd')}-d, {config.get('n_head')} head"
        )
        if "prompt_length" in config and config.get("use_prompt", True):
            parts.append(f"K′ {config['prompt_length']}")
    elif "hidden_dim" in config:
        parts.append(f"MLP {config.get('n_hidden_layers')} × {config.get('hidden_dim')}")
    if "batch_size" in config:
        parts.append(f"batch {config['batch_size']}")
    for k in ("lr", "q_lr", "policy_lr"):
        if k in config:
            parts.append(f"{k} {config[k]:g}")
    if "warmup_steps" in config:
        parts.append(f"warm-up {config['warmup_steps']}")
    return ", ".join(parts)


IMPROVEMENT_TEXT = (
    "P(X > Y): the chance that a run of X scores above a run of Y on the same task (ties count "
    "half), averaged over tasks (rliable's probability of improvement), with its 95 % "
    "stratified-bootstrap CI; p: an exact stratified rank (permutation) test of the same P. A "
    "reading names a winner only when the CI is off 0.5 and p ≤ 0.05 (docs/runner.md, "
    '"Claims").'
)


def variant_text(spec: RunSpec) -> str:
    """'extractor = none, prompt_window = first': the settings that make a suite entry a variant
    of its card's method (the card's ``variant_fields`` set to another value), beyond the
    prompt length the model summary shows as K′."""
    try:
        names = load_card(spec.card).variant_settings(spec.task(), spec.overrides)
    except BenchError:
        return ""
    value = {True: "true", False: "false"}
    return ", ".join(f"{k} = {value.get(v, v) if isinstance(v, bool) else v}"
                     for k in names if k != "prompt_length"
                     for v in [spec.config.get(k, spec.overrides[k])])  # fmt: skip


def budget_table(res: SuiteResults) -> str:
    """Per agent: updates, evaluations, model, stated and measured cost."""

    first: dict[str, RunSpec] = {}
    for spec in expand(res.suite):
        first.setdefault(spec.agent_id, spec)
    rows = []
    for a in res.agents:
        r = first.get(a)
        if r is None:  # a user agent found only in the store
            head = next((h for k, h in res.headers.items() if k.startswith(a + "/")), None)
            if head is None:
                continue
            cfg, train = head.get("config", {}), head.get("train", {})
            stated = "—"
        else:
            cfg, train = r.config, {"steps": r.train.steps, "eval_every": r.train.eval_every,
                                    "eval_episodes": r.train.eval_episodes}  # fmt: skip
            entry = res.suite.agent(a)
            stated = "—" if entry.ms_per_step is None else f"{entry.ms_per_step:g} ms/step"
        secs = [
            s
            for t in res.tasks
            if (c := res.cell(a, t)) is not None
            for s in c.train_seconds.values()
        ]
        measured = (f"{fmt_seconds(sum(secs) / len(secs))} per run ({len(secs)} run{'s' * (len(secs) > 1)})"
                    if secs else "—")  # fmt: skip
        every = train.get("eval_every") or train.get("steps")
        episodes = f"every {every}, {train.get('eval_episodes')} episodes"
        multi = [t.id for t in res.suite.tasks if len(get_task(t.id).directions) > 1
                 and (r is None or res.suite.agent(a).runs_on(t.id))]  # fmt: skip
        if multi:  # each evaluation runs every direction (Cheetah-dir: forward and backward)
            episodes += f" per direction on {', '.join(multi)}"
        model = model_summary(cfg)
        if r is not None and (variant := variant_text(r)):
            model += f"; {variant}"
        rows.append([a, f"{train.get('steps')}", episodes, model, stated, measured])
    return md_table(
        [
            "agent",
            "updates",
            "evaluation",
            "model and optimiser",
            "stated cost",
            "measured wall time",
        ],
        rows,
    )


def notes(res: SuiteResults) -> list[str]:
    """Plain statements about what is missing or odd in the results."""
    out = []
    for (a, t), c in res.cells.items():
        if c.n < c.seeds_asked and (c.n or c.curves):
            if c.outdated():  # not complete by what the suite trains now: `run` redoes them
                out.append(f"{a} on {t}: {c.n} of {c.seeds_asked} seeds finished (†, see below)")
            else:
                out.append(
                    f"{a} on {t}: {c.n} of {c.seeds_asked} seeds complete"
                    + (" (others still running or interrupted)" if c.curves else "")
                )
        elif c.n == 0 and a in [x.id for x in res.suite.agents]:
            out.append(f"{a} on {t}: no results yet")
        if c.outdated():
            out.append(f"{a} on {t} (†): {c.outdated()}")
    if res.not_run:
        out.append(f"not run yet, left out of these tables: {', '.join(res.not_run)}")
    evals: dict[str, int] = {}
    for spec in expand(res.suite):
        every = spec.train.eval_every or spec.train.steps
        evals.setdefault(spec.agent_id, -(-spec.train.steps // every))
    if len(set(evals.values())) > 1:
        counts = ", ".join(f"{a} {n}" for a, n in evals.items())
        out.append("Best evaluation is each run's highest over its evaluations, so an agent "
                   f"evaluated more often has more chances to score high: evaluations per run "
                   f"{counts}.")  # fmt: skip
    mine = {t.id for t in res.suite.tasks}
    for entry in res.suite.agents:
        if entry.tasks:
            out.append(f"{entry.id} runs on {', '.join(entry.tasks)} only (its entry's tasks; "
                       "n/a elsewhere)")  # fmt: skip
        if entry.runs_from is not None:
            source = entry.runs_from.agent(entry.id)
            there = [t.id for t in entry.runs_from.tasks
                     if t.id in mine and entry.runs_on(t.id) and source.runs_on(t.id)]  # fmt: skip
            if there:
                out.append(
                    f"{entry.id} on {', '.join(there)}: the runs of suite {entry.runs_from.name} "
                    "(a shared arm: the same configuration, trained and stored once)"
                )
    return out


VARIANT_HEADINGS = {
    "interval": (
        "Score vs reward-release interval (final evaluation)",
        "Reward released every k steps and at the episode's end (k = 1 is the dense task itself: "
        "the column 'dense'), in the data and "
        "in the environment; the score is the normalised true return, mean ± std over seeds; "
        "in brackets the change from the first column, in normalised points. The last column: "
        "whether the sparsest interval changes the agent's score, P(sparsest > densest) over "
        "the complete seeds (runs trained apart) with its 95 % bootstrap CI and the exact rank "
        "test's p (3 seeds each at least; a description, not a claim: one test per agent).",
    ),
    "delayed": (
        "Dense vs delayed reward (final evaluation)",
        "Delayed: all of an episode's reward at its last step, in the data and in the "
        "environment; the score is the normalised true (dense) return, mean ± std over seeds; in "
        "brackets the change from dense, in normalised points. The last column: whether delayed "
        "rewards change the agent's score, P(delayed > dense) over the complete seeds (runs "
        "trained apart) with its 95 % bootstrap CI and the exact rank test's p (3 seeds each at "
        "least; a description, not a claim: one test per agent).",
    ),
}


DIRECTION_HEADING = (
    "Per direction (final evaluation)",
    "A multi-direction task's score is the mean over its directions' episodes (the same number "
    "each), every episode normalised by its own direction's references. Here each direction is "
    "shown alone: mean ± std over seeds of that direction's episodes.",
)


def direction_section(res: SuiteResults, h: str = "#") -> list[str]:
    """Markdown lines of the per-direction tables (one per multi-direction task)."""
    tasks = direction_tasks(res)
    if not tasks:
        return []
    title, text = DIRECTION_HEADING
    lines = [f"{h}# {title}", "", text, ""]
    for task in tasks:
        lines += [f"**{task}**", "", direction_table(res, task), ""]
    return lines


def variant_section(res: SuiteResults, h: str = "#", reps: int = 2000) -> list[str]:
    """Markdown lines of the reward-variant tables (one per task); none without variants."""
    kind, groups = variant_groups(res)
    if not groups:
        return []
    title, text = VARIANT_HEADINGS[kind]
    lines = [f"{h}# {title}", "", text, ""]
    for task, cols in groups:
        lines += [f"**{task}**", "", variant_table(res, cols, reps=reps), ""]
        if control := reward_timing_controls(res, cols):
            lines += [control, ""]
    return lines


REPORTED = {
    True: (
        "The seed paper's own numbers — reported, not measured here",
        "The seed paper's tables (Table 2 on D4RL's v2 MuJoCo environments and datasets, Table 5 "
        "on Atari) for these tasks and agents, at its authors' budgets on a GPU: far more updates "
        "than any run above. They are the scale of what the paper saw, not a column to compare "
        "the measured tables with. An ablation or prompt variant of an agent has no column here: "
        "the paper's numbers are the method's as published.",
    ),
    False: (
        "Reported by others — not measured here",
        "Published numbers for the same task names (agent cards, task registry). They were "
        "measured on other environment versions (D4RL's v2 MuJoCo), other data and far larger "
        "budgets: context, not a column to compare the tables above with.",
    ),
}
"""The two tables of reported scores: the seed paper's own (its Table 2), then everyone else's."""


def render_markdown(
    res: SuiteResults, agg: Aggregates | None, *, heading: int = 1, plots: Sequence[str] = ()
) -> str:
    h = "#" * heading
    s = res.suite
    lines = [f"{h} Suite `{s.name}`", ""]
    if s.description:
        lines += [s.description, ""]
    seeds = s.seeds_text()
    lines += [
        f"Seeds {seeds}; {res.n_evals} evaluations stored"
        + (f", the latest {res.latest}" if res.latest else "") + ".",
        "Scores are normalised (100 × (R − random) / (expert − random), each task's references: "
        "D4RL's where it has them, else measured here, `envs/*.toml`) unless marked raw; mean ± "
        "std over seeds (population std).",
        "",
        f"{h}# Budget",
        "",
        budget_table(res),
        "",
    ]  # fmt: skip
    for which in ("final", "best"):
        lines += [f"{h}# {WHICH[which]}", "", score_table(res, which), ""]
    lines += variant_section(res, h, reps=2000 if agg is None else agg.reps)
    lines += direction_section(res, h)
    if agg is not None and agg.intervals:
        lines += [
            f"{h}# Aggregate statistics (final evaluation)",
            "",
            f"rliable (Agarwal et al. 2021) over runs × tasks ({len(agg.tasks)} normalised tasks), "
            "95 % stratified-bootstrap confidence intervals; IQM = interquartile mean.",
            "",
            aggregates_table(agg),
            "",
        ]
        if agg.improvement:
            lines += [f"{h}# Probability of improvement of {agg.reference} (final evaluation)", "",
                      IMPROVEMENT_TEXT, "", improvement_table(agg), ""]  # fmt: skip
            lines += [f"- {agg.verdict(a)}" for a in agg.improvement]
            lines.append("")
    for seed_paper, (title, text) in REPORTED.items():
        reported = reported_table(res, seed_paper)
        if reported is not None:
            table, sources = reported
            lines += [f"{h}# {title}", "", text, "", table, ""] + [f"{s_}  " for s_ in sources]
            lines.append("")
    if plots:
        lines += [f"{h}# Plots", ""] + [f"![{Path(p).stem}]({Path(p).name})" for p in plots] + [""]
    note = notes(res)
    if note or s.notes:
        lines += [f"{h}# Notes", ""] + [f"- {n}" for n in note] + [f"- {n}" for n in s.notes] + [""]
    return "\n".join(lines).rstrip() + "\n"


def write_report(
    suite: Suite,
    store: ResultsStore,
    out_dir: str | Path,
    formats: Iterable[str] = FORMATS,
    *,
    plots: bool = True,
    reps: int = 2000,
) -> dict[str, Path]:
    """Write report.md / summary.csv / evaluations.csv / report.tex and the PNG plots into
    ``out_dir``; returns what was written, by kind."""

    formats = list(formats)
    bad = [f for f in formats if f not in FORMATS]
    if bad:
        raise BenchError(
            f"unknown report format {bad[0]!r}; use a comma list of {', '.join(FORMATS)}"
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res = collect(suite, store)
    agg = aggregates(res, reps=reps)
    written: dict[str, Path] = {}
    pngs: list[str] = []
    if plots:
        for name, p in draw_figures(res, agg, out).items():
            if p is not None:
                written[name] = p
                pngs.append(str(p))
    if "md" in formats:
        written["md"] = atomic_write_text(out / "report.md", render_markdown(res, agg, plots=pngs))
    if "csv" in formats:
        written["csv"] = atomic_write_text(out / "summary.csv", summary_csv(res))
        written["evaluations"] = out / "evaluations.csv"
        store.export_csv(
            suite.name, written["evaluations"], runs=stored_runs(store, suite.name, expand(suite))
        )
    if "latex" in formats:
        parts = [f"% {WHICH[w]}\n{score_table(res, w, 'latex')}" for w in ("final", "best")]
        kind, groups = variant_groups(res)
        parts += [f"% {VARIANT_HEADINGS[kind][0]}: {task}\n{latex_from_md(variant_table(res, cols, reps=reps))}"
                  for task, cols in groups]  # fmt: skip
        parts += [f"% {DIRECTION_HEADING[0]}: {task}\n{latex_from_md(direction_table(res, task))}"
                  for task in direction_tasks(res)]  # fmt: skip
        tex = "\n\n".join(parts) + "\n"
        written["latex"] = atomic_write_text(out / "report.tex", tex)
    return written


__all__ = ["FORMATS", "collect", "render_markdown", "write_report"]

"""``leaderboard.md``: generated from the committed results store, never typed by hand.

The main board is the ``cpu-leaderboard`` suite (the seed paper's Table 2 tasks at a CPU
budget); every other suite with results under ``results/`` follows with its tables. The header
states what a reader needs to judge the numbers: the budget of every agent, where the data came
from and how big it is, the environment and package versions, the seeds, and the date of the
measurements (the newest stored evaluation's, so that rebuilding from a clean clone gives the
same file).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pldt_bench.catalog import get_task
from pldt_bench.catalog.datasets import dataset_registry
from pldt_bench.catalog.suites import Suite, list_suites
from pldt_bench.data.policy_meta import read_metadata
from pldt_bench.errors import BenchError
from pldt_bench.io import atomic_write_text
from pldt_bench.report import budget_table, render_markdown
from pldt_bench.report.plots import draw_figures
from pldt_bench.report.summary import (
    MIN_RUNS_TO_COMPARE,
    Aggregates,
    SuiteResults,
    aggregates,
    claim_verdict,
    collect,
)
from pldt_bench.report.tables import md_table
from pldt_bench.results import ResultsStore, RunRecords
from pldt_bench.runner.currency import current_checksum, source_checksums
from pldt_bench.runner.driver import is_complete
from pldt_bench.runner.runs import estimate_seconds, expand, load_suite, stored_runs

if TYPE_CHECKING:
    from pldt_bench.catalog.datasets import DatasetRegistry

MAIN = "cpu-leaderboard"


def _interval(header: Mapping[str, Any]) -> int | None:
    """The reward interval a results header states (None: none, or not a valid one)."""
    k = header.get("reward_interval")
    return k if type(k) is int and k >= 1 else None


def datasets_table(res: SuiteResults) -> str:
    """Per task: dataset card, how it was made, its size, and the checksum the runs trained on;
    then the cards that now pin other data than the runs trained on (rebuilt since), because
    the behaviour-policy column describes what each card builds now."""

    cards = dataset_registry()
    rows = []
    rebuilt: list[str] = []
    for t in res.suite.tasks:
        task = get_task(t.id)
        heads = [h for h in res.headers.values() if h.get("task") == t.id]
        if t.dataset_file:  # the file's own checksums, whatever the task's card pins
            checksums = sorted({str(h["dataset_checksum"]) for h in heads
                                if h.get("dataset_checksum")})  # fmt: skip
        else:  # the data each run was made from (before a delayed task moved its rewards)
            checksums = sorted({c for h in heads
                                for c in source_checksums(t.id, _interval(h), [h])})  # fmt: skip
        if t.dataset_file:
            rows.append(
                [
                    t.id,
                    Path(t.dataset_file).name,
                    "a file given by the suite",
                    "—",
                    ", ".join(checksums) or "—",
                ]
            )
            continue
        card = cards[task.dataset_id]
        how = card.recipe or card.source
        if card.policies:
            how += f" ({', '.join(card.policies)})"
        if card.components:
            how += f" ({' + '.join(card.components)})"
        # Each checksum is marked on its own: a run added on the current data must not take
        # the mark off the older runs' checksum.
        now = current_checksum(t.id)  # the pin, or this cache's import / accepted build of it
        old = [c for c in checksums if now and c != now]
        short = ", ".join(c.split(":")[-1][:12] + (" †" if c in old else "") for c in checksums)
        short = short or "—"
        behaviour = "; ".join(_behaviour(cards, card.id)) or "—"
        if old:
            rebuilt.append(f"{card.id} (now {now.split(':')[-1][:12]})")
        rows.append([t.id, card.id, how, behaviour, f"{card.n_steps:,} steps", short])
    header = ["task", "dataset", "made by", "behaviour policy: measured normalised score",
              "size", "checksum (sha256, first 12)"]  # fmt: skip
    text = md_table(header, rows)
    if rebuilt:
        text += (
            "\n\n† Rebuilt since these runs: the cards of " + ", ".join(rebuilt) + " pin other "
            "data than the checksums marked †, which those runs trained on; the behaviour-policy "
            "column describes what the cards build now (`pldt-bench datasets show ID`). Which "
            "runs trained on which data: the Provenance table."
        )
    return text


def _behaviour(cards: DatasetRegistry, dataset_id: str) -> list[str]:
    """``name score`` for every shipped policy behind a dataset (through mixtures), from the
    policy's own metadata, so a below-expert "expert" half is visible on the board."""

    card = cards[dataset_id]
    out: list[str] = []
    for comp in card.components:
        out += [b for b in _behaviour(cards, comp) if b not in out]
    for name in card.policies:
        try:
            evaluation = read_metadata(name).get("evaluation") or {}
        except BenchError:  # not shipped (yet)
            evaluation = {}
        score = evaluation.get("normalised_score")  # None where the task has no references
        out.append(f"{name} (no measured score)" if score is None else f"{name} {score:.1f}")
    return out


def environment_lines(res: SuiteResults) -> list[str]:
    """Environment ids of the tasks and the package versions / revisions the results record."""

    envs = sorted({get_task(t.id).env_id for t in res.suite.tasks})
    versions: dict[str, set[str]] = {}
    revisions: set[str] = set()
    for h in res.headers.values():
        for k, v in (h.get("versions") or {}).items():
            versions.setdefault(k, set()).add(str(v))
        if h.get("git_revision"):
            revisions.add(
                str(h["git_revision"])[:12]
                + ("-dirty" if str(h["git_revision"]).endswith("-dirty") else "")
            )
    keep = ("pldt_bench", "gymnasium", "mujoco", "torch", "numpy", "gymnasium_robotics", "ale_py")
    pkg = ", ".join(f"{k} {'/'.join(sorted(versions[k]))}" for k in keep if k in versions)
    out = [
        f"Environments: {', '.join(envs)} (Gymnasium; D4RL used the v2 MuJoCo environments, so numbers are close to, not equal to, D4RL's)."
    ]
    if pkg:
        out.append(f"Packages: {pkg}.")
    if revisions:
        out.append(f"Code: git {', '.join(sorted(revisions))}.")
    return out


PLOTS = (
    ("learning_curves", "Learning curves (mean ± std over seeds, per task)"),
    ("aggregates", "Aggregate normalised score over all tasks and seeds: IQM and mean, 95 % CIs"),
    ("performance_profile", "Performance profiles: fraction of runs above each score"),
)
"""The main board's figures: file stem under the plots folder, and the caption."""


def provenance_table(res: SuiteResults) -> str:
    """One row per (agent, task) with results: its seeds, dates, data checksum, config hash and
    code revision, read off that cell's own runs (a data checksum the card no longer pins is
    marked †). Adding an agent adds rows and changes none."""

    rows = []
    for a in res.agents:
        for t in res.tasks:
            c = res.cell(a, t)
            if c is None or not c.curves:
                continue
            p = c.provenance
            data = ", ".join(x.split(":")[-1][:12] + (" †" if x in p.stale_checksums else "")
                             for x in p.dataset_checksums) or "—"  # fmt: skip
            dates = " to ".join(dict.fromkeys((p.dates[0], p.dates[-1]))) if p.dates else "—"
            rows.append([a, t, ", ".join(map(str, p.seeds)), dates, data,
                         ", ".join(x.split(":")[-1] for x in p.config_hashes) or "—",
                         ", ".join(_rev(x) for x in p.revisions) or "—"])  # fmt: skip
    return md_table(["agent", "task", "seeds", "measured", "data checksum", "config hash",
                     "code"], rows)  # fmt: skip


def _rev(x: str) -> str:
    return x[:12] + ("-dirty" if x.endswith("-dirty") else "")


def provenance_section(res: SuiteResults, h: str = "###") -> list[str]:
    """The Provenance table folded in a <details> block (GitHub renders it collapsed)."""
    if not any(c.curves for c in res.cells.values()):
        return []
    return [f"{h} Provenance", "", "<details><summary>Seeds, dates, data checksum, config hash "
            "and code revision of every cell (read from its own runs)</summary>", "",
            provenance_table(res), "", "</details>", ""]  # fmt: skip


def suite_board(
    name_or_suite: Any, store: ResultsStore, *, reps: int = 2000, results_label: str = "results/",
    heading: int = 2, plots_dir: Path | None = None, plots_link: str = "",
    only_stored: bool = False,
) -> list[str]:  # fmt: skip
    """The full board of one suite (Markdown lines): headline, Budget, Data, environment, the
    report's tables and statistics, Provenance and, with ``plots_dir``, its figures."""
    suite = load_suite(name_or_suite) if isinstance(name_or_suite, str | Path) else name_or_suite
    h = "#" * heading
    res = collect(suite, store, only_stored=only_stored)
    agg = aggregates(res, reps=reps)
    lines = [f"{h} {suite.description or suite.name}", ""]
    lines += [f"Suite `{suite.name}`. Measured {res.measured()}; seeds "
              f"{suite.seeds_text()}; {res.n_evals} evaluations in "
              f"{res.stored_in(results_label)}.", ""]  # fmt: skip
    statement = _pldt_vs_dt(res, agg)
    if statement:
        lines += [f"**{statement}**", ""]
    if suite.claims:
        lines += [f"- {claim_verdict(res, c, reps=reps)}" for c in suite.claims] + [""]
    lines += [f"{h}# Budget", "", budget_table(res), ""]
    lines += [f"{h}# Data", "", datasets_table(res), ""]
    lines += [f"- {x}" for x in environment_lines(res)] + [""]
    body = render_markdown(res, agg, heading=heading)
    # The per-suite report without its title and budget (given above).
    body = body.split(f"{h}# Final evaluation", 1)[-1]
    lines += [f"{h}# Final evaluation" + body.rstrip(), ""]
    lines += provenance_section(res, f"{h}#")
    if plots_dir is not None:
        lines += _figures(res, agg, plots_dir, plots_link, f"{h}#")
    return lines


def _rebuilt_note(res: SuiteResults, tasks: Sequence[str]) -> str:
    """' †: …' when some stored runs on these tasks trained on data their card no longer pins."""
    labels = set(tasks) or set(res.normalised_tasks)
    old = sorted({t for (_, t), c in res.cells.items() if t in labels and c.rebuilt})
    if not old:
        return ""
    return (
        f" † Judged on runs whose data has been rebuilt since ({', '.join(old)}): rerun the "
        f"suite (`pldt-bench run {res.suite.name}` redoes them)."
    )


NOT_JUDGED = [
    "**Not judged here** (their suites, `adroit` and `atari`, run at the cards' budgets, but our "
    "data for them would make any result say nothing about the agents):",
    "",
    "- Adroit: D4RL's human and cloned demonstrations cannot be made here, and our expert-slot "
    "data comes from TD3 policies trained from scratch that play near random "
    '([datasets/README.md](datasets/README.md), "Adroit expert"); with your own D4RL or Minari '
    "files (`pldt-bench datasets import`) the suite runs on the real data.",
    "- Atari: our `<game>-mixed` data comes from 20k-50k-step DQN snapshots that play at random "
    "level (Breakout, Qbert, Pong) or up to 4× random (Seaquest) "
    "([datasets/README.md](datasets/README.md)), not DQN-replay's 50M-step agent; import "
    "DQN-replay files to run it on the real data.",
    "",
]
"""The two families the board leaves out, and why (issue 13: one line each)."""


def _has_results(store: ResultsStore, suite: Suite) -> bool:
    """Whether anything of the suite is stored (in its folder, or its shared arms' runs)."""
    return bool(stored_runs(store, suite.name, expand(suite)))


def claims_section(store: ResultsStore, *, reps: int = 2000) -> list[str]:
    """Every shipped suite's ``[[claim]]`` with its verdict from the committed results (a suite
    not run yet says so), as Markdown lines; empty when no suite states a claim."""
    lines: list[str] = []
    suites = [load_suite(name) for name in list_suites()]
    suites = [s for s in suites if s.claims]
    ran = {s.name: _has_results(store, s) for s in suites}
    # The main board first, then the suites with results, then those not run yet.
    suites.sort(key=lambda s: (s.name != MAIN, not ran[s.name]))
    for suite in suites:
        name = suite.name
        if ran[name]:
            res = collect(suite, store)  # over every task the suite names, stored or not
            verdicts = [claim_verdict(res, c, reps=reps) + _rebuilt_note(res, c.tasks)
                        for c in suite.claims]  # fmt: skip
        else:
            verdicts = [f"{c.claim} ({c.source}): **undecided**: `{name}` has no results yet "
                        f"(`pldt-bench run {name}`)." for c in suite.claims]  # fmt: skip
        lines += [f"- `{name}`: {v}" for v in verdicts]
    if not lines:
        return []
    return [
        "## Claims, judged",
        "",
        "Each suite that tests a claim states it (`[[claim]]` in its TOML) with its source: the "
        "seed paper's, unless the source names the reference code or this project. The verdict "
        "reads the probability P that one agent's final score beats the other's: **holds** when "
        "its 95 % stratified-bootstrap CI is above 0.5 and an exact stratified rank test of P "
        "gives p ≤ 0.05, **does not hold** when the CI is below 0.5 and p ≤ 0.05, **not "
        "distinguishable at this budget** otherwise, **undecided** with fewer than "
        f"{MIN_RUNS_TO_COMPARE} complete seeds or before every seed the suite asks for is in (a "
        "claim is judged once, on all of them). Where every seed of one agent is above every "
        "seed of the other (P = 1 or 0, a degenerate interval), the p-value alone decides; its "
        "smallest value is set by the seeds, so 3 vs 3 seeds on one task (p ≥ 0.1) can never "
        "decide, whatever they score: such a claim reads **not distinguishable with these "
        "seeds**, which says the seeds are too few, not that the agents are alike "
        '(docs/runner.md, "Claims").',
        "",
        *lines,
        "",
    ]


def run_seconds(records: RunRecords) -> float:
    """Measured seconds of one complete run: the ``train_wall_time`` of its final evaluation,
    which the trainer takes after that evaluation, so every evaluation is in it (0 where the
    run recorded none)."""
    x = (records.final() or {}).get("train_wall_time")
    return float(x) if isinstance(x, int | float) and x == x else 0.0


def run_status(store: ResultsStore, suites: Sequence[str]) -> list[str]:
    """Markdown lines: every shipped suite's complete runs (as ``pldt-bench run SUITE
    --dry-run`` counts them), its shared runs apart."""
    rows = []
    for suite in map(load_suite, suites):
        name = suite.name
        grid = expand(suite)
        own = [s for s in grid if s.suite == name]
        shared = [s for s in grid if s.suite != name]
        complete = {s.key: is_complete(store, s) for s in grid}
        done_own = sum(complete[s.key] for s in own)
        done_shared = sum(complete[s.key] for s in shared)
        homes = ", ".join(sorted({f"`{s.suite}`" for s in shared}))
        spent = sum(run_seconds(store.read(s.suite, s.key)) for s in own if complete[s.key])
        left = estimate_seconds(suite, [s for s in own if not complete[s.key]])
        rows.append([
            f"`{name}`", f"{done_own + done_shared} of {len(grid)}", f"{done_own} of {len(own)}",
            f"{done_shared} of {len(shared)} (stored in {homes})" if shared else "—",
            f"{spent / 3600:.1f}" if done_own else "—",
            "no stated cost" if left is None else f"{left / 3600:.1f}" if left else "—",
            "all complete" if done_own + done_shared == len(grid)
            else f"`pldt-bench run {name} --results results`",
        ])  # fmt: skip
    return [
        "## Runs complete",
        "",
        "Per shipped suite, the runs whose final evaluation is stored at the suite's "
        "configuration, trained on the data its card pins now: what `pldt-bench run SUITE "
        "--dry-run --results results` counts complete in this checkout. A shared run "
        "(`runs_from`) is stored once, in the suite that defines it, and counts in both. "
        "Hours spent: the recorded wall time (training and evaluations) of the suite's own complete "
        "runs (one core each; the machines differ, so this is what they took, not a "
        "benchmark); hours left: the runs not complete, by the suite's stated costs "
        "(what `pldt-bench run SUITE --dry-run` estimates on a machine with no saved "
        "`pldt-bench bench` of its own).",
        "",
        md_table(
            [
                "suite",
                "complete",
                "own runs",
                "shared runs",
                "hours spent",
                "hours left",
                "to finish",
            ],
            rows,
        ),
        "",
    ]


def render_leaderboard(
    store: ResultsStore, *, reps: int = 2000, results_label: str = "results/",
    plots_dir: Path | None = None, plots_link: str = "",
) -> str:  # fmt: skip
    """The whole leaderboard.md text. With ``plots_dir``, the main board's figures are drawn
    there as PNG and linked as ``plots_link`` + file name."""
    suites = [s for s in list_suites() if _has_results(store, load_suite(s))]
    others = [s for s in store.suites() if s not in list_suites()]
    ordered = ([MAIN] if MAIN in suites else []) + [s for s in suites if s != MAIN]
    lines = [
        "# pldt-bench leaderboard",
        "",
        f"Generated by `pldt-bench leaderboard` from the results committed under `{results_label}`; "
        "do not edit by hand. Add an agent with `pldt-bench run cpu-leaderboard --agent "
        "my_card.toml --results results`, then `pldt-bench leaderboard`; any suite's own board: "
        "`pldt-bench leaderboard SUITE_OR_FILE [--html DIR]`.",
        "",
    ]
    lines += claims_section(store, reps=reps)
    lines += NOT_JUDGED
    lines += run_status(store, list_suites())
    if MAIN not in suites:
        lines += [f"No results of `{MAIN}` are committed yet: `pldt-bench run {MAIN} --workers 2` "
                  f"(resumable; `--dry-run` estimates its CPU-hours), then `pldt-bench leaderboard`.",
                  ""]  # fmt: skip
    for i, name in enumerate(ordered):
        if name == MAIN:
            lines += suite_board(name, store, reps=reps, results_label=results_label,
                                 plots_dir=plots_dir, plots_link=plots_link)  # fmt: skip
        else:
            res = collect(load_suite(name), store, only_stored=True)
            lines += [render_markdown(res, aggregates(res, reps=reps), heading=2).rstrip(), ""]
            lines += provenance_section(res)
        if i < len(ordered) - 1:
            lines += ["---", ""]
    if others:
        lines += [
            f"Results in `{results_label}` of suites that are not shipped (their own boards: "
            f"`pldt-bench leaderboard SUITE_FILE --results {results_label.rstrip('/')}`): "
            f"{', '.join(others)}.",
            "",
        ]
    return "\n".join(lines).rstrip() + "\n"


def render_suite_leaderboard(
    suite: Any, store: ResultsStore, *, reps: int = 2000, results_label: str = "results/",
    plots_dir: Path | None = None, plots_link: str = "", command: str | None = None,
) -> str:  # fmt: skip
    """A leaderboard file of one suite, shipped or a user's (a Suite, name or .toml path)."""
    s = load_suite(suite) if isinstance(suite, str | Path) else suite
    lines = [f"# pldt-bench leaderboard: `{s.name}`", "",
             f"Generated by `{command or 'pldt-bench leaderboard ' + s.name}` from the results under "
             f"`{results_label}`; do not edit by hand.", ""]  # fmt: skip
    lines += suite_board(s, store, reps=reps, results_label=results_label, plots_dir=plots_dir,
                         plots_link=plots_link)  # fmt: skip
    return "\n".join(lines).rstrip() + "\n"


def _figures(res: SuiteResults, agg: Any, folder: Path, link: str, h: str = "###") -> list[str]:

    folder.mkdir(parents=True, exist_ok=True)
    name = res.suite.name
    drawn = draw_figures(res, agg, folder, prefix=f"{name}-")
    lines = [f"{h} Figures", ""]
    for stem, caption in PLOTS:
        path = drawn[stem]
        if path is not None:
            lines += [f"{caption}:", "", f"![{caption}]({link}{path.name})", ""]
        else:  # not drawable from these results: no stale figure
            (folder / f"{name}-{stem}.png").unlink(missing_ok=True)
    return lines if len(lines) > 2 else []


def _pldt_vs_dt(res: SuiteResults, agg: object) -> str | None:

    assert isinstance(agg, Aggregates)
    if agg.reference != "pldt" or "dt" not in agg.improvement:
        return None
    iqm = agg.intervals
    text = agg.verdict("dt", names=("PLDT", "DT"))
    text = text[0].upper() + text[1:]
    if "pldt" in iqm and "dt" in iqm:
        a, b = iqm["pldt"]["iqm"], iqm["dt"]["iqm"]
        text += (f" IQM: PLDT {a.estimate:.1f} [{a.low:.1f}, {a.high:.1f}], "
                 f"DT {b.estimate:.1f} [{b.low:.1f}, {b.high:.1f}] (final evaluation, 95 % CIs).")  # fmt: skip
    return text


def write_leaderboard(
    store: ResultsStore, path: str | Path, *, reps: int = 2000, results_label: str = "results/",
    plots: bool = True,
) -> Path:  # fmt: skip
    """Write leaderboard.md; with ``plots``, its figures go to ``docs/leaderboard/`` beside it."""

    path = Path(path)
    folder = path.parent / PLOTS_DIR if plots else None
    text = render_leaderboard(
        store, reps=reps, results_label=results_label, plots_dir=folder,
        plots_link=f"{PLOTS_DIR}/",
    )  # fmt: skip
    return atomic_write_text(path, text)


PLOTS_DIR = "docs/leaderboard"
"""Where ``pldt-bench leaderboard`` draws the board's figures, relative to leaderboard.md."""


def write_suite_leaderboard(
    suite: Any, store: ResultsStore, out_dir: str | Path, *, reps: int = 2000,
    results_label: str = "results/", plots: bool = True, command: str | None = None,
) -> Path:  # fmt: skip
    """``out_dir/leaderboard.md`` of one suite, its figures beside it (``out_dir/*.png``)."""

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    text = render_suite_leaderboard(suite, store, reps=reps, results_label=results_label,
                                    plots_dir=out if plots else None, command=command)  # fmt: skip
    return atomic_write_text(out / "leaderboard.md", text)


__all__: Sequence[str] = [
    "claims_section", "render_leaderboard", "render_suite_leaderboard", "suite_board",
    "write_leaderboard",
    "write_suite_leaderboard",
]  # fmt: skip

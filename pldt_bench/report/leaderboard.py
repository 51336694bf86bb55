"""``leaderboard.md``: generated from the committed results store, never typed by hand.

The main board is the ``cpu-leaderboard`` suite (the seed paper's Table 2 tasks at a CPU
budget); every other suite with results under ``results/`` follows with its tables. The header
states what a reader needs to judge the numbers: the budget of every agent, where the data came
from and how big it is, the environment and package versions, the seeds, and the date of the
measurements (the newest stored evaluation's, so that rebuilding from a clean clone gives the
same file).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pldt_bench.report import budget_table, render_markdown
from pldt_bench.report.summary import SuiteResults, aggregates, collect, verdict
from pldt_bench.report.tables import md_table
from pldt_bench.results import ResultsStore
from pldt_bench.runner.suite import list_suites, load_suite

if TYPE_CHECKING:
    from pldt_bench.data.cards import DatasetRegistry

MAIN = "cpu-leaderboard"


def datasets_table(res: SuiteResults) -> str:
    """Per task: dataset card, how it was made, its size, and the checksum the runs trained on;
    then the cards that now pin other data than the runs trained on (rebuilt since), because
    the behaviour-policy column describes what each card builds now."""
    from pldt_bench.catalog import get_task
    from pldt_bench.data.cards import dataset_registry

    cards = dataset_registry()
    rows = []
    rebuilt: list[str] = []
    for t in res.suite.tasks:
        task = get_task(t.id)
        checksums = sorted({str(h.get("dataset_checksum")) for k, h in res.headers.items()
                            if h.get("task") == t.id})  # fmt: skip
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
        short = ", ".join(c.split(":")[-1][:12] for c in checksums) or "—"
        behaviour = "; ".join(_behaviour(cards, card.id)) or "—"
        if checksums and card.checksum and card.checksum not in checksums:
            rebuilt.append(f"{card.id} (now {card.checksum.split(':')[-1][:12]})")
            short += " †"
        rows.append([t.id, card.id, how, behaviour, f"{card.n_steps:,} steps", short])
    header = ["task", "dataset", "made by", "behaviour policy: measured normalised score",
              "size", "checksum (sha256, first 12)"]  # fmt: skip
    text = md_table(header, rows)
    if rebuilt:
        text += (
            "\n\n† Rebuilt since these runs: the cards of " + ", ".join(rebuilt) + " pin other "
            "data than the checksums above, which the runs trained on; the behaviour-policy "
            "column describes what the cards build now (`pldt-bench datasets show ID`)."
        )
    return text


def _behaviour(cards: DatasetRegistry, dataset_id: str) -> list[str]:
    """``name score`` for every shipped policy behind a dataset (through mixtures), from the
    policy's own metadata, so a below-expert "expert" half is visible on the board."""
    from pldt_bench.data.policy import read_metadata
    from pldt_bench.errors import BenchError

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
    from pldt_bench.catalog import get_task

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


def render_leaderboard(
    store: ResultsStore, *, reps: int = 2000, results_label: str = "results/",
    plots_dir: Path | None = None, plots_link: str = "",
) -> str:  # fmt: skip
    """The whole leaderboard.md text. With ``plots_dir``, the main board's figures are drawn
    there as PNG and linked as ``plots_link`` + file name."""
    suites = [s for s in store.suites() if s in list_suites()]
    others = [s for s in store.suites() if s not in list_suites()]
    ordered = ([MAIN] if MAIN in suites else []) + [s for s in suites if s != MAIN]
    lines = [
        "# pldt-bench leaderboard",
        "",
        f"Generated by `pldt-bench leaderboard` from the results committed under `{results_label}`; "
        "do not edit by hand. Add an agent with `pldt-bench run cpu-leaderboard --agent "
        "my_card.toml`, then `pldt-bench leaderboard`.",
        "",
    ]
    if MAIN not in suites:
        lines += [f"No results of `{MAIN}` are committed yet: `pldt-bench run {MAIN} --workers 2` "
                  "(about 6 CPU-hours; resumable), then `pldt-bench leaderboard`.", ""]  # fmt: skip
    for i, name in enumerate(ordered):
        suite = load_suite(name)
        res = collect(suite, store, only_stored=name != MAIN)
        agg = aggregates(res, reps=reps)
        if name == MAIN:
            lines += [f"## {suite.description or name}", ""]
            date = (res.latest or "?")[:10]
            lines += [f"Measured {date}; seeds {', '.join(map(str, suite.seeds))}; "
                      f"{res.n_evals} evaluations in `{results_label}{name}/`.", ""]  # fmt: skip
            statement = _pldt_vs_dt(res, agg)
            if statement:
                lines += [f"**{statement}**", ""]
            lines += ["### Budget", "", budget_table(res), ""]
            lines += ["### Data", "", datasets_table(res), ""]
            lines += [f"- {x}" for x in environment_lines(res)] + [""]
            body = render_markdown(res, agg, heading=2)
            # The per-suite report without its title and budget (given above).
            body = body.split("### Final evaluation", 1)[-1]
            lines += ["### Final evaluation" + body.rstrip(), ""]
            if plots_dir is not None:
                lines += _figures(res, agg, plots_dir, plots_link)
        else:
            lines += [render_markdown(res, agg, heading=2).rstrip(), ""]
        if i < len(ordered) - 1:
            lines += ["---", ""]
    if others:
        lines += [
            f"Results in `{results_label}` without a suite file (not shown): {', '.join(others)}.",
            "",
        ]
    return "\n".join(lines).rstrip() + "\n"


def _figures(res: SuiteResults, agg: Any, folder: Path, link: str) -> list[str]:
    from pldt_bench.report.plots import draw_figures

    folder.mkdir(parents=True, exist_ok=True)
    drawn = draw_figures(res, agg, folder, prefix=f"{MAIN}-")
    lines = ["### Figures", ""]
    for stem, caption in PLOTS:
        path = drawn[stem]
        if path is not None:
            lines += [f"{caption}:", "", f"![{caption}]({link}{path.name})", ""]
        else:  # not drawable from these results: no stale figure
            (folder / f"{MAIN}-{stem}.png").unlink(missing_ok=True)
    return lines if len(lines) > 2 else []


def _pldt_vs_dt(res: SuiteResults, agg: object) -> str | None:
    from pldt_bench.report.summary import Aggregates

    assert isinstance(agg, Aggregates)
    if agg.reference != "pldt" or "dt" not in agg.improvement:
        return None
    p = agg.improvement["dt"]
    iqm = agg.intervals
    text = verdict("PLDT", "DT", p, (agg.runs["pldt"], agg.runs["dt"]))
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
    from pldt_bench.io import atomic_write_text

    path = Path(path)
    folder = path.parent / PLOTS_DIR if plots else None
    text = render_leaderboard(
        store, reps=reps, results_label=results_label, plots_dir=folder,
        plots_link=f"{PLOTS_DIR}/",
    )  # fmt: skip
    return atomic_write_text(path, text)


PLOTS_DIR = "docs/leaderboard"
"""Where ``pldt-bench leaderboard`` draws the board's figures, relative to leaderboard.md."""


__all__: Sequence[str] = ["render_leaderboard", "write_leaderboard"]

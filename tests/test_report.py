"""Reports from a store with known numbers: final and best tables (mean ± std, bold best,
average row, missing seeds said plainly), rliable aggregates, probability of improvement,
reported numbers kept apart, CSV / LaTeX / PNG outputs, and leaderboard.md."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pytest

from pldt_bench.cli import main
from pldt_bench.report import collect, render_markdown, write_report
from pldt_bench.report.leaderboard import render_leaderboard
from pldt_bench.report.site import render_page
from pldt_bench.report.summary import aggregates, verdict
from pldt_bench.results import ResultsStore
from pldt_bench.runner import expand, load_suite
from pldt_bench.scoring import Interval, iqm

SUITE = """
name = "rep"
description = "report test"
tasks = ["hopper-medium", "walker2d-medium"]
seeds = [0, 1, 2]

[budget]
steps = 100
eval_every = 50

[[agent]]
card = "pldt"

[[agent]]
card = "dt"

[[agent]]
card = "bc"
"""
# Final scores per (agent, task) over seeds 0, 1, 2; the step-50 evaluation scores 10 less,
# except dt on walker2d whose step-50 evaluation is its best (90).
FINAL = {
    ("pldt", "hopper-medium"): [50.0, 52.0, 54.0],
    ("pldt", "walker2d-medium"): [70.0, 72.0, 74.0],
    ("dt", "hopper-medium"): [40.0, 42.0, 44.0],
    ("dt", "walker2d-medium"): [60.0, 60.0, 60.0],
    ("bc", "hopper-medium"): [30.0, 31.0],  # seed 2 missing
    ("bc", "walker2d-medium"): [20.0, 21.0, 22.0],
}


OLD = "sha256:" + "ab" * 32
"""Data no card pins any more (the runs' data was rebuilt since)."""


def pinned(task: str) -> str:
    """The checksum the task's dataset card pins now: the data a fresh run trains on."""
    from pldt_bench.catalog import get_task
    from pldt_bench.catalog.datasets import dataset_registry

    return str(dataset_registry()[get_task(task).dataset_id].checksum)


def fill(store: ResultsStore, suite_path: Path | str, final: dict, *, suite_name: str | None = None,
         extra_agent: str | None = None, checksum: str | None = None) -> None:  # fmt: skip
    """Store ``final`` scores as runs of the suite, trained on ``checksum`` (default: the data
    each task's card pins now)."""
    suite = load_suite(suite_path)
    for spec in expand(suite):
        scores = final.get((spec.agent_id, spec.task_id))
        if scores is None or spec.seed >= len(scores):
            continue
        _write(store, spec.suite, spec.key, spec.config_hash, spec.task_id, spec.train.steps,
               scores[spec.seed], dt_walker=(spec.agent_id, spec.task_id) == ("dt", "walker2d-medium"),
               checksum=checksum)  # fmt: skip
        if extra_agent and spec.agent_id == "dt":
            key = spec.key.replace("dt/", f"{extra_agent}/")
            _write(
                store,
                spec.suite,
                key,
                "sha256:user",
                spec.task_id,
                spec.train.steps,
                scores[spec.seed] + 100,
                checksum=checksum,
            )


def _write(store: ResultsStore, suite: str, key: str, h: str, task: str, steps: int, score: float,
           dt_walker: bool = False, checksum: str | None = None) -> None:  # fmt: skip
    rf = store.run_file(suite, key)
    data = checksum or pinned(task)
    rf.write_header({"run": key, "config_hash": h, "task": task, "dataset_checksum": data,
                     "versions": {"gymnasium": "1.4.0", "mujoco": "4.0.1", "torch": "2.13.0"},
                     "git_revision": "0123456789abcdef", "config": {"n_embd": 64}, "train": {"steps": steps}})  # fmt: skip
    for step, s in ((steps // 2, 90.0 if dt_walker else score - 10), (steps, score)):
        rf.write_eval({"run": key, "step": step, "steps": steps, "returns": [s * 10, s * 10],
                       "lengths": [100, 100], "normalized": [s, s], "return_mean": s * 10,
                       "score": s, "score_std": 0.0, "train_wall_time": 60.0 * step / steps,
                       "config_hash": h, "time": "2026-12-13T04:00:00Z"})  # fmt: skip


@pytest.fixture()
def store(tmp_path: Path) -> tuple[Path, ResultsStore]:
    path = tmp_path / "rep.toml"
    path.write_text(SUITE)
    st = ResultsStore(tmp_path / "results")
    fill(st, path, FINAL, extra_agent="my_agent")
    return path, st


def _row(md: str, section: str, task: str) -> list[str]:
    part = md.split(section, 1)[1]
    line = next(x for x in part.splitlines() if x.startswith(f"| {task}"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_tables_and_statistics(store: tuple[Path, ResultsStore]) -> None:
    path, st = store
    stale = st.run_path("rep", "dt/walker2d-medium/seed1")  # stored under an older config
    text = stale.read_text()
    h = text.split('"config_hash": "')[1].split('"')[0]
    stale.write_text(text.replace(h, "sha256:older"))
    res = collect(load_suite(path), st)
    assert res.agents == ["pldt", "dt", "bc", "my_agent"]  # a user agent found in the store
    agg = aggregates(res, reps=300)
    md = render_markdown(res, agg)
    final = "Final evaluation"
    assert _row(md, final, "hopper-medium") == [
        "hopper-medium",
        "52.0 ± 1.6",
        "42.0 ± 1.6",
        "30.5 ± 0.5 (2/3 seeds)",
        "**142.0 ± 1.6**",
    ]  # population std of 50, 52, 54 is 1.63
    from pldt_bench.report import IMPROVEMENT_TEXT

    assert "Probability of improvement of pldt" in md and IMPROVEMENT_TEXT in md  # P and p said
    # bc's average takes 2 of hopper-medium's 3 seeds: marked, not the agent's average yet
    assert _row(md, final, "**average**")[1:] == ["62.0", "51.0", "25.8 (partial)", "**151.0**"]
    assert _row(md, final, "walker2d-medium")[2] == "60.0 ± 0.0 †"
    assert "dt on walker2d-medium (†): stored with another configuration" in md
    assert "(†): trained on data" not in md  # every run trained on the data pinned now
    best = _row(md, "Best evaluation", "walker2d-medium")
    assert best[2] == "90.0 ± 0.0 †"  # dt's best is its first evaluation
    assert "bc on hopper-medium: 2 of 3 seeds complete" in md
    # rliable aggregates over the seeds complete on both tasks.
    want = iqm(np.array([[50, 70], [52, 72], [54, 74]]))
    assert agg.intervals["pldt"]["iqm"].estimate == pytest.approx(want)
    assert agg.runs["bc"] == 2 and agg.runs["pldt"] == 3
    assert agg.improvement["dt"].estimate == pytest.approx(1.0)  # every pldt run beats every dt run
    assert agg.improvement["my_agent"].estimate == pytest.approx(0.0)
    # Every pldt run beats every dt run on both tasks: every resample gives P = 1, a zero-width
    # interval that says nothing, so the exact rank test's p of complete separation judges it:
    # 2 / C(6, 3)^2 = 0.005 for 3 vs 3 runs on two tasks.
    assert ("pldt beats dt: every run of pldt above every run of dt on every task "
            "(P(pldt > dt) = 1.00, 95 % CI [1.00, 1.00]; exact rank test p = 0.005).") in md  # fmt: skip
    assert "pldt beats my_agent" not in md and "my_agent beats pldt" in md
    # Reported numbers: their own tables, never in a measured one; the seed paper's Table 2 in
    # a table of its own, before everyone else's.
    measured, paper = md.split("The seed paper's own numbers", 1)
    paper, others = paper.split("Reported by others", 1)
    assert "69.4" not in measured
    assert "69.4 [1]" in _row(paper, "|", "hopper-medium")[1] and "Seed paper" in paper
    assert "69.4" not in others and "Seed paper" not in others and "CORL" in others


def test_an_ablation_arm_gets_none_of_the_papers_numbers_for_its_agent(tmp_path: Path) -> None:
    # pldt-no-prompt is another method than PLDT: the paper's PLDT column is not its own.
    path = tmp_path / "abl.toml"
    path.write_text(
        SUITE.replace('name = "rep"', 'name = "abl"')
        + """
[[agent]]
id = "pldt-no-prompt"
card = "pldt"
set = { n_layer = 1, use_prompt = false }

[[agent]]
id = "pldt-as-is"
card = "pldt"
set = { n_layer = 1, use_prompt = true, prompt_window = "last" }
"""
    )
    st = ResultsStore(tmp_path / "results")
    final = {**FINAL, ("pldt-no-prompt", "hopper-medium"): [1.0, 2.0, 3.0],
             ("pldt-as-is", "hopper-medium"): [1.0, 2.0, 3.0]}  # fmt: skip
    fill(st, path, final)
    res = collect(load_suite(path), st)
    md = render_markdown(res, aggregates(res, reps=100))
    paper = md.split("The seed paper's own numbers", 1)[1].split("Reported by others", 1)[0]
    header = next(x for x in paper.splitlines() if x.startswith("| task"))
    assert "| pldt |" in header and "pldt-no-prompt" not in header
    assert "pldt-as-is" in header  # spelling out the Config's defaults is PLDT itself
    assert _row(md, "Final evaluation", "hopper-medium")[4] == "2.0 ± 0.8"  # measured: shown


def test_bold_marks_the_best_cell_with_every_seed(tmp_path: Path) -> None:
    path = tmp_path / "rep.toml"
    path.write_text(SUITE)
    st = ResultsStore(tmp_path / "results")
    fill(st, path, {**FINAL, ("bc", "hopper-medium"): [300.0]})  # highest, but 1 seed of 3
    res = collect(load_suite(path), st)
    row = _row(render_markdown(res, aggregates(res, reps=100)), "Final evaluation", "hopper-medium")
    assert row[3] == "300.0 (1/3 seeds)" and row[1] == "**52.0 ± 1.6**"
    # Nor is an average over a one-seed cell the average row's best.
    fill(st2 := ResultsStore(tmp_path / "r2"), path, {**FINAL, ("bc", "walker2d-medium"): [300.0],
                                                     ("bc", "hopper-medium"): [300.0]})  # fmt: skip
    res2 = collect(load_suite(path), st2)
    avg = _row(render_markdown(res2, aggregates(res2, reps=100)), "Final evaluation", "**average**")
    assert avg[1:] == ["**62.0**", "51.0", "300.0 (partial)"]  # and it says so


def test_notes_say_when_agents_have_unequal_chances_at_their_best_evaluation(
    tmp_path: Path,
) -> None:
    from pldt_bench.report import notes

    path = tmp_path / "rep.toml"
    path.write_text(SUITE)
    assert not [
        n for n in notes(collect(load_suite(path), ResultsStore(tmp_path / "r"))) if "chances" in n
    ]
    path.write_text(
        SUITE.replace('card = "bc"', 'card = "bc"\nbudget = { steps = 100, eval_every = 25 }')
    )
    said = [
        n for n in notes(collect(load_suite(path), ResultsStore(tmp_path / "r"))) if "chances" in n
    ]
    assert said == ["Best evaluation is each run's highest over its evaluations, so an agent evaluated "
                    "more often has more chances to score high: evaluations per run pldt 2, dt 2, bc 4."]  # fmt: skip


def test_notes_do_not_call_runs_on_rebuilt_data_complete(tmp_path: Path) -> None:
    from pldt_bench.report import notes

    path = tmp_path / "rep.toml"
    path.write_text(SUITE)
    st = ResultsStore(tmp_path / "results")
    fill(st, path, FINAL, checksum=OLD)  # bc has 2 of 3 seeds on hopper-medium, on old data
    said = notes(collect(load_suite(path), st))
    assert "bc on hopper-medium: 2 of 3 seeds finished (†, see below)" in said
    assert not [n for n in said if "seeds complete" in n]


def test_verdict_needs_the_interval_and_the_rank_test() -> None:
    runs, tasks = (3, 3), 2  # 3 vs 3 runs on 2 tasks can reach p = 0.005
    assert verdict("a", "b", Interval(0.7, 0.55, 0.85), runs, 0.01, tasks).startswith("a beats b")
    assert verdict("a", "b", Interval(0.3, 0.1, 0.45), runs, 0.01, tasks).startswith("b beats a")
    # The two disagree (p small, the interval across 0.5): no verdict either way.
    wide = verdict("a", "b", Interval(0.6, 0.4, 0.8), runs, 0.01, tasks)
    assert wide.startswith("undecided between a and b") and "includes 0.5" in wide
    assert verdict("a", "b", Interval(0.6, 0.4, 0.8), runs, 0.05, tasks).startswith("undecided")
    # The bootstrap is lenient at 3 seeds: an interval above 0.5 at a rank-test p of 0.2 is no
    # verdict.
    lenient = verdict("a", "b", Interval(0.89, 0.6, 1.0), runs, 0.2, tasks)
    assert lenient.startswith("a and b not distinguishable") and "p = 0.2, above 0.05" in lenient
    assert verdict("a", "b", Interval(1.0, 1.0, 1.0), (1, 1), 1.0).startswith("too few runs")
    # Never "beats" below 3 runs per task, however clear the interval looks (issue 16).
    two = verdict("a", "b", Interval(0.9, 0.8, 0.95), (2, 3), 0.01, tasks)
    assert two.startswith("too few runs to compare a and b: 2 runs per task") and "beats" not in two
    # Complete separation (P = 1 or 0): the p-value decides, not the degenerate interval. On one
    # task 3 vs 3 runs cannot decide whatever they score (2 / C(6, 3) = 0.1): said as such.
    one = verdict("a", "b", Interval(1.0, 1.0, 1.0), runs, 0.1)
    assert one.startswith("too few runs to tell a and b apart: every run of a above every run")
    assert one.endswith("3 vs 3 runs per task on 1 task allow no p below 0.1, even with every "
                        "run of one above every run of the other; 4 vs 4 could allow one (p 0.029).")  # fmt: skip
    assert "beats" not in one
    assert verdict("a", "b", Interval(1.0, 1.0, 1.0), (4, 4), 2 / 70).startswith("a beats b")
    assert verdict("a", "b", Interval(0.0, 0.0, 0.0), runs, 0.005, tasks).startswith("b beats a")
    ties = verdict("a", "b", Interval(0.5, 0.5, 0.5), (3, 5), 1.0)  # ties everywhere
    assert ties.startswith("a and b not distinguishable")  # 3 vs 5 on one task can reach 0.036


def test_separation_p_value_is_the_exact_chance_of_complete_separation() -> None:
    import itertools
    import math

    from pldt_bench.scoring import separation_p_value

    # By enumeration: of the C(n + m, n) equally likely splits of distinct scores, exactly one
    # puts all of a's runs on top, and one all of b's.
    for n, m in ((3, 3), (2, 4), (4, 5)):
        splits = list(itertools.combinations(range(n + m), n))
        top = sum(set(c) == set(range(m, n + m)) or set(c) == set(range(n)) for c in splits)
        assert separation_p_value(n, m) == pytest.approx(top / len(splits))
    assert separation_p_value(3, 3, 2) == pytest.approx(2 / 400) and separation_p_value(1, 1) == 1
    assert separation_p_value(3, 3, 6) == pytest.approx(2 / math.comb(6, 3) ** 6)


def test_report_files(store: tuple[Path, ResultsStore], tmp_path: Path) -> None:
    path, st = store
    out = write_report(load_suite(path), st, tmp_path / "out", reps=200)
    assert set(out) == {"md", "csv", "evaluations", "latex", "learning_curves", "aggregates",
                        "performance_profile"}  # fmt: skip
    for kind in ("learning_curves", "aggregates", "performance_profile"):
        assert out[kind].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = list(csv.DictReader(io.StringIO(out["csv"].read_text())))
    bc = next(r for r in rows if r["agent"] == "bc" and r["task"] == "hopper-medium")
    assert (bc["seeds_done"], bc["seeds_asked"], float(bc["final_mean"])) == ("2", "3", 30.5)
    tex = out["latex"].read_text()
    assert r"\textbf{52.0 $\pm$ 1.6}" not in tex and r"\textbf{142.0 $\pm$ 1.6}" in tex
    assert tex.count(r"\begin{tabular}") == 2
    assert (
        len(out["evaluations"].read_text().splitlines()) == 1 + 2 * 23
    )  # (6 + 6 + 5 + 6) runs × 2 evals


def test_report_cli(
    store: tuple[Path, ResultsStore], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, st = store
    assert main(["report", str(path), "--results", str(st.root), "--out", str(tmp_path / "o"),
                 "--format", "md,csv", "--no-plots", "--reps", "100"]) == 0  # fmt: skip
    assert (tmp_path / "o/report.md").exists() and not (tmp_path / "o/report.tex").exists()
    assert main(["report", str(path), "--results", str(tmp_path / "empty")]) == 2
    assert "no results for suite 'rep'" in capsys.readouterr().err


def test_leaderboard_from_committed_results(tmp_path: Path) -> None:
    st = ResultsStore(tmp_path / "results")
    tasks = [t.id for t in load_suite("cpu-leaderboard").tasks]
    scores = {("pldt", t): [60.0, 61.0, 62.0] for t in tasks}
    scores |= {("dt", t): [50.0, 59.0, 65.0] for t in tasks}
    fill(st, "cpu-leaderboard", scores, checksum=OLD)
    text = render_leaderboard(st, reps=200)
    assert text.startswith("# pldt-bench leaderboard") and "do not edit by hand" in text
    assert (
        "Measured 2026-12-13; seeds 0, 1, 2 (hopper-medium-expert: 0, 1, 2, 3, 4); 72 evaluations"
        in text
    )
    assert "PLDT and DT not distinguishable" in text and "IQM: PLDT" in text  # the headline
    for part in ("### Budget", "### Data", "hopper-medium-expert-v0", "400,000 steps",
                 "Hopper-v5", "gymnasium 1.4.0", "8000"):  # fmt: skip
        assert part in text, part
    assert "gdt on hopper-medium: no results yet" in text
    # The Data table reads each behaviour policy's measured score from its own metadata, so a
    # medium-expert task whose "expert" half is below expert level says so.
    from pldt_bench.data.policy_meta import read_metadata

    hopper_expert = read_metadata("hopper-expert")["evaluation"]["normalised_score"]
    assert (
        f"hopper-medium {read_metadata('hopper-medium')['evaluation']['normalised_score']:.1f}; "
        f"hopper-expert {hopper_expert:.1f} |" in text
    )
    # The runs here trained on data with checksum ab…ab, which no card pins: the board says the
    # cards were rebuilt since, so the policy column is not read as the runs' data.
    from pldt_bench.catalog.datasets import dataset_registry

    pinned = dataset_registry()["hopper-medium-expert-v0"].checksum
    assert pinned is not None and "† Rebuilt since these runs: the cards of " in text
    assert "| 400,000 steps | abababababab † |" in text
    assert f"hopper-medium-expert-v0 (now {pinned.split(':')[-1][:12]})" in text
    out = tmp_path / "board" / "leaderboard.md"
    out.parent.mkdir()
    args = ["leaderboard", "--results", str(st.root), "--out", str(out), "--reps", "200"]
    assert main([*args, "--no-plots"]) == 0
    assert out.read_text() == text  # rebuilt from the store alone: the same file
    assert main(args) == 0  # with its figures, drawn beside it and linked
    figures = sorted(p.name for p in (out.parent / "docs" / "leaderboard").glob("*.png"))
    assert figures == [f"cpu-leaderboard-{n}.png"
                       for n in ("aggregates", "learning_curves", "performance_profile")]  # fmt: skip
    board = out.read_text()
    assert board.startswith(text.split("### Notes")[0])
    for name in figures:
        assert (
            f"](docs/leaderboard/{name})" in board
            and (out.parent / "docs/leaderboard" / name).stat().st_size > 1000
        )


def _fill_labels(store: ResultsStore, suite_path: Path, final: dict) -> None:
    """Like fill, keyed by (agent, task label) so interval variants get their own scores."""
    for spec in expand(load_suite(suite_path)):
        scores = final.get((spec.agent_id, spec.task_label))
        for seed, s in enumerate(scores or []):
            if seed == spec.seed:
                _write(store, spec.suite, spec.key, spec.config_hash, spec.task_id,
                       spec.train.steps, s)  # fmt: skip


def test_score_vs_interval_and_dense_vs_delayed(tmp_path: Path) -> None:
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(SUITE.replace('name = "rep"', 'name = "sweep"')
                     .replace("seeds = [0, 1, 2]", "seeds = [0, 1]\nreward_intervals = [1, 10, 50]"))  # fmt: skip
    st = ResultsStore(tmp_path / "results")
    _fill_labels(st, sweep, {
        ("pldt", "hopper-medium"): [50.0, 54.0],  # interval 1: the dense task itself
        ("pldt", "hopper-medium@interval10"): [40.0, 42.0],
        ("pldt", "hopper-medium@interval50"): [30.0],  # seed 1 missing
        ("dt", "hopper-medium"): [45.0, 45.0],
    })  # fmt: skip
    md = render_markdown(collect(load_suite(sweep), st), None)
    part = md.split("## Score vs reward-release interval", 1)[1].split("\n## ", 1)[0]
    assert "**walker2d-medium**" not in part  # nothing stored for it: no table
    assert _row(part, "**hopper-medium**", "agent") == [
        "agent",
        "dense",
        "k = 10",
        "k = 50",
        "seeds",
        "P(k = 50 > dense) [95 % CI]; rank test p",
    ]
    # Means over seeds and the change from k = 1 in brackets; the seeds each cell is over.
    assert _row(part, "**hopper-medium**", "pldt") == [
        "pldt", "52.0 ± 2.0", "41.0 ± 1.0 (-11.0)", "30.0 (-22.0)", "2 of 2 / 2 of 2 / 1 of 2",
        "—",  # too few seeds to compare
    ]  # fmt: skip
    assert _row(part, "**hopper-medium**", "dt") == [
        "dt", "45.0 ± 0.0", "—", "—", "2 of 2 / 0 of 2 / 0 of 2", "—"  # empty columns count too
    ]  # fmt: skip
    assert "| bc |" not in part  # an agent with nothing stored on the task has no row

    delayed = tmp_path / "dl.toml"
    delayed.write_text(SUITE.replace('name = "rep"', 'name = "dl"').replace(
        'tasks = ["hopper-medium", "walker2d-medium"]',
        'tasks = ["hopper-medium", "hopper-medium-delayed", "walker2d-medium"]'))  # fmt: skip
    fill(st, delayed, {("dt", "hopper-medium"): [60.0], ("dt", "hopper-medium-delayed"): [55.5],
                       ("pldt", "hopper-medium"): [60.0, 61.0, 62.0],
                       ("pldt", "hopper-medium-delayed"): [50.0, 51.0, 52.0],
                       ("bc", "hopper-medium"): [40.0], ("bc", "hopper-medium-delayed"): [41.0]})  # fmt: skip
    md = render_markdown(collect(load_suite(delayed), st), None)
    part = md.split("## Dense vs delayed reward", 1)[1]
    # BC reads no per-step reward: its row is named a control, the sequence models' are not.
    assert "\nbc reads no per-step reward, at most each trajectory's total return" in part
    assert _row(part, "**hopper-medium**", "dt") == ["dt", "60.0", "55.5 (-4.5)", "1 of 3", "—"]
    # Every delayed seed below every dense one: P = 0, and 3 vs 3 seeds give p = 0.1 at best.
    assert _row(part, "**hopper-medium**", "pldt")[3:] == ["3 of 3", "0.00 [0.00, 0.00]; p 0.1"]
    # The same table in the HTML page and the LaTeX report.
    res = collect(load_suite(delayed), st)
    page = render_page(res, aggregates(res, reps=100))
    html = page.split('id="variants"', 1)[1].split("</section>", 1)[0]
    assert "Dense vs delayed reward" in html and "<b>hopper-medium</b>" in html
    assert ">51.0 ± 0.8 (-10.0)</td>" in html and ">0.00 [0.00, 0.00]; p 0.1</td>" in html
    tex = write_report(load_suite(delayed), st, tmp_path / "tex", ["latex"], plots=False)
    latex = tex["latex"].read_text().split("% Dense vs delayed reward", 1)[1]
    assert (
        r"pldt & 61.0 $\pm$ 0.8 & 51.0 $\pm$ 0.8 (-10.0) & 3 of 3 & 0.00 [0.00, 0.00]; p 0.1"
        in latex
    )
    assert r"P(delayed > dense) [95 \% CI]; rank test p \\" in latex
    # Suites without reward variants have no such section.
    assert "Dense vs delayed" not in render_markdown(collect(load_suite(sweep), st), None)
    rep = tmp_path / "rep.toml"
    rep.write_text(SUITE)
    text = render_markdown(collect(load_suite(rep), st), None)
    assert "reward-release interval" not in text and "Dense vs delayed" not in text


def test_the_variant_interval_uses_the_reports_resamples(tmp_path: Path) -> None:
    """The dense-vs-delayed CI comes from as many bootstrap resamples as the report's others
    (``leaderboard --reps``), not a fixed count."""
    from pldt_bench.report.tables import variant_change
    from pldt_bench.scoring import probability_of_improvement

    delayed = tmp_path / "dl.toml"
    delayed.write_text(SUITE.replace('name = "rep"', 'name = "dl"').replace(
        'tasks = ["hopper-medium", "walker2d-medium"]',
        'tasks = ["hopper-medium", "hopper-medium-delayed", "walker2d-medium"]'))  # fmt: skip
    st = ResultsStore(tmp_path / "results")
    dense, late = [60.0, 52.0, 57.0], [55.0, 61.0, 50.0]  # overlapping: a CI that resampling moves
    fill(st, delayed, {("pldt", "hopper-medium"): dense, ("pldt", "hopper-medium-delayed"): late})
    res = collect(load_suite(delayed), st)
    cols = [("dense", "hopper-medium"), ("delayed", "hopper-medium-delayed")]
    x, y = (np.array(sorted(v), dtype=np.float64)[:, None] for v in (late, dense))
    texts = {}
    for reps in (7, 2000):
        p = probability_of_improvement(x, y, reps=reps, seed=0)
        texts[reps] = variant_change(res, "pldt", cols, reps=reps)
        assert texts[reps].startswith(f"{p.estimate:.2f} [{p.low:.2f}, {p.high:.2f}]; p ")
    assert texts[7] != texts[2000]
    md = render_markdown(res, aggregates(res, reps=7))
    assert texts[7] in md and texts[2000] not in md


def test_learning_curves_legend_names_every_agent(tmp_path: Path, monkeypatch) -> None:
    """An agent missing from the first panel still gets its legend entry."""
    from matplotlib.figure import Figure

    from pldt_bench.report.plots import learning_curves
    from pldt_bench.report.summary import collect

    path = tmp_path / "rep.toml"
    path.write_text(SUITE)
    st = ResultsStore(tmp_path / "results")
    fill(st, path, {k: v for k, v in FINAL.items() if k != ("bc", "hopper-medium")})
    legends: list[list[str]] = []
    original = Figure.legend

    def record(self, handles, labels, **kw):  # type: ignore[no-untyped-def]
        legends.append(list(labels))
        return original(self, handles, labels, **kw)

    monkeypatch.setattr(Figure, "legend", record)
    assert learning_curves(collect(load_suite(path), st), tmp_path / "c.png") is not None
    assert legends == [["pldt", "dt", "bc"]]


def test_data_table_says_when_a_behaviour_policy_has_no_score(monkeypatch) -> None:
    from pldt_bench.catalog.datasets import dataset_registry
    from pldt_bench.report import leaderboard

    real = leaderboard.read_metadata
    unscored = {"hopper-medium": {"evaluation": None},
                "hopper-expert": {"evaluation": {"normalised_score": None}}}  # fmt: skip
    monkeypatch.setattr(leaderboard, "read_metadata",
                        lambda name: unscored.get(str(name)) or real(name))  # fmt: skip
    got = leaderboard._behaviour(dataset_registry(), "hopper-medium-expert-v0")
    assert got == ["hopper-medium (no measured score)", "hopper-expert (no measured score)"]


def test_learning_curves_axis_follows_the_budgets(tmp_path: Path, monkeypatch) -> None:
    """Budgets within 2x share the update-step axis (budget-study: 10k and 20k updates);
    further apart, x is the fraction of each agent's budget and the legend gives the budget;
    an agent with nothing stored is named under the figure; eight agents all get an entry."""
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from pldt_bench.report.plots import learning_curves

    labels: list[str] = []
    legends: list[list[str]] = []
    notes: list[str] = []
    monkeypatch.setattr(Axes, "set_xlabel", lambda self, text, **kw: labels.append(text))
    original_legend, original_text = Figure.legend, Figure.text
    monkeypatch.setattr(Figure, "legend", lambda self, h, lab, **kw: (legends.append(list(lab)), original_legend(self, h, lab, **kw))[1])  # fmt: skip
    monkeypatch.setattr(Figure, "text", lambda self, x, y, s, **kw: (notes.append(s), original_text(self, x, y, s, **kw))[1])  # fmt: skip
    agents = [f"a{i}" for i in range(8)]
    body = "".join(f'\n[[agent]]\nid = "{a}"\ncard = "bc"\n' for a in agents)
    for name, long_steps, want in (("near", 200, "update step"),
                                   ("far", 500, "fraction of the agent's update budget")):  # fmt: skip
        path = tmp_path / f"{name}.toml"
        path.write_text(f'name = "{name}"\ntasks = ["hopper-medium"]\nseeds = [0, 1]\n'
                        f"[budget]\nsteps = 100\neval_every = 50\n{body}")  # fmt: skip
        st = ResultsStore(tmp_path / name)
        for spec in expand(load_suite(path)):
            if spec.agent_id == "a7":
                continue  # nothing stored: named in the note
            steps = long_steps if spec.agent_id == "a0" else 100
            _write(
                st, spec.suite, spec.key, spec.config_hash, spec.task_id, steps, 10.0 + spec.seed
            )
        labels.clear()
        assert learning_curves(collect(load_suite(path), st), tmp_path / f"{name}.png") is not None
        assert labels == [want]
    assert legends[0] == agents[:7]
    assert legends[1][0] == "a0 (500 updates)" and legends[1][1] == "a1 (100 updates)"
    assert [n for n in notes if n.startswith("no stored")] == [
        "no stored evaluation, not drawn: a7"
    ] * 2


CLAIMS = """
[[claim]]
claim = "PLDT beats DT"
source = "seed paper Table 2"
better = "pldt"
worse = "dt"

[[claim]]
claim = "DT beats PLDT on hopper"
source = "a made-up claim"
better = "dt"
worse = "pldt"
tasks = ["hopper-medium"]

[[claim]]
claim = "BC beats DT"
source = "another"
better = "bc"
worse = "dt"
"""


def test_a_claim_is_judged_once_every_seed_it_asks_for_is_in(tmp_path: Path) -> None:
    from pldt_bench.report.summary import claim_verdict

    # hopper-medium asks for 5 seeds ([task] seeds) and has 3: no verdict yet, however clear.
    path = tmp_path / "rep.toml"
    text = SUITE.replace("[budget]", "[task.hopper-medium]\nseeds = [0, 1, 2, 3, 4]\n[budget]")
    path.write_text(text + CLAIMS)
    st = ResultsStore(tmp_path / "results")
    fill(st, path, FINAL)
    suite = load_suite(path)
    on_hopper = claim_verdict(collect(suite, st), suite.claims[1], reps=100)
    assert "**undecided** (3 and 3 of 5 seeds complete; judged when all are)" in on_hopper
    # On both tasks the seeds every task has (3) decide: PLDT is above DT on every seed.
    assert "**holds**" in claim_verdict(collect(suite, st), suite.claims[0], reps=100)


def test_claims_are_judged_from_the_interval(tmp_path: Path) -> None:
    from pldt_bench.report.summary import claim_verdict, collect

    path = tmp_path / "rep.toml"
    path.write_text(SUITE + CLAIMS)
    st = ResultsStore(tmp_path / "results")
    fill(st, path, FINAL, checksum=OLD)
    suite = load_suite(path)
    res = collect(suite, st, only_stored=True)
    holds, opposite, few = (claim_verdict(res, c, reps=500) for c in suite.claims)
    # PLDT above DT on every seed of both tasks: P = 1, its CI above 0.5.
    assert "PLDT beats DT (seed paper Table 2): **holds**" in holds, holds
    assert "3 seeds on hopper-medium, walker2d-medium" in holds
    assert "exact rank test p = 0.005, every seed of one" in holds  # separated on two tasks
    # DT above PLDT is the opposite, on one task only: every PLDT seed above every DT seed, but
    # 3 vs 3 seeds complete separation has p = 0.1: no 3 seeds could give a verdict, and it says so.
    assert ("**not distinguishable with these seeds** (3 vs 3 runs per task on 1 task allow no p "
            "below 0.1, even with every run of one above every run of the other; 4 vs 4 could "
            "allow one (p 0.029))") in opposite  # fmt: skip
    assert opposite.endswith("p = 0.1, every seed of one above every seed of the other."), opposite
    assert "**undecided** (2 seeds, a verdict needs 3)" in few, few  # bc lacks seed 2
    # These runs say they trained on sha256:abab…, which no card pins: the verdict says so.
    from pldt_bench.report.leaderboard import _rebuilt_note

    assert "† Judged on runs whose data has been rebuilt since (hopper-medium)" in _rebuilt_note(
        res, ("hopper-medium",)
    )
    # Mixed on walker2d (PLDT 58, 61, 64 against DT's 60s): P = 0.83, but its CI reaches 0.5.
    mixed = ResultsStore(tmp_path / "mixed")
    fill(mixed, path, {**FINAL, ("pldt", "walker2d-medium"): [58.0, 61.0, 64.0]})
    verdict = claim_verdict(collect(suite, mixed, only_stored=True), suite.claims[0], reps=500)
    assert "**not distinguishable at this budget** (the rank test's p is above 0.05" in verdict
    assert "): P(pldt > dt) = 0.83" in verdict, verdict
    # A task without complete runs: the verdict names what is missing, not every task.
    partial = ResultsStore(tmp_path / "partial")
    fill(partial, path, {k: v for k, v in FINAL.items() if k != ("pldt", "walker2d-medium")})
    verdict = claim_verdict(collect(suite, partial, only_stored=True), suite.claims[0], reps=500)
    assert verdict == (
        "PLDT beats DT (seed paper Table 2): **undecided**: no complete runs yet of pldt on "
        "walker2d-medium (3 of its 6 runs complete); a verdict needs both agents' seeds on "
        "hopper-medium, walker2d-medium."
    ), verdict


def test_claims_are_checked_when_the_suite_is_read(tmp_path: Path) -> None:
    from pldt_bench.errors import BenchError

    cases = {
        'better = "pldt-typo"': "unknown agent 'pldt-typo'",
        'tasks = ["halfcheetah-medium"]': "unknown task 'halfcheetah-medium'",
        'better = "dt"': "better and worse name the same agent",
        'sauce = "x"': "unknown field 'sauce'",
    }
    base = '[[claim]]\nclaim = "x"\nsource = "y"\nbetter = "pldt"\nworse = "dt"\n'
    for change, message in cases.items():
        key = change.split(" = ")[0]
        text = (
            "\n".join(line for line in base.splitlines() if not line.startswith(key + " ="))
            + f"\n{change}\n"
        )
        path = tmp_path / "rep.toml"
        path.write_text(SUITE + text)
        with pytest.raises(BenchError, match=message) as e:
            load_suite(path)
        assert "\n" not in str(e.value)


def test_leaderboard_lists_the_shipped_suites_claims(tmp_path: Path) -> None:
    from pldt_bench.report.leaderboard import claims_section

    lines = claims_section(ResultsStore(tmp_path / "empty"), reps=200)
    text = "\n".join(lines)
    assert lines and lines[0] == "## Claims, judged"
    assert "`cpu-leaderboard`: PLDT beats DT" in text and "**undecided**" in text


def test_a_multi_direction_task_is_also_shown_per_direction(tmp_path: Path) -> None:
    from pldt_bench.report import render_markdown
    from pldt_bench.report.summary import collect

    path = tmp_path / "dir" / "rep.toml"
    path.parent.mkdir()
    path.write_text(SUITE.replace('["hopper-medium", "walker2d-medium"]', '["cheetah-dir-expert"]'))
    st = ResultsStore(tmp_path / "dir-results")
    # The evaluator's layout: each direction's episodes in the task's order (+1, then -1).
    halves = {"pldt": ([60.0, 62.0], [90.0, 92.0]), "dt": ([-10.0, 10.0], [0.0, 4.0])}
    for spec in expand(load_suite(path)):
        if spec.agent_id not in halves or spec.seed > 1:
            continue
        fwd, bwd = halves[spec.agent_id]
        normalized = [x + spec.seed for x in fwd + bwd]
        rf = st.run_file(spec.suite, spec.key)
        rf.write_header(
            {
                "run": spec.key,
                "config_hash": spec.config_hash,
                "task": spec.task_id,
                "train": {"eval_episodes": 2},
            }
        )  # 2 episodes per direction
        rf.write_eval({"run": spec.key, "step": 100, "steps": 100, "returns": normalized,
                       "lengths": [200] * 4, "normalized": normalized,
                       "return_mean": float(np.mean(normalized)),
                       "score": float(np.mean(normalized)), "time": "2026-12-18T00:00:00Z"})  # fmt: skip
    res = collect(load_suite(path), st)
    cell = res.cell("pldt", "cheetah-dir-expert")
    assert cell is not None and cell.by_direction == {
        1.0: {0: 61.0, 1: 62.0},
        -1.0: {0: 91.0, 1: 92.0},
    }
    md = render_markdown(res, None)
    table = md.split("## Per direction (final evaluation)", 1)[1]
    assert "| agent | forward (+1) | backward (−1) | both | seeds |" in table
    assert "| pldt | 61.5 ± 0.5 | 91.5 ± 0.5 | 76.5 ± 0.5 | 2 of 3 |" in table
    assert "| dt | 0.5 ± 0.5 | 2.5 ± 0.5 | 1.5 ± 0.5 | 2 of 3 |" in table
    assert "| bc |" not in table  # nothing stored
    assert "10 episodes per direction on cheetah-dir-expert" in md.split("## Budget", 1)[1]
    # A record whose episode count is not episodes × directions is not split.
    from pldt_bench.report.summary import direction_scores

    one = {"score": 1.0, "normalized": [1.0, 2.0, 3.0, 4.0]}
    assert direction_scores(one, (1.0, -1.0), episodes=4) == {}
    assert direction_scores(one, (1.0, -1.0), episodes=2) == {1.0: 1.5, -1.0: 3.5}
    # Other tasks have no such section.
    other = tmp_path / "rep.toml"
    other.write_text(SUITE)
    fill(plain := ResultsStore(tmp_path / "results"), other, FINAL)
    assert "Per direction" not in render_markdown(collect(load_suite(other), plain), None)


def test_an_agent_on_some_tasks_reads_na_elsewhere_and_a_run_left_there_is_not_counted(
    tmp_path: Path,
) -> None:
    """dt's entry lists walker2d-medium only: its hopper cell is "n/a", not pending; a dt run
    stored on hopper-medium (before the entry was restricted) shows nowhere: not in the
    tables, the average, the notes or the CSV."""
    from pldt_bench.report.tables import summary_csv

    full = tmp_path / "full" / "rep.toml"
    full.parent.mkdir()
    full.write_text(SUITE)
    st = ResultsStore(tmp_path / "results")
    fill(st, full, FINAL)  # every agent on both tasks, dt's hopper runs included
    path = tmp_path / "rep.toml"
    path.write_text(SUITE.replace('card = "dt"\n', 'card = "dt"\ntasks = ["walker2d-medium"]\n'))
    res = collect(load_suite(path), st)
    md = render_markdown(res, aggregates(res, reps=50))
    assert _row(md, "Final", "hopper-medium")[1:4] == [
        "**52.0 ± 1.6**",
        "n/a",
        "30.5 ± 0.5 (2/3 seeds)",
    ]
    assert _row(md, "Final", "walker2d-medium")[2] == "60.0 ± 0.0"
    assert ("dt", "hopper-medium") not in res.cells
    assert "dt runs on walker2d-medium only (its entry's tasks; n/a elsewhere)" in md
    assert "dt on hopper-medium" not in md
    assert ",dt,hopper-medium," not in summary_csv(res)
    assert _row(md, "Final", "**average**")[2] == "—"  # not over every task


def test_the_budget_table_names_what_makes_each_arm_a_variant(tmp_path: Path) -> None:
    # The ablation arms' rows read like PLDT's own unless the setting that makes each one
    # another method is shown.
    from pldt_bench.report import budget_table
    from pldt_bench.report.summary import collect

    res = collect(load_suite("ablations"), ResultsStore(tmp_path / "results"))
    rows = {line.split("|")[1].strip(): line for line in budget_table(res).splitlines()[2:]}
    assert "; use_prompt = false" in rows["pldt-no-prompt"]
    assert "; extractor = none" in rows["pldt-no-extractor"]
    assert "; extractor_scope = local" in rows["pldt-local"]
    assert ";" not in rows["pldt"] and ";" not in rows["dt"]


def test_the_hours_a_run_took_are_its_training_and_its_evaluations(tmp_path: Path) -> None:
    from pldt_bench.report.leaderboard import run_seconds
    from pldt_bench.results import RunRecords

    evals = tuple({"step": k, "steps": 20, "train_wall_time": 10.0 * k, "eval_wall_time": 2.5}
                  for k in (10, 20))  # fmt: skip
    # The trainer takes train_wall_time after each evaluation: the evaluations are in it.
    assert run_seconds(RunRecords("bc/t/seed0", None, evals, tmp_path)) == 200.0
    assert run_seconds(RunRecords("bc/t/seed0", None, evals[:1], tmp_path)) == 0.0  # no final

"""Per-cell provenance (issue 16 §1): adding an agent to a suite's results changes no other
cell — its score text, its provenance row, its hover text, its data mark — byte for byte, and
the board's date says when each evaluation was made instead of moving to the newest one."""

from __future__ import annotations

from pathlib import Path

from pldt_bench.catalog.datasets import dataset_registry
from pldt_bench.report.leaderboard import render_suite_leaderboard
from pldt_bench.report.site import render_page
from pldt_bench.report.summary import aggregates, collect
from pldt_bench.results import ResultsStore
from pldt_bench.runner import expand, load_suite

SUITE = """
name = "prov"
description = "provenance test"
tasks = ["hopper-medium", "walker2d-medium"]
seeds = [0, 1, 2]
reference_agent = "pldt"

[budget]
steps = 100
eval_every = 50

[[agent]]
card = "pldt"

[[agent]]
card = "dt"
"""
OLD = "sha256:" + "ab" * 32  # data no card pins any more: marked †


def _write(store: ResultsStore, key: str, h: str, task: str, score: float, checksum: str,
           time: str, revision: str) -> None:  # fmt: skip
    rf = store.run_file("prov", key)
    rf.write_header({"run": key, "config_hash": h, "task": task, "dataset_checksum": checksum,
                     "versions": {"gymnasium": "1.4.0"}, "git_revision": revision,
                     "config": {"n_embd": 64}, "train": {"steps": 100}})  # fmt: skip
    for step, s in ((50, score - 5), (100, score)):
        rf.write_eval({"run": key, "step": step, "steps": 100, "returns": [s, s],
                       "lengths": [10, 10], "normalized": [s, s], "return_mean": s * 10,
                       "score": s, "score_std": 0.0, "train_wall_time": 1.0 * step,
                       "config_hash": h, "dataset_checksum": checksum, "git_revision": revision,
                       "time": time})  # fmt: skip


def _cells(md: str, section: str, agents: list[str]) -> dict[tuple[str, str], str]:
    """(task, agent) → the cell text of a task × agent table, bold stripped (bold marks the
    row's best, a property of the row, not of the cell)."""
    lines = md.split(section, 1)[1].split("\n\n", 2)[1].splitlines()
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    out = {}
    for line in lines[2:]:
        cells = [c.strip().replace("**", "") for c in line.strip("|").split("|")]
        for a in agents:
            out[(cells[0], a)] = cells[head.index(a)]
    return out


def _rows(md: str, agents: list[str]) -> list[str]:
    part = md.split("### Provenance", 1)[1].split("</details>", 1)[0]
    return [x for x in part.splitlines() if any(x.startswith(f"| {a} |") for a in agents)]


def test_adding_an_agent_leaves_the_other_cells_byte_identical(tmp_path: Path) -> None:
    path = tmp_path / "prov.toml"
    path.write_text(SUITE)
    suite = load_suite(path)
    store = ResultsStore(tmp_path / "results")
    for spec in expand(suite):
        base = 50.0 if spec.agent_id == "pldt" else 40.0
        _write(store, spec.key, spec.config_hash, spec.task_id, base + spec.seed, OLD,
               "2026-12-13T04:00:00Z", "0123456789abcdef0123")  # fmt: skip
    before = render_suite_leaderboard(suite, store, reps=200)
    res0 = collect(suite, store)
    page0 = render_page(res0, aggregates(res0, reps=200))

    # A user's agent joins two days later, on the data the cards pin now, from newer code.
    cards = dataset_registry()
    for spec in expand(suite):
        if spec.agent_id != "dt":
            continue
        pinned = str(cards[f"{spec.task_id}-v0"].checksum)
        _write(store, spec.key.replace("dt/", "my_agent/"), "sha256:user", spec.task_id,
               30.0 + spec.seed, pinned, "2026-12-17T09:00:00Z", "fedcba9876543210fedc")  # fmt: skip
    after = render_suite_leaderboard(suite, store, reps=200)
    res1 = collect(suite, store)
    page1 = render_page(res1, aggregates(res1, reps=200))

    old = ["pldt", "dt"]
    for section in ("### Final evaluation", "### Best evaluation"):
        assert _cells(after, section, old) == _cells(before, section, old)
    assert "my_agent" in _cells(after, "### Final evaluation", ["my_agent"]).__repr__()
    assert _rows(after, old) == _rows(before, old) and len(_rows(before, old)) == 4
    assert "| my_agent | hopper-medium | 0, 1, 2 | 2026-12-17 |" in after
    # The data the old runs trained on keeps its † in every row; the new checksum has none.
    for task in ("hopper-medium", "walker2d-medium"):
        row = next(
            x for x in after.split("### Data")[1].splitlines() if x.startswith(f"| {task} |")
        )
        assert "abababababab †" in row
        assert str(cards[f"{task}-v0"].checksum).split(":")[1][:12] + " †" not in row
    # The date is per cell, and the board's says how many evaluations each day holds.
    assert "Measured 2026-12-13;" in before
    assert "Measured 2026-12-13 to 2026-12-17 (24 on 2026-12-13, 12 on 2026-12-17)" in after
    # The web page's hover text of every old cell is unchanged too.
    for a in old:
        for t in ("hopper-medium", "walker2d-medium"):
            text = res0.cells[(a, t)].provenance.text()
            assert text == res1.cells[(a, t)].provenance.text()
            assert f'title="{text}' in page0 and f'title="{text}' in page1
            assert "2026-12-13" in text and "abababababab" in text and "0123456789ab" in text

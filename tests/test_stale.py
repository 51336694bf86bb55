"""Results trained on data that the task's card no longer pins are stale: the plan counts them
as not done, and the runner moves them aside (never deletes them) before redoing them."""

from __future__ import annotations

import json
from pathlib import Path

from pldt_bench.data.cache import resolve
from pldt_bench.results import ResultsStore
from pldt_bench.runner import expand, load_suite
from pldt_bench.runner.driver import SUPERSEDED, plan, supersede
from pldt_bench.runner.execute import run_dir

SUITE = """
name = "stale"
tasks = ["hopper-medium"]
seeds = [0]
[budget]
steps = 20
eval_every = 10
eval_episodes = 2
[[agent]]
card = "bc"
"""


def _store_run(store: ResultsStore, spec, checksum: str) -> Path:  # type: ignore[no-untyped-def]
    path = store.run_path(spec.suite, spec.key)
    path.parent.mkdir(parents=True, exist_ok=True)
    fmt = {"format": "pldt-bench-result", "format_version": 1, "run": spec.key}
    lines = [{**fmt, "kind": "run", "config_hash": spec.config_hash, "dataset_checksum": checksum}]
    for step in (10, 20):
        lines.append({**fmt, "kind": "eval", "step": step, "steps": 20, "score": 1.0, "returns": [1.0],
                      "config_hash": spec.config_hash, "dataset_checksum": checksum})  # fmt: skip
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    return path


def test_results_on_other_data_are_stale_and_moved_aside(tmp_path: Path) -> None:
    (tmp_path / "stale.toml").write_text(SUITE)
    (spec,) = expand(load_suite(tmp_path / "stale.toml"))
    pinned = resolve("hopper-medium")[0].checksum
    assert pinned
    store = ResultsStore(tmp_path / "results")
    runs = tmp_path / "runs"

    _store_run(store, spec, pinned)
    (state,) = plan([spec], store, runs)
    assert state.complete and not state.stale  # trained on the pinned data: done

    old = "sha256:" + "ab" * 32
    path = _store_run(store, spec, old)
    (state,) = plan([spec], store, runs)
    assert state.stale == old and not state.complete and state.evals_stored == 0
    rdir = run_dir(runs, spec)
    rdir.mkdir(parents=True)
    kept = supersede(store, state, runs)
    assert not path.exists() and not rdir.exists()  # redone from scratch on the current data
    assert kept == store.root / SUPERSEDED / "stale" / f"{spec.key}.{'ab' * 6}.jsonl"
    assert json.loads(kept.read_text().splitlines()[1])["dataset_checksum"] == old
    assert store.suites() == []  # the kept copy is never read as a suite
    (state,) = plan([spec], store, runs)
    assert not state.stale and not state.complete


def test_the_leaderboards_run_count_is_the_dry_runs(tmp_path: Path) -> None:
    from pldt_bench.report.leaderboard import run_status
    from pldt_bench.runner.driver import is_complete

    (tmp_path / "stale.toml").write_text(SUITE.replace("seeds = [0]", "seeds = [0, 1, 2, 3]"))
    specs = expand(load_suite(tmp_path / "stale.toml"))
    store = ResultsStore(tmp_path / "results")
    pinned = resolve("hopper-medium")[0].checksum
    _store_run(store, specs[0], pinned)  # complete
    _store_run(store, specs[1], "sha256:" + "ab" * 32)  # complete on rebuilt data: stale
    partial = _store_run(store, specs[2], pinned)  # its final evaluation missing
    partial.write_text("".join(partial.read_text().splitlines(keepends=True)[:2]))
    # specs[3]: nothing stored
    states = plan(specs, store, tmp_path / "runs")
    assert [s.complete for s in states] == [is_complete(store, s) for s in specs]
    assert [s.complete for s in states] == [True, False, False, False]
    # A file of another configuration is refused by plan() and simply not complete here.
    other = _store_run(store, specs[3], pinned)
    other.write_text(other.read_text().replace(specs[3].config_hash, "sha256:other"))
    assert not is_complete(store, specs[3])
    table = "\n".join(run_status(store, [str(tmp_path / "stale.toml")]))
    assert "| `stale` | 1 of 4 | 1 of 4 | — | `pldt-bench run stale --results results` |" in table


def test_a_cell_trained_on_rebuilt_data_is_marked_with_the_reason(tmp_path: Path) -> None:
    from pldt_bench.report import notes
    from pldt_bench.report.summary import collect
    from pldt_bench.report.tables import score_table, summary_csv

    (tmp_path / "stale.toml").write_text(
        SUITE.replace('card = "bc"', 'card = "bc"\n[[agent]]\ncard = "dt"')
    )
    bc, dt = expand(load_suite(tmp_path / "stale.toml"))
    store = ResultsStore(tmp_path / "results")
    _store_run(store, bc, resolve("hopper-medium")[0].checksum)
    _store_run(store, dt, "sha256:" + "ab" * 32)  # the card pins other data now
    res = collect(load_suite(tmp_path / "stale.toml"), store)
    assert not res.cell("bc", "hopper-medium").rebuilt  # type: ignore[union-attr]
    assert res.cell("dt", "hopper-medium").rebuilt  # type: ignore[union-attr]
    assert "| hopper-medium | **1.0** | **1.0** † |" in score_table(res)
    assert "dt on hopper-medium (†): trained on data its card no longer pins" in " ".join(
        notes(res)
    )
    assert summary_csv(res).splitlines()[2].endswith(",False,True")  # stale, rebuilt
    # What the table marks is what the dry run redoes.
    assert [s.complete for s in plan([bc, dt], store, tmp_path / "runs")] == [True, False]


def test_a_delayed_variant_is_not_stale_for_training_on_its_parents_data_transformed(
    tmp_path: Path,
) -> None:
    # Its rewards are moved, so its data's checksum is never the parent's pin: it was counted
    # stale, and every delayed run would have been moved aside and retrained forever.
    (tmp_path / "stale.toml").write_text(
        SUITE.replace('"hopper-medium"', '"hopper-medium-delayed"')
    )
    (spec,) = expand(load_suite(tmp_path / "stale.toml"))
    store = ResultsStore(tmp_path / "results")
    _store_run(store, spec, "sha256:" + "cd" * 32)  # the delayed data's own checksum
    (state,) = plan([spec], store, tmp_path / "runs")
    assert state.complete and not state.stale

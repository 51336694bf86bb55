"""Results trained on data that the task's card no longer pins are stale: the plan counts them
as not done, and the runner moves them aside (never deletes them) before redoing them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pldt_bench.data.cache import resolve
from pldt_bench.results import ResultsStore
from pldt_bench.runner import currency, expand, load_suite
from pldt_bench.runner.driver import SUPERSEDED, plan, supersede
from pldt_bench.runner.execute import run_dir


@pytest.fixture(autouse=True)
def _no_cached_data(monkeypatch: pytest.MonkeyPatch) -> None:
    """As on a machine whose cache holds no dataset (whatever PLDT_BENCH_HOME_KEEP keeps)."""
    monkeypatch.setattr(currency, "_cache_header", lambda dataset_id: None)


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
    assert (
        "| `stale` | 1 of 4 | 1 of 4 | — | 0.0 | no stated cost | "
        "`pldt-bench run stale --results results` |"
    ) in table  # these hand-made runs record no times; the suite states no cost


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
    path = _store_run(store, spec, "sha256:" + "cd" * 32)  # the delayed data's own checksum
    _add_source(path, resolve("hopper-medium")[0].checksum)  # made from the parent's pin
    (state,) = plan([spec], store, tmp_path / "runs")
    assert state.complete and not state.stale
    _add_source(path, "sha256:" + "ab" * 32)  # made from the parent's data before a rebuild
    (state,) = plan([spec], store, tmp_path / "runs")
    assert state.stale == "sha256:" + "ab" * 32


def _interval_spec(tmp_path: Path, interval: int = 10):  # type: ignore[no-untyped-def]
    text = SUITE.replace("seeds = [0]", f"seeds = [0]\nreward_intervals = [{interval}]")
    (tmp_path / "stale.toml").write_text(text)
    (spec,) = expand(load_suite(tmp_path / "stale.toml"))
    return spec


def test_a_run_on_moved_rewards_is_judged_by_the_data_it_transformed(tmp_path: Path) -> None:
    # An interval variant trains on its task's data with the rewards released every k steps,
    # so its training set's checksum is never the pin: its records state the source's, which
    # is what is compared with the pin (the interval runs had been counted stale forever).
    spec = _interval_spec(tmp_path)
    assert spec.key == "bc/hopper-medium@interval10/seed0"
    pinned = resolve("hopper-medium")[0].checksum
    store = ResultsStore(tmp_path / "results")
    transformed = "sha256:" + "cd" * 32
    path = _store_run(store, spec, transformed)
    _add_source(path, pinned)
    (state,) = plan([spec], store, tmp_path / "runs")
    assert state.complete and not state.stale
    old = "sha256:" + "ab" * 32  # made from data the card no longer pins
    _add_source(path, old)
    (state,) = plan([spec], store, tmp_path / "runs")
    assert state.stale == old and not state.complete


def test_old_records_on_moved_rewards_are_checked_against_the_pinned_data_transformed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Records written before runs stated their source: the stored checksum is compared with
    # what the pinned data gives transformed now.
    spec = _interval_spec(tmp_path)
    store = ResultsStore(tmp_path / "results")
    now = "sha256:" + "cd" * 32
    monkeypatch.setattr(currency, "transformed_checksum", lambda task, k: now)
    _store_run(store, spec, now)
    (state,) = plan([spec], store, tmp_path / "runs")
    assert state.complete and not state.stale
    old = "sha256:" + "ef" * 32  # the transform of data rebuilt since
    _store_run(store, spec, old)
    (state,) = plan([spec], store, tmp_path / "runs")
    assert state.stale == old and not state.complete
    # Without the data built there is nothing to compare with: kept, never moved aside.
    monkeypatch.setattr(currency, "transformed_checksum", lambda task, k: None)
    (state,) = plan([spec], store, tmp_path / "runs")
    assert state.complete and not state.stale


def test_a_stale_interval_cell_is_marked_in_the_report(tmp_path: Path) -> None:
    from pldt_bench.report.leaderboard import provenance_table
    from pldt_bench.report.summary import collect

    spec = _interval_spec(tmp_path)
    store = ResultsStore(tmp_path / "results")
    transformed = "sha256:" + "cd" * 32
    _add_source(_store_run(store, spec, transformed), "sha256:" + "ab" * 32)
    res = collect(load_suite(tmp_path / "stale.toml"), store)
    cell = res.cell("bc", "hopper-medium@interval10")
    assert cell is not None and cell.rebuilt
    assert cell.provenance.stale_checksums == (transformed,)
    assert "cdcdcdcdcdcd †" in provenance_table(res)


def _add_source(path: Path, source: str) -> None:
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    path.write_text("".join(json.dumps({**x, "source_checksum": source}) + "\n" for x in lines))


def test_an_interval_of_one_is_the_data_itself(tmp_path: Path) -> None:
    # Interval 1 releases every reward where it is: it is the dense task itself, so a record is
    # compared with the pin directly, built or not (interval-1 runs on rebuilt data had read
    # "complete" on a machine without the data).
    text = SUITE.replace("seeds = [0]", "seeds = [0]\nreward_intervals = [1, 10]")
    (tmp_path / "stale.toml").write_text(text)
    spec, _ = expand(load_suite(tmp_path / "stale.toml"))
    assert spec.reward_interval is None and spec.key == "bc/hopper-medium/seed0"  # dense itself
    assert not currency.moves_rewards("hopper-medium", 1)  # an old header's interval 1 too
    store = ResultsStore(tmp_path / "results")
    _store_run(store, spec, "sha256:" + "ab" * 32)
    (state,) = plan([spec], store, tmp_path / "runs")
    assert state.stale == "sha256:" + "ab" * 32


def test_each_line_is_judged_on_its_own(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A run resumed after an upgrade keeps its old header (no source_checksum) and adds lines
    # that state it: a stale source in the new lines is not hidden by the old header.
    spec = _interval_spec(tmp_path)
    store = ResultsStore(tmp_path / "results")
    trained = "sha256:" + "cd" * 32
    monkeypatch.setattr(currency, "transformed_checksum", lambda task, k: trained)
    path = _store_run(store, spec, trained)
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    lines[-1]["source_checksum"] = "sha256:" + "ab" * 32
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    (state,) = plan([spec], store, tmp_path / "runs")
    assert state.stale == "sha256:" + "ab" * 32


@pytest.mark.parametrize(
    ("meta", "current"),
    [
        ({"origin": "import:d4rl_hdf5"}, True),  # the user's import for this card
        ({"accepted_mismatch": True, "card_checksum": "PIN"}, True),  # accepted against the pin
        ({"accepted_mismatch": True, "card_checksum": "sha256:other"}, False),  # another pin's
        ({}, False),  # a card build of other data (refused where a run loads it)
    ],
)
def test_imported_or_accepted_data_is_what_the_task_trains_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, meta: dict, current: bool
) -> None:
    # Every run on a user's imported data records its checksum, never the pin: judged against
    # the pin alone, each would be moved aside and retrained on every `pldt-bench run`.
    (tmp_path / "stale.toml").write_text(SUITE)
    (spec,) = expand(load_suite(tmp_path / "stale.toml"))
    pinned = resolve("hopper-medium")[0].checksum
    held = "sha256:" + "77" * 32
    meta = {k: pinned if v == "PIN" else v for k, v in meta.items()}
    monkeypatch.setattr(currency, "_cache_header", lambda dataset_id: (held, meta))
    assert currency.current_checksum("hopper-medium") == (held if current else pinned)
    store = ResultsStore(tmp_path / "results")
    _store_run(store, spec, held)
    (state,) = plan([spec], store, tmp_path / "runs")
    assert state.complete is current and bool(state.stale) is not current


def test_the_transformed_checksum_is_what_a_run_trains_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The legacy comparison is only as good as this equality: the checksum computed from the
    # cache is the checksum of the training set a run loads (delayed, and an interval).
    from conftest import hopper_episodes

    from pldt_bench.data import cache
    from pldt_bench.runner.execute import load_episodes

    dense = hopper_episodes(n=3, steps=25)
    pinned = resolve("hopper-medium")[0].checksum

    def load(task_id: str, **_: object):  # type: ignore[no-untyped-def]
        task = cache.resolve(task_id)[1]
        return (
            cache._reward_transform("delayed")(dense) if task and task.reward_transform else dense
        )

    monkeypatch.setattr(currency, "_cache_header", lambda dataset_id: (pinned, {}))
    monkeypatch.setattr(currency, "load_dataset", load)
    monkeypatch.setattr(cache, "load_dataset", load)
    monkeypatch.setattr(cache, "is_built", lambda dataset_id: True)
    currency._transformed.cache_clear()
    spec = _interval_spec(tmp_path, 10)
    assert currency.transformed_checksum("hopper-medium", 10) == load_episodes(spec).checksum()
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "stale.toml").write_text(
        SUITE.replace('"hopper-medium"', '"hopper-medium-delayed"')
    )
    (delayed,) = expand(load_suite(tmp_path / "d" / "stale.toml"))
    got = currency.transformed_checksum("hopper-medium-delayed", None)
    assert got == load_episodes(delayed).checksum() != dense.checksum()
    assert load_episodes(delayed).metadata["source_checksum"] == dense.checksum()
    currency._transformed.cache_clear()

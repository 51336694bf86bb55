"""Shared arms (``runs_from``): a suite reuses another suite's agent and its stored runs, so
an experiment's reference arm (PLDT at the board's budget) is trained once. The shared runs are
stored where they are defined, a configuration that differs is refused before anything runs,
and a suite cannot share with itself or in a circle."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from test_runner import tiny_suite

from pldt_bench.cli import main
from pldt_bench.errors import BenchError, CatalogError, UnknownIdError
from pldt_bench.report.summary import collect
from pldt_bench.results import ResultsStore
from pldt_bench.runner import expand, load_suite, run_suite


def sharing_suite(folder: Path, name: str = "exp", *, tasks: str = '["hopper-medium"]',
                  extra_task: str = "", shared: str = 'id = "dt"\nruns_from = "tiny.toml"') -> Path:  # fmt: skip
    """Suite `exp`: the tiny suite's DT as a shared arm, and a BC of its own."""
    path = folder / f"{name}.toml"
    path.write_text(f"""
name = "{name}"
tasks = {tasks}
seeds = [0]

[budget]
steps = 20
eval_every = 10
eval_episodes = 2
eval_max_episode_steps = 30
checkpoint_every = 10

[task.hopper-medium]
dataset_file = "tiny.npz"
{extra_task}
[[agent]]
{shared}

[[agent]]
id = "bc-own"
card = "bc"
set = {{ hidden_dim = 16, batch_size = 16 }}
""")
    return path


def test_a_shared_arm_is_trained_once_where_it_is_defined(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "suites"
    base = tiny_suite(folder)
    exp = sharing_suite(folder)
    results, runs = tmp_path / "results", tmp_path / "runs"
    first = run_suite(load_suite(base), results_root=results, runs_root=runs, progress=False)
    assert sorted(first.done) == ["bc/hopper-medium/seed0", "dt/hopper-medium/seed0"]
    shared_file = results / "tiny/dt/hopper-medium/seed0.jsonl"
    before = shared_file.read_bytes()

    assert main(["run", str(exp), "--dry-run", "--results", str(results), "--runs-dir",
                 str(runs)]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "dt/hopper-medium/seed0" in out and "complete (stored in tiny)" in out
    assert "2 runs, 1 complete, 1 to do" in out

    second = run_suite(load_suite(exp), results_root=results, runs_root=runs, progress=False)
    assert second.already_complete == 1 and second.done == ["bc-own/hopper-medium/seed0"]
    assert shared_file.read_bytes() == before  # not retrained, not appended to
    store = ResultsStore(results)
    assert sorted(store.runs("exp")) == ["bc-own/hopper-medium/seed0"]  # nothing copied

    res = collect(load_suite(exp), store)
    dt, bc = res.cell("dt", "hopper-medium"), res.cell("bc-own", "hopper-medium")
    assert dt is not None and bc is not None and dt.n == 1 and bc.n == 1
    theirs = collect(load_suite(base), store).cell("dt", "hopper-medium")
    assert theirs is not None and dt.final == theirs.final
    assert second.evals_after == 4  # the suite's evaluations, the shared run's included
    # The board's "N evaluations in …" line names both folders the evaluations came from.
    assert res.homes == {"exp": 2, "tiny": 2}
    assert res.stored_in() == "`results/exp/` (2) and `results/tiny/` (2, shared runs)"
    assert collect(load_suite(base), store).stored_in() == "`results/tiny/`"
    # The suite's report and its evaluations.csv include the shared run (stored under `tiny`).
    assert main(["report", str(exp), "--results", str(results), "--out", str(tmp_path / "rep"),
                 "--no-plots"]) == 0  # fmt: skip
    rows = (tmp_path / "rep" / "evaluations.csv").read_text().splitlines()
    assert len(rows) == 1 + 4 and sum(r.startswith("tiny,") for r in rows[1:]) == 2
    report = (tmp_path / "rep" / "report.md").read_text()
    assert "dt on hopper-medium: the runs of suite tiny (a shared arm" in report


def test_a_queue_of_suites_runs_in_one_pool_and_a_shared_run_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # `pldt-bench run A B`: both suites' runs in order in one pool (the workers do not wait at
    # a suite's end), the run B shares with A trained once, its evaluations counted once.
    from pldt_bench.runner import run_queue

    folder = tmp_path / "suites"
    base, exp = tiny_suite(folder), sharing_suite(folder)
    results, runs = tmp_path / "results", tmp_path / "runs"
    args = ["--results", str(results), "--runs-dir", str(runs)]
    assert main(["run", str(base), str(exp), "--dry-run", *args]) == 0
    out = capsys.readouterr().out
    assert "== suite tiny (1 of 2)" in out and "\n== suite exp (2 of 2)" in out
    # The queue's total counts the shared run once (these suites state no costs).
    assert "== queue: 3 runs to do over 2 suites; cost: not stated for every agent" in out
    queue = [load_suite(base), load_suite(exp)]
    done = run_queue(queue, results_root=results, runs_root=runs, progress=False, workers=2)
    assert done.total == 3 and not done.failed
    assert sorted(done.done) == [
        "bc-own/hopper-medium/seed0", "bc/hopper-medium/seed0", "dt/hopper-medium/seed0"
    ]  # fmt: skip
    assert done.evals_after == 6  # 3 runs × 2 evaluations: the shared run's counted once
    assert main(["run", str(base), str(exp), *args, "--no-progress"]) == 0
    assert (
        "suites tiny, exp: 3/3 runs complete (3 before, 0 now), 0 failed" in capsys.readouterr().out
    )
    # A suite named twice (by name and by file too) is refused before anything runs or prints.
    shipped = Path(__file__).resolve().parents[1] / "suites" / "quick.toml"
    for twice in ([str(base), str(base)], [str(base), str(base), "--dry-run"],
                  ["quick", str(shipped), "--dry-run"]):  # fmt: skip
        assert main(["run", *twice, *args]) == 2
        out, err = capsys.readouterr()
        assert out == "" and len(err.strip().splitlines()) == 1, err
        assert "is named twice in the queue; name each suite once" in err


def test_a_queue_tells_apart_two_suites_runs_of_the_same_key(tmp_path: Path) -> None:
    # Both suites have their own dt/hopper-medium/seed0: the outcome names each by its suite.
    from pldt_bench.runner import run_queue

    a = tiny_suite(tmp_path / "suites", steps=10, every=10)
    b = tiny_suite(tmp_path / "suites", name="tiny2", steps=10, every=10)
    out = run_queue([load_suite(a), load_suite(b)], results_root=tmp_path / "results",
                    runs_root=tmp_path / "runs", progress=False)  # fmt: skip
    assert out.total == 4 and not out.failed
    assert out.done == ["tiny:dt/hopper-medium/seed0", "tiny:bc/hopper-medium/seed0",
                        "tiny2:dt/hopper-medium/seed0", "tiny2:bc/hopper-medium/seed0"]  # fmt: skip


def test_runs_on_tasks_the_defining_suite_lacks_are_the_suites_own(tmp_path: Path) -> None:
    folder = tmp_path / "suites"
    tiny_suite(folder)
    exp = sharing_suite(
        folder,
        tasks='["hopper-medium", "hopper-medium-delayed"]',
        extra_task='[task.hopper-medium-delayed]\ndataset_file = "tiny.npz"\n',
    )
    where = {s.key: s.suite for s in expand(load_suite(exp))}
    assert where == {
        "dt/hopper-medium/seed0": "tiny",
        "dt/hopper-medium-delayed/seed0": "exp",
        "bc-own/hopper-medium/seed0": "exp",
        "bc-own/hopper-medium-delayed/seed0": "exp",
    }


def test_a_task_with_more_seeds_shares_them_all(tmp_path: Path) -> None:
    # The defining suite runs hopper-medium on seeds 0-2 ([task] seeds): an experiment with those
    # seeds finds all three there, and its seed 3 is its own.
    folder = tmp_path / "suites"
    tiny = tiny_suite(folder)
    tiny.write_text(
        tiny.read_text().replace(
            'dataset_file = "tiny.npz"', 'dataset_file = "tiny.npz"\nseeds = [0, 1, 2]', 1
        )
    )
    exp = sharing_suite(folder)
    exp.write_text(exp.read_text().replace("seeds = [0]", "seeds = [0, 1, 2, 3]"))
    where = {s.key: s.suite for s in expand(load_suite(exp)) if s.agent_id == "dt"}
    assert where == {f"dt/hopper-medium/seed{k}": "tiny" if k < 3 else "exp" for k in range(4)}


def test_a_shared_arm_configured_differently_is_refused_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "suites"
    tiny_suite(folder)
    exp = sharing_suite(folder, extra_task="target_return = 1234.0\n")
    with pytest.raises(BenchError, match=r"shares its runs with suite 'tiny', but run "
                       r"dt/hopper-medium/seed0 is configured differently"):  # fmt: skip
        load_suite(exp)
    results = tmp_path / "results"
    assert main(["run", str(exp), "--results", str(results), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "make them equal" in err and "Traceback" not in err
    assert not results.exists()


@pytest.mark.parametrize(
    "shared, error, match",
    [
        (
            'id = "dt"\nruns_from = "tiny.toml"\ncard = "dt"',
            CatalogError,
            r"'card' cannot go with runs_from",
        ),
        (
            'id = "dt"\nruns_from = "tiny.toml"\nset = { n_layer = 2 }',
            CatalogError,
            r"'set' cannot go with runs_from",
        ),
        ('id = "gdt"\nruns_from = "tiny.toml"', UnknownIdError, r"gdt"),
        ('id = "dt"\nruns_from = "no-such-suite"', UnknownIdError, r"no-such-suite"),
        ('id = "dt"\nruns_from = "missing.toml"', CatalogError, r"no suite file"),
        ('id = "dt"\nruns_from = 3', CatalogError, r"runs_from"),
        ('runs_from = "tiny.toml"', CatalogError, r"'id'"),
        ('id = "dt"\nruns_from = "exp.toml"', CatalogError, r"leads back to a suite"),
    ],
)
def test_bad_runs_from_is_one_line_naming_the_fix(
    tmp_path: Path, shared: str, error: type[Exception], match: str
) -> None:
    folder = tmp_path / "suites"
    tiny_suite(folder)
    with pytest.raises(error, match=match):
        load_suite(sharing_suite(folder, shared=shared))


def test_two_suites_sharing_with_each_other_are_refused(tmp_path: Path) -> None:
    folder = tmp_path / "suites"
    tiny_suite(folder)
    sharing_suite(folder, "one", shared='id = "dt"\nruns_from = "two.toml"')
    two = sharing_suite(folder, "two", shared='id = "dt"\nruns_from = "one.toml"')
    with pytest.raises(CatalogError, match="leads back to a suite being read"):
        load_suite(two)


def test_a_chain_of_shares_names_the_suite_that_defines_the_agent(tmp_path: Path) -> None:
    folder = tmp_path / "suites"
    tiny_suite(folder)
    sharing_suite(folder, "one")
    two = sharing_suite(folder, "two", shared='id = "dt"\nruns_from = "one.toml"')
    with pytest.raises(CatalogError, match="itself shared from suite 'tiny'; point runs_from at"):
        load_suite(two)


def test_a_queues_cost_counts_each_run_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # delayed shares its dense arms with cpu-leaderboard: in a queue of both they are priced once.
    from pldt_bench.runner.runs import estimate_seconds

    board, delayed = load_suite("cpu-leaderboard"), load_suite("delayed")
    own = [r for r in expand(delayed) if r.suite == "delayed"]
    want = estimate_seconds(board, expand(board)) + estimate_seconds(delayed, own)  # type: ignore[operator]
    args = ["--results", str(tmp_path / "r"), "--runs-dir", str(tmp_path / "runs")]
    assert main(["run", "delayed", "cpu-leaderboard", "--dry-run", *args]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith(f"== queue: {len(expand(board)) + len(own)} runs to do over 2 suites")
    assert f"cost: {want / 3600:.1f} CPU-hours" in line


def test_the_queue_order_is_suite_by_suite_then_seed_by_seed() -> None:
    # A run a later suite shares keeps the place of the first suite that names it; within a
    # suite every agent on every task takes its first seed before any takes its second, per-task
    # seed lists included (hopper-medium-expert runs 5 seeds on the board, the others 3).
    from pldt_bench.runner.driver import run_order

    delayed, board = expand(load_suite("delayed")), expand(load_suite("cpu-leaderboard"))
    order = run_order({"delayed": delayed, "cpu-leaderboard": board})
    assert order["cpu-leaderboard", "pldt/hopper-medium-expert/seed0"][:2] == (0, 0)  # delayed's
    assert order["cpu-leaderboard", "pldt/hopper-medium/seed0"][:2] == (1, 0)
    assert order["cpu-leaderboard", "pldt/hopper-medium-expert/seed4"][:2] == (0, 4)
    queue = sorted(order, key=order.__getitem__)
    board_only = [k for k in queue if order[k][0] == 1]
    seeds = [int(k[1].rsplit("seed", 1)[1]) for k in board_only]
    assert seeds == sorted(seeds)  # seed by seed (the shared hopper-medium-expert ones went first)
    assert len(queue) == len({(r.suite, r.key) for r in delayed + board})


def test_a_queue_builds_only_its_first_suites_data_before_it_starts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A later suite's data is built by the worker that first needs it (under the cache's build
    # lock): the queue does not hold every worker while it builds data for hours of later runs.
    from pldt_bench.runner import driver, run_queue

    built: list[list[str]] = []
    real = driver.prepare_datasets

    def prepare(specs, progress=True, label=None, *, build=True, workers=1):  # type: ignore[no-untyped-def]
        if build:  # what is built before the queue starts
            built.append([s.suite for s in specs])
        return {}

    monkeypatch.setattr(driver, "prepare_datasets", prepare)
    a = tiny_suite(tmp_path / "suites", steps=10, every=10)
    b = tiny_suite(tmp_path / "suites", name="tiny2", steps=10, every=10)
    out = run_queue([load_suite(a), load_suite(b)], results_root=tmp_path / "results",
                    runs_root=tmp_path / "runs", progress=False)  # fmt: skip
    assert built == [["tiny", "tiny"]] and len(out.done) == 4
    # An id nothing resolves still fails before anything runs, in any suite of the queue.
    spec = expand(load_suite(b))[0]
    bad = dataclasses.replace(spec, config={**spec.config, "prompt_dataset": "no-such-data"})
    failed = real([bad], build=False)
    assert list(failed) == [spec.key] and "no-such-data" in failed[spec.key]


def test_missing_datasets_are_built_in_up_to_workers_processes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A fresh machine built the board's six datasets one after the other (16 min, one core
    # idle): with --workers 2 the missing ones are built two at a time, in their own processes.
    from pldt_bench.runner import driver

    spec = expand(load_suite(tiny_suite(tmp_path / "suites")))[0]
    a, b = (
        dataclasses.replace(spec, config={**spec.config, "prompt_dataset": d})
        for d in ("pen-human-v0", "pen-cloned-v0")
    )
    calls: list[tuple[list[str], int]] = []
    real = driver._build_in_processes

    def pool(idents, workers):  # type: ignore[no-untyped-def]
        calls.append((list(idents), workers))
        return real(idents, workers)

    monkeypatch.setattr(driver, "_build_in_processes", pool)
    # Nothing of the pen data here, whatever this machine's own stores hold (the workers
    # inherit the environment).
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "d4rl"))
    opened: list[str] = []
    real_load = driver.load_dataset

    def load(ident, progress=True):  # type: ignore[no-untyped-def]
        opened.append(ident)
        return real_load(ident, progress=progress)

    monkeypatch.setattr(driver, "load_dataset", load)

    def label(r):  # type: ignore[no-untyped-def]
        return r.config["prompt_dataset"]

    failed = driver.prepare_datasets([a, b], progress=False, label=label, workers=2)
    assert calls == [(["pen-human-v0", "pen-cloned-v0"], 2)]
    # Neither can be had here (the user's Minari copy is not there): each run fails with its
    # own data's error, found in the build process and not tried again here.
    assert set(failed) == {"pen-human-v0", "pen-cloned-v0"}
    assert all(f"dataset {d}:" in e and "minari" in e.lower() for d, e in failed.items())
    assert opened == []  # what failed in the pool is not tried again here
    driver.prepare_datasets([a, b], progress=False, label=label, workers=1)
    assert len(calls) == 1  # one worker: built here, one at a time

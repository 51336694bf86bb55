"""Suites: every shipped suite loads and expands to the grid it promises; budgets merge card →
suite → agent; interval-reward variants; config hashes; user mistakes are one-line errors that
name the fix."""

from __future__ import annotations

from pathlib import Path

import pytest

from pldt_bench.catalog import get_task
from pldt_bench.catalog.suites import agent_entry, list_suites
from pldt_bench.cli import main
from pldt_bench.errors import BenchError
from pldt_bench.runner.runs import (
    estimate_seconds,
    expand,
    hashed_config,
    load_suite,
    with_reward_interval,
)
from pldt_bench.scoring import separation_p_value

REPO = Path(__file__).resolve().parents[1]
TABLE2 = {
    "halfcheetah-medium", "hopper-medium", "walker2d-medium",
    "halfcheetah-medium-expert", "hopper-medium-expert", "walker2d-medium-expert",
}  # fmt: skip
FIVE = ["pldt", "dt", "gdt", "cql", "bc"]


def write(tmp_path: Path, text: str, name: str = "s") -> Path:
    p = tmp_path / f"{name}.toml"
    p.write_text(f'name = "{name}"\n' + text)
    return p


MIN = 'tasks = ["hopper-medium"]\n[budget]\nsteps = 10\n[[agent]]\ncard = "bc"\n'


def test_every_shipped_suite_loads_and_expands() -> None:
    want = {
        "quick", "cpu-leaderboard", "paper-table2", "delayed", "sparse-sweep", "prompt-quality",
        "prompt-selection", "prompt-length", "ablations", "maze2d", "adroit", "atari",
        "maze2d-cpu", "cheetah-dir",
    }  # fmt: skip
    assert want <= set(list_suites())
    for name in list_suites():
        suite = load_suite(name)
        runs = expand(suite)
        n = len(suite.reward_intervals) * sum(
            len(suite.seeds_for(t.id)) for a in suite.agents for t in suite.tasks if a.runs_on(t.id)
        )
        assert len(runs) == n and len({r.key for r in runs}) == n, name


SEED_PAPER_EXPERIMENTS = (
    "prompt-quality", "prompt-selection", "prompt-length", "ablations", "delayed", "maze2d-cpu",
    "cheetah-dir",
)  # fmt: skip


def test_the_seed_papers_experiments_run_at_the_boards_budget_on_enough_seeds() -> None:
    """Issue 13 §3: every experiment at the board's budget and model size, its reference arms
    the board's own runs, on seeds enough that its one-task claims can be decided (5: 3 vs 3
    seeds on one task allow no p below 0.1), its own runs ~16.5 CPU-hours in all (10.3 at 3)."""
    board = {r.key: r for r in expand(load_suite("cpu-leaderboard"))}
    pldt = board["pldt/hopper-medium-expert/seed0"]
    total = 0.0
    for name in SEED_PAPER_EXPERIMENTS:
        suite = load_suite(name)
        runs = expand(suite)
        assert suite.claims and len(suite.seeds) >= 3, name
        for c in suite.claims:  # every claim can be decided by the seeds it is judged on
            tasks = c.tasks or tuple(t.id for t in suite.tasks)
            n = min(len(suite.seeds_for(t)) for t in tasks)
            assert separation_p_value(n, n, len(tasks)) <= 0.05, (name, c.claim)
        shared = [r for r in runs if r.suite != name]
        for r in shared:
            assert r.suite == "cpu-leaderboard" and board[r.key].config_hash == r.config_hash
        for r in runs:
            assert (r.train.eval_every, r.train.eval_episodes) in ((1000, 10), (2000, 10)), name
            if r.card in ("pldt", "dt", "gdt"):
                assert r.train.steps == pldt.train.steps, name
                for k in ("n_layer", "n_embd", "batch_size", "lr", "warmup_steps", "context"):
                    assert r.config[k] == pldt.config[k], (name, r.key, k)
        total += estimate_seconds(suite, [r for r in runs if r.suite == name]) or 0.0
    assert 15.0 <= total / 3600 <= 18.0, total / 3600
    # The reference arms are shared wherever the board has the task.
    assert {r.suite for r in expand(load_suite("ablations")) if r.agent_id in ("pldt", "dt")} == {
        "cpu-leaderboard"
    }


def test_quick_is_every_agent_once() -> None:
    runs = expand(load_suite("quick"))
    assert sorted(r.agent_id for r in runs) == sorted(FIVE)
    assert {r.seed for r in runs} == {0} and len({r.task_id for r in runs}) == 1


def test_cpu_leaderboard_is_table2_at_about_fifteen_cpu_hours() -> None:
    suite = load_suite("cpu-leaderboard")
    runs = expand(suite)
    assert {r.task_id for r in runs} == TABLE2 and {r.seed for r in runs} == {0, 1, 2, 3, 4}
    assert [a.id for a in suite.agents] == FIVE and len(runs) == 100
    # 3 seeds per task, 5 on hopper-medium-expert, whose runs the one-task experiments share.
    assert {t: len(suite.seeds_for(t)) for t in TABLE2} == {
        t: 5 if t == "hopper-medium-expert" else 3 for t in TABLE2
    }
    hours = estimate_seconds(suite, runs) / 3600  # type: ignore[operator]
    assert 13.0 <= hours <= 16.5, hours  # the issue's ~15 CPU-hours, + 1.6 for the 2 seeds
    by = {r.agent_id: r for r in runs}
    # PLDT and DT share the transformer and the budget (a like-for-like comparison).
    for k in ("n_layer", "n_embd", "context", "batch_size", "lr"):
        assert by["pldt"].config[k] == by["dt"].config[k]
    assert by["pldt"].train.steps == by["dt"].train.steps == by["cql"].train.steps == 8000
    assert by["bc"].train.steps == 16000 and by["cql"].config["batch_size"] == 128
    assert by["pldt"].config["n_layer"] == 1 and by["pldt"].config["n_embd"] == 128
    assert by["pldt"].config["prompt_length"] == 5  # the paper's K′


def test_budget_merges_card_then_suite_then_agent() -> None:
    paper = {r.agent_id: r.train for r in expand(load_suite("paper-table2"))}
    # No [budget] steps: the cards' (authors') budgets.
    assert paper["pldt"].steps == 60000 and paper["pldt"].eval_episodes == 50
    assert paper["dt"].steps == 100000 and paper["bc"].steps == 1_000_000
    assert paper["dt"].checkpoint_every == 10000  # from the suite's [budget]
    quick = {r.agent_id: r.train for r in expand(load_suite("quick"))}
    assert quick["dt"].steps == 400 and quick["bc"].steps == 1000  # agent budget over [budget]
    assert quick["dt"].eval_every == 200  # the card's eval_every (10000) is not used


def test_reward_interval_variants() -> None:
    suite = load_suite("sparse-sweep")
    labels = {r.task_label for r in expand(suite)}
    # Interval 1 is the dense task itself: its runs are the board's (shared arms).
    assert suite.reward_intervals == (None, 10, 100)
    # Densest first, whatever the order listed: the first column is what the others compare with.
    from pldt_bench.catalog.suite_fields import read_intervals
    from pldt_bench.catalog.tasks import registry

    got = read_intervals({"reward_intervals": [100, 1, 10]}, "s", ["hopper-medium"], registry())
    assert got == (None, 10, 100)
    assert labels == {"hopper-medium-expert"} | {
        f"hopper-medium-expert@interval{k}" for k in (10, 100)
    }
    # At the board's budget: its agents are the board's, their interval runs the sweep's own.
    board = {r.key: r for r in expand(load_suite("cpu-leaderboard"))}
    mine = {r.agent_id: r for r in board.values() if r.task_id == "hopper-medium-expert"}
    for r in expand(suite):
        assert r.config == mine[r.agent_id].config
        assert r.train.steps == mine[r.agent_id].train.steps
        if r.reward_interval is None:
            assert r.suite == "cpu-leaderboard" and board[r.key].config_hash == r.config_hash
        else:
            assert r.suite == "sparse-sweep"
    task = with_reward_interval(get_task("hopper-medium"), 10)
    assert task.id == "hopper-medium" and task.wrappers[-1].name == "interval_reward"
    assert dict(task.wrappers[-1].kwargs) == {"interval": 10} and not task.paper_scores
    with pytest.raises(BenchError, match="hopper-medium"):
        with_reward_interval(get_task("hopper-medium-delayed"), 10)


def test_config_hash_covers_results_not_bookkeeping(tmp_path: Path) -> None:
    def h(extra: str) -> str:
        return expand(load_suite(write(tmp_path, MIN.replace("steps = 10", extra))))[0].config_hash

    base = h("steps = 10")
    assert base == h("steps = 10\ncheckpoint_every = 3\nlog_every = 2\neval_n_envs = 1")
    assert base != h("steps = 11") and base != h("steps = 10\neval_episodes = 3")
    other = load_suite(write(tmp_path, MIN + "set = { lr = 1e-3 }\n"))
    assert expand(other)[0].config_hash != base


def test_a_field_added_with_omit_at_default_keeps_stored_hashes() -> None:
    import dataclasses

    from pldt_bench.runner.runs import HASH_OMIT_AT_DEFAULT, config_hash

    @dataclasses.dataclass
    class Old:
        lr: float = 1e-3

    @dataclasses.dataclass
    class New(Old):  # a later release adds two fields whose defaults keep the old behaviour
        tidy: bool = dataclasses.field(default=False, metadata={"hash": HASH_OMIT_AT_DEFAULT})
        extra: tuple = dataclasses.field(
            default_factory=tuple, metadata={"hash": HASH_OMIT_AT_DEFAULT}
        )

    @dataclasses.dataclass
    class Unmarked(Old):
        tidy: bool = False

    train = expand(load_suite("quick"))[0].train

    def h(cfg: object) -> str:
        return config_hash("m:A", hashed_config(cfg), "hopper-medium", None, 0, train, "d")

    assert h(New()) == h(Old())  # results stored by the old release stay valid
    assert h(New(tidy=True)) != h(Old()) and h(New(extra=(1,))) != h(Old())
    assert h(Unmarked()) != h(Old())  # unmarked: every stored result reads as another config
    assert hashed_config(New(lr=2.0)) == {"lr": 2.0}

    @dataclasses.dataclass
    class Sub:
        k: int = 1

    @dataclasses.dataclass
    class Nested(Old):
        sub: Sub = dataclasses.field(default_factory=Sub, metadata={"hash": HASH_OMIT_AT_DEFAULT})

    assert h(Nested()) == h(Old()) and h(Nested(sub=Sub(2))) != h(Old())


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('tasks = ["hoper-medium"]\n[[agent]]\ncard = "bc"\n', "did you mean 'hopper-medium'"),
        ('tasks = ["hopper-medium"]\n[[agent]]\ncard = "bcc"\n', "unknown agent 'bcc'"),
        ('tasks = ["hopper-medium"\n', "malformed TOML"),
        (MIN.replace("steps = 10", "steps = 0"), "impossible; it must be an integer >= 1"),
        (MIN.replace("steps = 10", "steps = 10\neval_every = 50"), "lower eval_every"),
        (MIN + "set = { hiden_dim = 3 }\n", "unknown hyperparameter"),
        (MIN + "colour = 1\n", "unknown field 'colour'"),
        (MIN + '[[agent]]\ncard = "bc"\n', "used twice"),
        (MIN.replace("[budget]", "seeds = [0, 0]\n[budget]"), "lists a seed twice"),
        ('tasks = ["hopper-medium-delayed"]\nreward_intervals = [5]\n' + MIN[MIN.index("[budget]"):],
         "needs dense tasks"),
        (MIN.replace("[budget]", "reward_intervals = [1, 10, 1]\n[budget]"),
         "'reward_intervals' lists an interval twice"),
        (MIN.replace("[budget]", "reward_intervals = [1]\n[budget]"), "the dense task alone"),
        (MIN.replace('[budget]', '[task.hopper-medium]\ndataset_file = "nope.npz"\n[budget]'),
         "does not exist"),
        ('tasks = ["hopper-medium"]\n[[agent]]\ncard = "dt"\n[budget]\nstep = 3\n', "unknown"),
        (MIN + 'tasks = ["walker2d-medium"]\n', "a subset of the suite's tasks"),
        (MIN + 'tasks = []\n', "'tasks' must be a non-empty list of the suite's task ids"),
        (MIN + 'tasks = ["hopper-medium", "hopper-medium"]\n', "lists a task twice"),
        (MIN.replace("[budget]", "[task.hopper-medium]\nseeds = []\n[budget]"),
         r"\[task.hopper-medium\]: field 'seeds' must be a non-empty list"),
        (MIN.replace("[budget]", "[task.hopper-medium]\nseeds = [3, 3]\n[budget]"),
         r"\[task.hopper-medium\]: field 'seeds' lists a seed twice"),
        ('tasks = ["hopper-medium", "walker2d-medium"]\nseeds = [0, 1, 2]\n'
         '[task.walker2d-medium]\nseeds = [2, 3, 4]\n[budget]\nsteps = 10\n'
         '[[agent]]\ncard = "bc"\n[[agent]]\ncard = "dt"\n'
         '[[claim]]\nclaim = "c"\nsource = "s"\nbetter = "bc"\nworse = "dt"\n',
         r"\[\[claim\]\] #1 is judged on the seeds its tasks share, \[2\]; give its tasks 3 or more"),
    ],
)  # fmt: skip
def test_mistakes_are_one_line_errors(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(BenchError, match=match) as info:
        load_suite(write(tmp_path, text))
    assert "\n" not in str(info.value)


def test_suite_name_must_match_file_and_unknown_suite(tmp_path: Path) -> None:
    p = tmp_path / "other.toml"
    p.write_text('name = "s"\n' + MIN)
    with pytest.raises(BenchError, match="must match the file name"):
        load_suite(p)
    with pytest.raises(BenchError, match="did you mean 'quick'"):
        load_suite("quik")


def test_user_card_joins_with_the_suite_budget() -> None:
    suite = load_suite("cpu-leaderboard")
    card = str(REPO / "examples/my_agent/my_agent.toml")
    bigger = suite.with_agents([agent_entry(card)])
    mine = [r for r in expand(bigger) if r.agent_id == "my_agent"]
    assert len(mine) == 20 and all(r.train.steps == 8000 for r in mine)  # 5 seeds on hopper-ME
    assert mine[0].agent_class == "my_agent:MyAgent"
    with pytest.raises(BenchError, match="already in suite"):
        suite.with_agents([agent_entry("dt")])
    only = bigger.filtered(["my_agent"], ["hopper-medium"])
    assert [r.key for r in expand(only)] == [f"my_agent/hopper-medium/seed{s}" for s in range(3)]
    with pytest.raises(BenchError, match="did you mean 'hopper-medium'"):
        suite.filtered([], ["hopper-mediun"])


def test_dry_run_prints_the_grid_and_its_cost(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        main(["run", "cpu-leaderboard", "--dry-run", "--results", str(tmp_path), "--workers", "2"])
        == 0
    )
    out = capsys.readouterr().out
    assert "pldt/hopper-medium/seed2" in out and "100 runs, 0 complete, 100 to do" in out
    assert "estimated cost: 16.0 CPU-hours" in out
    assert main(["run", "--list"]) == 0
    assert "sparse-sweep" in capsys.readouterr().out


TWO_TASKS = """
tasks = ["hopper-medium", "walker2d-medium"]
seeds = [0, 1, 2]
[budget]
steps = 10
[[agent]]
card = "bc"
[[agent]]
card = "dt"
tasks = ["walker2d-medium"]
"""


def test_an_agent_can_run_on_some_of_the_suites_tasks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``tasks = [...]`` in an [[agent]] entry: an arm too costly for every task runs on some."""
    suite = load_suite(write(tmp_path, TWO_TASKS))
    keys = [r.key for r in expand(suite)]
    assert [k for k in keys if k.startswith("dt/")] == [
        f"dt/walker2d-medium/seed{s}" for s in range(3)
    ]
    assert len(keys) == 9
    assert (
        main(["run", str(tmp_path / "s.toml"), "--dry-run", "--results", str(tmp_path / "r")]) == 0
    )
    assert "9 runs, 0 complete, 9 to do" in capsys.readouterr().out
    # Aggregates over both tasks leave it out, saying why.
    from pldt_bench.report.summary import aggregates, collect
    from pldt_bench.results import ResultsStore

    agg = aggregates(collect(suite, ResultsStore(tmp_path / "r")), reps=10)
    assert (
        agg.left_out["dt"] == "not run on hopper-medium (its entry's tasks = ['walker2d-medium'])"
    )
    assert agg.left_out["bc"] == "no complete run on some task"
    # A claim must be judged on tasks both agents run.
    claim = '[[claim]]\nclaim = "c"\nsource = "s"\nbetter = "dt"\nworse = "bc"\n'
    with pytest.raises(
        BenchError, match=r"better = 'dt' does not run on hopper-medium .*give the claim tasks"
    ) as info:
        load_suite(write(tmp_path, TWO_TASKS + claim))
    assert "\n" not in str(info.value)
    ok = load_suite(write(tmp_path, TWO_TASKS + claim + 'tasks = ["walker2d-medium"]\n'))
    assert ok.claims[0].tasks == ("walker2d-medium",)


def test_a_task_can_have_more_seeds_than_the_suite(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``seeds`` in a ``[task.<id>]`` table: a one-task experiment that shares this task's runs
    needs 5 seeds for a verdict, where the board's other tasks keep 3."""
    text = TWO_TASKS.replace(
        "[budget]", "[task.walker2d-medium]\nseeds = [0, 1, 2, 3, 4]\n[budget]"
    )
    suite = load_suite(write(tmp_path, text))
    keys = [r.key for r in expand(suite)]
    assert [k for k in keys if k.startswith("bc/")] == [
        *(f"bc/hopper-medium/seed{s}" for s in range(3)),
        *(f"bc/walker2d-medium/seed{s}" for s in range(5)),
    ]
    assert suite.seeds_for("walker2d-medium") == (0, 1, 2, 3, 4)
    assert suite.seeds_for("hopper-medium@5") == (0, 1, 2) and suite.all_seeds == (0, 1, 2, 3, 4)
    assert suite.seeds_text() == "0, 1, 2 (walker2d-medium: 0, 1, 2, 3, 4)"
    # --only-seed 3 runs walker2d-medium's seed 3 only; an unknown seed names every seed.
    only = suite.filtered(seeds=[3])
    assert [r.key for r in expand(only)] == ["bc/walker2d-medium/seed3", "dt/walker2d-medium/seed3"]
    with pytest.raises(BenchError, match=r"seed 7 is not in suite 's' \(seeds \[0, 1, 2, 3, 4\]\)"):
        suite.filtered(seeds=[7])
    # A seed the kept tasks do not run leaves nothing: said, not a silent "0/0 runs complete".
    with pytest.raises(BenchError, match=r"--only-seed 4 leaves suite 's' nothing to run on "
                       r"hopper-medium \(their seeds: hopper-medium \[0, 1, 2\]\)"):  # fmt: skip
        suite.filtered(tasks=["hopper-medium"], seeds=[4])
    assert (
        main(["run", str(tmp_path / "s.toml"), "--dry-run", "--results", str(tmp_path / "r")]) == 0
    )
    assert "13 runs, 0 complete, 13 to do" in capsys.readouterr().out
    # Each cell asks for its own task's seeds.
    from pldt_bench.report.summary import collect
    from pldt_bench.results import ResultsStore

    res = collect(suite, ResultsStore(tmp_path / "r"))
    assert res.cell("dt", "walker2d-medium").seeds_asked == 5
    assert res.cell("bc", "hopper-medium").seeds_asked == 3


def test_a_shared_arm_of_an_agent_with_tasks_runs_on_every_task_of_the_sharing_suite(
    tmp_path: Path,
) -> None:
    write(tmp_path, TWO_TASKS.replace('"hopper-medium", ', ""), name="base")  # dt on walker2d
    exp = write(tmp_path, TWO_TASKS.split("[[agent]]")[0] + '[[agent]]\nid = "dt"\nruns_from = "base.toml"\n', name="exp")  # fmt: skip
    where = {r.key: r.suite for r in expand(load_suite(exp))}
    assert where == {
        **{f"dt/hopper-medium/seed{s}": "exp" for s in range(3)},
        **{f"dt/walker2d-medium/seed{s}": "base" for s in range(3)},
    }


def test_what_an_agent_with_tasks_cannot_be(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    restricted_pldt = TWO_TASKS + '[[agent]]\ncard = "pldt"\ntasks = ["hopper-medium"]\n'
    # The reference agent must run on every task: refused when named, not chosen by default.
    with pytest.raises(BenchError, match="reference_agent = 'dt' runs on some of the tasks only"):
        load_suite(write(tmp_path, 'reference_agent = "dt"\n' + TWO_TASKS))
    assert load_suite(write(tmp_path, restricted_pldt)).reference_agent is None
    # --only-agent dt --only-task hopper-medium leaves dt nothing: said, not a silent 0 runs.
    suite = load_suite(write(tmp_path, TWO_TASKS))
    with pytest.raises(BenchError, match="agent 'dt' of suite 's' runs on walker2d-medium only"):
        suite.filtered(["dt"], ["hopper-medium"])
    assert [a.id for a in suite.filtered([], ["hopper-medium"]).agents] == ["bc", "dt"]
    # A shared arm may itself run on some of the sharing suite's tasks.
    write(tmp_path, TWO_TASKS, name="base")
    exp = write(tmp_path, TWO_TASKS.split("[[agent]]")[0] + '[[agent]]\nid = "bc"\nruns_from = "base.toml"\ntasks = ["hopper-medium"]\n', name="exp")  # fmt: skip
    assert [r.key for r in expand(load_suite(exp))] == [
        f"bc/hopper-medium/seed{s}" for s in range(3)
    ]
    # run --list counts the grid, not agents × tasks.
    assert main(["run", "--list"]) == 0
    row = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("budget-study"))
    assert row.split()[1] == str(len(expand(load_suite("budget-study")))) == "36"

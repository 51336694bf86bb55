"""Nonsense on the command line is one line naming the option and the rule, exit code 2, before
any dataset loads or run starts (QA pass: seeds, counts, non-finite floats, output paths that
are files, workers, a --no-progress before the command that was ignored, NaN in --json)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest

from pldt_bench.cli import main, parse_args
from pldt_bench.cli.common import json_text

HUGE = "99999999999999999999"
TRAIN = ["train", "--agent", "bc", "--task", "hopper-medium"]
EVALUATE = ["evaluate", "no-such-checkpoint"]
RUN = ["run", "quick", "--dry-run"]


def cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str]]:
    """Exit code and stderr lines of ``main(argv)`` (argparse errors exit, others return)."""
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code  # type: ignore[assignment]
    return rc, capsys.readouterr().err.strip().splitlines()


def forbidden(*a: object, **k: object) -> None:
    raise AssertionError("expensive work started before the argument was refused")


@pytest.fixture(autouse=True)
def _nothing_expensive(monkeypatch: pytest.MonkeyPatch) -> None:
    """No dataset loads, no run or timing starts, no board is drawn: a refusal comes first."""
    from pldt_bench import bench
    from pldt_bench.data import training_set
    from pldt_bench.report import leaderboard
    from pldt_bench.runner import driver

    monkeypatch.setattr(training_set, "load_training_set", forbidden)
    monkeypatch.setattr(driver, "run_queue", forbidden)
    monkeypatch.setattr(bench, "run_bench", forbidden)
    monkeypatch.setattr(leaderboard, "write_leaderboard", forbidden)
    monkeypatch.setattr(leaderboard, "write_suite_leaderboard", forbidden)


@pytest.fixture
def at_parse_time(monkeypatch: pytest.MonkeyPatch) -> None:
    """The command itself never runs: its arguments are refused while they are parsed."""
    import pldt_bench.cli

    monkeypatch.setattr(pldt_bench.cli, "dispatch", forbidden)


SEED_RULE = "must be an integer in [0, 1000)"
ANY_SEED_RULE = "must be an integer in [0, 2147483648)"
COUNT_RULE = "must be an integer >= {low} and <= {high}"
FINITE_RULE = "must be a finite number"


def _count(low: int, high: int = 2**31 - 1) -> str:
    return COUNT_RULE.format(low=low, high=high)


BAD = [
    # training seeds: a suite's rule, [0, 1000)
    (TRAIN, "--seed", "-1", SEED_RULE),
    (TRAIN, "--seed", "1000", SEED_RULE),
    (TRAIN, "--seed", HUGE, SEED_RULE),
    (RUN, "--only-seed", "-1", SEED_RULE),
    (RUN, "--only-seed", "1000", SEED_RULE),
    (["policies", "train", "hopper"], "--seed", "-1", SEED_RULE),
    # episode / sampling seeds
    (EVALUATE, "--seed", "-1", ANY_SEED_RULE),
    (EVALUATE, "--seed", HUGE, ANY_SEED_RULE),
    (["policies", "evaluate", "hopper-medium"], "--seed", "-1", ANY_SEED_RULE),
    (["datasets", "import", "breakout-mixed", "--from-dqn-replay", "x"], "--seed", "-1",
     ANY_SEED_RULE),
    # step-like counts: the suites' cap
    (TRAIN, "--steps", HUGE, _count(1)),
    (TRAIN, "--steps", "0", _count(1)),
    (TRAIN, "--eval-every", "-1", _count(0)),
    (TRAIN, "--eval-episodes", "0", _count(1)),
    (TRAIN, "--eval-max-steps", "0", _count(1)),
    (TRAIN, "--checkpoint-every", "-1", _count(0)),
    (TRAIN, "--log-every", HUGE, _count(1)),
    (TRAIN, "--threads", "0", _count(1, 1024)),
    (TRAIN, "--threads", "100000", _count(1, 1024)),
    (EVALUATE, "--episodes", "0", _count(1)),
    (EVALUATE, "--n-envs", "0", _count(1)),
    (EVALUATE, "--eval-max-steps", HUGE, _count(1)),
    (["agents", "check", "bc"], "--steps", "0", _count(1)),
    (["bench", "--quick"], "--steps", HUGE, _count(1)),
    (["datasets", "import", "breakout-mixed", "--from-dqn-replay", "x"], "--n-steps", "0",
     _count(1)),
    (["policies", "train", "hopper"], "--steps", HUGE, _count(1)),
    (["policies", "train", "hopper"], "--eval-every", "0", _count(1)),
    (["policies", "evaluate", "hopper-medium"], "--episodes", "0", _count(1)),
    (["policies", "ship-stages", "r"], "--episodes", "5", _count(10)),
    (["policies", "reference", "hopper", "--expert", "x"], "--episodes", "-1", _count(1)),
    # workers and bootstrap resamples
    (RUN, "--workers", "0", _count(1, 1024)),
    (RUN, "--workers", "-1", _count(1, 1024)),
    (RUN, "--threads", "0", _count(1, 1024)),
    (["quickstart"], "--workers", "0", _count(1, 1024)),
    (["report", "quick"], "--reps", "0", _count(1, 1_000_000)),
    (["report", "quick"], "--reps", "-5", _count(1, 1_000_000)),
    (["report", "quick"], "--reps", HUGE, _count(1, 1_000_000)),
    (["leaderboard", "quick"], "--reps", "0", _count(1, 1_000_000)),
    (["leaderboard"], "--reps", HUGE, _count(1, 1_000_000)),
    # non-finite floats
    (TRAIN, "--target-return", "nan", FINITE_RULE),
    (TRAIN, "--target-return", "inf", FINITE_RULE),
    (TRAIN, "--target-return", "-inf", FINITE_RULE),
    (TRAIN, "--target-return", "1e400", FINITE_RULE),
    (EVALUATE, "--target-return", "nan", FINITE_RULE),
    (["policies", "train", "hopper"], "--checkpoint-every", "nan", FINITE_RULE),
    (["policies", "train", "hopper"], "--checkpoint-every", "-1", "must be a number >= 0"),
    (["policies", "evaluate", "hopper-medium"], "--epsilon", "nan", FINITE_RULE),
    (["policies", "evaluate", "hopper-medium"], "--epsilon", "1.5", "must be a number in [0, 1]"),
]  # fmt: skip


@pytest.mark.parametrize(("base", "option", "value", "rule"), BAD,
                         ids=[f"{b[0]}{o}={v}" for b, o, v, _ in BAD])  # fmt: skip
def test_a_nonsense_number_is_one_line_naming_the_option(
    base: list[str], option: str, value: str, rule: str, tmp_path: Path,
    capsys: pytest.CaptureFixture[str], at_parse_time: None,
) -> None:  # fmt: skip
    extra = ["--run-dir", str(tmp_path / "run")] if base is TRAIN else []
    rc, err = cli([*base, *extra, f"{option}={value}"], capsys)  # (= lets "-inf" through)
    assert rc == 2 and len(err) == 1, err
    assert f"argument {option}" in err[0] and f": {rule}, got {value};" in err[0], err[0]
    assert "Traceback" not in err[0]
    assert not (tmp_path / "run").exists()


def test_integers_that_are_no_integers_keep_argparses_wording(
    capsys: pytest.CaptureFixture[str],
) -> None:
    rc, err = cli([*TRAIN, "--seed", "1e20"], capsys)
    assert rc == 2 and err == [
        "pldt-bench train: error: argument --seed: invalid int value: '1e20'; "
        "`pldt-bench train --help` lists the options"
    ]


GOOD = {
    "train": [*TRAIN, "--seed", "999", "--eval-every", "0", "--checkpoint-every", "0",
              "--target-return", "-5.5", "--threads", "1024", "--steps", str(2**31 - 1)],
    "evaluate": [*EVALUATE, "--seed", "1000000", "--target-return", "3600"],  # trainer's seeds
    "policies-evaluate": ["policies", "evaluate", "hopper-medium", "--epsilon", "1"],
    "ship-stages": ["policies", "ship-stages", "r", "--episodes", "10"],
    "run": [*RUN, "--workers", "1024", "--only-seed", "0"],
    "report": ["report", "quick", "--reps", "1"],
}  # fmt: skip


@pytest.mark.parametrize("argv", GOOD.values(), ids=GOOD.keys())
def test_edge_values_that_make_sense_still_parse(argv: list[str]) -> None:
    args = parse_args(argv)
    assert callable(args.func)


def test_a_ray_address_without_the_ray_backend_is_refused(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """It was silently ignored: the suite ran locally while its user thought it ran on Ray."""
    rc, err = cli([*RUN, "--address", "foo:1"], capsys)
    assert rc == 2 and err == [
        "pldt-bench: error: --address foo:1 is a Ray cluster's: add --backend ray"
    ]


# ---------------------------------------------------------------------------- output paths
@pytest.fixture
def a_file(tmp_path: Path) -> Path:
    path = tmp_path / "afile"
    path.write_text("keep me\n")
    return path


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["report", "quick", "--out", "{file}"], "--out"),
        ([*TRAIN, "--run-dir", "{file}"], "--run-dir"),
        ([*TRAIN, "--run-dir", "{file}/run"], "--run-dir"),
        (["report", "quick", "--out", "{file}/sub"], "--out"),
        (["report", "quick", "--out", "/dev/null"], "--out"),
        (["report", "quick", "--results", "{file}"], "--results"),
        (["leaderboard", "quick", "--html", "{file}"], "--html"),
        ([*RUN, "--results", "{file}"], "--results"),
        ([*RUN, "--runs-dir", "{file}"], "--runs-dir"),
        (["policies", "park", "r", "--out", "{file}"], "--out"),
        (["policies", "ship", "s.json", "n", "--out", "{file}"], "--out"),
        (["policies", "ship-stages", "r", "--out", "{file}"], "--out"),
    ],
)
def test_a_folder_option_refuses_a_file(
    argv: list[str], option: str, a_file: Path, capsys: pytest.CaptureFixture[str],
    at_parse_time: None,
) -> None:  # fmt: skip
    rc, err = cli([a.format(file=a_file) for a in argv], capsys)
    assert rc == 2 and len(err) == 1, err
    assert f"argument {option}: " in err[0] and "not a folder; give a folder" in err[0], err[0]
    assert a_file.read_text() == "keep me\n"


def test_a_suite_board_refuses_a_file_for_its_folder(
    a_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """With SUITE, leaderboard's --out is a folder (mkdir gave FileExistsError)."""
    rc, err = cli(["leaderboard", "quick", "--results", str(tmp_path / "r"), "--out",
                   str(a_file)], capsys)  # fmt: skip
    assert rc == 2 and err == [
        f"pldt-bench: error: --out {a_file} is a file, not a folder; give a folder (it is "
        "created if missing)"
    ]
    assert a_file.read_text() == "keep me\n"


@pytest.mark.parametrize(
    ("out", "message"),
    [
        (
            "/dev/full",
            "cannot write /dev/full: the disk is full: free space there or give --out "
            "a path on a writable disk",
        ),
        ("/dev/null", "--out /dev/null is not a regular file (a device or pipe); give a file"),
        ("{file}/board.md", "--out {file}/board.md: {file} is a file, not a folder"),
        ("{dir}", "--out {dir}/leaderboard.md is a folder; give a file path"),
    ],
    ids=["dev-full", "dev-null", "under-a-file", "board-is-a-folder"],
)
def test_the_whole_board_refuses_a_file_it_cannot_write_first(
    out: str, message: str, a_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Without SUITE, --out is the board's file: /dev/full gave FileExistsError, and an atomic
    write would rename over a device node; refused before the board is drawn."""
    if out.startswith("/dev/") and not os.path.exists(out):
        pytest.skip(f"no {out} here")
    (tmp_path / "d" / "leaderboard.md").mkdir(parents=True)
    fill = {"file": str(a_file), "dir": str(tmp_path / "d")}
    rc, err = cli(["leaderboard", "--results", str(tmp_path / "r"), "--no-plots", "--out",
                   out.format(**fill)], capsys)  # fmt: skip
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("pldt-bench: error: " + message.format(**fill)), err[0]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["bench", "--quick", "--json", "{dir}"], "--json {dir} is a folder; give a file path"),
        (["policies", "replay", "r", "--out", "{dir}"], "--out {dir} is a folder; give a file"),
    ],
)
def test_a_file_option_refuses_a_folder(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc, err = cli([a.format(dir=tmp_path) for a in argv], capsys)
    assert rc == 2 and err[0].startswith("pldt-bench: error: " + message.format(dir=tmp_path))
    assert len(err) == 1, err


# ---------------------------------------------------------------------------- --no-progress
@pytest.mark.parametrize("before", [True, False], ids=["before-the-command", "after-it"])
def test_no_progress_works_before_and_after_the_command(
    before: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`pldt-bench --no-progress train|run|datasets build …` drew the bars anyway: the
    subcommand's default False overwrote the flag given before it."""
    from pldt_bench.data import cache, training_set
    from pldt_bench.runner import driver
    from pldt_bench.training import trainer

    seen: list[tuple[str, bool]] = []

    def record(name: str, progress: bool) -> None:
        seen.append((name, progress))
        raise SystemExit(0)

    monkeypatch.setattr(trainer, "preflight", lambda *a, **k: None)
    monkeypatch.setattr(training_set, "load_training_set",
                        lambda task, f, progress=True: record("train", progress))  # fmt: skip
    monkeypatch.setattr(driver, "run_queue", lambda *a, progress=True, **k: record("run", progress))
    monkeypatch.setattr(cache, "build_dataset",
                        lambda i, force=False, progress=True, **k: record("build", progress))  # fmt: skip
    commands = [
        [*TRAIN, "--steps", "5", "--run-dir", str(tmp_path / "run")],
        ["run", "quick", "--results", str(tmp_path / "r"), "--runs-dir", str(tmp_path / "rd")],
        ["datasets", "build", "hopper-medium"],
    ]
    for argv in commands:
        with pytest.raises(SystemExit):
            main(["--no-progress", *argv] if before else [*argv, "--no-progress"])
        with pytest.raises(SystemExit):
            main(argv)
    assert seen == [("train", False), ("train", True), ("run", False), ("run", True),
                    ("build", False), ("build", True)]  # fmt: skip


# ---------------------------------------------------------------------------- --json
def _strict(text: str) -> object:
    def no_constant(name: str) -> None:
        raise AssertionError(f"{name} in --json output")

    return json.loads(text, parse_constant=no_constant)


def test_json_output_never_holds_nan() -> None:
    """`train --target-return nan --json` printed NaN, which no strict JSON parser reads."""
    record = {"score": math.nan, "returns": [1.5, math.inf, -math.inf], "nested": ({"x": 2.0},)}
    assert _strict(json_text(record)) == {
        "score": None, "returns": [1.5, None, None], "nested": [{"x": 2.0}]
    }  # fmt: skip
    assert _strict(json_text({"path": Path("/x"), "v": math.nan}, default=str)) == {
        "path": "/x", "v": None
    }  # fmt: skip


@pytest.mark.parametrize("argv", [["tasks", "--json"], ["agents", "--json"],
                                  ["tasks", "show", "hopper-medium", "--json"]])  # fmt: skip
def test_json_commands_print_strict_json(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 0
    assert _strict(capsys.readouterr().out)

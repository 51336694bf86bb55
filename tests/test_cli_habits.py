"""CLI habits (issue 16 §6): a bad argument type is one line, not a usage dump; every command
accepts --no-progress; train and evaluate share --eval-max-steps; a dataset build under
--no-progress still says that it runs."""

from __future__ import annotations

import argparse

import pytest

from pldt_bench.cli import build_parser, main


def test_bad_argument_type_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["train", "--agent", "bc", "--task", "hopper-medium", "--seed", "abc"])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["pldt-bench train: error: argument --seed: invalid int value: 'abc'; "
                   "`pldt-bench train --help` lists the options"]  # fmt: skip


def _leaves(parser: argparse.ArgumentParser):  # type: ignore[no-untyped-def]
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    yield parser
    for action in subs:
        for child in action.choices.values():
            yield from _leaves(child)


def test_every_command_takes_no_progress_and_the_same_eval_cap() -> None:
    parsers = list(_leaves(build_parser()))[1:]
    assert len(parsers) > 15
    assert all("--no-progress" in p._option_string_actions for p in parsers)
    for verb in ("train", "evaluate"):
        p = next(x for x in parsers if x.prog == f"pldt-bench {verb}")
        assert {"--eval-max-steps", "--max-episode-steps"} <= set(p._option_string_actions)


def test_dataset_build_is_announced_under_no_progress(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from pldt_bench.catalog import get_task
    from pldt_bench.data import cache
    from pldt_bench.data.training_set import load_training_set

    seen: list[bool] = []
    monkeypatch.setattr(cache, "is_built", lambda dataset_id: False)
    monkeypatch.setattr(cache, "load_dataset", lambda task_id, progress=True: seen.append(progress))
    load_training_set(get_task("hopper-medium"), None, progress=False)
    err = capsys.readouterr().err
    assert seen == [False]
    assert "building dataset hopper-medium-v0 for hopper-medium" in err and "built " in err


def test_no_progress_silences_the_commands_that_draw_bars(monkeypatch: pytest.MonkeyPatch) -> None:
    """`datasets build` / `import` draw progress bars: --no-progress is their --quiet (it was
    accepted and ignored)."""
    from pldt_bench.data import cache

    seen: list[bool] = []

    def fake_build(
        dataset_id: str, force: bool = False, progress: bool = True, **kw: object
    ) -> None:
        seen.append(progress)
        raise SystemExit(0)

    monkeypatch.setattr(cache, "build_dataset", fake_build)
    for flag in ("--no-progress", "--quiet"):
        with pytest.raises(SystemExit):
            main(["datasets", "build", "hopper-medium", flag])
    assert seen == [False, False]
    imp = next(p for p in _leaves(build_parser()) if p.prog == "pldt-bench datasets import")
    assert imp._option_string_actions["--no-progress"].dest == "quiet"


def test_a_reader_that_goes_away_ends_the_command_quietly() -> None:
    """`pldt-bench tasks | head -1` printed a BrokenPipeError traceback: now exit status 141
    (128 + SIGPIPE, as `yes | head` gives) and nothing on stderr."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "pldt_bench.cli", "tasks"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # the reader is gone before the first line is written
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141 and err == "", err


def test_a_broken_pipe_that_is_not_stdouts_is_not_taken_for_a_reader_gone(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Exit 141 with nothing said is only for stdout's reader closing it; any other pipe's
    BrokenPipeError (a FIFO given as an output file) still surfaces."""
    from pldt_bench.cli import common

    def other_pipe(args: object) -> int:
        raise BrokenPipeError(32, "Broken pipe")

    args = argparse.Namespace(func=other_pipe)
    with pytest.raises(BrokenPipeError):
        common.dispatch(args)
    monkeypatch.setattr(common, "_stdout_reader_gone", lambda: True)
    monkeypatch.setattr(common.os, "dup2", lambda fd, fd2: None)  # keep pytest's capture of fd 1
    assert common.dispatch(args) == 141

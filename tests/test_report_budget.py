"""Reading a budget off learning curves (pldt_bench.report.budget) on hand-made results."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from pldt_bench.report.budget import (
    Curve,
    clearly_above,
    curves,
    first_flat,
    flat_at,
    main,
    medium_level,
)
from pldt_bench.results import RunRecords


def _run(key: str, scores: dict[int, float], budget: int) -> RunRecords:
    evals = tuple(
        {"kind": "eval", "step": s, "steps": budget, "score": v} for s, v in sorted(scores.items())
    )
    return RunRecords(key, None, evals, Path(key))


def _curve(mean: list[float], std: list[float]) -> Curve:
    steps = tuple(1000 * (i + 1) for i in range(len(mean)))
    return Curve("a", "t", steps, tuple(mean), tuple(std), 2, steps[-1])


def test_curves_take_seed_means_and_sample_std_at_common_steps() -> None:
    runs = {
        "dt/hopper-medium/seed0": _run("dt/hopper-medium/seed0", {1000: 10.0, 2000: 20.0}, 3000),
        # seed 1 is one evaluation ahead: step 3000 is left out until seed 0 reaches it
        "dt/hopper-medium/seed1": _run(
            "dt/hopper-medium/seed1", {1000: 14.0, 2000: 30.0, 3000: 5.0}, 3000
        ),
    }
    (c,) = curves(runs).values()
    assert c.steps == (1000, 2000)
    assert c.mean == pytest.approx((12.0, 25.0))
    assert c.std == pytest.approx((math.sqrt(8.0), math.sqrt(50.0)))  # ddof 1
    assert (c.n_seeds, c.budget) == (2, 3000)


def test_flat_needs_three_evaluations_within_the_spread() -> None:
    rising = _curve([10, 20, 30, 40], [2, 2, 2, 2])
    assert first_flat(rising) is None
    plateau = _curve([10, 30, 31, 32, 31], [1, 1, 1.5, 1.5, 1.5])
    # 30, 31, 32: range 2 > mean std 1.33; 31, 32, 31: range 1 <= 1.5
    assert not flat_at(plateau, 3)
    assert flat_at(plateau, 4)
    assert first_flat(plateau) == 5000
    one_seed = Curve("a", "t", (1, 2, 3), (5.0, 5.0, 5.0), (math.nan,) * 3, 1, 3)
    assert first_flat(one_seed) is None  # no spread, no verdict


def test_clearly_above_subtracts_the_spread() -> None:
    c = _curve([30, 40, 50], [5, 10, 5])
    assert clearly_above(c, 32.0) == 3000  # 35-5 < 32, 40-10 < 32, 50-5 > 32
    assert clearly_above(c, 50.0) is None


def test_medium_level_reads_the_medium_component_build() -> None:
    builds = {"hopper-medium-v0": {"normalised_mean": 32.1}}
    assert medium_level("hopper-medium-expert", builds) == pytest.approx(32.1)
    assert medium_level("hopper-medium", builds) is None
    assert medium_level("walker2d-medium-expert", builds) is None  # not recorded
    assert medium_level("hopper-medium-expert") is not None  # the shipped builds.json


def test_cli_without_results_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["budget-study", "--results", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no results for suite 'budget-study'" in err[0]


def test_plot_draws_every_task_panel(tmp_path: Path) -> None:
    from pldt_bench.report.budget import budget_plot

    cs = {
        ("dt", "hopper-medium-expert"): _curve([10, 30, 31, 32], [1, 1, 1, 1]),
        ("bc", "hopper-medium"): _curve([20, 21, 22], [2, 2, 2]),
    }
    out = budget_plot(cs, ["dt", "bc"], tmp_path / "curves.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_curve_reads_only_the_suites_current_runs(tmp_path: Path) -> None:
    # A run of another configuration (or one no longer in the grid) in the store must not be
    # averaged into the seeds of the current configuration.
    import json

    from pldt_bench.report.budget import suite_runs
    from pldt_bench.results import ResultsStore
    from pldt_bench.runner import expand, load_suite

    (tmp_path / "b.toml").write_text(
        'name = "b"\ntasks = ["hopper-medium"]\nseeds = [0, 1, 2]\n'
        "[budget]\nsteps = 20\neval_every = 10\neval_episodes = 2\n"
        '[[agent]]\ncard = "bc"\n'
    )
    store = ResultsStore(tmp_path / "results")
    s0, s1, s2 = expand(load_suite(tmp_path / "b.toml"))
    rebuilt = {"dataset_checksum": "sha256:" + "ab" * 32}  # the card pins other data now
    for spec, cfg, more in ((s0, s0.config_hash, {}), (s1, "sha256:old", {}),
                            (s2, s2.config_hash, rebuilt)):  # fmt: skip
        path = store.run_path("b", spec.key)
        path.parent.mkdir(parents=True, exist_ok=True)
        line = {"format": "pldt-bench-result", "format_version": 1, "kind": "eval", "step": 10,
                "steps": 20, "score": 1.0, "returns": [1.0], "config_hash": cfg, **more}  # fmt: skip
        path.write_text(json.dumps(line) + "\n")
    orphan = store.run_path("b", "dt/hopper-medium/seed0")
    orphan.parent.mkdir(parents=True)
    orphan.write_text(store.run_path("b", s0.key).read_text())
    runs, left_out = suite_runs(store, tmp_path / "b.toml")
    assert list(runs) == [s0.key]
    assert left_out == (
        "bc/hopper-medium/seed1 (another configuration); bc/hopper-medium/seed2 (data rebuilt "
        "since); dt/hopper-medium/seed0 (not in the suite)"
    )

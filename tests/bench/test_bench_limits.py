"""`pldt-bench bench` (issue 17 §1, §4): the figures it reports are consistent with each other
(ratios, never timed assertions), its FLOP count sees every GEMM, and `run --dry-run` takes its
estimates from a stored bench of this machine, saying so."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from pldt_bench import bench
from pldt_bench.cli import main


@pytest.fixture(scope="module")
def quick() -> dict:
    return bench.run_bench(
        "hopper-medium", ["cpu-leaderboard"], cards=False, agents=["bc", "dt", "pldt", "cql"],
        quick=True,
    )  # fmt: skip


def test_quick_bench_reports_every_agent_with_consistent_figures(quick: dict) -> None:
    rows = {r["agent"]: r for r in quick["rows"]}
    assert set(rows) == {"bc", "dt", "pldt", "cql"}
    assert quick["peak_gflops"]["fp32"] > 0
    for r in rows.values():
        assert r["settings"] == "cpu-leaderboard"
        assert r["gflop_per_update"] > 0 and r["ms_per_update"] > 0
        # the derived columns follow from the measured ones
        assert r["gflops"] == pytest.approx(r["gflop_per_update"] / r["ms_per_update"] * 1000)
        assert r["fraction_of_peak"] == pytest.approx(r["gflops"] / quick["peak_gflops"]["fp32"])
        assert 0 < r["sample_fraction"] < 1
        assert r["gemm_ms"] > 0 and r["gemm_share"] == pytest.approx(
            r["gemm_ms"] / r["ms_per_update"]
        )
        assert r["eval"]["10"]["gflop_per_step"] > 0
    # PLDT computes DT's transformer plus a prompt and the InnerLSTM at the same settings
    assert rows["pldt"]["config"]["n_layer"] == rows["dt"]["config"]["n_layer"]
    assert rows["pldt"]["gflop_per_update"] > 1.2 * rows["dt"]["gflop_per_update"]
    text = bench.render(quick)
    assert "GEMM peak: fp32" in text and quick["cpu"] in text
    json.dumps(quick)  # JSON-able as it is


def test_flop_count_includes_in_place_addmm() -> None:
    a, b, c = torch.ones(4, 5), torch.ones(5, 6), torch.zeros(4, 6)
    assert bench.count_flops(lambda: c.addmm_(a, b)) == 2 * 4 * 5 * 6
    assert bench.count_flops(lambda: torch.mm(a, b, out=c)) == 2 * 4 * 5 * 6


def test_gemm_replay_sees_every_matmul_and_nothing_else() -> None:
    a, b = torch.ones(64, 64), torch.ones(64, 64).t()  # a transposed operand, replayed as such
    calls = []

    def work() -> None:
        calls.append(1)
        torch.mm(a, b).relu_().sum()

    assert bench.gemm_ms(lambda: (a + b).exp()) == 0.0  # no matmul, no GEMM time
    assert bench.gemm_ms(work) > 0 and calls == [1]  # fn runs once; its matmul replayed apart


def test_dry_run_uses_this_machines_stored_bench(
    quick: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["run", "cpu-leaderboard", "--dry-run", "--results", str(tmp_path)]
    assert main(args) == 0
    before = capsys.readouterr().out
    assert "estimate for dt: 59.0 ms/step" in before and "stated in suite" in before
    stored = dict(quick, quick=False)  # quick figures are never stored by the CLI
    for r in stored["rows"]:
        r["ms_per_update"], r["sample_ms"] = 1000.0, 0.0  # make the estimate easy to predict
    bench.save(stored)
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "estimate for dt: 1000.0 ms/step" in out and "`pldt-bench bench` on this machine" in out
    assert "estimate for gdt: 97.5 ms/step" in out  # not benched: the suite's figure stays
    assert "estimated cost:" in out and out != before
    # A bench measured at other settings (the suite changed since) is not used for that agent.
    for r in stored["rows"]:
        if r["agent"] == "dt":
            r["config"] = dict(r["config"], n_layer=r["config"]["n_layer"] + 1)
    bench.save(stored)
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "estimate for dt: 59.0 ms/step" in out and "estimate for pldt: 1000.0 ms/step" in out


def test_bench_cli_refuses_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--quick", "--save"]) == 2
    assert main(["bench", "--task", "hoper-medium", "--quick"]) == 2
    assert main(["bench", "--suite", "no-such-suite", "--quick"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("pldt-bench: error:") for line in err)
    with pytest.raises(SystemExit) as exit_:
        main(["bench", "--help"])
    assert exit_.value.code == 0


def test_suite_agent_builds_fresh_seeded_agents_of_a_suites_entry() -> None:
    """benchmarks/compile_vs_eager.py and dropout_rng.py time two variants of one update on it."""
    from pldt_bench.bench import suite_agent
    from pldt_bench.errors import BenchError

    make, batches = suite_agent("cpu-leaderboard", "bc", n_batches=2)
    a, b = make(), make()
    assert a is not b and len(batches) == 2 and a.batch_size == 256
    assert a.update(batches[0], 0) == b.update(batches[0], 0)  # same seed, same numbers
    with pytest.raises(BenchError, match="suite 'cpu-leaderboard' has no agent 'bc2'"):
        suite_agent("cpu-leaderboard", "bc2")

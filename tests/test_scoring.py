"""Normalised scores at their reference points, std scaling, and rliable aggregates."""

from __future__ import annotations

import numpy as np
import pytest

from pldt_bench import scoring
from pldt_bench.catalog import Reference, registry
from pldt_bench.errors import BenchError


def test_reference_points_score_exactly_0_and_100_for_every_d4rl_task() -> None:
    d4rl = [t for t in registry() if t.score_kind == "d4rl"]
    assert len(d4rl) == 62  # 30 mujoco + 24 adroit + 8 maze2d
    for t in d4rl:
        s = scoring.normalized_score(np.array([t.reference.min, t.reference.max]), t)
        assert s[0] == 0.0 and s[1] == 100.0, t.id


def test_known_values() -> None:
    hopper = registry()["hopper-medium"]
    # halfway between -20.272305 and 3234.3 is 1607.0138475
    assert scoring.normalized_score(1607.0138475, hopper) == pytest.approx(50.0, abs=1e-9)
    pong = registry()["pong-mixed"]
    assert scoring.normalized_score(14.6, pong) == pytest.approx(100.0)
    assert scoring.normalized_score(-3.05, pong) == pytest.approx(50.0)


def test_std_is_scaled_not_shifted() -> None:
    ref = Reference(min=-20.0, max=180.0, source="t")
    assert scoring.normalized_std(10.0, ref) == pytest.approx(5.0)
    assert scoring.normalized_std(0.0, ref) == 0.0  # a shift would make this -(-20)/200*100 = 10


def test_placeholder_reference_refuses_to_score() -> None:
    import dataclasses

    task = dataclasses.replace(
        registry()["cheetah-dir-forward-expert"],
        reference=Reference(min=None, max=None, source="to be measured", status="placeholder"),
    )
    with pytest.raises(BenchError, match="no reference scores yet"):
        scoring.normalized_score(100.0, task)


def test_seed_summary_and_iqm() -> None:
    s = scoring.summarize_seeds(np.array([1.0, 2.0, 3.0]))
    assert (s.mean, s.n) == (2.0, 3) and s.std == pytest.approx(np.sqrt(2 / 3))
    # IQM of 1..8: drop 1,2 and 7,8 -> mean(3,4,5,6) = 4.5
    assert scoring.iqm(np.arange(1, 9)) == 4.5


def test_bootstrap_intervals_contain_the_estimate_and_are_seeded() -> None:
    rng = np.random.default_rng(0)
    scores = {"a": rng.normal(50, 10, (5, 6)), "b": rng.normal(60, 10, (5, 6))}
    one = scoring.aggregate_intervals(scores, reps=300, seed=1)
    two = scoring.aggregate_intervals(scores, reps=300, seed=1)
    assert one == two
    assert scoring.aggregate_intervals(scores, reps=300, seed=2) != one
    state = np.random.get_state()[1].copy()
    scoring.aggregate_intervals(scores, reps=10, seed=3)
    assert (np.random.get_state()[1] == state).all()  # global state left as it was
    half = scoring.aggregate_intervals(scores, reps=300, seed=1, confidence=0.5)
    for agent in scores:
        assert set(one[agent]) == {"mean", "median", "iqm"}
        for name, iv in one[agent].items():
            # Normal scores: no interval is degenerate, and a 50 % one lies inside the 95 %.
            assert iv.low < iv.estimate < iv.high, (agent, name)
            inner = half[agent][name]
            assert inner.estimate == iv.estimate, (agent, name)
            assert iv.low < inner.low < inner.high < iv.high, (agent, name, inner, iv)
        # Each statistic under its own name (rliable's median is that of the per-task means).
        m = scores[agent]
        assert one[agent]["mean"].estimate == pytest.approx(m.mean())
        assert one[agent]["median"].estimate == pytest.approx(np.median(m.mean(axis=0)))
        assert one[agent]["iqm"].estimate == pytest.approx(scoring.iqm(m))


def test_probability_of_improvement_extremes() -> None:
    low, high = np.zeros((3, 4)), np.ones((3, 4))
    assert scoring.probability_of_improvement(high, low, reps=100).estimate == 1.0
    assert scoring.probability_of_improvement(low, high, reps=100).estimate == 0.0
    with pytest.raises(BenchError, match="same tasks"):
        scoring.probability_of_improvement(np.zeros((3, 4)), np.zeros((3, 5)))


def test_probability_of_improvement_interval_is_ordered_and_follows_the_confidence() -> None:
    """Overlapping agents: the interval brackets the estimate, low below high, a 50 % interval
    inside the 95 % one, and swapping the agents mirrors it about 1/2."""
    rng = np.random.default_rng(0)
    x, y = rng.normal(1, 1, (4, 3)), rng.normal(0.5, 1, (4, 3))
    p = scoring.probability_of_improvement(x, y, reps=300)
    assert p.estimate == pytest.approx(_mean_p(x, y))
    assert 0 < p.low < p.estimate < p.high < 1, p
    inner = scoring.probability_of_improvement(x, y, reps=300, confidence=0.5)
    assert p.low < inner.low < inner.high < p.high, (inner, p)
    q = scoring.probability_of_improvement(y, x, reps=300)
    assert q.estimate == pytest.approx(1 - p.estimate) and q.low < q.estimate < q.high, q


def test_bad_score_arrays() -> None:
    with pytest.raises(BenchError, match="NaN"):
        scoring.aggregate_intervals({"a": np.array([[1.0, np.nan]])}, reps=10)
    with pytest.raises(BenchError, match=r"shape \(n_runs, n_tasks\)"):
        scoring.aggregate_intervals({"a": np.ones(3)}, reps=10)


def test_performance_profile_is_monotone() -> None:
    prof = scoring.performance_profile(
        np.array([[10.0, 50.0], [90.0, 120.0]]), np.array([0, 50, 100, 200])
    )
    assert prof.tolist() == [1.0, 0.5, 0.25, 0.0]


def _mean_p(x: np.ndarray, y: np.ndarray) -> float:
    """P(x > y) averaged over tasks, ties as halves, by brute force."""
    per = [((x[:, t, None] > y[None, :, t]) + 0.5 * (x[:, t, None] == y[None, :, t])).mean()
           for t in range(x.shape[1])]  # fmt: skip
    return float(np.mean(per))


def test_rank_test_is_the_permutation_test_of_p_by_enumeration() -> None:
    import itertools

    from pldt_bench.scoring import rank_test_p_value

    rng = np.random.default_rng(3)
    # Two tasks, scores rounded so that some tie, 3 vs 3 and 2 vs 4 runs (a lopsided null):
    # every joint split enumerated.
    for n, m in ((3, 3), (2, 4)):
        x, y = rng.normal(1, 1, (n, 2)).round(), rng.normal(0, 1, (m, 2)).round()
        observed = abs(_mean_p(x, y) - 0.5)
        splits = list(itertools.combinations(range(n + m), n))
        hits = 0
        for a in splits:
            for b in splits:
                cols = []
                for t, chosen in enumerate((a, b)):
                    pooled = np.concatenate([x[:, t], y[:, t]])
                    rest = [i for i in range(n + m) if i not in chosen]
                    cols.append((pooled[list(chosen)], pooled[rest]))
                xs = np.stack([c[0] for c in cols], 1)
                ys = np.stack([c[1] for c in cols], 1)
                hits += abs(_mean_p(xs, ys) - 0.5) >= observed - 1e-12
        assert rank_test_p_value(x, y) == pytest.approx(hits / len(splits) ** 2), (n, m)
        assert rank_test_p_value(x, y) == pytest.approx(rank_test_p_value(y, x))  # two-sided


def test_rank_test_p_is_exact_at_the_boundary() -> None:
    """20 of 400 splits as far from 1/2 as observed: p is 0.05 itself, so it is a verdict."""
    from pldt_bench.scoring import rank_test_p_value

    x = np.array([[0.0, 3.0], [1.0, 4.0], [0.0, 4.0]])
    y = np.array([[-1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    assert rank_test_p_value(x, y) == 0.05


def test_rank_test_at_three_seeds_is_not_lenient() -> None:
    from pldt_bench.scoring import probability_of_improvement, rank_test_p_value

    low = np.array([[0.0], [1.0], [2.0]])
    # 8 of the 9 pairs ordered: the bootstrap puts P's interval above 0.5 ...
    near = np.array([[3.0], [4.0], [1.5]])
    assert probability_of_improvement(near, low, reps=500).low > 0.5
    # ... but 4 of the 20 splits are as far from 1/2 (2U = 16, 18 and their mirrors): p = 0.2.
    assert rank_test_p_value(near, low) == pytest.approx(0.2)
    # Complete separation is the closed form's 2 / C(n + m, n) ** tasks.
    for n, m, tasks in ((3, 3, 1), (2, 4, 1), (4, 5, 1), (3, 3, 2), (5, 5, 1)):
        x = np.arange(n * tasks, dtype=float).reshape(n, tasks) + 100
        y = np.arange(m * tasks, dtype=float).reshape(m, tasks)
        assert rank_test_p_value(x, y) == pytest.approx(scoring.separation_p_value(n, m, tasks))
    same = np.ones((3, 2))
    assert rank_test_p_value(same, same) == 1.0


def test_rank_test_draws_splits_beyond_its_enumeration_limit(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from pldt_bench import scoring

    rng = np.random.default_rng(0)
    x, y = rng.normal(0.6, 1, (7, 2)), rng.normal(0, 1, (7, 2))
    exact = scoring.rank_test_p_value(x, y)  # C(14, 7) = 3432 splits per task
    monkeypatch.setattr(scoring, "RANK_TEST_MAX_SPLITS", 3000)
    drawn = scoring.rank_test_p_value(x, y, seed=1)
    assert drawn == scoring.rank_test_p_value(x, y, seed=1)  # seeded
    assert abs(drawn - exact) < 0.03 and 0 < drawn <= 1, (drawn, exact)
    # The estimate is (hits + 1) / (draws + 1), hits counting splits at least as far from 1/2:
    # complete separation on two tasks (exact p 2 / 3432^2) is hit by no draw, so p is 1/3001,
    # never 0; all runs tied puts every split exactly as far as observed, so p is 1.
    x_sep = np.arange(14.0).reshape(7, 2) + 100
    assert scoring.rank_test_p_value(x_sep, x_sep - 100) == 1 / 3001
    assert scoring.rank_test_p_value(np.ones((7, 2)), np.ones((7, 2))) == 1.0


def test_rank_test_refuses_bad_matrices() -> None:
    from pldt_bench.scoring import rank_test_p_value

    with pytest.raises(BenchError, match="same tasks"):
        rank_test_p_value(np.ones((3, 2)), np.ones((3, 1)))
    with pytest.raises(BenchError, match="NaN"):
        rank_test_p_value(np.array([[np.nan]]), np.ones((3, 1)))


def test_fast_statistics_equal_rliables_to_the_last_bit() -> None:
    """The bootstrap's per-resample statistics are computed here without scipy's per-call
    overhead; they must be rliable's own, bit for bit, ties and identical columns included."""
    from rliable import metrics

    rng = np.random.default_rng(0)
    for i in range(500):
        n, m, tasks = (int(v) for v in rng.integers(1, 7, 3))
        x = rng.normal(size=(n, tasks)).round(int(rng.integers(0, 3)))
        y = x.copy() if i % 5 == 0 and n == m else rng.normal(size=(m, tasks)).round(1)
        assert scoring._improvement(x, y) == metrics.probability_of_improvement(x, y)
        assert scoring._iqm(x) == metrics.aggregate_iqm(x)
    x, y = rng.normal(1, 1, (3, 4)), rng.normal(0, 1, (3, 4))
    fast = scoring._bootstrap({"p": (x, y)}, scoring._improvement, 300, 0.95, 0)
    slow = scoring._bootstrap({"p": (x, y)}, metrics.probability_of_improvement, 300, 0.95, 0)
    np.testing.assert_array_equal(fast[1]["p"], slow[1]["p"])


def test_a_drawn_rank_test_p_is_reported_as_estimated() -> None:
    """Beyond the enumeration limit (11 vs 11 runs and up) the verdict says its p is estimated
    from random splits; below it, that the p is exact."""
    from pldt_bench.report.summary import rank_text, verdict

    assert scoring.rank_test_is_exact(10, 10) and not scoring.rank_test_is_exact(11, 11)
    assert rank_text(0.012, 10, 10) == "exact rank test p = 0.012"
    assert rank_text(0.012, 11, 11) == "rank test p ≈ 0.012 (200,000 random splits per task)"
    many = verdict("a", "b", scoring.Interval(0.8, 0.7, 0.9), (12, 11), 0.001)
    assert many.startswith("a beats b") and "rank test p ≈ 0.001 (200,000 random" in many, many
    assert "exact" not in many

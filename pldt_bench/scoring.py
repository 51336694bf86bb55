"""Scoring: pure functions over arrays of returns.

Normalised score (D4RL; Fu et al. 2020, and the gamer-normalised Atari score DT used) is
``100 * (R - REF_MIN) / (REF_MAX - REF_MIN)``. A standard deviation is scaled by
``100 / (REF_MAX - REF_MIN)`` only — REF_MIN is never subtracted from a spread
(`shared/reference/scores.md`).

Aggregates over runs × tasks follow rliable (Agarwal et al., NeurIPS 2021): IQM (25 % trimmed
mean) with 95 % stratified-bootstrap confidence intervals, probability of improvement and
performance profiles. rliable is used for the bootstrap rather than re-implemented.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from pldt_bench.catalog import Reference, TaskSpec
from pldt_bench.errors import BenchError


def _reference(ref: Reference | TaskSpec) -> tuple[float, float]:
    reference = ref.reference if isinstance(ref, TaskSpec) else ref
    if not reference.ready:
        raise BenchError(
            "this task has no reference scores yet (placeholder: "
            f"{reference.source}); report raw returns or measure the references first"
        )
    return float(reference.min), float(reference.max)  # type: ignore[arg-type]


def normalized_score(returns: np.ndarray | float, ref: Reference | TaskSpec) -> np.ndarray:
    """100 × (R − min) / (max − min), elementwise; 0 at the random reference, 100 at the expert."""
    lo, hi = _reference(ref)
    # Divide first: (max - min) / (max - min) is exactly 1, so the expert scores exactly 100.
    return (np.asarray(returns, dtype=np.float64) - lo) / (hi - lo) * 100.0


def normalized_std(std: np.ndarray | float, ref: Reference | TaskSpec) -> np.ndarray:
    """Scale a standard deviation of raw returns: 100 × std / (max − min) (no offset)."""
    lo, hi = _reference(ref)
    return 100.0 * np.asarray(std, dtype=np.float64) / (hi - lo)


@dataclass(frozen=True)
class SeedSummary:
    """Mean ± std of a score over seeds (population std over seeds, ddof=0, as D4RL tables)."""

    mean: float
    std: float
    n: int


def summarize_seeds(scores: np.ndarray, ddof: int = 0) -> SeedSummary:
    """Mean and std over seeds of one agent on one task (``scores`` shape (n_seeds,))."""
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim != 1 or scores.size == 0:
        raise BenchError(f"need a 1-D array of per-seed scores, got shape {scores.shape}")
    std = float(scores.std(ddof=ddof)) if scores.size > ddof else float("nan")
    return SeedSummary(float(scores.mean()), std, int(scores.size))


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean (25 % trimmed mean) over all runs × tasks entries."""
    return float(_iqm(np.asarray(scores, dtype=np.float64)))


def _iqm(scores: np.ndarray) -> np.floating:
    """rliable's ``aggregate_iqm`` (``scipy.stats.trim_mean(scores, 0.25, axis=None)``),
    computed as scipy computes it (the same partition, then the mean of the middle), without
    scipy's per-call argument handling: the bootstrap calls it thousands of times.
    ``tests/test_scoring.py`` checks it equals rliable's to the last bit."""
    a = np.ravel(scores)
    low = int(0.25 * a.size)
    high = a.size - low
    return np.mean(np.partition(a, (low, high - 1))[low:high])


def _improvement(x: np.ndarray, y: np.ndarray) -> np.floating:
    """rliable's ``probability_of_improvement``: the Mann-Whitney U of each task's runs over
    n·m (ties count a half), averaged over tasks. Counted pairwise for all tasks at once instead
    of one ``scipy.stats.mannwhitneyu`` per task: U is the same exact count either way, so the
    value equals rliable's to the last bit (``tests/test_scoring.py``) at a fraction of the
    cost, which the bootstrap pays per resample."""
    gt = (x[:, None, :] > y[None, :, :]).sum(axis=(0, 1))
    eq = (x[:, None, :] == y[None, :, :]).sum(axis=(0, 1))
    return np.mean((gt + 0.5 * eq) / (x.shape[0] * y.shape[0]))


@dataclass(frozen=True)
class Interval:
    """A point estimate with its confidence interval."""

    estimate: float
    low: float
    high: float


def _check_matrix(name: str, m: np.ndarray) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if m.ndim != 2 or 0 in m.shape:
        raise BenchError(f"{name}: scores must have shape (n_runs, n_tasks), got {m.shape}")
    if not np.isfinite(m).all():
        raise BenchError(f"{name}: scores hold NaN or inf; drop failed runs before aggregating")
    return m


def _check_pair(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two agents' (n_runs, n_tasks) matrices over the same tasks."""
    x, y = _check_matrix("x", x), _check_matrix("y", y)
    if x.shape[1] != y.shape[1]:
        raise BenchError(f"both agents need the same tasks: {x.shape[1]} vs {y.shape[1]} columns")
    return x, y


def _bootstrap(data: Mapping[str, object], fn, reps: int, confidence: float, seed: int):  # type: ignore[no-untyped-def]
    """rliable's stratified bootstrap (over runs, within each task), seeded explicitly."""
    import warnings

    from rliable import library as rly

    # rliable 1.2's StratifiedBootstrap.update_indices draws from the *global* np.random
    # (library.py: `np.random.choice`), ignoring `random_state`. To be reproducible without
    # leaking state, seed the global generator for this call only and restore it afterwards.
    saved = np.random.get_state()  # noqa: NPY002 - see above
    np.random.seed(seed)  # noqa: NPY002
    try:
        with warnings.catch_warnings():
            # rliable passes arch a RandomState, which arch 7 deprecates; harmless here.
            warnings.simplefilter("ignore", FutureWarning)
            return rly.get_interval_estimates(
                data,
                fn,
                reps=reps,
                confidence_interval_size=confidence,
                random_state=np.random.RandomState(seed),
            )
    finally:
        np.random.set_state(saved)  # noqa: NPY002


def aggregate_intervals(
    scores: Mapping[str, np.ndarray],
    *,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, dict[str, Interval]]:
    """Mean, median and IQM with stratified-bootstrap CIs per agent (rliable).

    ``scores[agent]`` has shape (n_runs, n_tasks) of normalised scores. Returns
    ``{agent: {"mean": Interval, "median": Interval, "iqm": Interval}}``.
    """
    from rliable import metrics

    data = {k: _check_matrix(k, v) for k, v in scores.items()}

    def fn(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_mean(x), metrics.aggregate_median(x), _iqm(x)])

    point, ci = _bootstrap(data, fn, reps, confidence, seed)
    return {
        agent: {
            name: Interval(float(point[agent][i]), float(ci[agent][0, i]), float(ci[agent][1, i]))
            for i, name in enumerate(("mean", "median", "iqm"))
        }
        for agent in data
    }


def probability_of_improvement(
    x: np.ndarray, y: np.ndarray, *, reps: int = 2000, confidence: float = 0.95, seed: int = 0
) -> Interval:
    """P(X > Y) averaged over tasks with a stratified-bootstrap CI (rliable).

    ``x`` and ``y`` have shape (n_runs, n_tasks) over the same tasks (runs may differ)."""

    x, y = _check_pair(x, y)
    point, ci = _bootstrap({"pair": (x, y)}, _improvement, reps, confidence, seed)
    low, high = np.ravel(ci["pair"])
    return Interval(float(np.ravel(point["pair"])[0]), float(low), float(high))


def separation_p_value(n: int, m: int, tasks: int = 1) -> float:
    """Two-sided exact p-value of complete separation: with no difference between two agents
    (every split of a task's n + m runs into the two agents equally likely, tasks independent),
    the chance that one agent's runs all score above the other's on every task, in either
    direction: 2 / C(n + m, n) ** tasks. This is what a P(X > Y) of exactly 1 (or 0) means,
    where the bootstrap interval has zero width and says nothing (rliable resamples within each
    agent's runs, so every resample separates too). 3 vs 3 runs on one task: 0.10."""
    if min(n, m, tasks) < 1:
        raise BenchError(f"separation needs runs of both agents on some task: {n}, {m}, {tasks}")
    return min(1.0, 2.0 / math.comb(n + m, n) ** tasks)


RANK_TEST_MAX_SPLITS = 200_000
"""Splits of one task's runs the exact rank test enumerates; beyond it (11 vs 11 runs and up)
it draws this many random splits instead (seeded)."""


def _task_splits(pooled: np.ndarray, n: int, rng: np.random.Generator | None) -> np.ndarray:
    """2U (twice the Mann-Whitney count, ties as halves) of the first agent for every split of
    one task's ``pooled`` runs into n and the rest: all C(len, n) splits, or random ones."""
    k = len(pooled)
    # gain[i, j]: 2 when run i beats run j, 1 on a tie; 2U sums it over i in X, j in Y.
    gain = 2 * (pooled[:, None] > pooled[None, :]) + (pooled[:, None] == pooled[None, :])
    if rng is None:
        rows = np.array(list(itertools.combinations(range(k), n)), dtype=np.intp)
        mask = np.zeros((len(rows), k))
        np.put_along_axis(mask, rows, 1.0, axis=1)
    else:
        order = rng.permuted(np.tile(np.arange(k), (RANK_TEST_MAX_SPLITS, 1)), axis=1)
        mask = (order < n).astype(np.float64)
    return (
        np.einsum("ci,ij,cj->c", mask, gain.astype(np.float64), 1.0 - mask).round().astype(np.int64)
    )


def rank_test_is_exact(n: int, m: int) -> bool:
    """Whether :func:`rank_test_p_value` enumerates every split of n vs m runs (else it draws
    :data:`RANK_TEST_MAX_SPLITS` random ones)."""
    return math.comb(n + m, n) <= RANK_TEST_MAX_SPLITS


def rank_test_p_value(x: np.ndarray, y: np.ndarray, *, seed: int = 0) -> float:
    """Two-sided p-value of the stratified permutation test of P(X > Y), the statistic
    :func:`probability_of_improvement` estimates (the mean over tasks of the Mann-Whitney
    P(x > y), ties counted as halves).

    Null hypothesis: within each task, which runs are the first agent's is a random split of
    the task's pooled runs, the tasks independent. The p-value is the chance under it of a
    statistic at least as far from 1/2 as the one observed. It is exact (every split of every
    task enumerated, the tasks' distributions convolved) unless a task has more than
    :data:`RANK_TEST_MAX_SPLITS` splits; then it is estimated from that many seeded random
    splits per task, (hits + 1) / (draws + 1). Unlike the bootstrap interval it does not grow
    lenient at 3 seeds: 3 vs 3 runs on one task can reach no p below 0.10, the p of complete
    separation (:func:`separation_p_value`).

    ``x`` and ``y`` have shape (n_runs, n_tasks) over the same tasks."""
    x, y = _check_pair(x, y)
    n, m, tasks = x.shape[0], y.shape[0], x.shape[1]
    exact = rank_test_is_exact(n, m)
    rng = None if exact else np.random.default_rng(seed)
    # Each task's 2U lies in 0 … 2nm with mean nm under the null; the statistic is their sum.
    observed = 0
    # Counts of splits, as Python ints: exact however many tasks multiply them, so that a p of
    # exactly 0.05 (20 of 400 splits) is 0.05 and not 0.05 plus rounding.
    null = np.ones(1, dtype=object)
    draws: list[np.ndarray] = []
    for t in range(tasks):
        pooled = np.concatenate([x[:, t], y[:, t]])
        xt, yt = x[:, t, None], y[None, :, t]
        observed += int((2 * (xt > yt) + (xt == yt)).sum())
        values = _task_splits(pooled, n, rng)
        if exact:
            counts = np.bincount(values, minlength=2 * n * m + 1).astype(object)
            null = np.convolve(null, counts)
        else:
            draws.append(values)
    centre = tasks * n * m
    far = abs(observed - centre)
    if exact:
        tail = int(null[np.abs(np.arange(len(null)) - centre) >= far].sum())
        return min(1.0, tail / math.comb(n + m, n) ** tasks)
    hits = int((np.abs(np.sum(draws, axis=0) - centre) >= far).sum())
    return (hits + 1) / (RANK_TEST_MAX_SPLITS + 1)


def performance_profile(scores: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Fraction of runs × tasks with a score above each threshold (rliable's run-score profile)."""
    m = _check_matrix("scores", scores)
    return np.array([(m > t).mean() for t in np.asarray(thresholds, dtype=np.float64)])

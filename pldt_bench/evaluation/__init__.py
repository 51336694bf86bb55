"""The one vectorised evaluator: N seeded episodes at once with a batched policy."""

from pldt_bench.evaluation.evaluator import EvalResult, evaluate, run_episodes

__all__ = ["EvalResult", "evaluate", "run_episodes"]

"""TrainConfig.from_budget, the one budget → TrainConfig path (issue 15): for every shipped suite
it builds exactly the TrainConfig the suite path built before it existed (stored results' config
hashes depend on it), its defaults are the suite's, and its errors name the fix."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

from pldt_bench.catalog import get_task
from pldt_bench.catalog.agents import load_card
from pldt_bench.errors import BenchError
from pldt_bench.runner.runs import expand, load_suite, with_reward_interval
from pldt_bench.training import TrainConfig
from pldt_bench.training.config import BUDGET_DEFAULTS

ROOT = Path(__file__).resolve().parents[1]
SUITES = sorted((ROOT / "suites").glob("*.toml"))


def suite_path_before_issue_15(
    card: Mapping[str, Any], ours: Mapping[str, Any], seed: int, target: float | None
) -> TrainConfig:
    """runner/suite.py ``_train_config`` as it was before from_budget (errors left out),
    frozen here: what every stored result's config hash was computed from."""
    from_card = dict(card)
    if "steps" in ours and "eval_every" not in ours and from_card.get("eval_every", 0) > ours["steps"]:  # fmt: skip
        from_card = {**from_card, "eval_every": 0}
    merged: dict[str, Any] = {"eval_every": 0, "eval_episodes": 10, "log_every": 100}
    merged.update({**from_card, **ours})
    steps = merged["steps"]
    merged.setdefault("checkpoint_every", max(1, steps // 10))
    return TrainConfig(
        steps=steps, eval_every=merged["eval_every"], eval_episodes=merged["eval_episodes"],
        checkpoint_every=merged["checkpoint_every"],
        checkpoint_every_s=float(merged.get("checkpoint_every_s", 300.0)),
        log_every=min(merged["log_every"], steps), seed=seed, target_return=target,
        eval_max_episode_steps=merged.get("eval_max_episode_steps"),
        eval_n_envs=merged.get("eval_n_envs"), tensorboard=False,
    )  # fmt: skip


@pytest.mark.parametrize("path", SUITES, ids=[p.stem for p in SUITES])
def test_every_shipped_suite_gets_the_train_config_it_had(path: Path) -> None:
    suite = load_suite(path)
    agents = {a.id: a for a in suite.agents}
    targets = {t.id: t.target_return for t in suite.tasks}
    runs = expand(suite)
    assert runs
    for run in runs:
        agent = agents[run.agent_id]
        task = with_reward_interval(get_task(run.task_id), run.reward_interval)
        card_budget = load_card(agent.card).training_for(task)
        want = suite_path_before_issue_15(
            card_budget, {**suite.budget, **agent.budget}, run.seed, targets[run.task_id]
        )
        assert run.train == want, run.key


def test_defaults_are_the_suites() -> None:
    cfg = TrainConfig.from_budget({}, {"steps": 250}, seed=3)
    assert (cfg.steps, cfg.eval_every, cfg.eval_episodes, cfg.log_every) == (250, 0, 10, 100)
    assert (cfg.checkpoint_every, cfg.checkpoint_every_s, cfg.seed) == (25, 300.0, 3)
    assert not cfg.tensorboard and cfg.device == "cpu"
    assert dict(BUDGET_DEFAULTS) == {
        "eval_every": 0, "eval_episodes": 10, "log_every": 100, "checkpoint_every_s": 300.0,
    }  # fmt: skip
    assert TrainConfig.from_budget({}, {"steps": 5}).log_every == 5  # never past the end


def test_the_callers_budget_wins_and_a_shorter_run_evaluates_at_its_end() -> None:
    card = {"steps": 100_000, "eval_every": 10_000, "eval_episodes": 100}
    full = TrainConfig.from_budget(card)
    assert (full.steps, full.eval_every, full.eval_episodes) == (100_000, 10_000, 100)
    assert full.checkpoint_every == 10_000
    short = TrainConfig.from_budget(card, {"steps": 2000})
    assert (short.steps, short.eval_every, short.eval_episodes) == (2000, 0, 100)
    assert TrainConfig.from_budget(card, {"steps": 2000, "eval_every": 500}).eval_every == 500


@pytest.mark.parametrize(
    ("card", "budget", "match"),
    [
        ({}, {}, "x: no training budget .*; pass --steps N"),
        ({"steps": 10}, {"eval_every": 50}, "x: eval_every = 50 is more than steps = 10; lower"),
        ({"steps": 10}, {"eval_episodes": 0}, "x: eval_episodes must be an integer >= 1"),
        ({"steps": 10}, {"steps": 0}, r"x: steps must be an integer >= 1, got 0 \(--steps\)"),
        ({"steps": 10}, {"stpes": 5}, "x: unknown budget field.*'stpes'"),
    ],
)
def test_budget_errors_are_one_line_naming_the_fix(
    card: dict[str, Any], budget: dict[str, Any], match: str
) -> None:
    with pytest.raises(BenchError, match=match) as err:
        TrainConfig.from_budget(card, budget, where="x", fix_steps="pass --steps N")
    assert "\n" not in str(err.value)


def test_from_budget_covers_every_budget_field() -> None:
    budget = {
        "steps": 40, "eval_every": 20, "eval_episodes": 2, "eval_max_episode_steps": 7,
        "eval_n_envs": 1, "checkpoint_every": 10, "checkpoint_every_s": 0, "log_every": 5,
    }  # fmt: skip
    cfg = TrainConfig.from_budget({}, budget, target_return=3.0, device="cpu", tensorboard=True)
    assert {k: getattr(cfg, k) for k in budget} == budget
    assert cfg.target_return == 3.0 and cfg.tensorboard
    assert dataclasses.replace(cfg) == cfg

"""The evaluator: the same returns as a hand-written loop over single envs, first episodes only,
true returns on delayed tasks, both Cheetah-dir directions, determinism, and the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pldt_bench.algos.base import Agent, TaskInfo
from pldt_bench.algos.registry import make_agent
from pldt_bench.catalog import get_task
from pldt_bench.environments import make_task_env
from pldt_bench.errors import BenchError
from pldt_bench.evaluation import EvalResult, evaluate

HOPPER = get_task("hopper-medium")


class Scripted:
    """A batched policy with a fixed action per env and step; records what it was given."""

    def __init__(self, act_dim: int, scale: float = 0.5) -> None:
        self.act_dim, self.scale = act_dim, scale
        self.resets: list[tuple[int, float]] = []
        self.rewards: list[np.ndarray | None] = []

    def action(self, env: int, t: int) -> np.ndarray:
        return self.scale * np.sin(np.arange(self.act_dim) + 0.7 * t + env).astype(np.float32)

    def reset(self, n_envs: int, target_return: float) -> None:
        self.resets.append((n_envs, target_return))
        self.n, self.t, self.offset = n_envs, 0, sum(r[0] for r in self.resets[:-1])

    def act(self, obs: np.ndarray, last_reward: np.ndarray | None) -> np.ndarray:
        assert obs.shape[0] == self.n
        self.rewards.append(None if last_reward is None else last_reward.copy())
        out = np.stack([self.action(self.offset + i, self.t) for i in range(self.n)])
        self.t += 1
        return out


def by_hand(
    task: str, n: int, seed: int, max_steps: int, scale: float = 0.5, **kw: object
) -> tuple[list[float], list[int]]:
    """One env at a time, one episode each: the loop the evaluator must reproduce."""
    policy = Scripted(3 if "hopper" in task else 6, scale)
    returns, lengths = [], []
    for i in range(n):
        env = make_task_env(task, max_episode_steps=max_steps, **kw)
        env.reset(seed=seed + i)
        total, t, done = 0.0, 0, False
        while not done:
            _, r, term, trunc, info = env.step(policy.action(i, t))
            total += info.get("dense_reward", r)
            t, done = t + 1, term or trunc
        env.close()
        returns.append(total)
        lengths.append(t)
    return returns, lengths


def test_matches_single_env_loop_with_waves() -> None:
    returns, lengths = by_hand("hopper-medium", 5, seed=7, max_steps=60)
    assert min(lengths) < 60  # some episodes end before the limit: first episodes only
    policy = Scripted(3)
    r = evaluate(policy, HOPPER, 5, seed=7, n_envs=2, max_episode_steps=60)
    np.testing.assert_allclose(r.returns, returns, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(r.lengths, lengths)
    assert policy.resets == [(2, 3600.0), (2, 3600.0), (1, 3600.0)]  # the task's target
    assert r.env_steps == sum(lengths) and r.seed == 7 and r.target_return == 3600.0
    # D4RL hopper references: 100 * (R + 20.272305) / (3234.3 + 20.272305).
    np.testing.assert_allclose(r.normalized, 100 * (np.array(returns) + 20.272305) / 3254.572305)
    assert r.score == pytest.approx(float(np.mean(r.normalized)))
    assert r.score_std == pytest.approx(100 * np.std(returns) / 3254.572305)
    one_wave = evaluate(Scripted(3), HOPPER, 5, seed=7, max_episode_steps=60, target_return=1800.0)
    np.testing.assert_array_equal(one_wave.returns, r.returns)
    assert one_wave.target_return == 1800.0


def test_delayed_task_scores_the_true_return_and_feeds_the_delayed_reward() -> None:
    dense = evaluate(Scripted(3), HOPPER, 3, seed=0, max_episode_steps=40)
    policy = Scripted(3)
    delayed = evaluate(policy, "hopper-medium-delayed", 3, seed=0, max_episode_steps=40)
    np.testing.assert_allclose(delayed.returns, dense.returns, rtol=0, atol=1e-9)
    assert delayed.normalized is not None  # scored with its dense parent's references
    # The policy saw the emitted (delayed) rewards: 0 while an episode runs; the payout of its
    # last step (its whole return) reaches the policy only if other episodes are still going.
    seen = np.stack([r for r in policy.rewards if r is not None])  # (max_len - 1, 3): step k's
    expected = np.zeros_like(seen)
    for i, n in enumerate(delayed.lengths):
        if n < delayed.lengths.max():
            expected[n - 1, i] = delayed.returns[i]
    assert delayed.lengths.min() < delayed.lengths.max()  # the payout case is exercised
    np.testing.assert_allclose(seen, expected, rtol=1e-6)
    dense_policy = Scripted(3)
    evaluate(dense_policy, HOPPER, 3, seed=0, max_episode_steps=40)
    assert np.any(np.stack([r for r in dense_policy.rewards if r is not None]) != 0.0)


class ContextAgent(Agent):
    """An agent whose policy depends on its context (as PLDT's on ``task=``); no weights."""

    name = "context"

    def modules(self) -> dict:
        return {}

    def optimizers(self) -> dict:
        return {}

    def update(self, batch: object, step: int) -> dict[str, float]:
        return {}

    def policy(self, **context: object) -> Scripted:
        self.asked.append(context.get("task"))
        return Scripted(self.task.action_dim)


def test_cheetah_dir_evaluates_both_directions() -> None:
    task = TaskInfo("cheetah-dir-expert", (17,), 6, False, 200, 1000.0, (1500.0,))
    agent = ContextAgent(task, None, seed=0)
    agent.asked = []  # type: ignore[attr-defined]
    r = evaluate(agent, "cheetah-dir-expert", 2, seed=3, max_episode_steps=20)
    asked = agent.asked  # type: ignore[attr-defined]
    assert asked == [1.0, -1.0]
    assert list(r.per_direction) == [1.0, -1.0]
    fwd, bwd = r.per_direction[1.0], r.per_direction[-1.0]
    np.testing.assert_allclose(
        fwd.returns, by_hand("cheetah-dir-expert", 2, 3, 20, direction=1.0)[0]
    )
    # Same seeds, same actions, same dynamics: the run terms cancel and twice the control cost
    # remains (reward = d * v - 0.05 * |a|^2, Prompt-DT's half_cheetah_dir).
    policy = Scripted(6)
    ctrl = [
        sum(-0.05 * float(np.sum(policy.action(i, t) ** 2)) for t in range(20)) for i in range(2)
    ]
    np.testing.assert_allclose(fwd.returns + bwd.returns, 2 * np.array(ctrl), atol=1e-6)
    np.testing.assert_array_equal(r.returns, np.concatenate([fwd.returns, bwd.returns]))
    assert r.env_steps == 80
    ready = get_task("cheetah-dir-expert").reference.ready  # measured by the zoo, or not yet
    assert (r.normalized is None) == (not ready)
    back = EvalResult.from_json(json.loads(json.dumps(r.to_json())))
    np.testing.assert_array_equal(back.per_direction[-1.0].returns, bwd.returns)
    assert back.to_json() == r.to_json()
    # The report splits a stored evaluation by this layout (equal counts, the task's order).
    from pldt_bench.report.summary import direction_scores

    key = "normalized" if ready else "returns"
    record = {"score": 1.0 if ready else None, key: list(getattr(r, key))}
    split = direction_scores(record, get_task("cheetah-dir-expert").directions)
    assert split == pytest.approx({d: getattr(x, key).mean() for d, x in r.per_direction.items()})


def test_agent_evaluation_is_deterministic() -> None:
    agent = make_agent("dt", HOPPER, None, 0, {"n_layer": 1, "n_embd": 32, "context": 5})
    a = evaluate(agent, HOPPER, 2, seed=0, max_episode_steps=30)
    b = evaluate(agent, HOPPER, 2, seed=0, max_episode_steps=30)
    c = evaluate(agent, HOPPER, 2, seed=1, max_episode_steps=30)
    np.testing.assert_array_equal(a.returns, b.returns)
    assert not np.array_equal(a.returns, c.returns)


def test_bad_inputs_are_one_line() -> None:
    for kwargs, match in [
        ({"episodes": 0}, "episodes must be a positive integer"),
        ({"episodes": 2, "n_envs": 0}, "n_envs must be a positive integer"),
    ]:
        with pytest.raises(BenchError, match=match):
            evaluate(Scripted(3), HOPPER, seed=0, **kwargs)  # type: ignore[arg-type]

    class Wrong(Scripted):
        def act(self, obs: np.ndarray, last_reward: np.ndarray | None) -> np.ndarray:
            return np.zeros(3)

    with pytest.raises(BenchError, match=r"one action per environment \(2, ...\)"):
        evaluate(Wrong(3), HOPPER, 2, seed=0, max_episode_steps=5)

    class NaNAt3(Scripted):  # before: played on, and the score was NaN
        def action(self, env: int, t: int) -> np.ndarray:
            return super().action(env, t) * (np.nan if t == 3 else 1.0)

    with pytest.raises(BenchError, match="NaN or inf actions at step 3 of an evaluation"):
        evaluate(NaNAt3(3), HOPPER, 2, seed=0, max_episode_steps=10)
    agent = make_agent("dt", HOPPER, None, 0, {"n_layer": 1, "n_embd": 32, "context": 5})
    with pytest.raises(BenchError, match=r"built for task 'hopper-medium' .* gives \(17,\)") as e:
        evaluate(agent, "halfcheetah-medium", 1, seed=0, max_episode_steps=5)
    assert "\n" not in str(e.value)


# ---------------------------------------------------------------------------- the CLI
def cli_main():  # type: ignore[no-untyped-def]
    """The package CLI."""
    from pldt_bench import cli

    return cli.main


def test_evaluate_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from pldt_bench.data.episodes import EpisodeSet
    from pldt_bench.training import TrainConfig, train

    rng = np.random.default_rng(0)  # a 3-episode dataset of random steps (shapes are all DT needs)
    episodes = EpisodeSet.from_episodes(
        dict(observations=rng.normal(size=(21, 11)).astype(np.float32),
             actions=rng.uniform(-1, 1, (20, 3)).astype(np.float32),
             rewards=rng.normal(size=20).astype(np.float32), terminated=False, truncated=True)
        for _ in range(3)
    )  # fmt: skip
    agent = make_agent(
        "dt", HOPPER, episodes, 0, {"n_layer": 1, "n_embd": 32, "context": 5, "batch_size": 4}
    )
    train(
        agent,
        episodes,
        HOPPER,
        TrainConfig(
            steps=3,
            eval_episodes=1,
            eval_max_episode_steps=5,
            checkpoint_every=1,
            keep_checkpoints=3,
        ),
        tmp_path,
        progress=False,
    )
    main = cli_main()
    assert (
        main(
            [
                "evaluate",
                str(tmp_path),
                "--task",
                "hopper-medium",
                "--episodes",
                "2",
                "--max-episode-steps",
                "30",
                "--json",
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    direct = evaluate(agent, HOPPER, 2, seed=0, max_episode_steps=30)
    assert out["agent"] == "dt" and out["returns"] == [float(x) for x in direct.returns]
    # A weights path evaluates those weights: step 1's, not the run's latest (step 3).
    step1 = tmp_path / "checkpoints/step_00000001/agent"
    early = make_agent(
        "dt", HOPPER, episodes, 0, {"n_layer": 1, "n_embd": 32, "context": 5, "batch_size": 4}
    )
    early.load(step1)
    assert not all(torch.equal(early.state_dict()[k], v) for k, v in agent.state_dict().items())
    argv = ["evaluate", f"{step1}.safetensors", "--task", "hopper-medium", "--episodes", "2",
            "--max-episode-steps", "30"]  # fmt: skip
    assert main([*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["returns"] != [float(x) for x in direct.returns]  # the latest's would differ
    assert out["returns"] == [float(x) for x in evaluate(early, HOPPER, 2, seed=0,
                                                         max_episode_steps=30).returns]  # fmt: skip
    assert main(argv) == 0
    assert "normalised score" in capsys.readouterr().out

    assert main(["evaluate", str(tmp_path), "--task", "walker2d-medium", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "pldt-bench: error: checkpoint was trained on task 'hopper-medium', not 'walker2d-medium'; evaluate it with --task hopper-medium"
    ]
    assert main(["evaluate", str(tmp_path), "--task", "hopper-medium", "--agent", "bc"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "pldt-bench: error: checkpoint is of agent 'dt', not 'bc'; load it with --agent dt"
    ]
    assert main(["evaluate", str(tmp_path / "nowhere"), "--task", "hopper-medium"]) == 2
    assert "no checkpoint at" in capsys.readouterr().err

"""The trainer: same seed → same weights and scores; 10 + resume 10 == 20 straight; DT's warm-up;
a NaN loss stops with one line and keeps the last good checkpoint; impossible budgets refused."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import hopper_episodes

from pldt_bench.algos.base import TaskInfo
from pldt_bench.algos.dt import DT, DTConfig
from pldt_bench.algos.registry import make_agent
from pldt_bench.catalog import get_task
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import BenchError
from pldt_bench.training import TrainConfig, latest_checkpoint, train, trainer

TASK = get_task("hopper-medium")
TINY = {"n_layer": 1, "n_embd": 32, "context": 5, "batch_size": 8, "warmup_steps": 4}


@pytest.fixture(scope="module")
def episodes() -> EpisodeSet:
    return hopper_episodes()


def cfg(**kw: object) -> TrainConfig:
    base = dict(steps=20, eval_every=10, eval_episodes=2, log_every=5, eval_max_episode_steps=40)
    return TrainConfig(**{**base, **kw})  # type: ignore[arg-type]


def agent(episodes: EpisodeSet, seed: int = 0) -> DT:
    return make_agent("dt", TASK, episodes, seed, TINY)


def same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_same_seed_same_weights_and_scores(episodes: EpisodeSet, tmp_path: Path) -> None:
    a, b, c = agent(episodes), agent(episodes), agent(episodes, seed=1)
    ra = train(a, episodes, TASK, cfg(), tmp_path / "a", progress=False)
    rb = train(b, episodes, TASK, cfg(), tmp_path / "b", progress=False)
    rc = train(c, episodes, TASK, cfg(seed=1), tmp_path / "c", progress=False)
    assert same_weights(a.state_dict(), b.state_dict())
    assert ra.final_eval is not None and rb.final_eval is not None and rc.final_eval is not None
    np.testing.assert_array_equal(ra.final_eval.returns, rb.final_eval.returns)
    assert [s for s, _ in ra.evals] == [10, 20]
    assert not same_weights(a.state_dict(), c.state_dict())
    assert not np.array_equal(ra.final_eval.returns, rc.final_eval.returns)
    # The training loop leaves torch's global generator as it found it.
    before = torch.get_rng_state()
    train(agent(episodes), episodes, TASK, cfg(steps=2), tmp_path / "d", progress=False)
    assert torch.equal(before, torch.get_rng_state())


def test_resume_gives_the_uninterrupted_weights(episodes: EpisodeSet, tmp_path: Path) -> None:
    straight = agent(episodes)
    train(straight, episodes, TASK, cfg(eval_every=0), tmp_path / "straight", progress=False)

    first = agent(episodes)
    train(first, episodes, TASK, cfg(steps=10, eval_every=0), tmp_path / "split", progress=False)
    state = torch.load(tmp_path / "split/checkpoints/step_00000010/trainer.pt", weights_only=True)
    assert state["step"] == 10 and set(state["optimizers"]) == {"opt"}
    assert json.loads(state["numpy_generators"])  # the sampler's generator, as JSON
    resumed = agent(episodes)  # a fresh process would build the agent anew
    result = train(resumed, episodes, TASK, cfg(eval_every=0), tmp_path / "split", progress=False)
    assert result.resumed_from == 10 and result.steps == 20
    assert same_weights(straight.state_dict(), resumed.state_dict())
    assert same_weights(
        {k: v for k, v in straight.opt.state_dict()["state"][0].items()},
        {k: v for k, v in resumed.opt.state_dict()["state"][0].items()},
    )
    assert [int(r["step"]) for r in rows(tmp_path / "split/metrics.csv")] == [5, 10, 15, 20]
    assert [int(r["step"]) for r in rows(tmp_path / "split/evals.csv")] == [10, 20]
    assert (
        latest_checkpoint(tmp_path / "split") == tmp_path / "split/checkpoints/step_00000020/agent"
    )
    assert not (tmp_path / "split/checkpoints/step_00000010").exists()  # keep_checkpoints = 1
    # Resuming a finished run trains nothing and returns the stored result.
    again = train(
        agent(episodes), episodes, TASK, cfg(eval_every=0), tmp_path / "split", progress=False
    )
    assert again.steps == 20 and again.final_eval is not None
    np.testing.assert_array_equal(again.final_eval.returns, result.final_eval.returns)  # type: ignore[union-attr]


def test_resume_refuses_another_run_and_no_resume_starts_over(
    episodes: EpisodeSet, tmp_path: Path
) -> None:
    train(agent(episodes), episodes, TASK, cfg(steps=10, eval_every=0), tmp_path, progress=False)
    with pytest.raises(BenchError, match=r"holds a run with another seed .*--no-resume") as e:
        train(agent(episodes, seed=1), episodes, TASK, cfg(seed=1), tmp_path, progress=False)
    assert "\n" not in str(e.value)
    with pytest.raises(BenchError, match="already holds 10 steps, more than the 5"):
        train(agent(episodes), episodes, TASK, cfg(steps=5), tmp_path, progress=False)
    fresh = train(
        agent(episodes, seed=1),
        episodes,
        TASK,
        cfg(seed=1, steps=5),
        tmp_path,
        resume=False,
        progress=False,
    )
    assert fresh.resumed_from is None
    assert [int(r["step"]) for r in rows(tmp_path / "metrics.csv")] == [5]


def test_warmup_is_dts_linear_schedule(
    episodes: EpisodeSet, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[float] = []
    original = DT.update

    def recording(self: DT, batch: object, step: int) -> dict[str, float]:
        seen.append(self.opt.param_groups[0]["lr"])
        return original(self, batch, step)

    monkeypatch.setattr(DT, "update", recording)
    a = make_agent("dt", TASK, episodes, 0, {**TINY, "lr": 1e-3, "warmup_steps": 4})
    train(a, episodes, TASK, cfg(steps=6, eval_every=0), tmp_path, progress=False)
    # kzl/decision-transformer: LambdaLR(lambda steps: min((steps + 1) / warmup_steps, 1)).
    np.testing.assert_allclose(seen, [2.5e-4, 5e-4, 7.5e-4, 1e-3, 1e-3, 1e-3])


def test_nan_loss_stops_and_keeps_last_good_checkpoint(
    episodes: EpisodeSet, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    original = DT.update

    def going_nan(self: DT, batch: object, step: int) -> dict[str, float]:
        out = original(self, batch, step)
        if step + 1 >= 7:  # the 7th update blows up the weights
            with torch.no_grad():
                for p in self.net.parameters():
                    p.fill_(float("nan"))
            out["loss"] = float("nan")
        return out

    monkeypatch.setattr(DT, "update", going_nan)
    with pytest.raises(BenchError) as e:
        train(agent(episodes), episodes, TASK, cfg(checkpoint_every=5), tmp_path, progress=False)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith("loss became NaN at step 7; lower the learning rate")
    assert msg.endswith(
        f"last good checkpoint kept at {tmp_path / 'checkpoints' / 'step_00000005'}"
    )
    monkeypatch.setattr(DT, "update", original)
    assert latest_checkpoint(tmp_path) == tmp_path / "checkpoints/step_00000005/agent"
    restored = agent(episodes, seed=0)
    restored.load(tmp_path / "checkpoints/step_00000005/agent")
    assert all(torch.isfinite(v).all() for v in restored.state_dict().values())
    # ... and the run resumes from it.
    assert (
        train(
            agent(episodes), episodes, TASK, cfg(steps=8, eval_every=0), tmp_path, progress=False
        ).resumed_from
        == 5
    )


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"steps": 0}, "steps must be an integer >= 1, got 0"),
        ({"eval_episodes": 0}, "eval_episodes must be an integer >= 1"),
        ({"eval_every": -1}, "eval_every must be an integer >= 0"),
        ({"log_every": 0}, "log_every must be an integer >= 1"),
    ],
)
def test_impossible_budgets_are_one_line(
    episodes: EpisodeSet, tmp_path: Path, kw: dict, match: str
) -> None:
    with pytest.raises(BenchError, match=match) as e:
        train(agent(episodes), episodes, TASK, cfg(**kw), tmp_path, progress=False)
    assert "\n" not in str(e.value)


def test_eval_every_beyond_steps_evaluates_once_at_the_end(
    episodes: EpisodeSet, tmp_path: Path
) -> None:
    result = train(
        agent(episodes), episodes, TASK, cfg(steps=3, eval_every=100), tmp_path, progress=False
    )
    assert [s for s, _ in result.evals] == [3]
    (row,) = rows(tmp_path / "evals.csv")
    returns = [float(x) for x in row["returns"].split()]
    np.testing.assert_allclose(returns, result.final_eval.returns)  # type: ignore[union-attr]
    ref = TASK.reference  # D4RL hopper: 100 * (R - min) / (max - min)
    expected = 100 * (np.mean(returns) - ref.min) / (ref.max - ref.min)  # type: ignore[operator]
    assert float(row["score_mean"]) == pytest.approx(expected)
    assert json.loads((tmp_path / "result.json").read_text())["steps"] == 3


def test_time_based_checkpoints_and_pruning(episodes: EpisodeSet, tmp_path: Path) -> None:
    config = cfg(
        steps=4, eval_every=0, checkpoint_every=0, checkpoint_every_s=1e-9, keep_checkpoints=2
    )
    train(agent(episodes), episodes, TASK, config, tmp_path, progress=False)
    kept = sorted(p.name for p in (tmp_path / "checkpoints").glob("step_*"))
    assert kept == ["step_00000003", "step_00000004"]  # one per step by time, newest two kept
    latest = json.loads((tmp_path / "checkpoints/latest.json").read_text())
    assert {k: latest[k] for k in ("step", "dir")} == {"step": 4, "dir": "step_00000004"}
    assert latest["manifest"].startswith("sha256:")  # the step's manifest.json, written last


def test_resume_after_the_last_checkpoint_but_before_the_result(
    episodes: EpisodeSet, tmp_path: Path
) -> None:
    first = train(
        agent(episodes), episodes, TASK, cfg(steps=3, eval_every=0), tmp_path, progress=False
    )
    (tmp_path / "result.json").unlink()  # as if the run died right after its last checkpoint
    again = train(
        agent(episodes), episodes, TASK, cfg(steps=3, eval_every=0), tmp_path, progress=False
    )
    assert again.resumed_from == 3 and again.final_eval is not None
    np.testing.assert_array_equal(again.final_eval.returns, first.final_eval.returns)  # type: ignore[union-attr]
    assert [int(r["step"]) for r in rows(tmp_path / "evals.csv")] == [3]  # not logged twice


# ---------------------------------------------------------------------------- the protocol
class TwoSets(DT):
    """A DT that names a second dataset (as PLDT names its prompt set) and records what the
    trainer hands its make_sampler."""

    def datasets(self) -> dict[str, str]:
        return {"other": "hopper-expert-v0"}

    def make_sampler(self, episodes, rng, extra=None):  # type: ignore[no-untyped-def]
        self.seen = extra
        return super().make_sampler(episodes, rng, extra)


def two_sets(episodes: EpisodeSet) -> TwoSets:
    return TwoSets(TaskInfo.from_task(TASK, episodes), DTConfig(**TINY), 0)


def test_the_trainer_loads_the_datasets_an_agent_names_and_hands_them_in(
    episodes: EpisodeSet, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    other = hopper_episodes(n=2, seed=7)
    a = two_sets(episodes)
    train(a, episodes, TASK, cfg(steps=2, eval_every=0), tmp_path / "a", extra={"other": other},
          progress=False)  # fmt: skip
    assert a.seen == {"other": other}
    loaded: list[tuple[str, bool]] = []

    def load(ident: str, progress: bool = True) -> EpisodeSet:
        loaded.append((ident, progress))
        return other

    monkeypatch.setattr(trainer, "load_dataset", load)  # the data layer, as the trainer calls it
    b = two_sets(episodes)
    train(b, episodes, TASK, cfg(steps=2, eval_every=0), tmp_path / "b", progress=False)
    assert loaded == [("hopper-expert-v0", False)] and b.seen == {"other": other}
    with pytest.raises(BenchError, match=r"needs the dataset\(s\) 'other'.*extra="):
        train(two_sets(episodes), episodes, TASK, cfg(steps=2), tmp_path / "c", extra={},
              progress=False)  # fmt: skip


def test_batch_size_and_warmup_come_from_the_agent(episodes: EpisodeSet) -> None:
    a = agent(episodes)
    assert (a.batch_size, a.warmup_steps) == (TINY["batch_size"], TINY["warmup_steps"])
    cql = make_agent("cql", TASK, episodes, 0, {"hidden_dim": 8, "batch_size": 4})
    assert (cql.batch_size, cql.warmup_steps) == (4, 0)  # no warm-up field: none


def test_a_sampler_outside_the_protocol_is_refused(
    episodes: EpisodeSet, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    class Bare:
        def sample(self, batch_size: int) -> None: ...

    monkeypatch.setattr(DT, "make_sampler", lambda self, ep, rng, extra=None: Bare())
    with pytest.raises(BenchError, match=r"not a Sampler.*subclass pldt_bench\.data\.samplers"):
        train(agent(episodes), episodes, TASK, cfg(steps=2), tmp_path, progress=False)


@pytest.mark.parametrize(
    ("name", "overrides", "numpy_names"),
    [
        ("dt", TINY, ["['sampler'].rng"]),
        ("bc", {"hidden_dim": 8, "batch_size": 4}, ["['sampler'].rng"]),
        ("pldt", {**TINY, "prompt_length": 3}, ["['sampler'].segments.rng"]),
    ],
)
def test_checkpoints_name_the_generators_as_they_always_have(
    episodes: EpisodeSet, tmp_path: Path, name: str, overrides: dict, numpy_names: list[str]
) -> None:
    """The names are the attribute paths the trainer used to find generators by (checkpoints
    written before generators() existed hold them, and resume by them)."""
    a = make_agent(name, TASK, episodes, 0, overrides)
    train(a, episodes, TASK, cfg(steps=2, eval_every=0), tmp_path, progress=False)
    state = torch.load(tmp_path / "checkpoints/step_00000002/trainer.pt", weights_only=True)
    assert list(json.loads(state["numpy_generators"])) == numpy_names
    assert state["torch_generators"] == {}

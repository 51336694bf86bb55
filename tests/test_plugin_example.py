"""The plug-in example end to end: a user's agent module and card outside the package, trained
and evaluated through the CLI (`pldt-bench train --agent examples/my_agent/my_agent.toml ...`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import hopper_episodes

from pldt_bench.data.episodes import EpisodeSet

CARD = Path(__file__).resolve().parents[1] / "examples" / "my_agent" / "my_agent.toml"


def cli_main():  # type: ignore[no-untyped-def]
    """The package CLI."""
    from pldt_bench import cli

    return cli.main


def hopper_file(path: Path, n: int = 5, steps: int = 40) -> Path:
    """A tiny Hopper-v5 dataset of a scripted gait (a stand-in for the task's real dataset)."""
    return hopper_episodes(n, steps, actions="gait").save_npz(path)


def test_user_agent_trains_and_evaluates_through_the_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = hopper_file(tmp_path / "tiny.npz")
    run = tmp_path / "run"
    main = cli_main()
    args = ["train", "--agent", str(CARD), "--task", "hopper-medium", "--steps", "50", "--eval-episodes", "2",
            "--eval-max-steps", "50", "--log-every", "10", "--run-dir", str(run), "--dataset-file", str(data), "--set", "lr=3e-3",
            "--no-progress", "--json"]  # fmt: skip
    assert main(args) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["steps"] == 50 and result["final_eval"]["task_id"] == "hopper-medium"
    assert len(result["final_eval"]["returns"]) == 2
    meta = json.loads((run / "checkpoints/step_00000050/agent.json").read_text())
    assert meta["agent"] == "my_agent" and meta["class"] == "my_agent:MyAgent"
    assert meta["config"] == {"hidden": 64, "lr": 3e-3, "batch_size": 64}  # card + --set
    assert json.loads((run / "run.json").read_text())["card"] == str(CARD)
    loss = [float(r.split(",")[3]) for r in (run / "metrics.csv").read_text().splitlines()[1:]]
    assert loss[-1] < loss[0]  # it learns the scripted gait

    # The checkpoint alone rebuilds the user's agent (its card is found through run.json).
    assert (
        main(
            [
                "evaluate",
                str(run),
                "--task",
                "hopper-medium",
                "--episodes",
                "2",
                "--max-episode-steps",
                "50",
                "--json",
            ]
        )
        == 0
    )
    ev = json.loads(capsys.readouterr().out)
    assert ev["agent"] == "my_agent" and len(ev["returns"]) == 2 and ev["score"] is not None
    # On the trainer's evaluation seeds (1_000_000 + 1000 × seed) it repeats the final evaluation.
    assert main(["evaluate", str(run), "--task", "hopper-medium", "--episodes", "2", "--seed", "1000000",
                 "--max-episode-steps", "50", "--json"]) == 0  # fmt: skip
    assert json.loads(capsys.readouterr().out)["returns"] == result["final_eval"]["returns"]
    assert main(["agents", "show", str(CARD)]) == 0
    assert "my_agent:MyAgent" in capsys.readouterr().out


def test_train_reads_the_cache_or_a_dataset_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from pldt_bench.catalog import get_task
    from pldt_bench.data import cache
    from pldt_bench.data.training_set import load_training_set

    data = hopper_file(tmp_path / "tiny.npz", n=3, steps=20)
    dense = EpisodeSet.load_npz(data)
    asked: list[str] = []

    def fake_load(task_id: str, **kw: object) -> EpisodeSet:
        asked.append(task_id)
        return dense

    monkeypatch.setattr(cache, "load_dataset", fake_load)
    assert load_training_set(get_task("hopper-medium"), None) is dense
    assert asked == ["hopper-medium"]
    # A user's dense file for a delayed task gets DT's delayed rewards, as the cache would do.
    delayed = load_training_set(get_task("hopper-medium-delayed"), str(data))
    ends = delayed.offsets[1:] - 1
    np.testing.assert_allclose(delayed.rewards[ends], dense.returns, rtol=1e-6)
    assert np.count_nonzero(delayed.rewards) == delayed.n_episodes
    from pldt_bench.errors import DataError

    with pytest.raises(DataError, match="is this the dataset of another task"):
        load_training_set(get_task("walker2d-medium"), str(data))

"""Bad agent configurations and misbehaving plug-ins are one line naming the fix, found before
the expensive work (QA pass: each case below was a torch traceback, an OOM kill, or silently
accepted).

1. Every shipped Config checks its fields' ranges in ``__post_init__``: a card, a suite's
   ``set`` or ``--set`` with ``lr = -1`` is refused before a dataset loads, and by
   ``run SUITE --dry-run``.
2. A plug-in whose own code raises (construction, update, act, save) is a failed check in
   ``agents check`` (method, exception, file:line) and one line in training; a shipped agent's
   exception keeps its traceback.
3. A model or a batch larger than half the machine's memory is refused before it is allocated.
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from conftest import hopper_episodes

from pldt_bench.algos import limits
from pldt_bench.algos.base import TaskInfo
from pldt_bench.algos.bc import BCConfig
from pldt_bench.algos.cql import CQLConfig
from pldt_bench.algos.dt import DT, DTConfig
from pldt_bench.algos.gdt import GDTConfig
from pldt_bench.algos.pldt import PLDTConfig
from pldt_bench.algos.registry import agent_class, config_for, make_agent
from pldt_bench.algos.sequence import gradient_step
from pldt_bench.catalog import get_task
from pldt_bench.catalog.agents import load_card
from pldt_bench.cli import main
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import BenchError
from pldt_bench.training import guard
from pldt_bench.training.config import TrainConfig
from pldt_bench.training.trainer import train

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "my_agent"
TASK = get_task("hopper-medium")
SMALL_SEQ = dict(context=4, n_layer=1, n_embd=16, batch_size=4, warmup_steps=0)


@pytest.fixture(scope="module")
def episodes() -> EpisodeSet:
    return hopper_episodes(n=4, steps=30)


def tiny_cfg(steps: int = 3) -> TrainConfig:
    return TrainConfig(steps=steps, eval_every=0, eval_episodes=1, checkpoint_every=0,
                       checkpoint_every_s=0, log_every=1, eval_max_episode_steps=5,
                       tensorboard=False)  # fmt: skip


def one_line(err: str) -> bool:
    return err.startswith("pldt-bench: error:") and err.count("\n") == 1


def no_dataset(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if the CLI touches a dataset (the checks must come first)."""
    from pldt_bench.data import training_set

    def refuse(*a: object, **k: object) -> None:
        raise AssertionError("the dataset was loaded before the cheap checks")

    monkeypatch.setattr(training_set, "load_training_set", refuse)


# ---------------------------------------------------------------------------- 1. ranges
BAD = [
    (BCConfig, "lr", -1.0, "> 0"), (BCConfig, "lr", 0.0, "> 0"),
    (BCConfig, "hidden_dim", 0, ">= 1"), (BCConfig, "batch_size", 0, ">= 1"),
    (BCConfig, "n_hidden_layers", -1, ">= 0"), (BCConfig, "top_fraction", 0.0, "(0, 1]"),
    (BCConfig, "top_fraction", 1.5, "(0, 1]"),
    (CQLConfig, "q_lr", -1.0, "> 0"), (CQLConfig, "policy_lr", 0.0, "> 0"),
    (CQLConfig, "discount", 2.0, "(0, 1]"), (CQLConfig, "discount", 0.0, "(0, 1]"),
    (CQLConfig, "tau", 0.0, "(0, 1]"), (CQLConfig, "cql_alpha", -1.0, ">= 0"),
    (CQLConfig, "cql_temp", 0.0, "> 0"), (CQLConfig, "alpha_multiplier", -0.5, ">= 0"),
    (CQLConfig, "bc_steps", -1, ">= 0"), (CQLConfig, "n_hidden_layers", -1, ">= 0"),
    (CQLConfig, "cql_n_actions", 0, ">= 1"), (CQLConfig, "target_update_period", 0, ">= 1"),
    (CQLConfig, "cql_target_action_gap", math.nan, "finite"),
    (DTConfig, "lr", -1.0, "> 0"), (DTConfig, "dropout", 2.0, "[0, 1)"),
    (DTConfig, "dropout", -0.5, "[0, 1)"), (DTConfig, "dropout", 1.0, "[0, 1)"),
    (DTConfig, "activation", "foo", "one of 'relu', 'gelu'"),
    (DTConfig, "grad_clip", -1.0, ">= 0"), (DTConfig, "warmup_steps", -1, ">= 0"),
    (DTConfig, "weight_decay", -1.0, ">= 0"), (DTConfig, "context", 0, ">= 1"),
    (DTConfig, "n_layer", 0, ">= 1"), (DTConfig, "n_head", 0, ">= 1"),
    (DTConfig, "n_embd", 0, ">= 1"), (DTConfig, "batch_size", 0, ">= 1"),
    (GDTConfig, "lr", -1.0, "> 0"), (GDTConfig, "dropout", 2.0, "[0, 1)"),
    (PLDTConfig, "lr", -1.0, "> 0"), (PLDTConfig, "lstm_layers", 0, ">= 1"),
    (PLDTConfig, "prompt_length", 0, ">= 1"), (PLDTConfig, "prompt_top_k", 0, ">= 1"),
    (PLDTConfig, "patch_size", -1, ">= 0"), (PLDTConfig, "extractor", "foo", "one of"),
    (PLDTConfig, "warmup_steps", -1, ">= 0"),
]  # fmt: skip


@pytest.mark.parametrize(("config_cls", "field", "value", "allowed"), BAD)
def test_out_of_range_fields_are_refused_naming_field_value_range_and_default(
    config_cls: type, field: str, value: Any, allowed: str
) -> None:
    with pytest.raises(BenchError) as info:
        config_cls(**{field: value})
    msg = str(info.value)
    assert isinstance(info.value, ValueError)  # code that builds Configs catches ValueError
    assert "\n" not in msg and msg.startswith(f"{field} = {value!r} is out of range")
    assert allowed in msg
    default = next(f.default for f in dataclasses.fields(config_cls) if f.name == field)
    assert msg.endswith(f", e.g. the default {default!r}")


@pytest.mark.parametrize("config_cls", [DTConfig, GDTConfig, PLDTConfig])
def test_n_embd_must_be_divisible_by_n_head(config_cls: type) -> None:
    with pytest.raises(BenchError, match=r"n_embd = 16 is not divisible by n_head = 3 .*"
                       r"pick n_head from 1, 2, 4, 8, 16"):  # fmt: skip
        config_cls(n_embd=16, n_head=3)
    assert config_cls(n_embd=16, n_head=4).n_head == 4


@pytest.mark.parametrize("config_cls", [BCConfig, CQLConfig, DTConfig, GDTConfig, PLDTConfig])
def test_defaults_and_edges_of_the_ranges_are_accepted(config_cls: type) -> None:
    config_cls()
    if issubclass(config_cls, DTConfig):
        config_cls(dropout=0.0, warmup_steps=0, grad_clip=0.0, weight_decay=0.0)
    if config_cls is CQLConfig:
        config_cls(discount=1.0, tau=1.0, cql_alpha=0.0, n_hidden_layers=0)


def test_every_shipped_card_builds_its_config_on_its_tasks() -> None:
    from pldt_bench.catalog.tasks import load_tasks

    tasks = load_tasks()
    for name in ("bc", "cql", "dt", "gdt", "pldt"):
        card = load_card(name)
        for family in card.families:
            for task in tasks.family(family):
                config_for(card, task)  # raises if a card's own numbers were out of range


@pytest.mark.parametrize(
    ("agent", "setting", "field"),
    [("bc", "lr=-1", "lr"), ("cql", "q_lr=-1", "q_lr"), ("dt", "n_head=3", "n_embd"),
     ("dt", "dropout=2", "dropout"), ("dt", "activation=foo", "activation"),
     ("pldt", "lstm_layers=0", "lstm_layers"), ("gdt", "lr=-1", "lr"),
     ("cql", "discount=2", "discount"), ("dt", "grad_clip=-1", "grad_clip"),
     ("dt", "warmup_steps=-1", "warmup_steps")],
)  # fmt: skip
def test_train_refuses_bad_settings_before_the_dataset(
    agent: str, setting: str, field: str, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    no_dataset(monkeypatch)
    small = [] if agent in ("bc", "cql") else ["--set", "n_embd=16"]
    args = ["train", "--agent", agent, "--task", "hopper-medium", "--steps", "2",
            "--run-dir", str(tmp_path / "run"), *small, "--set", setting]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert one_line(err) and f"{field} = " in err, err
    assert not (tmp_path / "run").exists()


def test_suite_dry_run_refuses_a_negative_learning_rate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    suite = tmp_path / "lrneg.toml"
    suite.write_text('name = "lrneg"\ndescription = "x"\ntasks = ["hopper-medium"]\nseeds = [0]\n'
                     "[budget]\nsteps = 10\neval_episodes = 1\n\n"
                     '[[agent]]\ncard = "bc"\nset = { lr = -1.0 }\n')  # fmt: skip
    args = ["run", str(suite), "--dry-run", "--results", str(tmp_path / "r"),
            "--runs-dir", str(tmp_path / "runs")]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert one_line(err) and "lr = -1.0 is out of range: it must be > 0" in err, err


def test_grad_clip_zero_turns_clipping_off() -> None:
    torch.manual_seed(0)
    net = torch.nn.Linear(4, 2)
    x = torch.randn(8, 4)
    grads = []
    for clip in (0.0, 1e30):
        opt = torch.optim.SGD(net.parameters(), lr=0.0)
        out = gradient_step((net(x) ** 2).sum() * 100, net, opt, clip)
        grads.append([p.grad.clone() for p in net.parameters()])  # type: ignore[union-attr]
        assert out["grad_norm"] > 1  # the norm is still measured
    assert all(torch.equal(a, b) for a, b in zip(*grads, strict=True))


# ---------------------------------------------------------------------------- 2. plug-ins
PLUGIN = """
from my_agent_base import MLPPolicy, MyAgent
import numpy as np


class InitRaises(MyAgent):
    name = "init_raises"
    def __init__(self, *a, **k):
        raise RuntimeError("boom in init")  # LINE:InitRaises


class UpdateRaises(MyAgent):
    name = "update_raises"
    def update(self, batch, step):
        raise KeyError("boom in update")  # LINE:UpdateRaises


class UpdateNone(MyAgent):
    name = "update_none"
    def update(self, batch, step):
        super().update(batch, step)
        return None


class UpdateStr(MyAgent):
    name = "update_str"
    def update(self, batch, step):
        super().update(batch, step)
        return {"loss": "high"}


class _Raise(MLPPolicy):
    def act(self, obs, last_reward):
        raise ZeroDivisionError("boom in act")  # LINE:ActRaises


class ActRaises(MyAgent):
    name = "act_raises"
    def policy(self, **c):
        return _Raise(self.net, self.task, self.device)


class _WrongShape(MLPPolicy):
    def act(self, obs, last_reward):
        return np.zeros((obs.shape[0], 7), np.float32)


class ActWrongShape(MyAgent):
    name = "act_wrong_shape"
    def policy(self, **c):
        return _WrongShape(self.net, self.task, self.device)


class _NaN(MLPPolicy):
    def act(self, obs, last_reward):
        return np.full((obs.shape[0], self.task.action_dim), np.nan, np.float32)


class ActNaN(MyAgent):
    name = "act_nan"
    def policy(self, **c):
        return _NaN(self.net, self.task, self.device)


class SaveRaises(MyAgent):
    name = "save_raises"
    def state_dict(self):
        raise OSError("boom in state_dict")  # LINE:SaveRaises


class BadBatchKind(MyAgent):
    name = "bad_batch_kind"
    batch_kind = "nonsense"
"""


@pytest.fixture(scope="module")
def plugins(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with the example agent (as my_agent_base) and bad subclasses of it, and a
    card per class (module names of their own: the example's may already be imported)."""
    folder = tmp_path_factory.mktemp("plugins")
    (folder / "my_agent_base.py").write_text((EXAMPLE / "my_agent.py").read_text())
    (folder / "bad_plugins.py").write_text(PLUGIN)
    card = (EXAMPLE / "my_agent.toml").read_text().replace("hidden = 64", "hidden = 8")
    card = card.replace("batch_size = 64", "batch_size = 8")
    for cls in ("InitRaises", "UpdateRaises", "UpdateNone", "UpdateStr", "ActRaises",
                "ActWrongShape", "ActNaN", "SaveRaises", "BadBatchKind"):  # fmt: skip
        text = card.replace('name = "my_agent"', f'name = "{cls}"')
        (folder / f"{cls}.toml").write_text(text.replace("my_agent:MyAgent", f"bad_plugins:{cls}"))
    return folder


def line_of(folder: Path, cls: str) -> str:
    lines = (folder / "bad_plugins.py").read_text().splitlines()
    n = next(i for i, text in enumerate(lines, 1) if text.endswith(f"# LINE:{cls}"))
    return f"bad_plugins.py:{n})"


@pytest.mark.parametrize(
    ("cls", "expected"),
    [("InitRaises", "FAIL  construct: InitRaises(task, config, seed=0, device='cpu') raised "
      "RuntimeError: boom in init (at "),
     ("UpdateRaises", "FAIL  update: update(<a TransitionBatch of 8>, 0) raised KeyError: "
      "'boom in update' (at "),
     ("UpdateNone", "FAIL  update: update must return a mapping of metric names to floats"),
     ("UpdateStr", "FAIL  update: update must return finite scalar metrics, got {'loss': 'high'}"),
     ("ActRaises", "raised ZeroDivisionError: boom in act (at "),
     ("ActWrongShape", "must return (3, 3) actions inside the action space; got shape (3, 7)"),
     ("ActNaN", "must return finite (3, 3) actions inside the action space; got 18 NaN of 18"),
     ("SaveRaises", "FAIL  save / load: save() raised OSError: boom in state_dict (at "),
     ("BadBatchKind", "FAIL  batch_kind: bad_plugins:BadBatchKind has batch_kind 'nonsense', "
      "which no sampler makes")],
)  # fmt: skip
def test_agents_check_reports_a_raising_plugin_as_a_failed_check(
    plugins: Path, cls: str, expected: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["agents", "check", str(plugins / f"{cls}.toml"), "--steps", "2"]) == 1
    out = capsys.readouterr().out
    assert expected in out, out
    if "(at " in expected:  # the plug-in's own file and line
        assert line_of(plugins, cls) in out.split(expected, 1)[1].splitlines()[0], out
    assert "Traceback" not in out and out.rstrip().endswith("1 failed")


@pytest.mark.parametrize(
    ("cls", "method", "error", "message"),
    [("InitRaises", "__init__", RuntimeError, "boom in init"),
     ("UpdateRaises", "update at step 1", KeyError, "'boom in update'"),
     ("ActRaises", "policy / act (evaluation) at step 3", ZeroDivisionError, "boom in act"),
     ("ActWrongShape", "policy / act (evaluation) at step 3", ValueError, "Action dimension"),
     ("SaveRaises", "save at step 3", OSError, "boom in state_dict")],
)  # fmt: skip
def test_training_a_raising_plugin_is_one_line_keeping_the_cause(
    plugins: Path, cls: str, method: str, error: type, message: str,
    episodes: EpisodeSet, tmp_path: Path,
) -> None:  # fmt: skip
    card = str(plugins / f"{cls}.toml")
    with pytest.raises(BenchError) as info:
        agent = make_agent(card, TASK, episodes, 0)
        train(agent, episodes, TASK, tiny_cfg(), tmp_path / "run", progress=False,
              run_info={"card": card})  # fmt: skip
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("agent '")
    assert f"(bad_plugins:{cls}) raised {error.__name__} in {method}: {message}" in msg, msg
    assert msg.endswith(f"— run `pldt-bench agents check {card}` to see where")
    assert isinstance(info.value.__cause__, error)


@pytest.mark.parametrize(
    ("cls", "got"), [("UpdateNone", "returned a NoneType"),
                     ("UpdateStr", "returned {'loss': 'high'} (a str)")]
)  # fmt: skip
def test_update_must_return_a_mapping_of_floats(
    plugins: Path, cls: str, got: str, episodes: EpisodeSet, tmp_path: Path
) -> None:
    card = str(plugins / f"{cls}.toml")
    agent = make_agent(card, TASK, episodes, 0)
    with pytest.raises(BenchError, match=f"{cls}\\) {re.escape(got)} from update at step 1, "
                       "not a mapping of metric names to floats"):  # fmt: skip
        train(agent, episodes, TASK, tiny_cfg(), tmp_path / "run", progress=False)


def test_an_unknown_batch_kind_is_refused_before_the_dataset(
    plugins: Path, episodes: EpisodeSet, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    card = str(plugins / "BadBatchKind.toml")
    no_dataset(monkeypatch)
    args = ["train", "--agent", card, "--task", "hopper-medium", "--steps", "2",
            "--run-dir", str(tmp_path / "run")]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert one_line(err) and "batch_kind 'nonsense', which no sampler makes" in err, err
    # Library callers that build the agent themselves: refused before any batch or file.
    cls = agent_class(load_card(card))
    agent = cls(TaskInfo.from_task(TASK, episodes), cls.Config(hidden=8, batch_size=8), 0)
    with pytest.raises(BenchError, match="which no sampler makes"):
        train(agent, episodes, TASK, tiny_cfg(), tmp_path / "lib", progress=False)
    assert not (tmp_path / "lib").exists()


def test_a_shipped_agents_exception_keeps_its_traceback(
    episodes: EpisodeSet, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A bug in our own agents is not dressed up as a user error."""

    def broken(self: DT, batch: object, step: int) -> dict[str, float]:
        raise KeyError("a real bug")

    monkeypatch.setattr(DT, "update", broken)
    agent = make_agent("dt", TASK, episodes, 0, SMALL_SEQ)
    with pytest.raises(KeyError, match="a real bug"):
        train(agent, episodes, TASK, tiny_cfg(), tmp_path, progress=False)


# ---------------------------------------------------------------------------- 3. memory
@pytest.mark.parametrize(
    ("setting", "expected"),
    [("batch_size=1e9", "one batch of batch_size = 1,000,000,000 needs about 105.0 GB"),
     ("hidden_dim=100000", "agent 'bc' (weights, gradients and optimiser state) needs about "
      "160.0 GB")],
)  # fmt: skip
def test_impossible_budgets_are_refused_before_the_dataset(
    setting: str, expected: str, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    monkeypatch.setattr(limits, "device_memory", lambda device: (16 * 10**9, "this machine's"))
    no_dataset(monkeypatch)
    args = ["train", "--agent", "bc", "--task", "hopper-medium", "--steps", "2",
            "--run-dir", str(tmp_path / "run"), "--set", setting]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert one_line(err) and expected in err, err
    assert "more than half of this machine's 16.0 GB of memory; lower " in err
    fix = (
        "lower batch_size (about 76,190,476 rows fit)"
        if "batch" in setting
        else "(hidden_dim = 100000, default 256)"
    )
    assert fix in err, err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("agent", "setting", "expected"),
    [("dt", "context=100000", "context = 100000 is longer than hopper-medium's episodes (at most "
      "1000 steps): the rest of every window would be padding; set context to at most 1000"),
     ("pldt", "prompt_length=5000", "prompt_length = 5000 is longer than hopper-medium's "
      "episodes")],
)  # fmt: skip
def test_a_window_longer_than_the_tasks_episodes_is_refused_before_the_dataset(
    agent: str, setting: str, expected: str, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    """context = 100000 passed every check and ran out of memory in the first update (a
    52-line traceback); a window beyond max_episode_steps is padding only."""
    no_dataset(monkeypatch)
    args = ["train", "--agent", agent, "--task", "hopper-medium", "--steps", "2",
            "--run-dir", str(tmp_path / "runs" / "run"), "--set", setting]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert one_line(err) and expected in err, err
    from pldt_bench.training.trainer import check_windows

    cls, field = agent_class(load_card(agent)), setting.split("=")[0]
    check_windows(cls, TASK, config_for(load_card(agent), TASK, {field: 1000}))  # = an episode
    short = dataclasses.replace(TASK, max_episode_steps=3)  # a user's task of short episodes
    check_windows(cls, short, config_for(load_card(agent), TASK))  # the defaults are never refused
    with pytest.raises(BenchError, match=f"{field} = 1000 is longer than"):
        check_windows(cls, short, config_for(load_card(agent), TASK, {field: 1000}))
    check_windows(agent_class(load_card("bc")), short, config_for(load_card("bc"), TASK))


def test_running_out_of_memory_in_an_update_is_one_line(
    episodes: EpisodeSet, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An allocation that fails mid-training (what the estimates missed) names the settings
    to lower instead of torch's traceback, for a shipped agent too."""

    def oom(self: DT, batch: object, step: int) -> dict[str, float]:
        raise RuntimeError(
            "DefaultCPUAllocator: can't allocate memory: you tried to allocate 3276800000 bytes."
        )

    monkeypatch.setattr(DT, "update", oom)
    agent = make_agent("dt", TASK, episodes, 0, {**SMALL_SEQ, "context": 8})
    with pytest.raises(BenchError) as info:
        train(agent, episodes, TASK, tiny_cfg(), tmp_path / "run", progress=False)
    msg = str(info.value)
    assert (
        "\n" not in msg
        and msg.startswith("agent 'dt': update at step ")
        and "ran out of memory" in msg
    ), msg
    assert "3276800000 bytes" in msg and "lower batch_size or lower the model size" in msg, msg


def test_a_suite_run_with_an_impossible_batch_is_refused_before_any_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`pldt-bench run` checks every run's model and batch in its preflight, before a dataset
    is built or a worker starts (it was a worker's failure, or an OOM kill, mid-queue)."""
    from test_runner import tiny_suite

    monkeypatch.setattr(limits, "device_memory", lambda device: (16 * 10**9, "this machine's"))
    suite = tiny_suite(tmp_path / "s", bc_set="{ hidden_dim = 16, batch_size = 1000000000 }")
    args = ["run", str(suite), "--results", str(tmp_path / "results"), "--runs-dir",
            str(tmp_path / "runs"), "--no-progress"]  # fmt: skip
    assert main(args) == 2
    errors = [x for x in capsys.readouterr().err.splitlines() if "error" in x]
    assert len(errors) == 1 and "run bc/hopper-medium/seed0: one batch of batch_size" in errors[0]
    assert not list((tmp_path / "results").rglob("*.jsonl"))


def never_whole(agent: Any, episodes: EpisodeSet, monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Record the agent's sampler's batch sizes, failing any over 64 rows (the huge batch is
    never allocated, with the fix or without it)."""
    sizes: list[int] = []
    sampler_cls = type(agent.make_sampler(episodes, np.random.default_rng(0)))
    real = sampler_cls.sample

    def recorded(self: Any, n: int) -> Any:
        sizes.append(n)
        assert n <= 64, f"sampled a batch of {n:,} rows"
        return real(self, n)

    monkeypatch.setattr(sampler_cls, "sample", recorded)
    return sizes


def test_a_batch_too_large_is_measured_on_a_few_rows_and_refused_before_writing(
    episodes: EpisodeSet, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The library path (a built agent handed to train): the batch is measured by sampling
    PROBE_ROWS rows, never the whole batch, and nothing is written."""
    monkeypatch.setattr(limits, "device_memory", lambda device: (16 * 10**9, "this machine's"))
    agent = make_agent("bc", TASK, episodes, 0, {"batch_size": 10**9, "hidden_dim": 8})
    sizes = never_whole(agent, episodes, monkeypatch)
    with pytest.raises(
        BenchError, match=r"one batch of batch_size = 1,000,000,000 needs about [\d,.]+ GB"
    ):
        train(agent, episodes, TASK, tiny_cfg(), tmp_path / "run", progress=False)
    assert sizes == [guard.PROBE_ROWS]
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("name", "overrides"),
    [("bc", {"hidden_dim": 8}), ("cql", {"hidden_dim": 8}), ("dt", SMALL_SEQ),
     ("pldt", {**SMALL_SEQ, "prompt_length": 3})],
)  # fmt: skip
def test_measuring_the_batch_leaves_the_runs_numbers_unchanged(
    name: str, overrides: dict[str, Any], episodes: EpisodeSet, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    """The probe draws from the sampler's generator and restores it, and measures an update
    on a copy of the agent: the same weights as a run without it (a batch above PROBE_ROWS,
    so the probe runs)."""
    weights, measured = [], []
    real = guard._saved_for_backward
    monkeypatch.setattr(
        guard, "_saved_for_backward", lambda a, b: measured.append(real(a, b)) or measured[-1]
    )
    for label, probe in (("with", True), ("without", False)):
        if not probe:
            monkeypatch.setattr(guard, "PROBE_ROWS", 10**9)
        agent = make_agent(name, TASK, episodes, 0, {**overrides, "batch_size": 16})
        train(agent, episodes, TASK, tiny_cfg(), tmp_path / label, progress=False)
        weights.append(agent.state_dict())
    assert len(measured) == 1 and measured[0] > 0  # activations were measured, once
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


def test_activations_count_towards_the_batch(
    episodes: EpisodeSet, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A batch of 105-byte transitions whose MLP keeps kilobytes per row for its backward
    pass: refused on the activations (was an OOM kill at batch_size 2e7 on 25 GB)."""
    monkeypatch.setattr(limits, "device_memory", lambda device: (16 * 10**9, "this machine's"))
    agent = make_agent("bc", TASK, episodes, 0, {"batch_size": 10**7, "hidden_dim": 256})
    never_whole(agent, episodes, monkeypatch)
    with pytest.raises(BenchError) as info:  # the batch alone: 1.05 GB, which would fit
        train(agent, episodes, TASK, tiny_cfg(), tmp_path / "run", progress=False)
    need = float(re.search(r"needs about ([\d.]+) GB", str(info.value)).group(1))  # type: ignore[union-attr]
    assert need > 8 and "lower batch_size" in str(info.value)


def test_an_allocation_failure_at_construction_is_one_line(
    episodes: EpisodeSet, monkeypatch: pytest.MonkeyPatch
) -> None:
    """When the meta-device estimate is not available, torch's own allocation error is
    converted (never allocated for real here)."""
    from pldt_bench.algos import bc, registry

    def oom(*a: object, **k: object) -> None:
        raise RuntimeError(
            "[enforce fail at alloc_cpu.cpp:117] data. DefaultCPUAllocator: not enough memory: "
            "you tried to allocate 40000000000 bytes."
        )

    monkeypatch.setattr(registry, "meta_training_bytes", lambda build: None)
    monkeypatch.setattr(bc, "BCNet", oom)
    with pytest.raises(BenchError, match=r"agent 'bc': building its networks ran out of memory "
                       r"\(.*not enough memory.*\); lower the model size \(hidden_dim = 100000"):  # fmt: skip
        make_agent("bc", TASK, episodes, 0, {"hidden_dim": 100000})

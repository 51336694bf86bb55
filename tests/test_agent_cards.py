"""Agent cards: the shipped cards hold the published settings, tables merge in order, reported
scores come from the registry without copies, and every mistake is one line naming the fix."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from pldt_bench.algos.dt import DT, DTConfig
from pldt_bench.algos.registry import agent_class, config_for, make_agent, parse_overrides
from pldt_bench.catalog import FAMILIES, get_task, registry
from pldt_bench.catalog.agents import list_cards, load_card, read_card
from pldt_bench.errors import BenchError

FIRST_TASK = {f: registry().family(f)[0] for f in FAMILIES}


def write_card(tmp_path: Path, text: str, name: str = "card.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


BASE = """
name = "mine"
class = "pldt_bench.algos.dt:DT"
families = ["mujoco", "maze2d"]
"""


def one_line_error(exc: pytest.ExceptionInfo[BaseException]) -> str:
    msg = str(exc.value)
    assert "\n" not in msg, msg
    return msg


# ---------------------------------------------------------------------------- shipped cards
def test_shipped_cards_resolve_for_every_family() -> None:
    assert list_cards() == ["bc", "cql", "dt", "gdt", "pldt"]
    for name in list_cards():
        card = load_card(name)
        cls = agent_class(card)
        assert cls.name == name and card.citation and card.description
        for family in card.families:
            task = FIRST_TASK[family]
            config = config_for(card, task)  # every table's names are the Config's fields
            assert dataclasses.is_dataclass(config)
        if "atari" in card.families:
            assert cls.supports_discrete


def test_dt_card_is_the_dt_code() -> None:
    card = load_card("dt")
    # gym/experiment.py defaults are DTConfig's defaults (themselves cited in dt.py).
    assert config_for(card, get_task("hopper-medium")) == DTConfig()
    breakout = config_for(card, get_task("breakout-mixed"))
    assert (breakout.context, breakout.n_layer, breakout.n_head, breakout.n_embd) == (30, 6, 8, 128)
    assert (breakout.lr, breakout.batch_size, breakout.weight_decay, breakout.grad_clip) == (
        6e-4,
        128,
        0.1,
        1.0,
    )
    pong = config_for(card, get_task("pong-mixed"))  # atari/run.sh: Pong K 50, batch 512
    assert (pong.context, pong.batch_size, pong.n_layer) == (50, 512, 6)
    assert card.training_for(get_task("hopper-medium")) == {
        "steps": 100000,
        "eval_every": 10000,
        "eval_episodes": 100,
    }


def test_pldt_card_is_the_papers_tables_3_and_4() -> None:
    card = load_card("pldt")
    c = config_for(card, get_task("hopper-medium"))
    assert (c.prompt_length, c.context, c.dropout, c.lr, c.weight_decay) == (5, 20, 0.1, 1e-4, 1e-4)
    assert (c.n_embd, c.batch_size, c.n_head, c.lstm_layers) == (128, 64, 1, 1)
    assert c.prompt_selection == "top_return" and c.extractor_scope == "global"
    a = config_for(card, get_task("qbert-mixed"))
    assert (a.prompt_length, a.context, a.lr, a.n_embd, a.batch_size, a.n_head) == (
        5,
        30,
        6e-4,
        64,
        64,
        1,
    )
    assert config_for(card, get_task("pong-mixed")).context == 50
    # A delayed variant takes its parent's settings.
    assert config_for(card, get_task("hopper-medium-delayed")) == c


def test_paper_scores_point_into_the_registry_and_add_other_sources() -> None:
    dt = load_card("dt")
    scores = dt.paper_scores(get_task("hopper-medium"))
    assert scores[0] == (67.6, get_task("hopper-medium").paper_source)  # seed paper Table 2
    assert scores[1][0] == 65.10 and "CORL" in scores[1][1]
    assert dt.paper_scores(get_task("hopper-medium-delayed")) == [
        (60.7, "Chen et al. 2021 (DT), Table 5: delayed (sparse) reward, D4RL Hopper, normalised")
    ]
    assert load_card("pldt").paper_scores(get_task("pong-mixed")) == [
        (117.0, get_task("pong-mixed").paper_source)
    ]
    assert load_card("pldt").paper_scores(get_task("maze2d-umaze")) == []


def test_a_variant_of_an_agent_carries_none_of_its_reported_scores() -> None:
    # The seed paper's PLDT number is PLDT's at any size or budget, not its ablations'.
    pldt, task = load_card("pldt"), get_task("hopper-medium-expert")
    paper = pldt.paper_scores(task)
    assert paper and paper[0][0] == 110.8
    assert pldt.paper_scores(task, {"n_layer": 1, "lr": 6e-4, "warmup_steps": 1000}) == paper
    assert pldt.paper_scores(task, {"prompt_selection": "top_return"}) == paper  # the card's own
    for variant in ({"use_prompt": False}, {"prompt_dataset": "hopper-random-v0"},
                    {"extractor_scope": "local"}, {"prompt_window": "first"}):  # fmt: skip
        assert pldt.variant_settings(task, {"n_layer": 1, **variant}) == list(variant)
        assert pldt.paper_scores(task, {"n_layer": 1, **variant}) == []


# ---------------------------------------------------------------------------- merging
def test_tables_merge_default_family_task(tmp_path: Path) -> None:
    card = read_card(
        write_card(
            tmp_path,
            BASE
            + """
[hyperparameters.default]
lr = 1.0
n_layer = 1
[hyperparameters.mujoco]
lr = 2.0
[hyperparameters.task.hopper-medium]
lr = 3.0
[hyperparameters.task.hopper-medium-delayed]
n_layer = 4
""",
        )
    )
    assert config_for(card, get_task("hopper-medium")).lr == 3.0
    delayed = config_for(card, get_task("hopper-medium-delayed"))
    assert (delayed.lr, delayed.n_layer) == (3.0, 4)  # parent's table, then its own
    assert config_for(card, get_task("walker2d-medium")).lr == 2.0
    assert config_for(card, get_task("maze2d-umaze")).lr == 1.0
    assert config_for(card, get_task("maze2d-umaze"), {"lr": 5.0}).lr == 5.0  # --set last


def test_make_agent_uses_card_and_overrides() -> None:
    agent = make_agent("dt", "hopper-medium", None, seed=3, overrides={"n_layer": 1, "n_embd": 32})
    assert isinstance(agent, DT) and agent.seed == 3
    assert (agent.config.n_layer, agent.config.n_embd, agent.config.context) == (1, 32, 20)
    assert agent.task.obs_shape == (11,) and agent.task.action_dim == 3


def test_user_card_imports_from_its_path(tmp_path: Path) -> None:
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "user_dt_mod.py").write_text(
        "from pldt_bench.algos.dt import DT\nclass UserDT(DT):\n    name = 'user_dt'\n"
    )
    card = read_card(
        write_card(
            tmp_path,
            BASE.replace("pldt_bench.algos.dt:DT", "user_dt_mod:UserDT") + 'path = "pkg"\n',
        )
    )
    assert card.import_dir == (tmp_path / "pkg").resolve()
    assert agent_class(card).name == "user_dt"


# ---------------------------------------------------------------------------- --set
def test_overrides_are_typed_by_the_config() -> None:
    from pldt_bench.algos.pldt import PLDTConfig

    got = parse_overrides(DTConfig, ["lr=3e-4", "n_layer=2", "activation=gelu", "warmup_steps=1e3"])
    assert got == {"lr": 3e-4, "n_layer": 2, "activation": "gelu", "warmup_steps": 1000}
    assert type(got["lr"]) is float and type(got["n_layer"]) is int
    assert parse_overrides(PLDTConfig, ["use_prompt=false"]) == {"use_prompt": False}
    with pytest.raises(BenchError, match="must be an integer") as e:
        parse_overrides(DTConfig, ["n_layer=2.5"])
    one_line_error(e)
    with pytest.raises(BenchError, match="did you mean 'n_layer'") as e:
        parse_overrides(DTConfig, ["n_layers=2"])
    one_line_error(e)
    with pytest.raises(BenchError, match="key=value"):
        parse_overrides(DTConfig, ["lr"])
    with pytest.raises(BenchError, match="true or false"):
        parse_overrides(PLDTConfig, ["use_prompt=maybe"])


# ---------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('name = "x"\nclass = ', "malformed TOML .*fix the syntax"),
        (BASE + "colour = 1\n", "unknown field 'colour'; allowed fields are"),
        (
            BASE.replace("pldt_bench.algos.dt:DT", "pldt_bench.algos.dt.DT"),
            "must be 'module:Class'",
        ),
        (
            BASE.replace("pldt_bench.algos.dt:DT", "no_such_module_xyz:A"),
            "cannot import module 'no_such_module_xyz'.*path",
        ),
        (
            BASE.replace("pldt_bench.algos.dt:DT", "pldt_bench.algos.dt:DTConfig"),
            "not a subclass of pldt_bench.algos.base.Agent; subclass Agent",
        ),
        (
            BASE.replace("pldt_bench.algos.dt:DT", "pldt_bench.algos.dt:Nope"),
            "has no 'Nope'; check `class`",
        ),
        (
            BASE + "[hyperparameters.mujoco]\nn_layers = 2\n",
            r"\[hyperparameters.mujoco\]: unknown hyperparameter\(s\) 'n_layers' for DT; known: ",
        ),
        (BASE + "[hyperparameters.mujoco]\nlr = 'fast'\n", "hyperparameter 'lr' must be a number"),
        (BASE.replace('"maze2d"', '"mujocoo"'), "unknown family 'mujocoo'; did you mean 'mujoco'"),
        (
            BASE + "[hyperparameters.task.hoper-medium]\nlr = 1.0\n",
            "unknown task 'hoper-medium'; did you mean 'hopper-medium'",
        ),
        (
            BASE + "[hyperparameters.robots]\nlr = 1.0\n",
            r"unknown table \[hyperparameters.robots\]",
        ),
        (BASE + "[training.default]\nepochs = 3\n", "field 'epochs' unknown; allowed: steps"),
        # `agents show` took steps = 0; `train` then blamed --steps, which was not given.
        (BASE + "[training.default]\nsteps = 0\n", "'training.default.steps' must be a positive"),
        (BASE + "[training.mujoco]\neval_episodes = 0\n", "eval_episodes' must be a positive"),
        (
            BASE.replace("families", 'variant_fields = ["contxt"]\nfamilies'),
            "variant_fields names 'contxt', not a hyperparameter of DT; known: ",
        ),
        (BASE.replace("families", 'variant_fields = "context"\nfamilies'), "a list of strings"),
        # The name names the run's folders (runs/<name>/...): it must not leave them.
        (BASE.replace('"mine"', '"../evil"'), "name '../evil' cannot name a run folder"),
        (BASE.replace('"mine"', '"a/b"'), "name 'a/b' cannot name a run folder"),
        (BASE.replace('"mine"', '""'), "name '' cannot name a run folder"),
    ],
)
def test_card_mistakes_are_one_line(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(BenchError, match=match) as e:
        card = read_card(write_card(tmp_path, text))
        config_for(card, get_task("hopper-medium"))
    one_line_error(e)


def test_family_not_listed_and_unknown_agent(tmp_path: Path) -> None:
    card = read_card(write_card(tmp_path, BASE))
    with pytest.raises(
        BenchError, match=r"does not support the atari family .*add 'atari' to `families`"
    ) as e:
        config_for(card, get_task("pong-mixed"))
    one_line_error(e)
    with pytest.raises(
        BenchError, match=r"unknown agent 'dtt'; did you mean 'dt'.*`pldt-bench agents`"
    ) as e:
        load_card("dtt")
    one_line_error(e)
    with pytest.raises(BenchError, match="no agent card at"):
        load_card(tmp_path / "missing.toml")

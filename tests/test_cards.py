"""Dataset cards: the shipped catalogue, and every malformed card the loader must refuse."""

from __future__ import annotations

from pathlib import Path

import pytest

from pldt_bench.catalog import registry
from pldt_bench.catalog.datasets import DatasetSpec, dataset_registry, get_dataset, load_cards
from pldt_bench.errors import CatalogError, UnknownIdError


# ---------------------------------------------------------------------------- shipped cards
def test_every_task_dataset_resolves_to_a_card() -> None:
    cards = dataset_registry()
    missing = [t.id for t in registry() if t.dataset_id not in cards]
    assert missing == []
    # One card per dataset id that envs/*.toml uses (delayed variants share their parent's).
    assert set(cards.cards) == {t.dataset_id for t in registry()}
    assert len(cards) == 42


def test_known_cards_hold_their_recipes() -> None:
    medium = get_dataset("hopper-medium-v0")
    assert isinstance(medium, DatasetSpec)
    assert (medium.task, medium.source, medium.recipe) == ("hopper-medium", "generated", "policy")
    assert medium.policies == ("hopper-medium",)
    assert medium.n_steps == 200_000
    assert medium.minari_id == "mujoco/hopper/medium-v0"
    assert medium.d4rl_file == "hopper_medium-v2.hdf5"
    # [defaults] params merge key by key with the card's own.
    assert dict(medium.params) == {"n_envs": 8, "noise_std": 0.1}
    assert medium.card_file == "datasets/mujoco.toml"
    # Pinned by `pldt-bench datasets record --pin` (tests/test_regenerate.py regenerates it).
    assert str(medium.checksum).startswith("sha256:") and medium.slice_steps == 2000
    assert str(medium.slice_checksum).startswith("sha256:")

    me = get_dataset("walker2d-medium-expert-v0")
    assert me.recipe == "mixture"
    assert me.components == ("walker2d-medium-v0", "walker2d-expert-v0")
    assert me.n_steps == sum(get_dataset(c).n_steps for c in me.components) == 400_000

    human = get_dataset("pen-human-v0")
    assert (human.source, human.recipe, human.minari_id, human.d4rl_file) == (
        "minari",
        None,
        "D4RL/pen/human-v2",
        "pen-human-v1.hdf5",
    )
    assert human.n_steps == 0  # all the source holds

    atari = get_dataset("pong-mixed-v0")
    assert atari.recipe == "dqn_mixture" and len(atari.policies) == 5
    assert atari.n_steps == 200_000  # DT: 500k, 1% of DQN-replay (the card says why less)
    assert atari.params["dqn_replay_game"] == "Pong" and atari.params["epsilon"] == 0.01

    assert get_dataset("cheetah-dir-expert-v0").components == (
        "cheetah-dir-forward-expert-v0", "cheetah-dir-backward-expert-v0"
    )  # fmt: skip
    assert get_dataset("maze2d-large-v0").n_steps == 4_000_000


def test_every_shipped_card_is_documented() -> None:
    for card in dataset_registry():
        assert card.description.strip() and card.differences.strip(), card.id
    seeds = [c.seed for c in dataset_registry() if c.generated]
    assert len(seeds) == len(set(seeds)), "two generated cards share a collection seed"


def test_unknown_dataset_id_suggests_close_ones() -> None:
    with pytest.raises(UnknownIdError, match="did you mean 'hopper-medium-v0'"):
        get_dataset("hoper-medium-v0")


# ---------------------------------------------------------------------------- bad cards
GOOD = """
[[dataset]]
id = "hopper-medium-v0"
task = "hopper-medium"
source = "generated"
recipe = "policy"
policies = ["hopper-medium"]
n_steps = 1000
seed = 1
description = "d"
differences = "x"
"""


def _load(tmp_path: Path, *texts: str):
    for i, text in enumerate(texts):
        (tmp_path / f"f{i}.toml").write_text(text)
    return load_cards(tmp_path, tasks=registry())


def test_a_minimal_card_loads(tmp_path: Path) -> None:
    cards = _load(tmp_path, GOOD)
    assert cards["hopper-medium-v0"].n_steps == 1000


@pytest.mark.parametrize(
    ("change", "error", "message"),
    [
        (("n_steps = 1000", "n_steps = -5"), CatalogError,
         "f0.toml: dataset 'hopper-medium-v0': field 'n_steps' must be a positive integer, got -5"),
        (("seed = 1", "seed = 1\ncolour = 'red'"), CatalogError, "unknown field 'colour'"),
        (('source = "generated"', 'source = "genrated"'), UnknownIdError,
         "unknown dataset source 'genrated'; did you mean 'generated'?"),
        (('recipe = "policy"', 'recipe = "polcy"'), UnknownIdError,
         "unknown recipe 'polcy'; did you mean 'policy'?"),
        (('recipe = "policy"', ""), CatalogError, "a generated dataset needs field 'recipe'"),
        (('task = "hopper-medium"', 'task = "hopper-mediun"'), UnknownIdError,
         "unknown task 'hopper-mediun'; did you mean 'hopper-medium'"),
        (('task = "hopper-medium"', 'task = "hopper-medium-delayed"'), CatalogError,
         "must be a dense task, not the variant 'hopper-medium-delayed'"),
        (('policies = ["hopper-medium"]', "policies = []"), CatalogError,
         "recipe 'policy' takes exactly 1 behaviour policies"),
        (('id = "hopper-medium-v0"', 'id = "hopper-medium"'), CatalogError,
         "must be lower-case and versioned"),
        (("seed = 1", 'seed = 1\nchecksum = "md5:abc"'), CatalogError,
         "field 'checksum' must be 'sha256:'"),
        (("seed = 1\n", ""), CatalogError, "missing required field 'seed'"),
        (('description = "d"', 'description = " "'), CatalogError, "must not be empty"),
        (('n_steps = 1000', 'n_steps = "many"'), CatalogError, "got 'many'"),
        (('recipe = "policy"', 'recipe = "policy"\ncomponents = ["hopper-expert-v0"]'),
         CatalogError, "field 'components' is required for recipe 'mixture'"),
        (("seed = 1", "seed = 1\nslice_steps = 100"), CatalogError,
         "fields 'slice_steps' and 'slice_checksum' go together"),
        (("seed = 1", 'seed = 1\nslice_checksum = "sha256:x"'), CatalogError,
         "field 'slice_checksum' must be 'sha256:' and 64 hex digits"),
        (("seed = 1", f'seed = 1\nslice_steps = 2000\nslice_checksum = "sha256:{"0" * 64}"'),
         CatalogError, "field 'slice_steps' must not exceed n_steps (1000)"),
        (('recipe = "policy"', f'recipe = "replay"\nslice_steps = 10\nslice_checksum = "sha256:{"0" * 64}"'),
         CatalogError, "recipe 'replay' has no slice check"),
    ],
)  # fmt: skip
def test_bad_card_fields_are_named(
    tmp_path: Path, change: tuple[str, str], error: type, message: str
) -> None:
    text = GOOD.replace(*change)
    assert text != GOOD
    with pytest.raises(error) as exc:
        _load(tmp_path, text)
    assert message in str(exc.value)
    assert "\n" not in str(exc.value)


def test_minari_and_d4rl_sources_need_their_ids(tmp_path: Path) -> None:
    minari = GOOD.replace('source = "generated"\nrecipe = "policy"\npolicies = ["hopper-medium"]',
                          'source = "minari"')  # fmt: skip
    with pytest.raises(CatalogError, match="source 'minari' needs field 'minari_id'"):
        _load(tmp_path, minari)
    bad_id = minari.replace("seed = 1", 'seed = 1\nminari_id = "no version"')
    with pytest.raises(CatalogError, match="must look like 'namespace/name-v0'"):
        _load(tmp_path, bad_id)
    ok = minari.replace("seed = 1", 'seed = 1\nminari_id = "mujoco/hopper/medium-v0"')
    assert _load(tmp_path, ok)["hopper-medium-v0"].source == "minari"
    d4rl = GOOD.replace('source = "generated"\nrecipe = "policy"\npolicies = ["hopper-medium"]',
                        'source = "d4rl_hdf5"')  # fmt: skip
    with pytest.raises(CatalogError, match="source 'd4rl_hdf5' needs field 'd4rl_file'"):
        _load(tmp_path, d4rl)
    with pytest.raises(CatalogError, match="only for source = 'generated'"):
        _load(
            tmp_path,
            minari.replace("seed = 1", 'seed = 1\nminari_id = "a/b-v0"\nrecipe = "random"'),
        )


def test_duplicate_ids_across_files(tmp_path: Path) -> None:
    with pytest.raises(
        CatalogError,
        match=r"f1.toml: duplicate dataset id 'hopper-medium-v0' \(first defined in .*f0.toml\)",
    ):
        _load(tmp_path, GOOD, GOOD)


def test_mixture_checks(tmp_path: Path) -> None:
    expert = GOOD.replace("medium", "expert").replace("seed = 1", "seed = 2")
    mix = """
[[dataset]]
id = "hopper-medium-expert-v0"
task = "hopper-medium-expert"
source = "generated"
recipe = "mixture"
components = ["hopper-medium-v0", "hopper-expert-v0"]
n_steps = 2000
seed = 3
description = "d"
differences = "x"
"""
    cards = _load(tmp_path, GOOD + expert + mix)
    assert cards["hopper-medium-expert-v0"].components == ("hopper-medium-v0", "hopper-expert-v0")
    with pytest.raises(CatalogError, match="'n_steps' is 1999 but its components hold 2000"):
        _load(tmp_path, GOOD + expert + mix.replace("n_steps = 2000", "n_steps = 1999"))
    with pytest.raises(UnknownIdError, match="unknown dataset 'hopper-expert-v9'"):
        _load(tmp_path, GOOD + expert + mix.replace('"hopper-expert-v0"]', '"hopper-expert-v9"]'))
    other = GOOD.replace("hopper-medium", "walker2d-medium").replace("seed = 1", "seed = 4")
    with pytest.raises(CatalogError, match="comes from Walker2d-v5, not Hopper-v5"):
        _load(tmp_path, GOOD + other + mix.replace('"hopper-expert-v0"]', '"walker2d-medium-v0"]'))
    with pytest.raises(CatalogError, match="cannot contain itself"):
        _load(tmp_path, mix.replace('"hopper-expert-v0"]', '"hopper-medium-expert-v0"]'))


def test_defaults_and_malformed_files(tmp_path: Path) -> None:
    text = (
        '[defaults]\nsource = "generated"\nparams = { n_envs = 4, epsilon = 0.1 }\n'
        + GOOD.replace('source = "generated"\n', "").replace(
            "seed = 1", "seed = 1\nparams = { n_envs = 2 }"
        )
    )
    card = _load(tmp_path, text)["hopper-medium-v0"]
    assert dict(card.params) == {"n_envs": 2, "epsilon": 0.1}
    with pytest.raises(CatalogError, match=r"f0.toml: malformed TOML"):
        _load(tmp_path, "[[dataset]\nid = 1")
    with pytest.raises(CatalogError, match=r"\[defaults\]: unknown field 'sourse'"):
        _load(tmp_path, '[defaults]\nsourse = "x"\n' + GOOD)
    with pytest.raises(CatalogError, match="needs at least one"):
        _load(tmp_path, 'family = "mujoco"\n')
    with pytest.raises(CatalogError, match="no dataset cards"):
        load_cards(tmp_path / "empty", tasks=registry())

"""Every buildable dataset is pinned, regenerates identically, and datasets/README.md says what
the committed files say.

The full datasets take minutes each (datasets/builds.json); here each card's recipe runs for its
``slice_steps`` (2000 transitions, a few seconds) with the card's seed and params, and must give
the checksum the card pins: a change to the collection loop, the policy, the environment or a
package that changes the data fails here before anyone rebuilds 200k steps."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import pytest

from pldt_bench.catalog.datasets import (
    SLICE_RECIPES,
    dataset_registry,
    get_dataset,
    load_card_file,
)
from pldt_bench.data import cache, measured
from pldt_bench.data.policy import read_metadata
from pldt_bench.errors import DataError
from pldt_bench.paths import catalog_dir


def test_hopper_medium_slice_regenerates_the_cards_checksum() -> None:
    spec = get_dataset("hopper-medium-v0")
    assert spec.recipe == "policy" and spec.slice_steps == 2000 and spec.slice_checksum
    report = cache.check_slice("hopper-medium-v0")
    assert (report.checksum, report.n_steps) == (spec.slice_checksum, 2000)
    # The checksum sees what generation depends on: another seed, or other noise, is other data.
    other_seed = cache.regenerate_slice("hopper-medium-v0", seed=spec.seed + 1)
    other_noise = cache.regenerate_slice(
        "hopper-medium-v0", params={**spec.params, "noise_std": 0.2}
    )
    assert other_seed.n_steps == other_noise.n_steps == 2000
    checksums = {spec.slice_checksum, other_seed.checksum(), other_noise.checksum()}
    assert len(checksums) == 3


@pytest.mark.parametrize("dataset_id", ["hopper-random-v0", "maze2d-umaze-v0", "pong-mixed-v0"])
def test_other_recipes_regenerate_their_slices(dataset_id: str) -> None:
    assert cache.check_slice(dataset_id).checksum == get_dataset(dataset_id).slice_checksum


def test_a_changed_slice_is_refused_with_the_likely_cause(monkeypatch: pytest.MonkeyPatch) -> None:
    real = cache.resolve

    def shifted(did: str):
        spec, task = real(did)
        return dataclasses.replace(spec, seed=spec.seed + 1), task

    monkeypatch.setattr(cache, "resolve", shifted)
    with pytest.raises(DataError) as exc:
        cache.check_slice("hopper-random-v0")
    msg = str(exc.value)
    assert "regenerated (2000 steps) has checksum" in msg and "\n" not in msg
    assert "MuJoCo/numpy/torch versions" in msg and "--accept-checksum" in msg


def test_every_buildable_card_is_pinned_and_recorded() -> None:
    builds = measured.read_builds()
    for spec in dataset_registry():
        if measured.missing_inputs(spec) is not None:
            continue
        fix = f"build it, then `pldt-bench datasets record {spec.id} --pin`"
        assert spec.checksum, f"{spec.id} can be built here but its card pins no checksum; {fix}"
        if spec.recipe in SLICE_RECIPES:
            assert spec.slice_checksum, f"{spec.id} pins no slice checksum; {fix}"
        assert builds.get(spec.id, {}).get("checksum") == spec.checksum, (
            f"datasets/builds.json does not record {spec.id}'s pinned checksum; {fix}"
        )


def test_missing_policies_are_named() -> None:
    why = measured.missing_inputs(get_dataset("walker2d-expert-v0"))
    if why is not None:  # until the zoo ships it
        assert why == "behaviour policy not shipped yet: walker2d-expert"
    assert "human demonstrations" in str(measured.missing_inputs(get_dataset("pen-human-v0")))
    assert measured.missing_inputs(get_dataset("hopper-medium-v0")) is None
    assert measured.missing_inputs(get_dataset("maze2d-large-v0")) is None


def test_readme_table_is_up_to_date() -> None:
    readme = measured.readme_path().read_text()
    assert measured.BEGIN in readme and measured.END in readme
    assert measured.updated_readme(readme, measured.render()) == readme, (
        "datasets/README.md's table is stale: run `pldt-bench datasets table --write`"
    )


def test_readme_says_when_a_level_is_not_reached() -> None:
    def row(dataset_id: str, data_score: float) -> str:
        builds = {dataset_id: {**measured.read_builds()[dataset_id], "normalised_mean": data_score}}
        table = measured.render(builds)
        return next(ln for ln in table.splitlines() if ln.startswith(f"| {dataset_id} |"))

    # walker2d-expert's policy is below 90: named "not expert" whatever its data scores;
    # hopper-expert's and hopper-medium's policies reach their levels, so low data is called
    # out on its own.
    walker_policy = get_dataset("walker2d-expert-v0").policies[0]
    walker = read_metadata(walker_policy)["evaluation"]["normalised_score"]
    assert f"**not expert**: policy {walker:.1f}, data 95.0, not >= 90" in row(
        "walker2d-expert-v0", 95.0
    )
    hopper = read_metadata("hopper-expert")["evaluation"]["normalised_score"]
    assert hopper >= 90
    assert "expert (>= 90): policy and data both are" in row("hopper-expert-v0", 95.0)
    assert f"**data below expert**: its episodes score 80.0, not >= 90 (the policy alone: " \
        f"{hopper:.1f})" in row("hopper-expert-v0", 80.0)  # fmt: skip
    assert "**data below medium**: its episodes score 20.0, not in [25, 65]" in row(
        "hopper-medium-v0", 20.0
    )
    assert "medium (in [25, 65]): policy and data both are" in row("hopper-medium-v0", 35.0)


def test_pin_card_rewrites_only_its_entry(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    shutil.copytree(catalog_dir("datasets"), tmp_path / "datasets")
    monkeypatch.setenv("PLDT_BENCH_CATALOG", str(tmp_path))
    spec = get_dataset("pen-expert-v0")
    path = tmp_path / "datasets" / "adroit.toml"
    before = path.read_text()
    measured.pin_card(spec, "sha256:" + "a" * 64, 2000, "sha256:" + "b" * 64)
    measured.pin_card(spec, "sha256:" + "c" * 64, 2000, "sha256:" + "d" * 64)  # replaces
    after = {c.id: c for c in load_card_file(path)}
    assert after[spec.id].checksum == "sha256:" + "c" * 64
    assert (after[spec.id].slice_steps, after[spec.id].slice_checksum) == (
        2000,
        "sha256:" + "d" * 64,
    )
    text = path.read_text()
    changed = set(text.splitlines()) ^ set(before.splitlines())
    assert changed and {ln.split(" = ")[0] for ln in changed} <= {
        "checksum", "slice_steps", "slice_checksum"
    }  # fmt: skip
    pins = text.count("\nchecksum = ") - before.count("\nchecksum = ")
    assert pins == (0 if spec.checksum else 1)  # one pin per card, replaced in place
    for cid, card in after.items():
        if cid != spec.id:
            assert dataclasses.replace(card, card_file="") == dataclasses.replace(
                get_dataset(cid), card_file=""
            ), cid

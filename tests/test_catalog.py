"""The task registry: every family present, fields typed, bad catalogues rejected with one line."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from pldt_bench.catalog import FAMILIES, get_task, load_tasks, registry
from pldt_bench.errors import BenchError, CatalogError, UnknownIdError

MUJOCO = [f"{e}-{q}" for e in ("halfcheetah", "hopper", "walker2d")
          for q in ("random", "medium", "medium-replay", "medium-expert", "expert")]  # fmt: skip


def test_every_family_and_expected_ids_present() -> None:
    reg = registry()
    assert {t.family for t in reg} == set(FAMILIES)
    for task_id in MUJOCO:
        assert task_id in reg and f"{task_id}-delayed" in reg
    for maze in ("open", "umaze", "medium", "large"):
        assert f"maze2d-{maze}" in reg and f"maze2d-{maze}-dense" in reg
    for hand in ("pen", "hammer", "door", "relocate"):
        for q in ("human", "cloned", "expert"):
            assert f"{hand}-{q}" in reg and f"{hand}-{q}-delayed" in reg
    for game in ("breakout", "qbert", "pong", "seaquest"):
        assert f"{game}-mixed" in reg
    for t in ("cheetah-dir-forward-expert", "cheetah-dir-backward-expert", "cheetah-dir-expert"):
        assert t in reg and f"{t}-delayed" in reg
    assert len(reg) == 72


def test_d4rl_references_match_scores_md() -> None:
    # shared/reference/scores.md, from d4rl/infos.py
    expected = {
        "hopper": (-20.272305, 3234.3), "halfcheetah": (-280.178953, 12135.0),
        "walker2d": (1.629008, 4592.3), "pen": (96.262799, 3076.8331017826877),
        "hammer": (-274.856578, 12794.134825156867), "door": (-56.512833, 2880.5693087298737),
        "relocate": (-6.425911, 4233.877797728884),
    }  # fmt: skip
    for t in registry():
        if t.family in ("mujoco", "adroit"):
            assert (t.reference.min, t.reference.max) == expected[t.env_name], t.id
            assert "D4RL" in t.reference.source
    assert (get_task("maze2d-large").reference.min, get_task("maze2d-large").reference.max) == (
        6.7,
        273.99,
    )
    assert get_task("maze2d-umaze-dense").reference.max == 193.66285642381482
    assert (
        get_task("pong-mixed").reference.min == -20.7
        and get_task("pong-mixed").reference.max == 14.6
    )


def test_conventions_from_the_papers() -> None:
    hopper = get_task("hopper-medium")
    assert hopper.rtg_targets == (3600.0, 1800.0) and hopper.rtg_scale == 1000.0
    assert hopper.max_episode_steps == 1000 and hopper.env_id == "Hopper-v5"
    assert hopper.paper_scores["PLDT"] == 69.4 and hopper.paper_scores["DT"] == 67.6
    assert get_task("halfcheetah-medium-expert").paper_scores["PLDT"] == 94.1
    assert get_task("breakout-mixed").rtg_targets[0] == 120.0  # seed paper Table 4
    assert get_task("pen-human").max_episode_steps == 100  # D4RL's pen horizon
    cheetah = get_task("cheetah-dir-forward-expert")
    assert cheetah.max_episode_steps == 200
    assert "uniform-random" in cheetah.reference.source  # our procedure: no published reference
    assert cheetah.reference.status in ("placeholder", "measured")
    assert get_task("cheetah-dir-expert").directions == (1.0, -1.0)


def test_delayed_variant_derives_from_its_parent() -> None:
    dense, delayed = get_task("hopper-medium"), get_task("hopper-medium-delayed")
    assert delayed.parent == "hopper-medium" and delayed.delayed and not dense.delayed
    assert delayed.reference == dense.reference and delayed.dataset_id == dense.dataset_id
    assert delayed.reward_transform == "delayed"
    assert [w.name for w in delayed.wrappers] == ["delayed_reward"]
    assert not delayed.paper_scores  # the paper has no delayed numbers: never carried over


def test_unknown_task_suggests_close_match() -> None:
    with pytest.raises(UnknownIdError) as info:
        get_task("hoper-medium")
    assert str(info.value).startswith("unknown task 'hoper-medium'; did you mean 'hopper-medium'")


GOOD = """
family = "mujoco"
[env.hopper]
env_id = "Hopper-v5"
max_episode_steps = 1000
rtg_targets = [3600.0]
rtg_scale = 1000.0
ref_min = 0.0
ref_max = 1.0
ref_source = "test"
[[task]]
id = "hopper-medium"
env = "hopper"
dataset = "hopper-medium-v0"
quality = "medium"
"""

BAD_CASES = {
    "malformed TOML": (GOOD.replace("rtg_scale = 1000.0", "rtg_scale = = 1"), "malformed TOML"),
    "missing field": (GOOD.replace('quality = "medium"\n', ""), "missing required field 'quality'"),
    "wrong type": (GOOD.replace("max_episode_steps = 1000", 'max_episode_steps = "1000"'),
                   "field 'max_episode_steps' must be a positive integer"),
    "negative max steps": (GOOD.replace("max_episode_steps = 1000", "max_episode_steps = -5"),
                           "field 'max_episode_steps' must be a positive integer, got -5"),
    "bad wrapper name": (GOOD.replace('env_id = "Hopper-v5"', 'env_id = "Hopper-v5"\nwrappers = [{name = "delayed_rewards"}]'),
                         "unknown wrapper 'delayed_rewards'; did you mean 'delayed_reward'"),
    "unknown family": (GOOD.replace('family = "mujoco"', 'family = "mujocoo"'),
                       "unknown family 'mujocoo'; did you mean 'mujoco'"),
    "unknown field": (GOOD.replace("rtg_scale = 1000.0", "rtg_scale = 1000.0\nrtg_sacle = 1.0"),
                      "unknown field 'rtg_sacle'"),
    "ref max below min": (GOOD.replace("ref_max = 1.0", "ref_max = -1.0"), "ref_max must be greater than ref_min"),
    "unknown env table": (GOOD.replace('env = "hopper"', 'env = "hoper"'), "unknown env table 'hoper'"),
    "no reference, no placeholder": (GOOD.replace("ref_min = 0.0\n", ""), "ref_min and ref_max are required"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_catalogue_is_one_line_naming_file_task_and_field(tmp_path: Path, case: str) -> None:
    text, expected = BAD_CASES[case]
    (tmp_path / "mujoco.toml").write_text(text)
    with pytest.raises(BenchError) as info:
        load_tasks(tmp_path)
    message = str(info.value)
    assert expected in message and "\n" not in message
    assert "mujoco.toml" in message


def test_duplicate_id_across_files(tmp_path: Path) -> None:
    (tmp_path / "mujoco.toml").write_text(GOOD)
    (tmp_path / "extra.toml").write_text(GOOD)
    with pytest.raises(CatalogError, match="duplicate task id 'hopper-medium'"):
        load_tasks(tmp_path)


def test_good_minimal_catalogue_loads(tmp_path: Path) -> None:
    (tmp_path / "mujoco.toml").write_text(GOOD)
    reg = load_tasks(tmp_path)
    assert list(reg.tasks) == ["hopper-medium"]


@pytest.mark.parametrize("case", ["malformed TOML", "negative max steps", "bad wrapper name"])
def test_cli_reports_bad_catalogue_in_one_line(tmp_path: Path, case: str) -> None:
    (tmp_path / "envs").mkdir()
    (tmp_path / "envs" / "mujoco.toml").write_text(textwrap.dedent(BAD_CASES[case][0]))
    proc = subprocess.run(
        [sys.executable, "-m", "pldt_bench.cli", "tasks"],
        capture_output=True, text=True, env={**os.environ, "PLDT_BENCH_CATALOG": str(tmp_path)},
    )  # fmt: skip
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pldt-bench: error: "), proc.stderr
    assert BAD_CASES[case][1] in lines[0]

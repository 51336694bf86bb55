"""The dataset cache: build on first use, never rebuild, atomic builds, imports, verification,
the reward transform of delayed tasks, every bad input, and the `datasets` CLI."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shutil
import zipfile
from pathlib import Path
from types import MappingProxyType

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest

from pldt_bench.catalog.datasets import DatasetRegistry, dataset_registry, get_dataset
from pldt_bench.data import cache, minari_io, sources
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import DataError, UnknownIdError

SPACES = {  # (obs shape, act) per family, as the task envs give them
    "mujoco": (gym.spaces.Box(-np.inf, np.inf, (11,), np.float64), gym.spaces.Box(-1, 1, (3,))),
    "walker2d": (gym.spaces.Box(-np.inf, np.inf, (17,), np.float64), gym.spaces.Box(-1, 1, (6,))),
    "adroit": (gym.spaces.Box(-np.inf, np.inf, (45,), np.float64), gym.spaces.Box(-1, 1, (24,))),
    "maze2d": (gym.spaces.Box(-np.inf, np.inf, (6,), np.float64), gym.spaces.Box(-1, 1, (2,))),
    "atari": (gym.spaces.Box(0, 255, (4, 84, 84), np.uint8), gym.spaces.Discrete(4)),
}


def fake_set(n_steps: int, seed: int, obs_dim: int = 11, act_dim: int = 3, length: int = 50):
    """Episodes of `length` steps, alternately terminated and truncated, rewards in [0, 1)."""
    rng = np.random.default_rng(seed)
    eps = []
    for i, start in enumerate(range(0, n_steps, length)):
        n = min(length, n_steps - start)
        eps.append(dict(
            observations=rng.standard_normal((n + 1, obs_dim)).astype(np.float32),
            actions=rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
            rewards=rng.uniform(0, 1, n), terminated=i % 2 == 0, truncated=i % 2 == 1,
        ))  # fmt: skip
    return EpisodeSet.from_episodes(eps, metadata={"generator": "fake", "seed": seed})


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Fake generation (600 hopper-sized steps per card) and the tasks' spaces; records calls."""
    made: list[str] = []

    def generate(spec, task, progress):
        made.append(spec.id)
        if spec.recipe == "mixture":  # the real recipe, which loads its parts through the cache
            from pldt_bench.data.generate import generate as real

            return real(spec, task, progress=False, load=cache.load_dataset)
        return fake_set(spec.n_steps, spec.seed)

    monkeypatch.setattr(cache, "_generate", generate)
    monkeypatch.setattr(
        cache, "task_spaces", lambda task: SPACES.get(task.env_name) or SPACES[task.family]
    )
    small = {
        # Fake data cannot have the real data's checksum: unpin (tests pin their own).
        cid: dataclasses.replace(c, n_steps=1200 if c.recipe == "mixture" else 600, checksum=None)
        for cid, c in dataset_registry().cards.items()
    }
    monkeypatch.setattr(cache, "dataset_registry", lambda: DatasetRegistry(MappingProxyType(small)))
    return made


def _pin(monkeypatch: pytest.MonkeyPatch, dataset_id: str, checksum: str) -> None:
    cards = dict(cache.dataset_registry().cards)
    cards[dataset_id] = dataclasses.replace(cards[dataset_id], checksum=checksum)
    monkeypatch.setattr(cache, "dataset_registry", lambda: DatasetRegistry(MappingProxyType(cards)))


def _leftovers() -> list[str]:
    return (
        sorted(p.name for p in cache.cache_root().iterdir()) if cache.cache_root().exists() else []
    )


# ---------------------------------------------------------------------------- build and load
def test_built_on_first_use_and_never_rebuilt(calls: list[str]) -> None:
    ep = cache.load_dataset("hopper-medium", progress=False)
    assert calls == ["hopper-medium-v0"]
    assert ep.checksum() == fake_set(600, 2001).checksum()
    d = cache.dataset_dir("hopper-medium-v0")
    assert (d / "episodes.npz").is_file() and (d / "data" / "main_data.hdf5").is_file()
    stamp = (d / "episodes.npz").stat().st_mtime_ns
    again = cache.load_dataset("hopper-medium-v0", progress=False)
    assert cache.build_dataset("hopper-medium", progress=False).checksum() == ep.checksum()
    assert calls == ["hopper-medium-v0"] and again.checksum() == ep.checksum()
    assert (d / "episodes.npz").stat().st_mtime_ns == stamp
    cache.build_dataset("hopper-medium-v0", force=True, progress=False)
    assert calls == ["hopper-medium-v0"] * 2
    assert _leftovers() == ["hopper-medium-v0"]  # no temporary folders left behind


def test_cached_copy_is_a_minari_dataset_with_provenance(
    calls: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    ep = cache.build_dataset("hopper-medium-v0", progress=False)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(cache.cache_root()))
    dataset = minari.load_dataset("hopper-medium-v0")
    assert dataset.total_steps == 600 and dataset.total_episodes == 12
    meta = json.loads((cache.dataset_dir("hopper-medium-v0") / "data/metadata.json").read_text())
    assert (meta["ref_min_score"], meta["ref_max_score"]) == (-20.272305, 3234.3)  # D4RL hopper
    ours = meta["pldt_bench"]
    assert ours["checksum"] == ep.checksum()
    prov = ours["metadata"]
    assert prov["origin"] == "card" and prov["dataset_id"] == "hopper-medium-v0"
    assert prov["task"] == "hopper-medium" and prov["generator"] == "fake"
    assert prov["card"]["policies"] == ["hopper-medium"] and prov["card"]["seed"] == 2001
    assert {"numpy", "minari", "gymnasium", "pldt_bench"} <= set(prov["versions"])
    assert "git_revision" in prov and prov["n_episodes"] == 12 and prov["n_steps"] == 600
    info = cache.entry_info("hopper-medium-v0")
    assert info is not None and info["checksum"] == ep.checksum() and info["has_minari"]


def test_not_built_and_unknown_ids(calls: list[str]) -> None:
    with pytest.raises(DataError) as exc:
        cache.load_dataset("hopper-medium", build=False)
    assert "run `pldt-bench datasets build hopper-medium-v0`" in str(exc.value)
    with pytest.raises(UnknownIdError) as unknown:
        cache.load_dataset("hopper-superb")
    msg = str(unknown.value)
    assert "unknown task or dataset 'hopper-superb'" in msg
    assert (
        "known qualities for 'hopper': expert, medium, medium-expert, medium-replay, random" in msg
    )
    assert calls == []


def test_delayed_task_gets_delayed_rewards(calls: list[str]) -> None:
    dense = fake_set(600, 2001)
    ep = cache.load_dataset("hopper-medium-delayed", progress=False)
    assert calls == ["hopper-medium-v0"]  # the dense parent's dataset, built once
    last = dense.offsets[1:] - 1
    np.testing.assert_allclose(ep.rewards[last], dense.returns, rtol=1e-6)
    mask = np.ones(ep.n_steps, bool)
    mask[last] = False
    assert not ep.rewards[mask].any()
    assert ep.metadata["reward_transform"] == "delayed"
    # The same data by dataset id (or the dense task) keeps its dense rewards.
    assert np.array_equal(cache.load_dataset("hopper-medium-v0").rewards, dense.rewards)
    assert np.array_equal(cache.load_dataset("hopper-medium").rewards, dense.rewards)


@pytest.mark.slow
def test_mixture_loads_its_components_through_the_cache(calls: list[str]) -> None:
    ep = cache.load_dataset("hopper-medium-expert", progress=False)
    assert calls == ["hopper-medium-expert-v0", "hopper-medium-v0", "hopper-expert-v0"]
    medium, expert = fake_set(600, 2001), fake_set(600, 2003)
    assert ep.n_steps == 1200 and ep.n_episodes == medium.n_episodes + expert.n_episodes
    assert np.array_equal(ep.rewards, np.concatenate([medium.rewards, expert.rewards]))
    assert [c["id"] for c in ep.metadata["components"]] == ["hopper-medium-v0", "hopper-expert-v0"]
    assert sorted(_leftovers()) == [
        "hopper-expert-v0",
        "hopper-medium-expert-v0",
        "hopper-medium-v0",
    ]


def test_a_mixture_builds_its_components_with_the_callers_progress_display(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # `run --no-progress` built hopper-medium-expert with its components' bars showing.
    seen: list[tuple[str, bool]] = []

    def load_dataset(ident: str, progress: bool = True) -> EpisodeSet:
        seen.append((ident, progress))
        return fake_set(100, 1)

    monkeypatch.setattr(cache, "load_dataset", load_dataset)
    monkeypatch.setattr(cache, "generate", lambda spec, task, progress, load: load("part-v0"))
    spec = get_dataset("hopper-medium-expert-v0")
    for progress in (False, True):
        cache._generate(spec, cache.get_task("hopper-medium-expert"), progress)
    assert seen == [("part-v0", False), ("part-v0", True)]


def test_real_task_spaces() -> None:
    obs, act = cache.task_spaces(cache.resolve("hopper-medium")[1])
    assert obs.shape == (11,) and act.shape == (3,)


# ---------------------------------------------------------------------------- atomic builds
def test_interrupted_build_leaves_nothing(
    calls: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    real_write = minari_io.write_minari

    def write_then_die(*args, **kwargs):
        real_write(*args, **kwargs)  # the Minari copy is complete, episodes.npz not yet
        raise KeyboardInterrupt

    monkeypatch.setattr(minari_io, "write_minari", write_then_die)
    with pytest.raises(KeyboardInterrupt):
        cache.build_dataset("hopper-medium-v0", progress=False)
    assert not cache.dataset_dir("hopper-medium-v0").exists() and _leftovers() == []
    assert not cache.is_built("hopper-medium-v0")

    def half_npz(self, path, compress=True):
        Path(path).write_bytes(b"PK\x03\x04half")
        raise OSError("disk full")

    monkeypatch.setattr(minari_io, "write_minari", real_write)
    monkeypatch.setattr(EpisodeSet, "save_npz", half_npz)
    with pytest.raises(OSError, match="disk full"):
        cache.build_dataset("hopper-medium-v0", progress=False)
    assert _leftovers() == []


def test_stale_temporary_folders_are_swept(calls: list[str]) -> None:
    stale = cache.cache_root() / ".tmp-hopper-medium-v0-4194999-dead"
    (stale / "hopper-medium-v0").mkdir(parents=True)
    live = cache.cache_root() / f".tmp-hopper-medium-v0-{os.getpid()}-live"
    live.mkdir()
    cache.build_dataset("hopper-medium-v0", progress=False)
    assert not stale.exists() and live.exists()  # a running process's build is left alone


# ---------------------------------------------------------------------------- bad input
def test_checksum_mismatches(calls: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    want = fake_set(600, 2001).checksum()
    _pin(monkeypatch, "hopper-medium-v0", "sha256:" + "0" * 64)
    with pytest.raises(DataError) as exc:
        cache.build_dataset("hopper-medium-v0", progress=False)
    assert f"has checksum {want} but its card (datasets/mujoco.toml) pins sha256:000" in str(
        exc.value
    )
    assert _leftovers() == []  # refused before anything was written
    _pin(monkeypatch, "hopper-medium-v0", want)
    assert cache.build_dataset("hopper-medium-v0", progress=False).checksum() == want
    assert cache.verify("hopper-medium-v0").pinned == want
    # A cached file whose bytes changed is refused, with the fix.
    npz = cache.dataset_dir("hopper-medium-v0") / "episodes.npz"
    raw = bytearray(npz.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    npz.write_bytes(bytes(raw))
    with pytest.raises(
        DataError, match="`pldt-bench datasets build hopper-medium-v0 --force` rebuilds it"
    ):
        cache.load_dataset("hopper-medium-v0")


def test_a_build_that_differs_from_the_card(
    calls: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Another machine's floating point: refused with the likely cause and the ways out;
    --accept-checksum keeps the data under its own checksum, and says so ever after."""
    want = fake_set(600, 2001).checksum()
    pinned = "sha256:" + "0" * 64
    _pin(monkeypatch, "hopper-medium-v0", pinned)
    with pytest.raises(DataError) as exc:
        cache.build_dataset("hopper-medium-v0", progress=False)
    msg = str(exc.value)
    assert msg.startswith(f"dataset 'hopper-medium-v0' built here has checksum {want} but")
    assert "most likely other MuJoCo/numpy/torch versions" in msg and "\n" not in msg
    assert "--accept-checksum" in msg and "datasets verify hopper-medium-v0 --slice" in msg
    ep = cache.build_dataset("hopper-medium-v0", progress=False, accept_checksum=True)
    assert ep.metadata["accepted_mismatch"] is True and ep.metadata["card_checksum"] == pinned
    report = cache.verify("hopper-medium-v0")
    assert (report.checksum, report.pinned, report.matches_card) == (want, pinned, False)
    assert cache.load_dataset("hopper-medium-v0").checksum() == want  # opens, as accepted
    # A card pinning yet another checksum refuses the accepted copy.
    _pin(monkeypatch, "hopper-medium-v0", "sha256:" + "1" * 64)
    with pytest.raises(DataError, match="rebuild with `pldt-bench datasets build"):
        cache.load_dataset("hopper-medium-v0")
    build = cache.build_record("hopper-medium-v0")
    assert build is not None and build["checksum"] == want and build["wall_s"] >= 0
    assert build["cpu_count"] == os.cpu_count()


def test_slices_regenerate_outside_the_cache(
    calls: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    cards = dict(cache.dataset_registry().cards)
    unpinned = dataclasses.replace(cards["hopper-medium-v0"], slice_steps=0, slice_checksum=None)
    monkeypatch.setattr(cache, "dataset_registry", lambda: DatasetRegistry(MappingProxyType(
        {**cards, "hopper-medium-v0": unpinned})))  # fmt: skip
    with pytest.raises(DataError, match="pins no slice checksum"):
        cache.check_slice("hopper-medium-v0")
    want = fake_set(300, 2001).checksum()
    cards["hopper-medium-v0"] = dataclasses.replace(
        cards["hopper-medium-v0"], slice_steps=300, slice_checksum=want
    )
    monkeypatch.setattr(cache, "dataset_registry", lambda: DatasetRegistry(MappingProxyType(cards)))
    report = cache.check_slice("hopper-medium")
    assert (report.checksum, report.n_steps) == (want, 300)
    assert not cache.is_built("hopper-medium-v0") and calls == ["hopper-medium-v0"]
    assert (
        cache.regenerate_slice("hopper-medium-v0", seed=7).checksum() == fake_set(300, 7).checksum()
    )
    with pytest.raises(DataError, match="has no slice to regenerate"):
        cache.regenerate_slice("hopper-medium-replay-v0", 100)


def test_data_that_does_not_fit_the_task(calls: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(
        cache, "_generate", lambda spec, task, progress: fake_set(100, 0, obs_dim=7)
    )
    with pytest.raises(DataError) as exc:
        cache.build_dataset("hopper-medium-v0", progress=False)
    assert str(exc.value) == (
        "dataset 'hopper-medium-v0' does not fit task 'hopper-medium': observations have shape "
        "(7,) per step but the task's observation space is (11,); is this the dataset of "
        "another task?"
    )
    assert _leftovers() == []


def _d4rl_file(path: Path, n: int, obs_dim: int, act_dim: int, goal: bool = False, **bad) -> Path:
    rng = np.random.default_rng(1)
    arrays = {
        "observations": rng.standard_normal((n, obs_dim)), "actions": rng.uniform(-1, 1, (n, act_dim)),
        "rewards": rng.uniform(0, 1, n), "terminals": np.arange(n) % 40 == 39,
        "timeouts": np.arange(n) % 25 == 24,
    }  # fmt: skip
    if goal:
        arrays["infos/goal"] = np.tile([1.5, 2.5], (n, 1))
    arrays.update(bad)
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
    return path


def test_import_d4rl_points_the_task_at_it(calls: list[str], tmp_path: Path) -> None:
    path = _d4rl_file(tmp_path / "hopper_medium-v2.hdf5", 300, 11, 3)
    ep = cache.import_dataset("hopper-medium", d4rl=path, progress=False)
    assert ep.checksum() == sources.read_d4rl_hdf5(path).checksum()
    assert ep.metadata["origin"] == "import:d4rl" and ep.metadata["path"] == str(path)
    d = cache.dataset_dir("hopper-medium-v0")
    assert (d / "episodes.npz").is_file() and not (d / "data").exists()
    assert cache.load_dataset("hopper-medium").checksum() == ep.checksum()
    assert calls == []  # never generated: the import is the dataset
    with pytest.raises(DataError, match=r"already in the cache .*; add --force to replace it"):
        cache.import_dataset("hopper-medium", d4rl=path)
    cache.import_dataset("hopper-medium", d4rl=path, force=True, progress=False)
    # A card's pinned checksum is for its own recipe, not for imported data.
    report = cache.verify("hopper-medium")
    assert report.origin == "import:d4rl" and not report.minari_checked


def test_import_bad_files_leaves_the_cache_alone(calls: list[str], tmp_path: Path) -> None:
    wrong = _d4rl_file(tmp_path / "walker.hdf5", 100, 17, 6)
    with pytest.raises(
        DataError, match="does not fit task 'hopper-medium': observations have shape"
    ):
        cache.import_dataset("hopper-medium", d4rl=wrong)
    nan = _d4rl_file(tmp_path / "nan.hdf5", 100, 11, 3, actions=np.full((100, 3), np.nan))
    with pytest.raises(
        DataError,
        match=r"nan.hdf5: actions holds NaN or inf \(first at row 0\); clean the source data",
    ):
        cache.import_dataset("hopper-medium", d4rl=nan)
    empty = _d4rl_file(tmp_path / "empty.hdf5", 0, 11, 3)
    with pytest.raises(DataError, match="empty dataset"):
        cache.import_dataset("hopper-medium", d4rl=empty)
    cut = _d4rl_file(tmp_path / "cut.hdf5", 100, 11, 3)
    cut.write_bytes(cut.read_bytes()[:3000])
    with pytest.raises(DataError, match=r"cut.hdf5 is truncated or corrupt"):
        cache.import_dataset("hopper-medium", d4rl=cut)
    with pytest.raises(DataError, match="give exactly one of"):
        cache.import_dataset("hopper-medium")
    assert _leftovers() == []


def test_import_d4rl_maze_appends_the_goal(calls: list[str], tmp_path: Path) -> None:
    path = _d4rl_file(tmp_path / "maze2d-umaze-sparse-v1.hdf5", 120, 4, 2, goal=True)
    ep = cache.import_dataset("maze2d-umaze", d4rl=path, progress=False)
    assert ep.observations.shape == (120, 6) and ep.observations[7, 4:].tolist() == [1.5, 2.5]


def _minari_dataset(minari_id: str, n_eps: int, obs_dim: int, act_dim: int) -> None:
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(0)
    bufs = []
    for _ in range(n_eps):
        term = np.zeros(20, bool)
        trunc = np.zeros(20, bool)
        trunc[-1] = True
        bufs.append(EpisodeBuffer(
            observations=rng.standard_normal((21, obs_dim)), actions=rng.uniform(-1, 1, (20, act_dim)),
            rewards=rng.uniform(0, 1, 20), terminations=term, truncations=trunc,
        ))  # fmt: skip
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(
            minari_id, bufs,
            observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float64),
            action_space=gym.spaces.Box(-1, 1, (act_dim,), np.float32),
        )  # fmt: skip


def test_minari_card_reads_the_users_store(
    calls: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "store"))
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "d4rl"))
    with pytest.raises(DataError) as exc:
        cache.load_dataset("pen-human", progress=False)
    msg = str(exc.value)
    assert (
        f"put the Minari dataset 'D4RL/pen/human-v2' at {tmp_path / 'store/D4RL/pen/human-v2'}"
        in msg
    )
    assert f"or D4RL's pen-human-v1.hdf5 to {tmp_path / 'd4rl/pen-human-v1.hdf5'}" in msg
    assert "never downloads" in msg and "\n" not in msg
    _minari_dataset("D4RL/pen/human-v2", 3, 45, 24)
    ep = cache.load_dataset("pen-human", progress=False)
    assert ep.n_steps == 60 and ep.observations.shape == (60, 45) and ep.truncated.all()
    assert ep.metadata["minari_id"] == "D4RL/pen/human-v2" and ep.metadata["origin"] == "card"
    assert not (cache.dataset_dir("pen-human-v0") / "data").exists()  # the user holds the original
    monkeypatch.setattr(sources, "read_minari", lambda *a, **k: pytest.fail("read again"))
    assert cache.load_dataset("pen-human-delayed").n_steps == 60  # from the cache, not the store
    # Without a Minari copy, D4RL's file where D4RL keeps it is the fallback.
    (tmp_path / "d4rl").mkdir()
    _d4rl_file(tmp_path / "d4rl" / "door-human-v1.hdf5", 90, 45, 24)
    assert cache.load_dataset("door-human", progress=False).metadata["source"] == "d4rl_hdf5"


def test_import_minari_and_dqn_replay(
    calls: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "store"))
    _minari_dataset("mujoco/hopper/medium-v0", 2, 11, 3)
    ep = cache.import_dataset("hopper-medium", minari="mujoco/hopper/medium-v0", progress=False)
    assert ep.metadata["origin"] == "import:minari" and ep.n_steps == 40
    from test_sources import _dqn_replay

    _dqn_replay(tmp_path / "Breakout" / "1" / "replay_logs", size=300)
    atari = cache.import_dataset("breakout-mixed", dqn_replay=tmp_path / "Breakout", n_steps=200,
                                 seed=5, progress=False)  # fmt: skip
    assert atari.observations.shape[1:] == (84, 84) and atari.frame_stack == 4
    assert atari.n_steps >= 200 and atari.metadata["seed"] == 5
    with zipfile.ZipFile(cache.dataset_dir("breakout-mixed-v0") / "episodes.npz") as z:
        kinds = {i.filename: i.compress_type for i in z.infolist()}
    assert kinds["observations.npy"] == zipfile.ZIP_DEFLATED  # frames are stored compressed
    back = cache.load_dataset("breakout-mixed-v0")
    assert back.checksum() == atari.checksum() and back.frame_stack == 4


def test_dqn_replay_import_samples_dts_size_by_default(
    calls: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The card generates 200k transitions of our own runs; real DQN-replay data is sampled at
    DT's 500k unless --n-steps says otherwise."""
    from pldt_bench.data import sources

    asked: dict[str, int] = {}

    def fake(folder, *, n_steps, seed, progress):
        asked.update(n_steps=n_steps, seed=seed)
        raise DataError("stop here")

    monkeypatch.setattr(sources, "read_dqn_replay", fake)
    with pytest.raises(DataError, match="stop here"):
        cache.import_dataset("breakout-mixed", dqn_replay=tmp_path, progress=False)
    assert asked == {"n_steps": 500_000, "seed": get_dataset("breakout-mixed-v0").seed}
    assert get_dataset("breakout-mixed-v0").n_steps == 200_000


# ---------------------------------------------------------------------------- verify
def test_verify_checks_the_minari_copy(calls: list[str]) -> None:
    ep = cache.build_dataset("hopper-medium-v0", progress=False)
    report = cache.verify("hopper-medium")
    assert report.checksum == ep.checksum() and report.minari_checked and report.origin == "card"
    assert (report.n_steps, report.n_episodes, report.pinned) == (600, 12, None)
    d = cache.dataset_dir("hopper-medium-v0")
    # episodes.npz lost: re-derived from the Minari copy, not regenerated.
    (d / "episodes.npz").unlink()
    assert cache.load_dataset("hopper-medium-v0").checksum() == ep.checksum()
    assert calls == ["hopper-medium-v0"] and (d / "episodes.npz").is_file()
    with h5py.File(d / "data" / "main_data.hdf5", "a") as f:
        f["episode_3/rewards"][0] += 1.0
    with pytest.raises(DataError, match="does not match the checksum it was written with"):
        cache.verify("hopper-medium-v0")
    with pytest.raises(DataError, match="is not in the cache"):
        cache.verify("walker2d-medium")


# ---------------------------------------------------------------------------- CLI
def _cli(*argv: str) -> int:
    from pldt_bench.cli.datasets import register

    parser = argparse.ArgumentParser(prog="pldt-bench")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["datasets", *argv])
    return args.func(args)


def test_cli(calls: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _cli("build", "hopper-medium", "--quiet") == 0
    assert re.match(r"hopper-medium-v0: built in \d+ s: 600 steps, 12 episodes, sha256:",
                    capsys.readouterr().out)  # fmt: skip
    assert _cli("build", "hopper-medium-v0", "--quiet") == 0
    assert "already in the cache" in capsys.readouterr().out and len(calls) == 1
    assert _cli("list", "--json") == 0
    rows = {r["id"]: r for r in json.loads(capsys.readouterr().out)}
    assert len(rows) == 42 and rows["hopper-medium-v0"]["status"] == "built"
    assert rows["walker2d-medium-v0"]["status"] == "not built"
    assert rows["pen-human-v0"]["status"].startswith("needs files")
    assert _cli("list") == 0
    assert "hopper-medium-v0" in capsys.readouterr().out
    assert _cli("show", "hopper-medium-v0", "--json") == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["origin"] == "card" and shown["n_episodes"] == 12 and shown["has_minari"]
    assert _cli("show", "hopper-medium") == 0
    assert "task hopper-medium trains on (built from the card):" in capsys.readouterr().out
    assert _cli("verify", "hopper-medium-v0", "--json") == 0
    assert json.loads(capsys.readouterr().out)["ok"] is True
    path = _d4rl_file(tmp_path / "w.hdf5", 100, 17, 6)
    assert _cli("import", "walker2d-medium", "--from-d4rl", str(path), "--quiet") == 0
    assert "walker2d-medium-v0: imported 100 steps" in capsys.readouterr().out
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:  # argparse: one source required
        _cli("import", "walker2d-medium")
    assert info.value.code == 2 and "one of the arguments --from-" in capsys.readouterr().err
    assert _cli("build", "hopper-random", "--quiet", "--force") == 0
    assert re.match(r"hopper-random-v0: built in \d+ s: 600 steps", capsys.readouterr().out)


def test_cli_record_and_table(
    calls: list[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    """`record --pin` measures a built dataset into builds.json and its card; `table --write`
    renders the README from them (on a copy of the catalogue)."""
    from pldt_bench.catalog.datasets import load_card_file
    from pldt_bench.data import measured
    from pldt_bench.paths import catalog_dir

    for name in ("datasets", "envs"):
        shutil.copytree(catalog_dir(name), tmp_path / name)
    monkeypatch.setenv("PLDT_BENCH_CATALOG", str(tmp_path))
    with pytest.raises(DataError, match="is not in the cache"):
        _cli("record", "hopper-medium-v0")
    assert _cli("build", "hopper-medium", "--quiet") == 0
    want = fake_set(600, 2001).checksum()
    assert _cli("record", "hopper-medium", "--pin") == 0
    out = capsys.readouterr().out
    assert "hopper-medium-v0: 600 steps, 12 episodes, return" in out and want in out
    rec = measured.read_builds()["hopper-medium-v0"]
    # Complete: the 6 terminated episodes; the truncated ones end before the 1000-step limit.
    fake = fake_set(600, 2001)
    assert (rec["checksum"], rec["n_steps"], rec["complete_episodes"]) == (want, 600, 6)
    assert rec["return_mean"] == round(float(fake.returns[fake.terminated].mean()), 1)
    card = {c.id: c for c in load_card_file(tmp_path / "datasets" / "mujoco.toml")}
    assert card["hopper-medium-v0"].checksum == want
    assert card["hopper-medium-v0"].slice_checksum == fake_set(600, 2001).checksum()  # n <= 600
    assert _cli("table", "--write") == 0
    row = next(line for line in (tmp_path / "datasets" / "README.md").read_text().splitlines()
               if line.startswith("| hopper-medium-v0 |"))  # fmt: skip
    # The shipped card (read once per session) pins the real data, not this fake one.
    assert "600 / 12" in row and "**(card pins another!)**" in row
    with pytest.raises(DataError, match="regenerated \\(2000 steps\\) has checksum"):
        _cli("verify", "hopper-medium-v0", "--slice")

"""Readers of data users already have, on small files the tests write: Minari (Box and Dict
observations, written with minari.create_dataset_from_buffers), D4RL hdf5, DQN-replay; and our
Minari writer, read back by minari itself and by our reader."""

from __future__ import annotations

import gzip
import itertools
import json
import warnings
from pathlib import Path

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
from minari.data_collector import EpisodeBuffer

from pldt_bench.data import minari_io, sources
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import DataError


# ---------------------------------------------------------------------------- Minari
def _minari_box(dataset_id: str, lengths=(3, 4, 2), ends=("term", "trunc", "trunc")) -> None:
    """A Minari dataset of hand-numbered steps: obs[t] = [t, 10 t], reward = t (global t)."""
    bufs, t0 = [], 0
    for n, end in zip(lengths, ends, strict=True):
        t = np.arange(t0, t0 + n + 1, dtype=np.float64)
        term, trunc = np.zeros(n, bool), np.zeros(n, bool)
        (term if end == "term" else trunc)[-1] = True
        bufs.append(EpisodeBuffer(
            observations=np.stack([t, 10 * t], axis=1), actions=np.full((n, 1), 0.5, np.float32),
            rewards=t[:-1].copy(), terminations=term, truncations=trunc,
        ))  # fmt: skip
        t0 += n + 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(
            dataset_id, bufs,
            observation_space=gym.spaces.Box(-np.inf, np.inf, (2,), np.float64),
            action_space=gym.spaces.Box(-1, 1, (1,), np.float32),
        )  # fmt: skip


@pytest.fixture
def store(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    root = tmp_path / "minari-store"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def test_minari_by_id_keeps_terminal_and_timeout_apart(store: Path) -> None:
    _minari_box("test/box-v0")
    ep = sources.read_minari("test/box-v0")
    assert ep.n_episodes == 3 and ep.n_steps == 9
    assert ep.offsets.tolist() == [0, 3, 7, 9]
    assert ep.terminated.tolist() == [True, False, False]
    assert ep.truncated.tolist() == [False, True, True]
    # Steps numbered globally with the final observation in between: 0 1 2 (3) 4 5 6 7 (8) ...
    assert ep.observations[:, 0].tolist() == [0, 1, 2, 4, 5, 6, 7, 9, 10]
    assert ep.final_observations[:, 0].tolist() == [3, 8, 11]
    assert ep.final_observations[:, 1].tolist() == [30, 80, 110]
    assert ep.rewards.dtype == np.float32 and ep.observations.dtype == np.float32
    assert ep.rewards.tolist() == [0, 1, 2, 4, 5, 6, 7, 9, 10]
    assert ep.metadata["source"] == "minari" and ep.metadata["minari_id"] == "test/box-v0"


def test_minari_read_where_it_lies(store: Path, tmp_path: Path) -> None:
    """A dataset downloaded elsewhere and copied anywhere: read by its folder or data folder."""
    _minari_box("test/box-v0")
    by_id = sources.read_minari("test/box-v0")
    moved = tmp_path / "elsewhere"
    (store / "test" / "box-v0").rename(moved)
    a = sources.read_minari(moved)
    b = sources.read_minari(moved / "data")
    assert a.checksum() == b.checksum() == by_id.checksum() and a.n_steps == 9


def test_minari_dict_observations_flatten_like_the_task(store: Path) -> None:
    """PointMaze: [observation(4), desired_goal(2)], achieved_goal dropped."""
    n = 5
    t = np.arange(n + 1, dtype=np.float64)[:, None]
    obs = {
        "achieved_goal": np.hstack([t, t]) + 100,
        "desired_goal": np.hstack([t * 0 + 7, t * 0 + 8]),
        "observation": np.hstack([t, t + 1, t + 2, t + 3]),
    }
    trunc = np.zeros(n, bool)
    trunc[-1] = True
    space = gym.spaces.Dict({
        k: gym.spaces.Box(-np.inf, np.inf, (v.shape[1],), np.float64) for k, v in obs.items()
    })  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(
            "test/pointmaze-v0",
            [EpisodeBuffer(observations=obs, actions=np.zeros((n, 2), np.float32),
                           rewards=np.ones(n), terminations=np.zeros(n, bool), truncations=trunc)],
            observation_space=space, action_space=gym.spaces.Box(-1, 1, (2,), np.float32),
        )  # fmt: skip
    ep = sources.read_minari("test/pointmaze-v0")
    assert ep.observations.shape == (5, 6)
    assert ep.observations[2].tolist() == [2, 3, 4, 5, 7, 8]
    assert ep.final_observations[0].tolist() == [5, 6, 7, 8, 7, 8]
    assert ep.truncated.tolist() == [True] and ep.terminated.tolist() == [False]


def test_empty_minari_dataset(store: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers(
            "test/empty-v0", [], observation_space=gym.spaces.Box(-1, 1, (2,)),
            action_space=gym.spaces.Box(-1, 1, (1,)),
        )  # fmt: skip
    with pytest.raises(DataError, match=r"empty dataset: .* holds no episodes"):
        sources.read_minari("test/empty-v0")


def test_missing_minari_id_names_what_to_fetch(store: Path) -> None:
    with pytest.raises(DataError) as exc:
        sources.read_minari("D4RL/pen/human-v2")
    msg = str(exc.value)
    assert "'D4RL/pen/human-v2'" in msg and str(store / "D4RL" / "pen" / "human-v2") in msg
    assert "never downloads" in msg and "\n" not in msg


def test_corrupt_or_truncated_minari_file(store: Path) -> None:
    _minari_box("test/box-v0")
    main = store / "test" / "box-v0" / "data" / "main_data.hdf5"
    main.write_bytes(main.read_bytes()[:1000])
    with pytest.raises(DataError, match=r"main_data.hdf5 is truncated or corrupt"):
        sources.read_minari("test/box-v0")
    _minari_box("test/box2-v0")
    meta_path = store / "test" / "box2-v0" / "data" / "metadata.json"
    meta = json.loads(meta_path.read_text())
    meta["total_steps"] = 8
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DataError, match=r"more steps than metadata.json's total_steps"):
        sources.read_minari("test/box2-v0")
    meta["total_episodes"] = 4
    meta["total_steps"] = 9
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DataError, match="missing episode data"):
        sources.read_minari("test/box2-v0")


# ---------------------------------------------------------------------------- our writer
def _episode_set(frames: bool = False) -> EpisodeSet:
    rng = np.random.default_rng(0)
    eps = []
    for i, n in enumerate((4, 1, 6)):
        if frames:
            obs = rng.integers(0, 256, (n + 1, 84, 84), dtype=np.uint8)
            act = rng.integers(0, 4, n).astype(np.int64)
        else:
            obs = rng.standard_normal((n + 1, 3)).astype(np.float32)
            act = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
        eps.append(dict(observations=obs, actions=act, rewards=rng.standard_normal(n),
                        terminated=i == 0, truncated=i != 0,
                        extras={"goal": np.full((n, 2), i, np.float32)}))  # fmt: skip
    return EpisodeSet.from_episodes(eps, frame_stack=4 if frames else 1,
                                    metadata={"seed": np.int64(7), "policy": "p"})  # fmt: skip


@pytest.mark.parametrize("frames", [False, True])
def test_written_minari_dataset_opens_in_minari_and_reads_back(
    tmp_path: Path, frames: bool
) -> None:
    ep = _episode_set(frames)
    data = minari_io.write_minari(ep, "mine-v0", tmp_path, ref_min_score=-1.0, ref_max_score=2.0,
                                  description="test data")  # fmt: skip
    assert data == tmp_path / "mine-v0" / "data"
    meta = json.loads((data / "metadata.json").read_text())
    assert meta["ref_min_score"] == -1.0 and meta["ref_max_score"] == 2.0
    assert meta["jpeg_encoding"] is False  # frames stored raw: JPEG would alter them
    ours = meta["pldt_bench"]
    assert ours["checksum"] == ep.checksum() and ours["frame_stack"] == ep.frame_stack
    assert ours["metadata"] == {"seed": 7, "policy": "p"} and ours["extras"] == ["goal"]
    # Minari itself opens it, with T+1 observations per episode and the flags at the end.
    dataset = minari.MinariDataset(data)
    assert dataset.total_steps == 11 and dataset.total_episodes == 3
    e2 = dataset[2]
    assert np.array_equal(e2.observations[:-1], ep.episode(2).observations)
    assert np.array_equal(e2.observations[-1], ep.final_observations[2])
    assert e2.truncations.tolist() == [False] * 5 + [True] and not e2.terminations.any()
    assert dataset[0].terminations[-1]
    # Our reader gives back exactly the same EpisodeSet.
    back = minari_io.read_minari_data(data)
    assert back.checksum() == ep.checksum()
    assert back.frame_stack == ep.frame_stack and dict(back.metadata) == {"seed": 7, "policy": "p"}
    assert np.array_equal(back.extras["goal"], ep.extras["goal"])


def test_written_minari_dataset_loads_by_id(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    minari_io.write_minari(_episode_set(), "mine-v0", tmp_path)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    assert minari.load_dataset("mine-v0").total_steps == 11
    assert sources.read_minari("mine-v0").checksum() == _episode_set().checksum()


# ---------------------------------------------------------------------------- D4RL
def _d4rl(path: Path, *, next_obs: bool = True, goal: bool = False, **override) -> Path:
    """10 steps: terminal at 2, timeout at 5, both at 7, none at the end (9)."""
    n = 10
    t = np.arange(n, dtype=np.float64)
    arrays = {
        "observations": np.stack([t, -t, 2 * t], axis=1),
        "actions": np.tile([0.1, -0.1], (n, 1)).astype(np.float32),
        "rewards": t.copy(),
        "terminals": np.isin(t, [2, 7]),
        "timeouts": np.isin(t, [5, 7]),
    }
    if next_obs:
        arrays["next_observations"] = arrays["observations"] + 0.5
    if goal:
        arrays["infos/goal"] = np.tile([3.0, 4.0], (n, 1))
    arrays.update(override)
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            if v is not None:
                f.create_dataset(k, data=v)
    return path


def test_d4rl_episode_boundaries(tmp_path: Path) -> None:
    ep = sources.read_d4rl_hdf5(_d4rl(tmp_path / "hopper_medium-v2.hdf5"))
    assert ep.offsets.tolist() == [0, 3, 6, 8, 10]
    assert ep.terminated.tolist() == [True, False, True, False]  # 7: terminal wins over timeout
    assert ep.truncated.tolist() == [False, True, False, True]  # 9: end of the file
    assert ep.final_observations[:, 0].tolist() == [2.5, 5.5, 7.5, 9.5]
    assert ep.returns.tolist() == [3.0, 12.0, 13.0, 17.0]
    assert ep.metadata["final_observations"] == "next_observations"


def test_d4rl_without_next_observations_and_with_goal(tmp_path: Path) -> None:
    ep = sources.read_d4rl_hdf5(_d4rl(tmp_path / "m.hdf5", next_obs=False, goal=True),
                                append_goal=True)  # fmt: skip
    assert ep.observations.shape == (10, 5)
    assert ep.observations[4].tolist() == [4, -4, 8, 3, 4]
    assert ep.final_observations[:, 0].tolist() == [2, 5, 7, 9]  # approximate: last obs itself
    assert ep.metadata["final_observations"].startswith("approximate")
    with pytest.raises(DataError, match="has no 'infos/goal'"):
        sources.read_d4rl_hdf5(_d4rl(tmp_path / "n.hdf5"), append_goal=True)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"timeouts": None}, "lacks the D4RL key 'timeouts' (D4RL v0 files have no 'timeouts'"),
        ({"rewards": np.zeros(9)}, "'observations' has 10 rows but 'rewards' has 9"),
        ({"observations": np.full((10, 3), np.nan)}, "observations holds NaN or inf (first at row 0)"),
        ({"rewards": np.array([0, 1, np.inf, 3, 4, 5, 6, 7, 8, 9.0])}, "rewards holds NaN or inf (first at row 2)"),
    ],
)  # fmt: skip
def test_d4rl_bad_files(tmp_path: Path, override: dict, message: str) -> None:
    path = _d4rl(tmp_path / "bad.hdf5", **override)
    with pytest.raises(DataError) as exc:
        sources.read_d4rl_hdf5(path)
    assert message in str(exc.value) and str(path) in str(exc.value)


def test_d4rl_truncated_empty_and_missing(tmp_path: Path) -> None:
    path = _d4rl(tmp_path / "t.hdf5")
    path.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(DataError, match=r"t.hdf5 is truncated or corrupt"):
        sources.read_d4rl_hdf5(path)
    empty = _d4rl(tmp_path / "e.hdf5", **{k: np.zeros((0, 3)) for k in ("observations",)},
                  rewards=np.zeros(0), actions=np.zeros((0, 2)), terminals=np.zeros(0, bool),
                  timeouts=np.zeros(0, bool), next_observations=np.zeros((0, 3)))  # fmt: skip
    with pytest.raises(DataError, match="empty dataset"):
        sources.read_d4rl_hdf5(empty)
    with pytest.raises(DataError, match=r"no D4RL file at .*nope.hdf5; put the file there"):
        sources.read_d4rl_hdf5(tmp_path / "nope.hdf5")


# ---------------------------------------------------------------------------- DQN-replay
def _dqn_replay(folder: Path, ckpts=(0, 1, 2), size=400, seed=0) -> dict[int, np.ndarray]:
    """Dopamine-style checkpoints; frame[0, 0:3] encodes (checkpoint, index // 256, index % 256)."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    terminals = {}
    for c in ckpts:
        idx = np.arange(size)
        frames = np.zeros((size, 84, 84), np.uint8)
        frames[:, 0, 0], frames[:, 0, 1], frames[:, 0, 2] = c, idx // 256, idx % 256
        term = np.zeros(size, np.uint8)
        ends = np.cumsum(rng.integers(5, 25, size))  # episodes of 5..24 steps
        term[ends[ends < size]] = 1
        terminals[c] = term.astype(bool)
        arrays = {"observation": frames, "action": rng.integers(0, 4, size).astype(np.int32),
                  "reward": rng.integers(0, 2, size).astype(np.float32), "terminal": term}  # fmt: skip
        for name, arr in arrays.items():
            with gzip.open(folder / f"$store$_{name}_ckpt.{c}.gz", "wb") as f:
                np.save(f, arr, allow_pickle=False)
    return terminals


def _dt_reference(terminals: dict[int, np.ndarray], n_steps: int, seed: int, tpb: int):
    """DT's create_dataset.py loop, literally (its `i >= 1000000` = the checkpoint's length),
    with the checkpoint drawn as our reader draws it."""
    rng = np.random.default_rng(seed)
    candidates = sorted(terminals)
    taken, exhausted, visits, total = dict.fromkeys(candidates, 0), set(), [], 0
    while total < n_steps:
        avail = [c for c in candidates if c not in exhausted]
        b = avail[int(rng.integers(len(avail)))]
        i = start = taken[b]
        to_load, done, kept = tpb, False, True
        while not done:
            if terminals[b][i]:
                if to_load == 0:
                    done = True
                else:
                    to_load -= 1
            i += 1
            if i >= len(terminals[b]):
                done, kept = True, False
        if not kept:
            exhausted.add(b)
            continue
        visits.append([b, start, i])
        taken[b] = i
        total += i - start
    return visits


def test_dqn_replay_follows_dt_protocol(tmp_path: Path) -> None:
    terminals = _dqn_replay(tmp_path / "Pong" / "1" / "replay_logs")
    ep = sources.read_dqn_replay(tmp_path / "Pong", n_steps=300, seed=3, trajectories_per_buffer=2)
    visits = ep.metadata["visits"]
    assert visits == _dt_reference(terminals, 300, 3, 2)
    assert ep.n_steps == sum(e - s for _, s, e in visits) >= 300
    assert ep.n_steps - (visits[-1][2] - visits[-1][1]) < 300  # stopped after crossing n_steps
    # Single frames, stacked later; never stored four times.
    assert ep.observations.shape == (ep.n_steps, 84, 84) and ep.observations.dtype == np.uint8
    assert ep.frame_stack == 4
    # Every frame is the one its visit names, in visit order; each checkpoint read as a prefix.
    where = np.concatenate(
        [np.stack([np.full(e - s, c), np.arange(s, e)], 1) for c, s, e in visits]
    )
    got = np.stack([ep.observations[:, 0, 0], ep.observations[:, 0, 1].astype(int) * 256
                    + ep.observations[:, 0, 2]], 1)  # fmt: skip
    assert np.array_equal(got, where)
    for c in {v[0] for v in visits}:
        spans = sorted((s, e) for cc, s, e in visits if cc == c)
        assert spans[0][0] == 0 and all(a[1] == b[0] for a, b in itertools.pairwise(spans))
    # Episodes end exactly at the terminal flags: 3 trajectories per visit (DT's counter + 1).
    assert ep.terminated.all() and not ep.truncated.any()
    assert ep.n_episodes == 3 * len(visits)
    ends = ep.offsets[1:] - 1
    assert all(terminals[int(got[k, 0])][got[k, 1]] for k in ends)
    # Same seed, same data; another seed, other visits.
    again = sources.read_dqn_replay(
        tmp_path / "Pong", n_steps=300, seed=3, trajectories_per_buffer=2
    )
    assert again.checksum() == ep.checksum()
    other = sources.read_dqn_replay(
        tmp_path / "Pong", n_steps=300, seed=4, trajectories_per_buffer=2
    )
    assert other.metadata["visits"] != visits


def test_dqn_replay_bad_folders(tmp_path: Path) -> None:
    with pytest.raises(
        DataError, match=r"no DQN-replay checkpoints \(\$store\$_action_ckpt.N.gz\)"
    ):
        sources.read_dqn_replay(tmp_path, n_steps=10)
    folder = tmp_path / "logs"
    _dqn_replay(folder, ckpts=(0,), size=100)
    with pytest.raises(
        DataError, match=r"holds only .* usable transitions, fewer than n_steps = 5000"
    ):
        sources.read_dqn_replay(folder, n_steps=5000, trajectories_per_buffer=1)
    (folder / "$store$_reward_ckpt.0.gz").unlink()
    with pytest.raises(DataError, match=r"\$store\$_reward_ckpt.0.gz is missing"):
        sources.read_dqn_replay(folder, n_steps=10, trajectories_per_buffer=0)
    raw = (folder / "$store$_observation_ckpt.0.gz").read_bytes()
    _dqn_replay(folder, ckpts=(0,), size=100)
    (folder / "$store$_observation_ckpt.0.gz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DataError, match=r"observation_ckpt.0.gz is truncated"):
        sources.read_dqn_replay(folder, n_steps=50, trajectories_per_buffer=0)
    with gzip.open(folder / "$store$_observation_ckpt.0.gz", "wb") as f:
        np.save(f, np.zeros((100, 64, 64), np.uint8), allow_pickle=False)
    with pytest.raises(DataError, match=r"frames are uint8\(64, 64\), expected uint8 \(84, 84\)"):
        sources.read_dqn_replay(folder, n_steps=10, trajectories_per_buffer=0)

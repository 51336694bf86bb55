"""Fuzzing every parser and loader a user's file reaches (issue 14).

A seeded mutator (bit flips, byte overwrites, truncation, deletions, duplications, and for text
the values that broke things before: nan, inf, 2^63, '..', '', invalid UTF-8) turns a valid
file of each kind into `fuzz_cases` variants, and each is handed to the real loader in-process.
The contract: a :class:`BenchError` whose message is one line, or success with content that
passes validation; never another exception (a traceback at the CLI), never a hang (each case
has a 20 s alarm), never a partial file left behind (no ``.tmp`` file in the case's folder).

CI runs the bounded profile (40 cases per kind); ``pytest tests/test_fuzz.py --fuzz-long`` runs
1,000 per kind (11 kinds: 11,000 in all). A failure prints the kind, seed and exception to reproduce it:
``PLDT_FUZZ_CASES=<seed+1> pytest tests/test_fuzz.py -k <kind>``.
"""

from __future__ import annotations

import gzip
import io
import math
import re
import shutil
import signal
import traceback
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import h5py
import numpy as np
import torch
from test_cache import fake_set
from test_trainer import TASK, TINY, hopper_episodes

from pldt_bench.algos.registry import config_for, make_agent
from pldt_bench.catalog import load_family_file, read_toml, valid_id
from pldt_bench.catalog.agents import load_card
from pldt_bench.catalog.datasets import load_card_file
from pldt_bench.data import policy, sources
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.minari_io import read_minari_data, write_minari
from pldt_bench.errors import BenchError
from pldt_bench.paths import catalog_dir
from pldt_bench.results import ResultsStore, RunFile, eval_record
from pldt_bench.runner.runs import parse_suite
from pldt_bench.training import TrainConfig, train
from pldt_bench.training.checkpoints import latest, load_trainer_state

# ---------------------------------------------------------------------------- the mutator
_TOKENS = [b"nan", b"inf", b"-inf", b"1e400", b"-1", b"0", b"9223372036854775807", b'""',
           b'"../x"', b"\xff\xfe", b"[[", b"{", b"]", b"=", b"true", b'"a"', b"\x00", b"\n",
           b"1.5", b"[]", b"{}", b"null", b'"' + b"x" * 300 + b'"']  # fmt: skip
_NUMBER = re.compile(rb"-?\d+(\.\d+)?([eE][-+]?\d+)?")


def mutate(data: bytes, rng: np.random.Generator, text: bool) -> bytes:
    """1-3 random edits of `data` (for text also token insertions and number swaps)."""
    buf = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        op = int(rng.integers(0, 8 if text else 6))
        n = len(buf)
        i = int(rng.integers(0, n)) if n else 0
        if op == 0 and n:  # flip one bit
            buf[i] ^= 1 << int(rng.integers(0, 8))
        elif op == 1 and n:  # overwrite a few bytes
            k = int(rng.integers(1, 9))
            buf[i : i + k] = rng.integers(0, 256, k, dtype=np.uint8).tobytes()
        elif op == 2:  # truncate
            del buf[i:]
        elif op == 3 and n:  # delete a slice
            del buf[i : i + int(rng.integers(1, 65))]
        elif op == 4 and n:  # duplicate a slice
            j = min(n, i + int(rng.integers(1, 65)))
            buf[j:j] = buf[i:j]
        elif op == 5:  # insert random bytes
            buf[i:i] = rng.integers(0, 256, int(rng.integers(1, 9)), dtype=np.uint8).tobytes()
        elif op == 6:  # insert a token that broke things before
            buf[i:i] = _TOKENS[int(rng.integers(0, len(_TOKENS)))]
        else:  # replace a number with one of the tokens
            nums = list(_NUMBER.finditer(bytes(buf)))
            if nums:
                m = nums[int(rng.integers(0, len(nums)))]
                buf[m.start() : m.end()] = _TOKENS[int(rng.integers(0, 8))]
    return bytes(buf)


class _Hang(Exception):
    pass


def _alarm(signum: int, frame: Any) -> None:
    raise _Hang()


def fuzz(kind: str, cases: int, seed_file: bytes, text: bool,
         check: Callable[[bytes, Path, int], None], tmp: Path) -> dict[str, int]:  # fmt: skip
    """Run `cases` mutations of `seed_file` through `check(data, folder, i)`; fail listing every
    case that broke the contract."""
    # The unmutated file must pass: else every case is refused at the first check and the
    # content checks behind it never run (a loader that refused everything would pass). An
    # empty seed_file: the check mutates its own file (no unmutated case to run).
    if seed_file:
        (tmp / "unmutated").mkdir()
        check(seed_file, tmp / "unmutated", cases)  # an index no mutated case uses
        shutil.rmtree(tmp / "unmutated", ignore_errors=True)
    outcomes = {"accepted": 0, "refused": 0}
    broken: list[str] = []
    old = signal.signal(signal.SIGALRM, _alarm)
    try:
        for i in range(cases):
            rng = np.random.default_rng([zlib.crc32(kind.encode()), i])
            data = mutate(seed_file, rng, text)
            folder = tmp / f"case{i}"
            folder.mkdir()
            signal.alarm(20)
            try:
                check(data, folder, i)
                outcomes["accepted"] += 1
            except BenchError as exc:
                msg = str(exc)
                if not msg or "\n" in msg:
                    broken.append(f"{kind} case {i}: a multi-line or empty error: {msg!r}")
                outcomes["refused"] += 1
            except _Hang:
                broken.append(f"{kind} case {i}: hang (> 20 s)")
            except Exception as exc:
                tb = traceback.format_exception(exc)[-3:]
                broken.append(
                    f"{kind} case {i}: {type(exc).__name__}: {exc!s:.200} | {''.join(tb)!s:.600}"
                )
            finally:
                signal.alarm(0)
            partial = [p.name for p in folder.rglob("*") if ".tmp" in p.name]
            if partial:
                broken.append(f"{kind} case {i}: partial files left: {partial}")
            shutil.rmtree(folder, ignore_errors=True)
    finally:
        signal.signal(signal.SIGALRM, old)
    print(f"fuzz {kind}: {cases} cases, {outcomes['accepted']} accepted, "
          f"{outcomes['refused']} refused with one line, {len(broken)} broken")  # fmt: skip
    assert not broken, "\n".join(broken[:10])
    return outcomes


def _finite(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


# ---------------------------------------------------------------------------- catalogues
def test_fuzz_task_catalogue(fuzz_cases: int, tmp_path: Path) -> None:
    def check(data: bytes, folder: Path, i: int) -> None:
        (folder / "mujoco.toml").write_bytes(data)
        for t in load_family_file(folder / "mujoco.toml"):
            assert valid_id(t.id) and t.max_episode_steps > 0
            assert math.isfinite(t.rtg_scale) and t.rtg_scale > 0
            assert all(math.isfinite(x) for x in t.rtg_targets)
            assert t.reference.min is None or math.isfinite(t.reference.min)
            assert t.reference.max is None or math.isfinite(t.reference.max)

    fuzz("envs", fuzz_cases, (catalog_dir("envs") / "mujoco.toml").read_bytes(), True, check,
         tmp_path)  # fmt: skip


def test_fuzz_dataset_cards(fuzz_cases: int, tmp_path: Path) -> None:
    def check(data: bytes, folder: Path, i: int) -> None:
        (folder / "mujoco.toml").write_bytes(data)
        for c in load_card_file(folder / "mujoco.toml"):
            assert valid_id(c.id) and c.n_steps >= 0 and 0 <= c.seed < 2**31

    fuzz("dataset cards", fuzz_cases, (catalog_dir("datasets") / "mujoco.toml").read_bytes(),
         True, check, tmp_path)  # fmt: skip


def test_fuzz_agent_cards(fuzz_cases: int, tmp_path: Path) -> None:
    def check(data: bytes, folder: Path, i: int) -> None:
        (folder / "dt.toml").write_bytes(data)
        card = load_card(folder / "dt.toml")
        config_for(card, TASK)  # the hyperparameters of a task are checked when they are used

    fuzz("agent cards", fuzz_cases, (catalog_dir("agents") / "dt.toml").read_bytes(), True,
         check, tmp_path)  # fmt: skip


def test_fuzz_suites(fuzz_cases: int, tmp_path: Path) -> None:
    def check(data: bytes, folder: Path, i: int) -> None:
        (folder / "quick.toml").write_bytes(data)
        suite = parse_suite(read_toml(folder / "quick.toml"), "quick.toml", folder / "quick.toml")
        for agent in suite.agents:
            assert ".." not in agent.id and len(agent.id) <= 100
        assert all(0 <= s < 1000 for s in suite.seeds)

    fuzz("suites", fuzz_cases, (catalog_dir("suites") / "quick.toml").read_bytes(), True, check,
         tmp_path)  # fmt: skip


# ---------------------------------------------------------------------------- data files
def _valid(ep: EpisodeSet) -> None:
    ep.validate()
    for arr in (ep.observations, ep.actions, ep.rewards):
        assert arr.dtype.kind in "biuf"


def test_fuzz_npz_cache(fuzz_cases: int, tmp_path: Path) -> None:
    good = fake_set(300, 3)
    good.save_npz(tmp_path / "seed.npz", compress=False)

    def check(data: bytes, folder: Path, i: int) -> None:
        (folder / "episodes.npz").write_bytes(data)
        ep, checksum = EpisodeSet.load_npz_verified(folder / "episodes.npz")
        assert checksum == ep.checksum()
        _valid(ep)

    fuzz("npz cache", fuzz_cases, (tmp_path / "seed.npz").read_bytes(), False, check, tmp_path)


_OBS, _ACT = gym.spaces.Box(-np.inf, np.inf, (11,)), gym.spaces.Box(-1, 1, (3,))


def _d4rl_bytes(path: Path, n: int = 120) -> bytes:
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        f["observations"] = rng.standard_normal((n, 11)).astype(np.float32)
        f["next_observations"] = rng.standard_normal((n, 11)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
        f["rewards"] = rng.uniform(0, 1, n).astype(np.float32)
        f["terminals"] = np.arange(n) % 40 == 39
        f["timeouts"] = np.zeros(n, bool)
    return path.read_bytes()


_H5_EDITS: list[Callable[[Any, np.random.Generator], None]] = []


def _h5_edit(fn: Callable[[Any, np.random.Generator], None]) -> Callable[..., None]:
    _H5_EDITS.append(fn)
    return fn


_KEYS = ("observations", "next_observations", "actions", "rewards", "terminals", "timeouts")


def _replace(f: Any, key: str, value: Any) -> None:
    del f[key]
    f[key] = value


@_h5_edit
def _drop(f: Any, rng: np.random.Generator) -> None:
    del f[_KEYS[int(rng.integers(0, len(_KEYS)))]]


@_h5_edit
def _retype(f: Any, rng: np.random.Generator) -> None:
    key = _KEYS[int(rng.integers(0, len(_KEYS)))]
    arr = f[key][()]
    kinds = [arr.astype(np.complex64) * (1 + 1j), arr.astype(np.float16), arr.astype(np.int8),
             arr.astype(np.float64), np.array([b"ab"] * len(arr))]  # fmt: skip
    _replace(f, key, kinds[int(rng.integers(0, len(kinds)))])


@_h5_edit
def _reshape(f: Any, rng: np.random.Generator) -> None:
    key = _KEYS[int(rng.integers(0, len(_KEYS)))]
    arr = f[key][()]
    shapes = [arr[: int(rng.integers(0, len(arr)))], arr[..., None], np.float32(1.0),
              np.concatenate([arr, arr]), arr.reshape(-1)[:5]]  # fmt: skip
    _replace(f, key, shapes[int(rng.integers(0, len(shapes)))])


@_h5_edit
def _values(f: Any, rng: np.random.Generator) -> None:
    key = _KEYS[int(rng.integers(0, len(_KEYS)))]
    arr = f[key][()].astype(np.float64)
    flat = arr.reshape(-1)
    bad = [np.nan, np.inf, -np.inf, 0.5, 2.0, -1.0, 1e30, 1.0005][int(rng.integers(0, 8))]
    flat[rng.integers(0, flat.size, int(rng.integers(1, 4)))] = bad
    _replace(f, key, arr)


@_h5_edit
def _group(f: Any, rng: np.random.Generator) -> None:
    key = _KEYS[int(rng.integers(0, len(_KEYS)))]
    del f[key]
    f.create_group(key)


def test_fuzz_d4rl_hdf5(fuzz_cases: int, tmp_path: Path) -> None:
    """Structural edits of a D4RL file (keys, dtypes, shapes, values, groups) and raw
    truncation; byte flips inside HDF5 metadata are left out (the C library's own robustness,
    not ours)."""
    seed_bytes = _d4rl_bytes(tmp_path / "seed.hdf5")

    def check(data: bytes, folder: Path, i: int) -> None:
        path = folder / "f.hdf5"
        rng = np.random.default_rng([7, i])
        if i % 5 == 4:
            path.write_bytes(seed_bytes[: int(rng.integers(0, len(seed_bytes)))])
        else:
            path.write_bytes(seed_bytes)
            with h5py.File(path, "a") as f:
                for _ in range(int(rng.integers(1, 3))):
                    key = int(rng.integers(0, len(_H5_EDITS)))
                    try:
                        _H5_EDITS[key](f, rng)
                    except (KeyError, TypeError, ValueError, IndexError):
                        pass  # an edit that does not apply after an earlier one (test side)
        ep = sources.read_d4rl_hdf5(path)
        ep.check_spaces(_OBS, _ACT, box_tolerance=1e-3)
        _valid(ep)

    fuzz("d4rl hdf5", fuzz_cases, b"", False, check, tmp_path)


def test_fuzz_minari(fuzz_cases: int, tmp_path: Path) -> None:
    ep = fake_set(200, 4)
    data = write_minari(ep, "fuzz/set-v0", tmp_path / "store", observation_space=_OBS,
                        action_space=_ACT)  # fmt: skip
    meta = (data / "metadata.json").read_bytes()

    def check(mutated: bytes, folder: Path, i: int) -> None:
        shutil.copytree(data, folder / "data")
        (folder / "data" / "metadata.json").write_bytes(mutated)
        _valid(read_minari_data(folder / "data"))

    fuzz("minari metadata", fuzz_cases, meta, True, check, tmp_path)


def _dqn(folder: Path, size: int = 300) -> None:
    rng = np.random.default_rng(0)
    arrays = {
        "observation": rng.integers(0, 256, (size, 84, 84), dtype=np.uint8),
        "action": rng.integers(0, 4, size).astype(np.int32),
        "reward": rng.integers(0, 2, size).astype(np.float32),
        "terminal": (np.arange(size) % 30 == 29).astype(np.uint8),
    }
    folder.mkdir(parents=True, exist_ok=True)
    for name, arr in arrays.items():
        buf = io.BytesIO()
        np.save(buf, arr)
        (folder / f"$store$_{name}_ckpt.0.gz").write_bytes(gzip.compress(buf.getvalue(), 1))


def test_fuzz_dqn_replay(fuzz_cases: int, tmp_path: Path) -> None:
    seed = tmp_path / "seed"
    _dqn(seed)
    names = sorted(p.name for p in seed.iterdir())

    def check(_: bytes, folder: Path, i: int) -> None:
        shutil.copytree(seed, folder / "replay_logs")
        rng = np.random.default_rng([11, i])
        name = names[int(rng.integers(0, len(names)))]
        path = folder / "replay_logs" / name
        raw = gzip.decompress(path.read_bytes())
        # Half the cases mutate the compressed bytes, half the .npy inside (its header too).
        if i % 2:
            path.write_bytes(mutate(path.read_bytes(), rng, False))
        else:
            path.write_bytes(gzip.compress(mutate(raw, rng, False), 1))
        ep = sources.read_dqn_replay(folder, n_steps=100, seed=0, num_buffers=1,
                                     trajectories_per_buffer=1)  # fmt: skip
        _valid(ep)

    fuzz("dqn replay", fuzz_cases, b"", False, check, tmp_path)


def test_fuzz_policy_files(fuzz_cases: int, tmp_path: Path) -> None:
    src = policy.resolve_policy("hopper-medium")
    meta, weights = src.read_bytes(), src.with_suffix(".safetensors").read_bytes()

    def check(mutated: bytes, folder: Path, i: int) -> None:
        rng = np.random.default_rng([13, i])
        if i % 3 == 2:  # the weights (their sha256 is in the JSON)
            (folder / "p.json").write_bytes(meta)
            (folder / "p.safetensors").write_bytes(mutate(weights, rng, False))
        else:
            (folder / "p.json").write_bytes(mutated)
            (folder / "p.safetensors").write_bytes(weights)
        pol = policy.load_policy(folder / "p.json")
        act = pol.act(np.zeros((2, *pol.spec.obs_shape), np.float32), np.random.default_rng(0))
        assert np.isfinite(act).all()

    fuzz("policy json/safetensors", fuzz_cases, meta, True, check, tmp_path)


# ---------------------------------------------------------------------------- checkpoints
def test_fuzz_checkpoints(fuzz_cases: int, tmp_path: Path) -> None:
    """Mutations of every file of a checkpoint, then the resume path (latest.json, manifest,
    trainer state, weights): refused with one line, or loaded bit-identical to the original."""
    episodes = hopper_episodes()
    run = tmp_path / "seed-run"
    cfg = TrainConfig(steps=5, eval_every=0, eval_episodes=1, log_every=5, checkpoint_every=5,
                      eval_max_episode_steps=5)  # fmt: skip
    agent = make_agent("dt", TASK, episodes, 0, TINY)
    train(agent, episodes, TASK, cfg, run, progress=False)
    want = {k: v.clone() for k, v in agent.state_dict().items()}
    ckpt = run / "checkpoints" / "step_00000005"
    files = ["checkpoints/latest.json", *(f"checkpoints/step_00000005/{p.name}"
                                          for p in sorted(ckpt.iterdir()))]  # fmt: skip
    fresh = make_agent("dt", TASK, episodes, 1, TINY)

    def check(_: bytes, folder: Path, i: int) -> None:
        rng = np.random.default_rng([17, i])
        shutil.copytree(run, folder / "run")
        name = files[int(rng.integers(0, len(files)))]
        path = folder / "run" / name
        path.write_bytes(mutate(path.read_bytes(), rng, name.endswith(".json")))
        found = latest(folder / "run")
        assert found is not None
        step, where = found
        load_trainer_state(where / "trainer.pt", step)
        try:
            fresh.load(where / "agent")
        except (ValueError, KeyError, TypeError) as exc:  # what train() turns into one line
            raise BenchError(f"does not load: {type(exc).__name__}") from None
        got = fresh.state_dict()
        assert all(torch.equal(got[k], want[k]) for k in want), f"{name}: other weights loaded"

    fuzz("checkpoints", fuzz_cases, b"", False, check, tmp_path)


# ---------------------------------------------------------------------------- results
def test_fuzz_results_lines(fuzz_cases: int, tmp_path: Path) -> None:
    from pldt_bench.evaluation import EvalResult

    rf = RunFile(tmp_path / "seed" / "s" / "dt" / "hopper-medium" / "seed0.jsonl")
    rf.write_header({"suite": "s", "run": "dt/hopper-medium/seed0", "config_hash": "sha256:x"})
    for step in (10, 20, 30):
        result = EvalResult(task_id="hopper-medium", returns=np.array([1.0 * step, 2.0]),
                            lengths=np.array([5, 6]),
                            normalized=np.array([0.5, 0.7]), seed=0, target_return=None,
                            env_steps=11, wall_time=0.1)  # fmt: skip
        rf.write_eval(eval_record(
            suite="s", key="dt/hopper-medium/seed0", agent="dt", task="hopper-medium",
            reward_interval=None, seed=0, step=step, steps=30, result=result,
            train_wall_time=1.0, dataset_checksum="sha256:y", config_hash="sha256:x",
            versions={}, git_revision=None, time="t",
        ))  # fmt: skip

    def check(mutated: bytes, folder: Path, i: int) -> None:
        path = folder / "s" / "dt" / "hopper-medium" / "seed0.jsonl"
        path.parent.mkdir(parents=True)
        path.write_bytes(mutated)
        store = ResultsStore(folder)
        for rec in store.runs("s", report=False).values():
            for e in rec.evals:
                assert isinstance(e["step"], int) and all(_finite(r) for r in e["returns"])
            assert len({e["step"] for e in rec.evals}) == len(rec.evals)
        store.export_csv("s")

    fuzz("results lines", fuzz_cases, rf.path.read_bytes(), True, check, tmp_path)


def test_the_mutator_is_seeded_and_changes_its_input() -> None:
    data = b'name = "x"\nsteps = 10\n'
    a = [mutate(data, np.random.default_rng([1, i]), True) for i in range(50)]
    b = [mutate(data, np.random.default_rng([1, i]), True) for i in range(50)]
    assert a == b and sum(x != data for x in a) >= 45

"""Hand-made faults (issue 14): every class of silently wrong result and of traceback seen when
the package was tried as a hostile user would, each refused with one line (exit 2 at the CLI)
or tolerated with the right numbers. Each test names the class it covers."""

from __future__ import annotations

import dataclasses
import errno
import gzip
import io
import json
import os
import pickle
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from test_cache import (
    _pin,
    calls,  # noqa: F401  (a fixture)
    fake_set,
)
from test_trainer import TASK, TINY, hopper_episodes

from pldt_bench import io as pio
from pldt_bench.algos.registry import make_agent
from pldt_bench.catalog import load_family_file, read_toml
from pldt_bench.cli import main
from pldt_bench.data import cache, minari_io, policy
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import BenchError, CatalogError, DataError
from pldt_bench.paths import catalog_dir
from pldt_bench.results import ResultsStore, RunFile, read_run
from pldt_bench.training import TrainConfig, train

ROOT = Path(__file__).resolve().parents[1]


def one_line(exc: BaseException) -> str:
    msg = str(exc)
    assert msg and "\n" not in msg and "Traceback" not in msg, msg
    return msg


def cli(*argv: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    rc = main(list(argv))
    err = capsys.readouterr().err
    return rc, err


# ---------------------------------------------------------------------------- catalogues
def _mujoco_copy(tmp_path: Path, old: str, new: str) -> Path:
    text = (catalog_dir("envs") / "mujoco.toml").read_text()
    assert old in text
    path = tmp_path / "mujoco.toml"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ("ref_max = 12135.0", "ref_max = nan", "ref_max"),
        ("rtg_scale = 1000.0", "rtg_scale = inf", "rtg_scale"),
        ("ref_max = 12135.0", "ref_max = 1e400", "ref_max"),  # TOML's inf by overflow
        ("max_episode_steps = 1000", "max_episode_steps = 9223372036854775807", "max_episode"),
    ],
)
def test_non_finite_or_absurd_catalogue_numbers_are_refused(
    tmp_path: Path, old: str, new: str, field: str
) -> None:
    """Silently wrong before: ref_max = nan, rtg_scale = inf and 2^63 were accepted."""
    with pytest.raises(CatalogError) as info:
        load_family_file(_mujoco_copy(tmp_path, old, new))
    assert field in one_line(info.value)


def test_task_ids_are_validated(tmp_path: Path) -> None:
    """Silently wrong before: a task id '..' sent results and run dirs out of their folder; a
    task id '' escaped as Gymnasium's traceback."""
    for bad in ('"../escape"', '""', '"Hopper Medium"', '"' + "a" * 300 + '"'):
        with pytest.raises(CatalogError, match="not a valid id") as info:
            load_family_file(_mujoco_copy(tmp_path, 'id = "halfcheetah-random"', f"id = {bad}"))
        one_line(info.value)


def test_suite_agent_id_with_dotdot_and_overlong_card_are_refused(tmp_path: Path) -> None:
    from pldt_bench.runner.runs import load_suite

    base = 'name = "s"\ntasks = ["hopper-medium"]\n[budget]\nsteps = 10\n[[agent]]\n'
    for body, what in ((f'card = "{"x" * 5000}"', "card"), ('card = "bc"\nid = ".."', "id")):
        (tmp_path / "s.toml").write_text(base + body + "\n")
        with pytest.raises(BenchError, match=what) as info:
            load_suite(tmp_path / "s.toml")
        one_line(info.value)
    (tmp_path / "s.toml").write_text(base + 'card = "bc"\n[budget]\n')
    (tmp_path / "s.toml").write_text(
        base.replace("steps = 10", "steps = 9223372036854775807") + 'card = "bc"\n'
    )
    with pytest.raises(CatalogError, match="impossible"):
        load_suite(tmp_path / "s.toml")


def test_invalid_utf8_toml_is_one_line(tmp_path: Path) -> None:
    """Traceback before: UnicodeDecodeError escaped from every catalogue, card and suite."""
    path = tmp_path / "bad.toml"
    path.write_bytes(b'name = "x"\n# caf\xe9\n')
    with pytest.raises(CatalogError, match="line 2 is not valid UTF-8") as info:
        read_toml(path)
    one_line(info.value)


def test_a_utf8_byte_order_mark_is_read_past(tmp_path: Path) -> None:
    """It was "malformed TOML (Invalid statement at line 1, column 1)", a line that looks
    fine in every editor."""
    path = tmp_path / "bom.toml"
    path.write_bytes(b'\xef\xbb\xbfname = "x"\n')
    assert read_toml(path) == {"name": "x"}


def test_invalid_utf8_in_envs_at_import_and_cli(tmp_path: Path) -> None:
    """Traceback before: a non-UTF-8 envs/*.toml crashed `import pldt_bench` itself."""
    for name in ("envs", "datasets", "agents", "suites"):
        shutil.copytree(catalog_dir(name), tmp_path / name)
    (tmp_path / "envs" / "mujoco.toml").write_bytes(
        (tmp_path / "envs" / "mujoco.toml").read_bytes() + b"\n# \xff\xfe\n"
    )
    env = {**os.environ, "PLDT_BENCH_CATALOG": str(tmp_path)}
    code = "import pldt_bench; from pldt_bench.cli import main; raise SystemExit(main(['tasks']))"
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "mujoco.toml: line" in lines[0] and "UTF-8" in lines[0]


# ---------------------------------------------------------------------------- datasets
@pytest.mark.usefixtures("calls")
def test_other_data_under_a_dataset_id_is_refused() -> None:
    """Silently wrong before: a valid npz of other data, with the header's metadata of the
    right one (its recorded checksum = the card's pin), trained and `datasets build` said
    'as the card pins'."""
    ep = cache.build_dataset("hopper-medium-v0", progress=False)
    npz = cache.dataset_dir("hopper-medium-v0") / "episodes.npz"
    shutil.rmtree(cache.dataset_dir("hopper-medium-v0") / "data")
    other = dataclasses.replace(fake_set(600, 7), metadata=ep.metadata)
    other.save_npz(npz, compress=False)
    with pytest.raises(DataError, match="provenance records") as info:
        cache.load_dataset("hopper-medium-v0", progress=False)
    one_line(info.value)
    # The same file filed under another dataset's id.
    ep2 = cache.build_dataset("hopper-random-v0", progress=False)
    shutil.rmtree(cache.dataset_dir("hopper-random-v0") / "data")
    dataclasses.replace(ep2, metadata={**ep2.metadata, "dataset_id": "walker2d-medium-v0"}
                        ).save_npz(cache.dataset_dir("hopper-random-v0") / "episodes.npz")  # fmt: skip
    with pytest.raises(DataError, match="holds dataset 'walker2d-medium-v0'"):
        cache.load_dataset("hopper-random-v0", progress=False)


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04trunc", b"garbage" * 10, b"\x93NUMPY"])
@pytest.mark.usefixtures("calls")
def test_empty_or_truncated_npz_is_one_line(content: bytes) -> None:
    """Traceback before: EOFError / BadZipFile in verify, load, build and show."""
    cache.build_dataset("hopper-medium-v0", progress=False)
    d = cache.dataset_dir("hopper-medium-v0")
    shutil.rmtree(d / "data")
    (d / "episodes.npz").write_bytes(content)
    for call in (lambda: cache.load_dataset("hopper-medium-v0", progress=False),
                 lambda: cache.verify("hopper-medium-v0"),
                 lambda: cache.build_dataset("hopper-medium-v0", progress=False),
                 lambda: cache.entry_info("hopper-medium-v0")):  # fmt: skip
        with pytest.raises(DataError) as info:
            call()
        one_line(info.value)


def _d4rl(path: Path, n: int = 100, **over: np.ndarray) -> Path:
    rng = np.random.default_rng(0)
    arrays = {
        "observations": rng.standard_normal((n, 11)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
        "rewards": rng.uniform(0, 1, n).astype(np.float32),
        "terminals": np.zeros(n, bool), "timeouts": (np.arange(n) % 50 == 49),
    }  # fmt: skip
    arrays.update(over)
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f[k] = v
    return path


@pytest.mark.parametrize(
    ("over", "match"),
    [
        ({"observations": np.ones((100, 11)) * (1 + 2j)}, "complex numbers"),
        ({"observations": np.array([b"x"] * 100)}, "byte strings"),
        ({"observations": np.float32(3.0)}, "shape"),
        ({"terminals": np.full(100, 0.5)}, "not 0/1"),
        ({"actions": np.full((100, 3), 7.0, np.float32)}, "100 of 100 actions lie outside"),
    ],
)
@pytest.mark.usefixtures("calls")
def test_d4rl_import_is_checked_against_the_task(
    tmp_path: Path,
    over: dict,
    match: str,
) -> None:
    """Silently wrong before: complex observations (imaginary part dropped), float terminals
    (0.5: every step an episode end), actions far outside the box; tracebacks for byte-string or
    scalar observations."""
    path = _d4rl(tmp_path / "f.hdf5", **over)
    with pytest.raises(DataError, match=match) as info:
        cache.import_dataset("hopper-medium", d4rl=path, progress=False)
    one_line(info.value)
    assert not cache.is_built("hopper-medium-v0")


@pytest.mark.usefixtures("calls")
def test_actions_rounding_outside_the_box_are_accepted(tmp_path: Path) -> None:
    acts = np.random.default_rng(1).uniform(-1, 1, (100, 3)).astype(np.float32)
    acts[0, 0] = 1.0001  # a D4RL file's rounding: inside the tolerance
    ep = cache.import_dataset("hopper-medium", d4rl=_d4rl(tmp_path / "f.hdf5", actions=acts),
                              progress=False)  # fmt: skip
    assert ep.n_steps == 100


@pytest.mark.usefixtures("calls")
def test_verify_and_show_keep_imported_data_apart_from_the_card(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Silently wrong before: `datasets verify` said 'matches the card' for imported data whose
    checksum differs from the card's pin; `show` mixed the card's size with the import's."""
    _pin(monkeypatch, "hopper-medium-v0", "sha256:" + "0" * 64)
    cache.import_dataset("hopper-medium", d4rl=_d4rl(tmp_path / "f.hdf5"), progress=False)
    assert main(["datasets", "verify", "hopper-medium-v0"]) == 0
    out = capsys.readouterr().out
    assert "matches the card" not in out and "NOT the card's pinned" in out
    assert main(["datasets", "show", "hopper-medium"]) == 0
    out = capsys.readouterr().out
    assert "NOT the imported data" in out and "100 steps in 2 episodes" in out
    assert "(imported: import:d4rl)" in out and "(NOT the card's pin)" in out


def test_one_damaged_cache_entry_does_not_hide_the_others_from_datasets_list(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`datasets list` stopped at the first damaged entry (rc 2, the other 40 unlisted): it is
    now one row saying so, with the command that rebuilds it."""
    entry = cache.dataset_dir("hopper-medium-v0")
    entry.mkdir(parents=True)
    (entry / "episodes.npz").write_bytes(b"PK\x03\x04 cut short")
    assert main(["datasets", "list"]) == 0
    rows = capsys.readouterr().out.splitlines()
    row = next(r for r in rows if r.startswith("hopper-medium-v0 "))
    assert "unreadable (" in row and "datasets build hopper-medium-v0 --force" in row, row
    assert any(r.startswith("walker2d-medium-v0 ") for r in rows)
    assert main(["datasets", "list", "--json"]) == 0
    listed = {r["id"]: r["status"] for r in json.loads(capsys.readouterr().out)}
    assert listed["hopper-medium-v0"].startswith("unreadable") and len(listed) > 30


def test_a_dry_run_names_a_damaged_dataset_instead_of_calling_it_built(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from test_runner import tiny_suite

    path = tiny_suite(tmp_path / "s")
    path.write_text(path.read_text().replace('dataset_file = "tiny.npz"', ""))  # the cache's data
    entry = cache.dataset_dir("hopper-medium-v0")
    entry.mkdir(parents=True)
    (entry / "episodes.npz").write_bytes(b"PK\x03\x04 cut short")
    args = ["run", str(path), "--dry-run", "--results", str(tmp_path / "r")]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "datasets: hopper-medium-v0 (unreadable: " in out, out
    assert "`pldt-bench datasets build hopper-medium-v0 --force` rebuilds it" in out


def test_minari_metadata_not_utf8_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "metadata.json").write_bytes(b'{"total_steps": 1, "x": "\xff"}')
    with pytest.raises(DataError, match="not UTF-8") as info:
        minari_io.read_minari_data(tmp_path)
    one_line(info.value)


def test_policy_format_version_not_an_integer_is_one_line(tmp_path: Path) -> None:
    src = policy.resolve_policy("hopper-medium")
    meta = json.loads(src.read_text())
    for bad in ("1", [1], 1.5, None):
        meta["format_version"] = bad
        (tmp_path / "p.json").write_text(json.dumps(meta))
        shutil.copy(src.with_suffix(".safetensors"), tmp_path / "p.safetensors")
        with pytest.raises(DataError, match="format_version") as info:
            policy.load_policy(tmp_path / "p.json")
        one_line(info.value)


def test_dqn_replay_truncated_gz_is_one_line(tmp_path: Path) -> None:
    from pldt_bench.data.sources import read_dqn_replay

    logs = tmp_path / "replay_logs"
    logs.mkdir()
    for name in ("observation", "action", "reward", "terminal"):
        buf = io.BytesIO()
        np.save(buf, np.zeros((20, 84, 84) if name == "observation" else 20, np.uint8))
        data = gzip.compress(buf.getvalue())
        (logs / f"$store$_{name}_ckpt.0.gz").write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError) as info:
        read_dqn_replay(tmp_path, n_steps=10, seed=0)
    one_line(info.value)


# ---------------------------------------------------------------------------- checkpoints
@pytest.fixture(scope="module")
def episodes() -> EpisodeSet:
    return hopper_episodes()


def _cfg(steps: int) -> TrainConfig:
    return TrainConfig(steps=steps, eval_every=0, eval_episodes=1, log_every=5,
                       checkpoint_every=5, eval_max_episode_steps=10, keep_checkpoints=3)  # fmt: skip


def _trained(episodes: EpisodeSet, run: Path, steps: int = 10) -> None:
    train(make_agent("dt", TASK, episodes, 0, TINY), episodes, TASK, _cfg(steps), run,
          progress=False)  # fmt: skip


def _resume(episodes: EpisodeSet, run: Path, steps: int = 15) -> None:
    train(make_agent("dt", TASK, episodes, 0, TINY), episodes, TASK, _cfg(steps), run,
          progress=False)  # fmt: skip


def _flip(path: Path, at: int | None = None) -> None:
    data = bytearray(path.read_bytes())
    i = len(data) // 2 if at is None else at
    data[i] ^= 0x01
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("target", ["trainer.pt", "agent.safetensors", "agent.json"])
def test_bit_flipped_checkpoint_is_refused_on_resume(
    episodes: EpisodeSet, tmp_path: Path, target: str
) -> None:
    """Silently wrong before: a resume from a bit-flipped trainer.pt or agent.safetensors went
    ahead with other numbers."""
    run = tmp_path / "run"
    _trained(episodes, run)
    _flip(
        run / "checkpoints" / "step_00000010" / target, at=-40 if target == "agent.json" else None
    )
    with pytest.raises(BenchError, match="differs from its sha256") as info:
        _resume(episodes, run)
    msg = one_line(info.value)
    assert "step_00000005" in msg  # the fix: the previous checkpoint, or start over (`run` and
    # `evaluate` have no --no-resume: the fix that works for them all is deleting the run dir)
    assert msg.endswith(
        f"start the run over: delete {run} (`pldt-bench train` also takes --no-resume)"
    )


def test_latest_json_naming_the_wrong_step_is_refused(episodes: EpisodeSet, tmp_path: Path) -> None:
    run = tmp_path / "run"
    _trained(episodes, run)
    pointer = run / "checkpoints" / "latest.json"
    latest = json.loads(pointer.read_text())
    pointer.write_text(json.dumps({**latest, "step": 5}))  # step 5, folder step_10
    with pytest.raises(BenchError, match="names step 5 but folder"):
        _resume(episodes, run)
    pointer.write_text(json.dumps({"step": 5, "dir": "step_00000005",
                                   "manifest": latest["manifest"]}))  # fmt: skip
    with pytest.raises(BenchError, match=r"not the one latest\.json names"):
        _resume(episodes, run)


@pytest.mark.parametrize(
    "content",
    [b"", b"garbage" * 20, pickle.dumps({"format": "pldt-bench-trainer"}), "incomplete"],
)
def test_corrupt_trainer_pt_is_one_line(
    episodes: EpisodeSet, tmp_path: Path, content: bytes | str
) -> None:
    """Traceback before: empty (crashed inside the error handler), garbage, pickled or
    incomplete trainer.pt."""
    run = tmp_path / "run"
    _trained(episodes, run)
    ckpt = run / "checkpoints" / "step_00000010"
    if content == "incomplete":
        buf = io.BytesIO()
        torch.save({"format": "pldt-bench-trainer", "format_version": 1, "step": 10}, buf)
        content = buf.getvalue()
    assert isinstance(content, bytes)
    (ckpt / "trainer.pt").write_bytes(content)
    (ckpt / "manifest.json").unlink(missing_ok=True)  # the loader itself meets it, not the manifest
    pointer = run / "checkpoints" / "latest.json"
    pointer.write_text(json.dumps({"step": 10, "dir": "step_00000010"}))
    with pytest.raises(BenchError) as info:
        _resume(episodes, run)
    one_line(info.value)


@pytest.mark.parametrize("name", ["run.json", "result.json", "metrics.csv", "latest.json"])
def test_corrupt_run_files_are_one_line_or_repaired(
    episodes: EpisodeSet, tmp_path: Path, name: str
) -> None:
    """Traceback before: corrupt run.json, result.json, metrics.csv."""
    run = tmp_path / "run"
    _trained(episodes, run)
    path = run / "checkpoints" / name if name == "latest.json" else run / name
    path.write_bytes(b"\xff\xfe{not json,,\n\x00")
    try:
        _resume(episodes, run, steps=10 if name == "result.json" else 15)
    except BenchError as exc:
        assert name in one_line(exc)
    else:  # result.json and metrics.csv are rebuilt from what the run holds
        assert name in ("result.json", "metrics.csv")
        if name == "result.json":
            assert json.loads(path.read_text())["steps"] == 10


def test_device_cuda_on_cpu_only_torch_is_one_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    rc, err = cli("train", "--agent", "dt", "--task", "hopper-medium", "--steps", "5", "--device",
                  "cuda", capsys=capsys)  # fmt: skip
    assert rc == 2 and err.count("\n") == 1 and "sees no CUDA GPU" in err


# ---------------------------------------------------------------------------- results store
def _line(step: int, returns: list[float], **kw: object) -> dict:
    return {"suite": "s", "run": "dt/hopper-medium/seed0", "step": step, "steps": 20,
            "returns": returns, "lengths": [5] * len(returns), "normalized": None,
            "score": None, "config_hash": "sha256:x", "dataset_checksum": "sha256:y",
            "time": "t", **kw}  # fmt: skip


def test_conflicting_duplicate_is_an_error_naming_both_lines(tmp_path: Path) -> None:
    """Silently wrong before: a second, different line for the same (run, step) won."""
    rf = RunFile(tmp_path / "s" / "dt" / "hopper-medium" / "seed0.jsonl")
    rf.write_eval(_line(10, [2.25]))
    rf.write_eval(_line(20, [3.0]))
    same = {"format": "pldt-bench-result", "format_version": 1, "kind": "eval",
            **_line(10, [2.25], time="later")}  # fmt: skip
    with open(rf.path, "a") as f:
        f.write(json.dumps(same) + "\n")  # an identical duplicate (a resume's): fine
    assert read_run(rf.path).steps_done == {10, 20}
    with open(rf.path, "a") as f:
        f.write(json.dumps({**same, "returns": [500.6]}) + "\n")
    with pytest.raises(DataError, match="lines 1 and 4 both hold step 10") as info:
        read_run(rf.path)
    one_line(info.value)


def test_stray_copies_and_malformed_lines_are_reported_not_counted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Silently wrong before: a stray copy of a results file counted twice; a line without an
    integer step crashed report, leaderboard and run."""
    store = ResultsStore(tmp_path)
    rf = store.run_file("s", "dt/hopper-medium/seed0")
    rf.write_eval(_line(10, [1.0]))
    rf.write_eval(_line(20, [2.0]))
    base = tmp_path / "s" / "dt" / "hopper-medium"
    shutil.copy(rf.path, base / "seed0 copy.jsonl")
    shutil.copy(rf.path, base / "seed1.jsonl")  # a copy under another run's name
    (tmp_path / "s" / "old").mkdir()
    shutil.copytree(tmp_path / "s" / "dt", tmp_path / "s" / "old" / "dt")
    with open(rf.path, "a") as f:
        bad = {"format": "pldt-bench-result", "kind": "eval", **_line(30, [1.0])}
        f.write(json.dumps({**bad, "step": "30"}) + "\n")
        f.write(json.dumps({**bad, "step": 40, "score": float("nan")}) + "\n")
        f.write("{torn\n")
    assert store.count("s") == 2
    err = capsys.readouterr().err
    assert "seed0 copy.jsonl: not a run file" in err and "old/dt" in err
    assert f"{rf.path}:3: its 'step' is '30'" in err and f"{rf.path}:4: its 'score'" in err
    assert f"{rf.path}:5: not valid JSON" in err
    assert "seed1.jsonl:1: a line of run 'dt/hopper-medium/seed0'" in err


# ---------------------------------------------------------------------------- disks
def _root() -> bool:
    return hasattr(os, "geteuid") and os.geteuid() == 0


def test_atomic_write_cleanup_never_hides_the_real_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Traceback before: atomic_write's clean-up error replaced the real one."""

    def full(src: object, dst: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device", str(dst))

    def unlink(self: Path, missing_ok: bool = False) -> None:
        raise PermissionError(errno.EACCES, "cleanup failed")

    monkeypatch.setattr(os, "replace", full)
    monkeypatch.setattr(Path, "unlink", unlink)
    with pytest.raises(OSError) as info:
        pio.atomic_write_text(tmp_path / "x.txt", "hello")
    assert info.value.errno == errno.ENOSPC
    err = pio.disk_error(info.value, tmp_path)
    assert err is not None and "the disk is full" in one_line(err) and str(tmp_path) in str(err)


def test_a_disk_fault_names_the_way_out_for_its_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Under PLDT_BENCH_HOME the fix is another home; a folder the user chose (--out, --results)
    is fixed by the option that chose it, which PLDT_BENCH_HOME does not move."""
    monkeypatch.setenv("PLDT_BENCH_HOME", str(tmp_path / "home"))
    option = "give the command a writable folder with its output option (--out, --results, "
    for code in (errno.ENOSPC, errno.EROFS, errno.EACCES):
        err = OSError(code, os.strerror(code))
        inside = str(pio.disk_error(err, tmp_path / "home" / "runs"))
        chosen = str(pio.disk_error(err, Path("/srv/no-such-mount/report")))
        temporary = str(pio.disk_error(err, tmp_path / "report"))  # under the temp folder
        assert "PLDT_BENCH_HOME" in inside and "--out" not in inside
        assert option in chosen and "PLDT_BENCH_HOME" not in chosen and "TMPDIR" not in chosen
        assert option in temporary and temporary.endswith("or point TMPDIR at one for its "
                                                          "temporary files")  # fmt: skip


def _readonly(path: Path) -> None:
    path.mkdir(parents=True, exist_ok=True)
    path.chmod(0o555)
    probe = path / "probe"
    try:
        probe.write_text("x")
    except OSError:
        return
    probe.unlink()
    path.chmod(0o755)
    pytest.skip("running as root: chmod does not stop writes (the tmpfs test covers EROFS)")


def test_read_only_folders_are_refused_up_front(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    home = tmp_path / "home"
    _readonly(home)
    monkeypatch.setenv("PLDT_BENCH_HOME", str(home))
    with pytest.raises(BenchError, match="permission denied") as info:
        pio.check_writable(home / "datasets")
    one_line(info.value)
    t0 = time.perf_counter()
    rc, err = cli("datasets", "build", "hopper-random-v0", "--quiet", capsys=capsys)
    assert rc == 2 and err.count("\n") == 1 and str(home) in err
    assert time.perf_counter() - t0 < 10  # refused before the generation, not after it


def _mount_tmpfs(path: Path, size: str, ro: bool = False) -> bool:
    if not _root() or shutil.which("mount") is None:
        return False
    path.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if ro else "")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)],
                          capture_output=True)  # fmt: skip
    return done.returncode == 0


@pytest.fixture
def tiny_disk(tmp_path: Path):
    mnt = tmp_path / "disk"
    if not _mount_tmpfs(mnt, "2m"):
        pytest.skip("cannot mount a tmpfs here (needs root and CAP_SYS_ADMIN)")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.usefixtures("calls")
def test_full_disk_is_one_line_and_leaves_nothing(
    tiny_disk: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Traceback before: thousands of h5py error lines, a segfault in minari's writer and a
    staging folder left behind. Now: refused before writing (the size is known), and a write
    that still fills the disk is one line with its staging swept."""
    monkeypatch.setenv("PLDT_BENCH_HOME", str(tiny_disk))
    small = dataclasses.replace(cache.dataset_registry()["hopper-medium-v0"], n_steps=200_000)
    cards = dict(cache.dataset_registry().cards, **{"hopper-medium-v0": small})
    from pldt_bench.catalog.datasets import DatasetRegistry

    monkeypatch.setattr(cache, "dataset_registry",
                        lambda: DatasetRegistry(__import__("types").MappingProxyType(cards)))  # fmt: skip
    monkeypatch.setattr(cache, "_generate", lambda spec, task, progress: fake_set(20_000, 1))
    with pytest.raises(BenchError, match="needs about") as info:
        cache.build_dataset("hopper-medium-v0", progress=False)
    one_line(info.value)
    # A write that fills the disk (the free-space estimate let it through).
    monkeypatch.setattr(cache, "check_free_space", lambda *a, **k: None)
    monkeypatch.setattr(cache, "_check_space_for", lambda *a, **k: None)
    (tiny_disk / "datasets").mkdir(exist_ok=True)
    rc, err = cli("datasets", "build", "hopper-medium-v0", "--quiet", capsys=capsys)
    assert rc == 2 and err.count("\n") == 1 and "the disk is full" in err, err
    assert [p.name for p in (tiny_disk / "datasets").iterdir()] == []  # nothing half-written


@pytest.mark.usefixtures("calls")
def test_read_only_file_system_is_one_line(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Traceback before: a read-only home or results folder in build (after the whole
    generation), train, report and leaderboard."""
    mnt = tmp_path / "ro"
    if not _mount_tmpfs(mnt, "8m"):
        pytest.skip("cannot mount a tmpfs here (needs root and CAP_SYS_ADMIN)")
    try:
        shutil.copytree(ROOT / "results" / "quick", mnt / "results" / "quick")
        if subprocess.run(["mount", "-o", "remount,ro", str(mnt)]).returncode != 0:
            pytest.skip("cannot remount the tmpfs read-only")
        monkeypatch.setenv("PLDT_BENCH_HOME", str(mnt / "home"))
        results = str(mnt / "results")
        for argv in (["datasets", "build", "hopper-medium-v0", "--quiet"],
                     ["train", "--agent", "bc", "--task", "hopper-medium", "--steps", "5"],
                     ["report", "quick", "--results", results],
                     ["leaderboard", "quick", "--results", results]):  # fmt: skip
            rc, err = cli(*argv, capsys=capsys)
            assert rc == 2 and err.count("\n") == 1 and "read-only" in err, (argv, err)
            assert str(mnt) in err
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


# ---------------------------------------------------------------------------- cheap checks
def test_cheap_checks_run_before_the_dataset(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before: an unknown card hyperparameter was reported after a 171 s build, and a
    continuous-only agent on Atari was still building after 7 minutes. Now both are refused
    before any data is touched, in seconds from an empty home."""
    from pldt_bench.data import training_set

    def no_data(*a: object, **k: object) -> None:
        raise AssertionError("the dataset was loaded before the cheap checks")

    monkeypatch.setattr(training_set, "load_training_set", no_data)
    card = (ROOT / "examples" / "my_agent" / "my_agent.toml").read_text()
    shutil.copy(ROOT / "examples" / "my_agent" / "my_agent.py", tmp_path / "my_agent.py")
    atari = card.replace('"adroit"]', '"adroit", "atari"]')
    (tmp_path / "atari.toml").write_text(atari)
    (tmp_path / "bad.toml").write_text(card.replace("hidden = 64", "hidden = 64\nnot_a_param = 3"))
    for toml, task, match in (("bad.toml", "hopper-medium", "unknown hyperparameter"),
                              ("atari.toml", "breakout-mixed", "no discrete-action variant")):  # fmt: skip
        t0 = time.perf_counter()
        rc, err = cli("train", "--agent", str(tmp_path / toml), "--task", task, "--steps", "5",
                      "--run-dir", str(tmp_path / "run"), capsys=capsys)  # fmt: skip
        took = time.perf_counter() - t0
        assert rc == 2 and err.count("\n") == 1 and match in err, err
        # "before the dataset" is what no_data pins; the time is printed, not asserted (shared cores)
        print(f"{toml} on {task}: refused in {took:.2f} s in-process")


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "9223372036854775807"])
def test_a_non_finite_or_absurd_hyperparameter_is_refused(tmp_path: Path, value: str) -> None:
    """lr = nan or batch_size = 2^63 - 1 in a suite's `set` is one line naming the field, at load."""
    from pldt_bench.runner import load_suite

    field = "batch_size" if value.isdigit() else "lr"
    (tmp_path / "s.toml").write_text(
        f'name = "s"\ntasks = ["hopper-medium"]\nseeds = [0]\n[[agent]]\ncard = "bc"\n'
        f"set = {{ {field} = {value} }}\n"
    )
    with pytest.raises(BenchError, match=f"hyperparameter '{field}'"):
        load_suite(tmp_path / "s.toml")


def test_agents_with_a_catalogue_that_holds_none_says_where_it_looked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """`PLDT_BENCH_CATALOG=/nonexistent pldt-bench agents` printed "0 agents", rc 0."""
    monkeypatch.setenv("PLDT_BENCH_CATALOG", str(tmp_path / "nowhere"))
    assert main(["agents"]) == 2
    err = capsys.readouterr().err
    assert f"no agent cards (*.toml) found in {tmp_path}/nowhere/agents" in err, err

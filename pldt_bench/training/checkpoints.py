"""Checkpoint I/O of the trainer: what a ``checkpoints/step_N/`` folder holds, how it is
written (atomically, manifest last), found (``latest.json``, validated byte for byte) and read
back into an agent, its optimisers, schedulers and random generators.

``trainer.pt`` holds what the weights do not: optimiser and scheduler state dicts, the step,
torch's RNG state, and the generators' states (numpy ``bit_generator.state`` as JSON text,
torch generator states as tensors); it loads with ``torch.load(weights_only=True)``.

The generators are named as the trainer has always named them (the attribute paths from
``{"sampler": ..., "sampler_rng": ..., "agent": ...}``): ``['sampler'].rng``,
``['sampler'].segments.rng`` (PLDT), ``['agent'].gen`` (CQL). :func:`run_generators` builds
those names from ``sampler.generators()`` and ``agent.generators()``, so checkpoints written
before those methods existed still resume.
"""

from __future__ import annotations

import io
import json
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pldt_bench.algos.base import Agent, Sampler
from pldt_bench.errors import BenchError
from pldt_bench.io import (
    atomic_write_bytes,
    atomic_write_text,
    disk_error,
    read_json,
    sha256_bytes,
    sha256_file,
)

TRAINER_FORMAT = 1
MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = 1

Generators = Mapping[str, np.random.Generator | torch.Generator]
"""Random generators by checkpoint name (``['sampler'].rng``)."""


# ---------------------------------------------------------------------------- generators
def run_generators(agent: Agent, sampler: Sampler, sampler_rng: np.random.Generator) -> Generators:
    """Every generator a run draws from, by its checkpoint name, each object once: the
    sampler's (``['sampler'].<path>``), the rng the trainer gave the sampler if the sampler
    does not list it (``['sampler_rng']``), the agent's own (``['agent'].<path>``)."""
    named = [
        *((f"['sampler'].{k}", g) for k, g in sampler.generators().items()),
        ("['sampler_rng']", sampler_rng),
        *((f"['agent'].{k}", g) for k, g in agent.generators().items()),
    ]
    found: dict[str, np.random.Generator | torch.Generator] = {}
    seen: set[int] = set()
    for name, g in named:
        if not isinstance(g, np.random.Generator | torch.Generator):
            raise BenchError(
                f"agent {agent.name!r}: generators() must give numpy Generators or "
                f"torch.Generators; {name} is a {type(g).__name__}"
            )
        if id(g) not in seen:
            seen.add(id(g))
            found[name] = g
    return found


def _generator_states(gens: Generators) -> tuple[str, dict[str, torch.Tensor]]:
    numpy_states = {
        k: g.bit_generator.state for k, g in gens.items() if isinstance(g, np.random.Generator)
    }
    torch_states = {k: g.get_state() for k, g in gens.items() if isinstance(g, torch.Generator)}
    return json.dumps(numpy_states), torch_states


def _restore_generators(
    gens: Generators, numpy_json: str, torch_states: Mapping[str, Any], where: Path
) -> None:
    numpy_states = json.loads(numpy_json)
    want = {k for k, g in gens.items() if isinstance(g, np.random.Generator)}
    if set(numpy_states) != want or set(torch_states) != set(gens) - want:
        raise BenchError(
            f"{where}: the sampler's random generators differ from the checkpoint's "
            f"(agent code changed?); resume with the same code or {start_over(where.parent.parent)}"
        )
    for k, state in numpy_states.items():
        gen = gens[k]
        assert isinstance(gen, np.random.Generator)
        gen.bit_generator.state = state
    for k, state in torch_states.items():
        gen = gens[k]
        assert isinstance(gen, torch.Generator)
        gen.set_state(state)


# ---------------------------------------------------------------------------- writing
def save_checkpoint(
    agent: Agent,
    optimizers: Mapping[str, torch.optim.Optimizer],
    schedulers: Mapping[str, Any],
    generators: Generators,
    run_dir: Path,
    step: int,
    elapsed: float,
    keep: int,
) -> None:
    """Weights + trainer state into step_N/, then the latest.json pointer, then prune. A write
    that fails (a full disk) removes the unfinished step_N/ and raises one line naming it;
    latest.json still names the previous checkpoint, which a rerun resumes from."""
    ckpt_root = run_dir / "checkpoints"
    name = f"step_{step:08d}"
    folder = ckpt_root / name
    try:
        _write_checkpoint(agent, optimizers, schedulers, generators, folder, step, elapsed)
    except OSError as exc:
        if _pointed_at(ckpt_root) != name:  # never the checkpoint latest.json names
            shutil.rmtree(folder, ignore_errors=True)
        err = disk_error(exc, folder)
        if err is None:
            raise
        raise err from None
    old = sorted(p for p in ckpt_root.glob("step_*") if p.is_dir() and p.name != name)
    for p in old[: max(0, len(old) - (keep - 1))]:
        shutil.rmtree(p, ignore_errors=True)


def _pointed_at(ckpt_root: Path) -> str | None:
    """The folder name latest.json names, or None (absent or unreadable)."""
    try:
        data = json.loads((ckpt_root / "latest.json").read_text("utf-8"))
    except (OSError, ValueError):
        return None
    return data.get("dir") if isinstance(data, dict) else None


def _write_checkpoint(
    agent: Agent,
    optimizers: Mapping[str, torch.optim.Optimizer],
    schedulers: Mapping[str, Any],
    generators: Generators,
    folder: Path,
    step: int,
    elapsed: float,
) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    agent.save(folder / "agent")
    numpy_json, torch_gens = _generator_states(generators)
    state: dict[str, Any] = {
        "format": "pldt-bench-trainer",
        "format_version": TRAINER_FORMAT,
        "step": step,
        "elapsed": elapsed,
        "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
        "schedulers": {k: s.state_dict() for k, s in schedulers.items()},
        "torch_rng": torch.get_rng_state(),
        "numpy_generators": numpy_json,
        "torch_generators": torch_gens,
    }
    if agent.device.type == "cuda":
        state["cuda_rng"] = torch.cuda.get_rng_state(agent.device)  # the loop's device
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(folder / "trainer.pt", buf.getvalue())
    # The manifest is written last: a checkpoint with a manifest was complete, and resume checks
    # every byte against it (a bit flip in the weights would otherwise resume silently).
    files = {p.name: sha256_file(p) for p in sorted(folder.iterdir())
             if p.is_file() and not p.name.startswith(".") and p.name != MANIFEST_FILE}  # fmt: skip
    manifest = json.dumps({"format": "pldt-bench-checkpoint", "format_version": MANIFEST_FORMAT,
                           "step": step, "files": files}, indent=1).encode()  # fmt: skip
    atomic_write_bytes(folder / MANIFEST_FILE, manifest)
    atomic_write_text(
        folder.parent / "latest.json",
        json.dumps({"step": step, "dir": folder.name, "manifest": sha256_bytes(manifest)}),
    )


# ---------------------------------------------------------------------------- finding
def latest(run_dir: Path) -> tuple[int, Path] | None:
    """(step, folder) of the checkpoint latest.json names, validated: the folder is the step's,
    and its manifest (when it has one) matches its files byte for byte."""
    pointer = run_dir / "checkpoints" / "latest.json"
    if not pointer.exists():
        return None
    fix = start_over(run_dir)
    data = read_json(pointer, error=BenchError, fix=fix)
    step = data.get("step") if isinstance(data, dict) else None
    folder = data.get("dir") if isinstance(data, dict) else None
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise BenchError(f"{pointer} is corrupt (no integer 'step'); {fix}")
    if folder != f"step_{step:08d}":
        raise BenchError(
            f"{pointer} names step {step} but folder {folder!r} (expected 'step_{step:08d}'); "
            f"it was edited or is corrupt: {fix}"
        )
    ckpt = run_dir / "checkpoints" / folder
    if not ckpt.is_dir():
        raise BenchError(f"{pointer} names {ckpt}, which does not exist; {fix}")
    manifest = data.get("manifest")
    if manifest is not None or (ckpt / MANIFEST_FILE).exists():
        check_manifest(ckpt, step, manifest if isinstance(manifest, str) else None)
    return step, ckpt


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """Stem of a run's newest weights (``.../step_N/agent``), or None before the first one."""
    found = latest(Path(run_dir))
    return None if found is None else found[1] / "agent"


def _previous_checkpoints(ckpt: Path) -> list[str]:
    return sorted(p.name for p in ckpt.parent.glob("step_*") if p.is_dir() and p.name < ckpt.name)


def start_over(run_dir: Path) -> str:
    """The fix that always works for a run whose checkpoint cannot be used: train it again.
    (`run` and `evaluate` have no --no-resume; `train` has.)"""
    return f"start the run over: delete {run_dir} (`pldt-bench train` also takes --no-resume)"


def corrupt_checkpoint(ckpt: Path, what: str) -> BenchError:
    """The error for a checkpoint that does not load, naming the previous one to fall back on."""
    prev = _previous_checkpoints(ckpt)
    back = (
        f"resume from the previous checkpoint (delete {ckpt} and write "
        f'{{"step": {int(prev[-1][5:])}, "dir": "{prev[-1]}"}} into {ckpt.parent / "latest.json"})'
        " or "
        if prev
        else ""
    )
    return BenchError(
        f"checkpoint {ckpt} is corrupt ({what}); {back}{start_over(ckpt.parent.parent)}"
    )


def check_manifest(ckpt: Path, step: int, manifest_sha: str | None) -> None:
    """Every file of a checkpoint has the sha256 its manifest (written last) records."""
    path = ckpt / MANIFEST_FILE
    try:
        raw = path.read_bytes()
    except OSError:
        raise corrupt_checkpoint(ckpt, f"its {MANIFEST_FILE} is missing") from None
    if manifest_sha is not None and sha256_bytes(raw) != manifest_sha:
        raise corrupt_checkpoint(ckpt, f"{MANIFEST_FILE} is not the one latest.json names")
    try:
        doc = json.loads(raw.decode("utf-8"))
        files = doc["files"]
        ok = doc.get("format") == "pldt-bench-checkpoint" and isinstance(files, dict) and files
    except (ValueError, KeyError, TypeError):
        ok, files = False, {}
    if not ok:
        raise corrupt_checkpoint(ckpt, f"{MANIFEST_FILE} is unreadable")
    if doc.get("step") != step:
        raise corrupt_checkpoint(ckpt, f"its manifest is of step {doc.get('step')!r}, not {step}")
    for name, want in sorted(files.items()):
        f = ckpt / str(name)
        if Path(str(name)).name != name or not f.is_file():
            raise corrupt_checkpoint(ckpt, f"{name} is missing")
        if sha256_file(f) != want:
            raise corrupt_checkpoint(ckpt, f"{name} differs from its sha256 in the manifest")


# ---------------------------------------------------------------------------- reading
_STATE_KEYS = {"step": int, "elapsed": float, "optimizers": dict, "schedulers": dict,
               "torch_rng": torch.Tensor, "numpy_generators": str, "torch_generators": dict}  # fmt: skip


def load_trainer_state(path: Path, step: int | None = None) -> dict[str, Any]:
    """A checkpoint's trainer.pt, checked: ours, not newer than this code, complete, and of
    ``step`` (the one latest.json names) when given."""
    again = start_over(path.parent.parent.parent)  # <run>/checkpoints/step_N/trainer.pt
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise BenchError(
            f"{path} is unreadable ({first}); resume from an earlier checkpoint or {again}"
        ) from None
    if not isinstance(state, dict) or state.get("format") != "pldt-bench-trainer":
        raise BenchError(f"{path} is not a pldt-bench trainer state; {again}")
    if state.get("format_version", 0) > TRAINER_FORMAT:
        raise BenchError(f"{path} was written by a newer pldt-bench; upgrade the package")
    for key, kind in _STATE_KEYS.items():
        value = state.get(key)
        if not isinstance(value, kind) and not (kind is float and isinstance(value, int)):
            raise BenchError(f"{path} is incomplete (no valid {key!r}); {again}")
    if step is not None and state["step"] != step:
        raise BenchError(
            f"{path} is of step {state['step']}, but latest.json names step {step}; the "
            f"checkpoint was mixed up: {again}"
        )
    return state


def restore_checkpoint(
    ckpt_dir: Path,
    step: int,
    agent: Agent,
    optimizers: Mapping[str, torch.optim.Optimizer],
    schedulers: Mapping[str, Any],
    generators: Generators,
) -> float:
    """Load a checkpoint into the run's agent, optimisers, schedulers, generators and torch's
    generators; returns the seconds of training it records."""
    state = load_trainer_state(ckpt_dir / "trainer.pt", step)
    try:
        agent.load(ckpt_dir / "agent")
        for k, opt in optimizers.items():
            opt.load_state_dict(state["optimizers"][k])
        for k, sch in schedulers.items():
            sch.load_state_dict(state["schedulers"][k])
        _restore_generators(
            generators, state["numpy_generators"], state["torch_generators"], ckpt_dir
        )
        torch.set_rng_state(state["torch_rng"])
    except BenchError:
        raise
    except (ValueError, KeyError, TypeError, RuntimeError, IndexError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise corrupt_checkpoint(ckpt_dir, f"it does not load: {first}") from None
    if agent.device.type == "cuda" and "cuda_rng" in state:
        torch.cuda.set_rng_state(state["cuda_rng"], agent.device)
    return float(state["elapsed"])

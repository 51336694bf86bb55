"""Parked zoo runs: a training run's state in portable files, committed so another machine resumes.

A zoo run's local checkpoint (SB3's model zip and replay-buffer pickle, under
``$PLDT_BENCH_HOME/zoo/<run>/``) never leaves the machine that wrote it, and a new machine keeps
only what is committed. Training an expert takes more CPU hours than one session has, so before
a session ends the run is *parked* in the repository::

    datasets/zoo-runs/<run>/
        checkpoint.safetensors   every network (actor, critics and their targets) and every
                                 optimiser moment, float32, no pickle
        checkpoint.json          optimiser settings, SB3 counters, package versions, sha256
        config.json, state.json  the run's settings and progress (evaluations, best, medium)
        eval.csv                 every evaluation so far
        snapshots/               the best and the medium snapshot (BehaviourPolicy files)
        replay/                  recorded transitions, while the run still records (medium-replay)

``pldt-bench policies train ENV ... --resume`` on a machine without the local run *unparks* it:
the networks and optimisers continue exactly where they stopped, but the replay buffer does not
travel (it is up to 1M transitions). The resumed run first refills its buffer by acting with its
own actor and exploration noise for ``REFILL_STEPS`` environment steps (counted as training
steps: they are real interaction), then updates resume. That is the one difference from an
uninterrupted run, and ``state.json`` records every unpark (``unparked``).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pldt_bench.errors import DataError
from pldt_bench.io import jsonable, read_json_object, sha256_file
from pldt_bench.paths import catalog_dir

FORMAT = "pldt-bench-parked-run"
FORMAT_VERSION = 1
REFILL_STEPS = 10_000
"""Environment steps of the run's own noisy actor that refill the buffer after an unpark."""


def parked_dir(run_name: str) -> Path:
    """Where run `run_name` is parked: ``datasets/zoo-runs/<run>/`` of the checkout."""
    return catalog_dir("datasets") / "zoo-runs" / run_name


def _flatten(params: Mapping[str, Mapping[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
    """SB3's ``get_parameters()`` (module and optimiser state dicts) → tensors + JSON."""
    import torch

    tensors: dict[str, torch.Tensor] = {}
    meta: dict[str, Any] = {}
    for name, sd in params.items():
        if "param_groups" in sd and "state" in sd:  # an optimiser
            for idx, slots in sd["state"].items():
                for slot, value in slots.items():
                    t = value if torch.is_tensor(value) else torch.tensor(value)
                    tensors[f"{name}/state/{int(idx)}/{slot}"] = t.detach().clone().contiguous()
            meta[name] = {"kind": "optimizer", "param_groups": jsonable(sd["param_groups"])}
        else:
            for key, value in sd.items():
                tensors[f"{name}/{key}"] = value.detach().clone().contiguous()
            meta[name] = {"kind": "module", "keys": list(sd)}
    return tensors, meta


def _unflatten(tensors: Mapping[str, Any], meta: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for name, m in meta.items():
        if m["kind"] == "module":
            out[name] = {k: tensors[f"{name}/{k}"] for k in m["keys"]}
            continue
        state: dict[int, dict[str, Any]] = {}
        prefix = f"{name}/state/"
        for key, value in tensors.items():
            if key.startswith(prefix):
                idx, slot = key[len(prefix) :].split("/", 1)
                state.setdefault(int(idx), {})[slot] = value
        groups = [dict(g) for g in m["param_groups"]]
        for g in groups:
            if isinstance(g.get("betas"), list):
                g["betas"] = tuple(g["betas"])
        out[name] = {"state": state, "param_groups": groups}
    return out


# Counters SB3 keeps outside the state dicts; restoring them keeps TD3's policy delay, the
# schedules (DQN's ε) and DQN's target-network updates (every target_update_interval calls of
# its _on_step, counted by _n_calls) in step; only those the model has are parked.
_COUNTERS = ("num_timesteps", "_n_updates", "_episode_num", "_n_calls")
# torch variables that are not modules (SAC's entropy coefficient).
_VARIABLES = ("log_ent_coef",)


def model_payload(model: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """Everything needed to continue `model`'s training, as (tensors, JSON metadata)."""
    import stable_baselines3
    import torch

    tensors, meta = _flatten(model.get_parameters())
    variables = {}
    for name in _VARIABLES:
        v = getattr(model, name, None)
        if torch.is_tensor(v):
            tensors[f"variables/{name}"] = v.detach().clone().contiguous()
            variables[name] = list(v.shape)
    info = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "parameters": meta,
        "variables": variables,
        "counters": {c: int(getattr(model, c)) for c in _COUNTERS if hasattr(model, c)},
        "versions": {"stable_baselines3": stable_baselines3.__version__,
                     "torch": torch.__version__},
    }  # fmt: skip
    return tensors, info


def restore_model(model: Any, directory: Path) -> dict[str, Any]:
    """Load a parked checkpoint into a freshly built SB3 `model` (same algorithm and sizes)."""
    import torch
    from safetensors.torch import load_file

    info = read_json_object(directory / "checkpoint.json", fix="park the run again")
    weights = directory / "checkpoint.safetensors"
    if info.get("format") != FORMAT:
        raise DataError(f"{directory}/checkpoint.json is not a parked zoo run; park it again")
    if sha256_file(weights) != info.get("sha256"):
        raise DataError(
            f"{weights} does not match the sha256 in checkpoint.json (truncated or edited?); "
            "restore it with `git checkout -- datasets/zoo-runs` or park the run again"
        )
    tensors = load_file(str(weights))
    try:
        model.set_parameters(_unflatten(tensors, info["parameters"]), exact_match=True)
    except (RuntimeError, ValueError, KeyError) as exc:
        raise DataError(
            f"{directory}: the parked networks do not fit this run's model ({exc}); resume with "
            "the run's original settings (see its config.json)"
        ) from exc
    for name in info.get("variables", {}):
        with torch.no_grad():
            getattr(model, name).copy_(tensors[f"variables/{name}"])
    for c, v in info["counters"].items():
        setattr(model, c, int(v))
    return info


def park(run: Path, state: Mapping[str, Any], model: Any, out: Path | None = None) -> Path:
    """Write run folder `run` (its state and the loaded `model`) to its parked folder.

    Written into ``<out>.tmp`` first and renamed over the previous parked copy, so a crash
    leaves the previous one intact."""
    from safetensors.torch import save_file

    out = out if out is not None else parked_dir(run.name)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "snapshots").mkdir(parents=True)
    tensors, info = model_payload(model)
    save_file(tensors, str(tmp / "checkpoint.safetensors"))
    info["sha256"] = sha256_file(tmp / "checkpoint.safetensors")
    info["parked_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    (tmp / "checkpoint.json").write_text(json.dumps(info, indent=2) + "\n")
    shutil.copyfile(run / "config.json", tmp / "config.json")
    steps = int(model.num_timesteps)
    if (run / "eval.csv").exists():  # the evaluations up to the checkpoint, as in the state
        lines = (run / "eval.csv").read_text().splitlines(keepends=True)
        kept_rows = [ln for ln in lines[1:] if int(ln.split(",", 1)[0]) <= steps]
        (tmp / "eval.csv").write_text("".join(lines[:1] + kept_rows))
    kept = {}
    for key in ("best", "medium"):
        row = state.get(key) or {}
        snap = row.get("snapshot")
        if snap:
            for suffix in (".json", ".safetensors"):
                shutil.copyfile(run / f"{snap}{suffix}", tmp / f"{snap}{suffix}")
            kept[key] = snap
    chunks = list(state.get("replay_chunks", [])) if state.get("recording") else []
    for chunk in chunks:
        (tmp / chunk).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(run / chunk, tmp / chunk)
    ckpt = state.get("checkpoint")
    if state.get("recording") and ckpt and (run / ckpt / "open_episode.npz").exists():
        shutil.copyfile(run / ckpt / "open_episode.npz", tmp / "open_episode.npz")
    parked_state = {
        **state, "checkpoint": None, "replay_chunks": chunks,
        "parked": {"steps": steps, "snapshots": kept,
                   "at": info["parked_at"]},
    }  # fmt: skip
    (tmp / "state.json").write_text(json.dumps(jsonable(parked_state), indent=2) + "\n")
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, out)
    return out


def copy_parked(parked: Path, run: Path) -> dict[str, Any]:
    """Recreate local run folder `run` from a parked copy; returns its state."""
    if not (parked / "state.json").exists():
        raise DataError(f"{parked} holds no parked run (state.json missing)")
    if run.exists():
        raise DataError(f"{run} exists; resume it locally or move it away before unparking")
    tmp = run.with_name(f".{run.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(parked, tmp)
    os.replace(tmp, run)
    return read_json_object(run / "state.json", fix="park the run again")


def refill(model: Any, steps: int, on_step: Any = None) -> None:
    """Act `steps` environment steps with the model's own actor and exploration noise, storing
    them in its replay buffer (no gradient updates); `on_step(obs, action, reward, new_obs,
    done, info)` sees each transition (the recorder)."""
    env = model.env
    if model._last_obs is None:
        model._last_obs = env.reset()
    for _ in range(steps):
        actions, buffer_actions = model._sample_action(0, model.action_noise, env.num_envs)
        new_obs, rewards, dones, infos = env.step(actions)
        model.num_timesteps += env.num_envs
        if on_step is not None:
            on_step(model._last_obs[0], actions[0], float(rewards[0]), new_obs[0],
                    bool(dones[0]), infos[0])  # fmt: skip
        model._store_transition(model.replay_buffer, buffer_actions, new_obs, rewards, dones, infos)
        if model.action_noise is not None and bool(np.any(dones)):
            model.action_noise.reset()


__all__ = ["REFILL_STEPS", "copy_parked", "park", "parked_dir", "refill", "restore_model"]

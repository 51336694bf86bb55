"""The training run's own transitions: recorded in episode form until the medium snapshot, and
exported as the medium-replay dataset (D4RL, Fu et al. 2020, sec. 5: "medium-replay" = the
replay buffer of the run stopped at the medium policy).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import DataError
from pldt_bench.provenance import training_versions
from pldt_bench.zoo.config import JobConfig, job_config, read_json, run_dir
from pldt_bench.zoo.envs import ZooEnv, zoo_env


def _obs32(obs: Any) -> np.ndarray:
    """A copy of one observation; MuJoCo's float64 vectors become float32 (as D4RL stores them)."""
    a = np.asarray(obs)
    return a.astype(np.float32) if a.dtype == np.float64 else a.copy()


class Recorder:
    """Keeps the training run's transitions in episode form (single environment).

    Episode ends come from the environment's own flags as SB3 reports them: a VecEnv "done" with
    ``info["TimeLimit.truncated"]`` is a truncation (timeout), any other done is a termination;
    the observation after the last action is ``info["terminal_observation"]``."""

    def __init__(self) -> None:
        self.obs: list[np.ndarray] = []  # T+1 observations of the open episode (last = current)
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.done: list[dict[str, Any]] = []  # finished episodes not yet written to a chunk

    def step(self, obs: np.ndarray, action: np.ndarray, reward: float, new_obs: np.ndarray,
             done: bool, info: Mapping[str, Any]) -> None:  # fmt: skip
        """Record one transition; obs is the observation the action was taken in."""
        if not self.obs:
            self.obs.append(_obs32(obs))
        self.actions.append(np.array(action, copy=True))
        self.rewards.append(float(reward))
        if done:
            truncated = bool(info.get("TimeLimit.truncated", False))
            self.obs.append(_obs32(info["terminal_observation"]))
            self._close(terminated=not truncated, truncated=truncated)
        else:
            self.obs.append(_obs32(new_obs))

    def _close(self, *, terminated: bool, truncated: bool) -> None:
        if self.actions:
            self.done.append({
                "observations": np.stack(self.obs), "actions": np.stack(self.actions),
                "rewards": np.asarray(self.rewards, np.float32),
                "terminated": terminated, "truncated": truncated,
            })  # fmt: skip
        self.obs, self.actions, self.rewards = [], [], []

    def cut(self) -> None:
        """End the open episode as truncated (end of collection, not a terminal)."""
        self._close(terminated=False, truncated=True)

    def n_steps(self) -> int:
        return sum(len(e["rewards"]) for e in self.done) + len(self.rewards)

    def flush(self, path: Path, metadata: Mapping[str, Any]) -> Path | None:
        """Write finished episodes to an EpisodeSet npz chunk and forget them."""
        if not self.done:
            return None
        EpisodeSet.from_episodes(self.done, metadata=metadata).save_npz(path)
        self.done = []
        return path

    def save_open(self, path: Path) -> None:
        """Store the open episode (to be closed as truncated when the run resumes)."""
        arrays: dict[str, Any] = {}
        if self.actions:
            arrays = {"obs": np.stack(self.obs), "actions": np.stack(self.actions),
                      "rewards": np.asarray(self.rewards, np.float32)}  # fmt: skip
        np.savez(path, **arrays)

    def load_open(self, path: Path) -> None:
        if not path.exists():
            return
        with np.load(path, allow_pickle=False) as z:
            if "obs" in z.files:
                self.obs, self.actions = list(z["obs"]), list(z["actions"])
                self.rewards = [float(r) for r in z["rewards"]]
        self.cut()


def export_replay(
    run: Path,
    state: Mapping[str, Any],
    zenv: ZooEnv,
    cfg: JobConfig,
    out: Path | None = None,
) -> Path:
    """Concatenate the run's replay chunks into ``medium-replay.npz`` (or `out`), an EpisodeSet
    with float32 observations (chunks of early runs hold float64)."""
    fix = "restore the chunk from a copy of the zoo run, or train the run again"
    chunks = [EpisodeSet.load_npz(run / c, fix=fix) for c in state.get("replay_chunks", [])]
    if not chunks:
        raise DataError(f"{run} recorded no transitions; was record_replay off?")
    medium = state.get("medium") or {}
    meta = {
        "source": "pldt-bench zoo: every transition of the training run up to its medium snapshot",
        "env_id": zenv.env_id, "env_kwargs": dict(zenv.env_kwargs), "algorithm": cfg.algorithm,
        "seed": cfg.seed, "run": cfg.run_name, "until_step": medium.get("steps"),
        "medium_snapshot": medium.get("snapshot"), "versions": training_versions(),
    }  # fmt: skip
    es = EpisodeSet.concatenate(chunks, metadata=meta)
    if es.observations.dtype == np.float64:
        es = dataclasses.replace(
            es,
            observations=es.observations.astype(np.float32),
            final_observations=es.final_observations.astype(np.float32),
        )
    return es.save_npz(out if out is not None else run / "medium-replay.npz")


def reexport_replay(run_name: str, out: str | Path | None = None) -> Path:
    """Export a run's medium-replay again (e.g. into ``datasets/replay/``) from its chunks."""
    run = run_dir(run_name)
    cfg_json = read_json(run / "config.json")
    state = read_json(run / "state.json")
    if not state.get("medium"):
        raise DataError(
            f"run {run_name!r} has no medium snapshot yet (best normalised score so far: "
            f"{(state.get('best') or {}).get('normalised')}); resume it until it does"
        )
    zenv = ZooEnv(**cfg_json["zoo_env"]) if "zoo_env" in cfg_json else zoo_env(cfg_json["env"])
    cfg = job_config(cfg_json)
    return export_replay(run, state, zenv, cfg, Path(out) if out is not None else None)


__all__ = ["Recorder", "export_replay", "reexport_replay"]

"""Zoo training jobs: one stable-baselines3 run on one environment, resumable, that exports
behaviour-policy snapshots and records its own transitions (for medium-replay).

The run folder's layout is in :mod:`pldt_bench.zoo.config`. The SB3 checkpoint files (zip,
replay-buffer pickle) are local only: they resume a run on the machine that wrote them and never
cross machines. Everything that leaves the machine is a BehaviourPolicy (safetensors), an
EpisodeSet (npz) or a parked run (:mod:`pldt_bench.zoo.park`: networks and optimisers as
safetensors, committed so another machine resumes the run).

Checkpoints are written every ``checkpoint_every_s`` seconds, at the end and on SIGTERM/SIGINT:
first into ``ckpt-<steps>.tmp/``, renamed when complete, then ``state.json`` is replaced — so a
crash at any moment leaves the previous checkpoint intact. ``--resume`` reloads the last one and
continues to the same step target. A resumed run is not bit-identical to an uninterrupted one
(the environment is reset and re-seeded with ``seed + steps``, the open episode is closed as
truncated, and the step in flight when a stop was requested is lost).

Every ``eval_every`` steps the actor is evaluated (:mod:`pldt_bench.zoo.evaluation`: the one
evaluator, the scores of :mod:`pldt_bench.scoring`) and exported as a snapshot. Quality levels
(D4RL, Fu et al. 2020, sec. 5): the medium snapshot is the first evaluation whose normalised
score reaches ``medium_score`` (a third of expert); the run's transitions up to it are the
medium-replay dataset (:mod:`pldt_bench.zoo.replay`); the expert candidate is the best
evaluation at the end.
"""

from __future__ import annotations

import csv
import dataclasses
import inspect
import os
import shutil
import signal
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

# stable-baselines3 and torch are required dependencies (pyproject), so they are imported here,
# not lazily: this module is the zoo's SB3 training job.
import stable_baselines3 as sb3
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise

from pldt_bench.data.policy import Provenance, from_sb3
from pldt_bench.errors import BenchError, DataError, UnknownIdError
from pldt_bench.provenance import training_versions
from pldt_bench.zoo import park as parking
from pldt_bench.zoo.config import (
    MUTABLE,
    POLICY_KEYS,
    JobConfig,
    initial_state,
    job_config,
    jsonable_config,
    local_run,
    read_json,
    run_dir,
    write_json,
)
from pldt_bench.zoo.envs import ZooEnv, env_factory, zoo_env
from pldt_bench.zoo.evaluation import evaluate
from pldt_bench.zoo.replay import Recorder, export_replay


class Job:
    """A resumable zoo training run (see the module docstring for the folder layout)."""

    def __init__(
        self,
        config: JobConfig,
        *,
        zenv: ZooEnv | None = None,
        log: Callable[[str], None] | None = None,
    ) -> None:
        """`zenv` overrides the catalogue lookup of config.env (tests, custom environments)."""
        config.validate()
        self.config = config
        self.zenv = zenv if zenv is not None else zoo_env(config.env)
        self.dir = run_dir(config.run_name)
        self.log = log or (lambda msg: print(msg, flush=True))
        self.stop_requested = False
        self.state: dict[str, Any] = {}
        self.model: Any = None
        self.recorder = Recorder()

    # ---------------------------------------------------------------- setup
    def _train_env(self) -> Any:
        """The environment SB3 trains in: the task's, with the training wrappers."""
        return env_factory(self.zenv, train=True)()

    def _new_model(self) -> Any:
        hp = self.config.resolved_hyperparameters()
        env = self._train_env()
        kw: dict[str, Any] = {k: v for k, v in hp.items() if k not in POLICY_KEYS}
        kw.setdefault("buffer_size", self.config.total_steps)
        policy_kwargs: dict[str, Any] = {}
        if "net_arch" in hp:
            policy_kwargs["net_arch"] = list(hp["net_arch"])
        if hp.get("fused_adam"):
            policy_kwargs["optimizer_kwargs"] = {"fused": True}
        if "features_dim" in hp:
            if self.config.algorithm != "DQN":
                raise BenchError("features_dim is the size of DQN's CNN features; drop --hp "
                                 "features_dim for SAC/TD3 (their MLP sizes: net_arch)")  # fmt: skip
            policy_kwargs["features_extractor_kwargs"] = {"features_dim": int(hp["features_dim"])}
        if policy_kwargs:
            kw["policy_kwargs"] = policy_kwargs
        if self.config.algorithm == "TD3":
            n = int(np.prod(env.action_space.shape))
            std = float(hp.get("action_noise_std", 0.1))
            kw["action_noise"] = NormalActionNoise(np.zeros(n), std * np.ones(n))
        policy = "CnnPolicy" if self.config.algorithm == "DQN" else "MlpPolicy"
        cls = getattr(sb3, self.config.algorithm)
        known = set(inspect.signature(cls.__init__).parameters)
        unknown = sorted(set(kw) - known)
        if unknown:
            raise BenchError(
                f"unknown {self.config.algorithm} hyperparameter(s) {', '.join(unknown)}; see "
                f"stable_baselines3.{self.config.algorithm} for the accepted --hp keys"
            )
        return cls(policy, env, seed=self.config.seed, device="cpu", verbose=0, **kw)

    def _load_model(self, ckpt: Path, *, buffer: bool = True) -> Any:
        cls = getattr(sb3, self.config.algorithm)
        env = self._train_env()
        model = cls.load(ckpt / "model.zip", env=env, device="cpu")
        if buffer and (ckpt / "replay_buffer.pkl").exists():
            model.load_replay_buffer(ckpt / "replay_buffer.pkl")
        # Start a fresh episode in the new environment, seeded apart from the first segment's.
        model._last_obs = None
        model.env.seed(self.config.seed + int(model.num_timesteps))
        if model.action_noise is not None:
            model.action_noise.reset()
        return model

    def start(self, *, resume: bool) -> None:
        """Create the run folder and model, or reload both from the last checkpoint (or from
        the run's parked copy in the repository)."""
        if resume:
            self._resume()
        else:
            self._create()

    def _create(self) -> None:
        cfg_path, state_path = self.dir / "config.json", self.dir / "state.json"
        if state_path.exists():
            raise BenchError(
                f"run {self.config.run_name!r} already exists at {self.dir}; pass --resume "
                "to continue it, or --run NAME / --seed to start another"
            )
        self._fresh_model_and_state()  # first, so bad settings leave no run folder
        self.dir.mkdir(parents=True, exist_ok=True)
        write_json(cfg_path, self._config_json())
        write_json(state_path, self.state)
        self.log(f"started {self.config.run_name} in {self.dir}")
        if self.state.get("init_from"):
            self._refill_inherited()

    def _resume(self) -> None:
        cfg_path, state_path = self.dir / "config.json", self.dir / "state.json"
        parked = parking.parked_dir(self.config.run_name)
        unpark = not state_path.exists() and (parked / "state.json").exists()
        if not state_path.exists() and not unpark:
            raise DataError(
                f"no run to resume at {self.dir} (and none parked at {parked}); start it "
                "without --resume first"
            )
        # Checked before anything is copied: a refused unpark leaves no local folder.
        old_path = cfg_path if state_path.exists() else parked / "config.json"
        old = read_json(old_path)
        if not self.config.init_from and old.get("init_from"):
            # Where the networks came from is the run's history, not a setting to repeat.
            self.config = dataclasses.replace(self.config, init_from=old["init_from"])
        mine = self._config_json()
        diff = sorted(k for k in mine if k not in MUTABLE and k in old and old[k] != mine[k])
        if diff:
            raise BenchError(
                f"--resume with different settings ({', '.join(diff)}) than {old_path}; "
                "use the original arguments or another --run name"
            )
        if unpark:
            parking.copy_parked(parked, self.dir)
            self.log(f"unparked {self.config.run_name} from {parked}")
        self.state = read_json(state_path)
        if old.get("total_steps") != self.config.total_steps:
            self.log(f"step target changed {old.get('total_steps')} -> {self.config.total_steps}")
        write_json(cfg_path, mine)
        self._clean_partial_files()
        ckpt = self.dir / self.state["checkpoint"] if self.state.get("checkpoint") else None
        if unpark:
            try:
                self._unpark()
            except BaseException:
                shutil.rmtree(self.dir, ignore_errors=True)  # the parked copy stays intact
                raise
        elif ckpt is None:
            self._restart_without_checkpoint()
        else:
            self.model = self._load_model(ckpt)
            if self.state.get("recording", False):
                self.recorder.load_open(ckpt / "open_episode.npz")
            self.log(f"resumed {self.config.run_name} at step {self.model.num_timesteps}")

    def _restart_without_checkpoint(self) -> None:
        """A run stopped before its first checkpoint starts again from step 0 (one stopped
        during an --init-from refill inherits again)."""
        self.log("no checkpoint yet: restarting from step 0")
        for stale in ("eval.csv", "medium-replay.npz"):
            (self.dir / stale).unlink(missing_ok=True)
        shutil.rmtree(self.dir / "snapshots", ignore_errors=True)
        shutil.rmtree(self.dir / "replay", ignore_errors=True)
        self._fresh_model_and_state()
        if self.state.get("init_from"):
            write_json(self.dir / "state.json", self.state)
            self._refill_inherited()

    def _fresh_model_and_state(self) -> None:
        """A new model and a step-0 state; with ``init_from``, the parked run's networks."""
        self.model = self._new_model()
        inherited = self._inherit() if self.config.init_from else None
        self.state = initial_state()
        self.state["recording"] = bool(self.config.record_replay) and self._can_record()
        if inherited is not None:
            self.state["init_from"] = inherited

    def _inherit(self) -> dict[str, Any]:
        """Load the networks and optimisers of the parked run ``init_from`` into the new model
        (same algorithm and sizes; checked) and reset its counters: this run's steps start at 0."""
        name = self.config.init_from
        source = parking.parked_dir(name)
        if not (source / "checkpoint.json").exists():
            parked = sorted(p.parent.name for p in source.parent.glob("*/checkpoint.json"))
            raise UnknownIdError("parked zoo run", name, parked,
                                 hint="park it first: `pldt-bench policies park RUN`")  # fmt: skip
        theirs = read_json(source / "config.json")
        if theirs.get("algorithm") != self.config.algorithm:
            raise BenchError(
                f"--init-from {name}: that run is {theirs.get('algorithm')}, this one "
                f"{self.config.algorithm}; pass --algo {theirs.get('algorithm')}"
            )
        try:
            info = parking.restore_model(self.model, source)
        except DataError as exc:
            if "do not fit" not in str(exc):
                raise  # a damaged parked copy: its own message names the fix
            raise DataError(
                f"--init-from {name}: its networks do not fit this run ({str(exc).split(' (')[0]});"
                f" use a source with the same observation/action spaces and the --hp sizes of "
                f"{source / 'config.json'}"
            ) from None
        steps = int(info["counters"].get("num_timesteps", 0))
        for counter in info["counters"]:
            setattr(self.model, counter, 0)
        self.model.learning_starts = parking.REFILL_STEPS  # the buffer refill comes first
        return {"run": name, "steps": steps, "parked_at": info.get("parked_at"),
                "env_id": (theirs.get("zoo_env") or {}).get("env_id", ""),
                "refill_steps": parking.REFILL_STEPS}  # fmt: skip

    def _refill_inherited(self) -> None:
        n = parking.REFILL_STEPS
        self.log(f"initialised from {self.config.init_from} ({self.state['init_from']['steps']} "
                 f"steps); filling the replay buffer with {n} steps of its noisy actor")  # fmt: skip
        self._segment_start = time.time()
        self._wall_base = 0.0
        recording = bool(self.state.get("recording"))
        parking.refill(self.model, n, self.recorder.step if recording else None)
        self.checkpoint()

    def _unpark(self) -> None:
        """Rebuild the model from the parked checkpoint now in the run folder, refill its replay
        buffer by acting (the buffer does not travel), then checkpoint locally."""
        self.model = self._new_model()
        info = parking.restore_model(self.model, self.dir)
        if self.state.get("init_from"):  # a fine-tuning run keeps its short start (see _inherit)
            self.model.learning_starts = int(self.state["init_from"]["refill_steps"])
        steps = int(self.model.num_timesteps)
        self.model.env.seed(self.config.seed + steps)
        self.model._last_obs = None
        recording = bool(self.state.get("recording"))
        if recording:
            self.recorder.load_open(self.dir / "open_episode.npz")
        (self.dir / "open_episode.npz").unlink(missing_ok=True)
        refill = parking.REFILL_STEPS if hasattr(self.model, "replay_buffer") else 0
        self.log(f"restored step {steps} (parked {info.get('parked_at')}); refilling the replay "
                 f"buffer with {refill} steps of the run's own noisy actor")  # fmt: skip
        self._segment_start = time.time()
        self._wall_base = float(self.state.get("wall_time_s", 0.0))
        parking.refill(self.model, refill, self.recorder.step if recording else None)
        self.state.setdefault("unparked", []).append(
            {"steps": steps, "refill_steps": refill, "parked_at": info.get("parked_at")}
        )
        self.state["evals_done_at"] = max(int(self.state.get("evals_done_at", 0)), steps)
        self.checkpoint()

    def park(self, out: Path | None = None) -> Path:
        """Park this run's last local checkpoint (see :mod:`pldt_bench.zoo.park`)."""
        state_path = self.dir / "state.json"
        if not state_path.exists():
            raise DataError(f"no zoo run at {self.dir}; `pldt-bench policies list --runs`")
        name = read_json(state_path).get("checkpoint")
        if not name:
            raise DataError(f"{self.config.run_name} has no checkpoint yet; park it after one")
        ckpt = self.dir / name
        # The checkpoint's own copy of the state (older checkpoints: state.json, which may list
        # evaluations made after the checkpoint).
        self.state = read_json(
            ckpt / "state.json" if (ckpt / "state.json").exists() else state_path
        )
        self.model = self._load_model(ckpt, buffer=False)
        return parking.park(self.dir, self.state, self.model, out)

    def _config_json(self) -> dict[str, Any]:
        return {**jsonable_config(self.config), "zoo_env": asdict(self.zenv)}

    def _can_record(self) -> bool:
        return self.config.algorithm != "DQN" and self.zenv.ref_min is not None

    def _clean_partial_files(self) -> None:
        """Drop checkpoint folders and replay chunks newer than the state file knows about."""
        keep = self.state.get("checkpoint")
        for p in self.dir.glob("ckpt-*"):
            if p.name != keep:
                shutil.rmtree(p, ignore_errors=True)
        listed = set(self.state.get("replay_chunks", []))
        for p in (self.dir / "replay").glob("*.npz"):
            if f"replay/{p.name}" not in listed:
                p.unlink()

    # ---------------------------------------------------------------- checkpoints
    def checkpoint(self) -> None:
        """Write model + replay buffer + open episode, then state.json (atomic as a whole)."""
        steps = int(self.model.num_timesteps)
        name = f"ckpt-{steps:010d}"
        final, tmp = self.dir / name, self.dir / f"{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        self.model.save(tmp / "model.zip")
        if hasattr(self.model, "replay_buffer") and self.model.replay_buffer is not None:
            self.model.save_replay_buffer(tmp / "replay_buffer.pkl")
        if self.state.get("recording"):
            self.recorder.save_open(tmp / "open_episode.npz")
            self._flush_replay(steps)
        wall = self.wall_time()
        # The state as of this checkpoint (state.json runs ahead: evaluations are added to it
        # between checkpoints); parking reads this copy so weights and progress agree.
        write_json(tmp / "state.json", {**self.state, "checkpoint": name, "steps": steps,
                                         "wall_time_s": wall})  # fmt: skip
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        old = self.state.get("checkpoint")
        self.state.update(checkpoint=name, steps=steps, wall_time_s=wall)
        write_json(self.dir / "state.json", self.state)
        if old and old != name:
            shutil.rmtree(self.dir / old, ignore_errors=True)
        self._last_ckpt = time.time()
        self.log(f"checkpoint {name} ({self.wall_time() / 3600:.2f} h of training)")

    def _flush_replay(self, steps: int) -> None:
        meta = {"source": "zoo training run", "run": self.config.run_name}
        path = self.recorder.flush(self.dir / "replay" / f"chunk-{steps:010d}.npz", meta)
        if path is not None:
            self.state.setdefault("replay_chunks", []).append(f"replay/{path.name}")

    def wall_time(self) -> float:
        return self._wall_base + (time.time() - self._segment_start)

    # ---------------------------------------------------------------- evaluation + snapshots
    def provenance(self) -> Provenance:
        return Provenance(
            algorithm=self.config.algorithm, env_id=self.zenv.env_id,
            env_kwargs=dict(self.zenv.env_kwargs), total_steps=int(self.model.num_timesteps),
            seed=self.config.seed, wall_time_s=round(self.wall_time(), 3),
            hyperparameters=self._provenance_hyperparameters(), versions=training_versions(),
            run=self.config.run_name,
        )  # fmt: skip

    def _provenance_hyperparameters(self) -> dict[str, Any]:
        hp = self.config.resolved_hyperparameters()
        inherited = self.state.get("init_from") if self.state else None
        if inherited:  # where the networks started; total_steps counts this run's steps only
            hp["init_from"] = {
                k: inherited[k] for k in ("run", "steps", "env_id") if k in inherited
            }
            hp["learning_starts"] = inherited.get("refill_steps", hp.get("learning_starts"))
        return hp

    def evaluate_and_snapshot(self) -> dict[str, Any]:
        """Evaluate the current actor, export it to snapshots/, log it, update medium/best."""
        steps = int(self.model.num_timesteps)
        policy = from_sb3(self.model, provenance=self.provenance())
        ev = evaluate(
            policy, self.zenv, episodes=self.config.eval_episodes,
            first_seed=self.config.eval_seed, epsilon=self.config.evaluation_epsilon,
            max_episode_steps=self.config.eval_max_episode_steps,
        )  # fmt: skip
        name = f"{self.config.run_name}-{steps:09d}"
        policy.with_info(name=name, evaluation=ev).save(self.dir / "snapshots" / name)
        row = {
            "steps": steps, "wall_time_s": round(self.wall_time(), 1),
            "return_mean": round(ev.return_mean, 3), "return_std": round(ev.return_std, 3),
            "length_mean": ev.length_mean,
            "normalised": None if ev.normalised_score is None else round(ev.normalised_score, 2),
            "snapshot": f"snapshots/{name}",
        }  # fmt: skip
        self.state.setdefault("evaluations", []).append(row)
        self.state["steps"] = steps
        _append_csv(self.dir / "eval.csv", row)
        best = self.state.get("best")
        if best is None or ev.return_mean > best["return_mean"]:
            self.state["best"] = row
        score = ev.normalised_score
        self.log(
            f"eval @ {steps}: return {ev.return_mean:.1f} ± {ev.return_std:.1f} "
            f"(normalised {'-' if score is None else f'{score:.1f}'}, length {ev.length_mean:.0f})"
        )
        if (
            self.state.get("medium") is None
            and score is not None
            and score >= self.config.medium_score
        ):
            self.state["medium"] = row
            self.log(f"medium snapshot: {name} (normalised {score:.1f})")
            if self.state.get("recording"):
                self._export_medium_replay(steps)
        write_json(self.dir / "state.json", self.state)
        return row

    def _export_medium_replay(self, steps: int) -> None:
        self.recorder.cut()
        self._flush_replay(steps)
        self.state["recording"] = False
        path = export_replay(self.dir, self.state, self.zenv, self.config)
        self.state["medium_replay"] = {
            "file": path.name,
            "steps": steps,
            "bytes": path.stat().st_size,
        }
        self.log(f"medium-replay: {path} ({path.stat().st_size / 2**20:.1f} MiB)")

    # ---------------------------------------------------------------- training loop
    def medium_done(self) -> bool:
        """A 'medium' run is done once its medium snapshot exists."""
        return self.config.quality == "medium" and self.state.get("medium") is not None

    def run(self) -> dict[str, Any]:
        """Train to the step target (or until stopped), checkpointing; returns the state."""
        torch.set_num_threads(1)
        self._segment_start = time.time()
        self._wall_base = float(self.state.get("wall_time_s", 0.0))  # earlier segments
        self._last_ckpt = time.time()
        remaining = self.config.total_steps - int(self.model.num_timesteps)
        if self.medium_done():
            remaining = 0
        if remaining <= 0:
            self.log("nothing to do: the step target is reached")
            return self.state

        def on_signal(signum: int, _frame: Any) -> None:
            self.log(f"signal {signum}: checkpointing and stopping")
            self.stop_requested = True

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        self.state["status"] = "running"
        try:
            while remaining > 0 and not self.stop_requested:
                self.model.learn(remaining, callback=ZooCallback(self), reset_num_timesteps=False,
                                 progress_bar=False)  # fmt: skip
                remaining = self.config.total_steps - int(self.model.num_timesteps)
                if self.medium_done():
                    break
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            done = int(self.model.num_timesteps) >= self.config.total_steps or self.medium_done()
            self.state["status"] = "finished" if done else "stopped"
            if self.state.get("recording"):
                self.recorder.cut()  # the next segment starts a fresh episode in any case
            self.checkpoint()
        self.log(f"{self.state['status']} at step {self.model.num_timesteps}")
        return self.state


class ZooCallback(BaseCallback):
    """The job's hooks into SB3's ``learn``: stop requests, the transition recorder, periodic
    evaluations, checkpoints and progress lines."""

    def __init__(self, job: Job) -> None:
        super().__init__()
        self.job = job
        self.t_log, self.n_log = time.time(), int(job.model.num_timesteps)

    def _on_step(self) -> bool:
        job = self.job
        if job.stop_requested or job.medium_done():
            return False  # the step in flight is dropped (documented)
        if job.state.get("recording"):
            infos, dones = self.locals["infos"], self.locals["dones"]
            job.recorder.step(
                job.model._last_obs[0], self.locals["actions"][0],
                float(self.locals["rewards"][0]), self.locals["new_obs"][0],
                bool(dones[0]), infos[0],
            )  # fmt: skip
        return True

    def _on_rollout_end(self) -> None:
        # After the transition is stored in SB3's buffer: a consistent point to save.
        job = self.job
        steps = job.model.num_timesteps
        if (
            steps // job.config.eval_every
            > job.state.get("evals_done_at", 0) // job.config.eval_every
        ):
            job.state["evals_done_at"] = steps
            job.evaluate_and_snapshot()
        if time.time() - job._last_ckpt >= job.config.checkpoint_every_s:
            job.checkpoint()
        if time.time() - self.t_log >= 60:
            rate = (steps - self.n_log) / (time.time() - self.t_log)
            left = (job.config.total_steps - steps) / rate / 3600 if rate else float("nan")
            job.log(f"step {steps}/{job.config.total_steps}  {rate:.1f} steps/s  "
                    f"ETA {left:.1f} h")  # fmt: skip
            self.t_log, self.n_log = time.time(), steps


def _append_csv(path: Path, row: Mapping[str, Any]) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def park_run(run_name: str, out: str | Path | None = None) -> Path:
    """Park local zoo run `run_name` (its last checkpoint) into ``datasets/zoo-runs/<run>``."""
    run = local_run(run_name, "config.json", "`pldt-bench policies list --runs` lists them")
    cfg_json = read_json(run / "config.json")
    cfg = job_config(cfg_json)
    zenv = ZooEnv(**cfg_json["zoo_env"]) if "zoo_env" in cfg_json else None
    return Job(cfg, zenv=zenv).park(Path(out) if out is not None else None)


__all__ = ["Job", "park_run"]

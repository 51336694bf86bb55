"""The one training loop, for every agent: sample a batch, ``agent.update``, step the warm-up
schedule, log, evaluate, checkpoint — with resume that reproduces an uninterrupted run.

What a run directory holds (all written atomically; CSV logs are rewritten on resume)::

    run.json                       identity: agent, config, task, seed, dataset checksum
    metrics.csv                    step, wall_time, lr, the agent's metrics (means over log_every)
    evals.csv                      step, wall_time, return/score mean and std, per-episode returns
    evals.jsonl                    every evaluation in full (EvalResult.to_json per line)
    checkpoints/latest.json        {"step": N, "dir": "step_0000000N"}, written last
    checkpoints/step_0000000N/     agent.safetensors + agent.json (Agent.save), trainer.pt
    result.json                    the final evaluation, once the run is complete
    tb/                            TensorBoard events, when the tensorboard package is installed

What the trainer takes from the agent is declared by the Agent protocol (``algos/base.py``):
``batch_size``, ``warmup_steps``, ``optimizers()``, ``generators()``, ``datasets()``,
``make_sampler``, ``update``, ``policy``. Resume rebuilds the sampler from the seed (so any
state the agent sets while building it is rebuilt too), then restores weights, optimisers,
schedulers and every generator the agent and the sampler name (``checkpoints.py``), so
10 + 10 steps give the same weights as 20 straight.

Warm-up: one ``LambdaLR`` per optimiser with DT's ``min((t + 1) / warmup_steps, 1)``
(kzl/decision-transformer gym/experiment.py), stepped after each update.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tqdm.auto import tqdm

from pldt_bench.algos.base import Agent, Sampler, TaskInfo
from pldt_bench.algos.limits import (
    batch_row_bytes,
    field_default,
    refuse_batch,
)
from pldt_bench.algos.registry import (
    agent_class,
    batch_kind_problem,
    check_model_fits,
    config_for,
)
from pldt_bench.catalog import TaskSpec
from pldt_bench.data.cache import load_dataset
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import BenchError
from pldt_bench.evaluation.evaluator import EvalResult, evaluate, seeded_devices
from pldt_bench.io import atomic_write_text, check_writable, file_lock, read_json_object
from pldt_bench.training.checkpoints import (
    TRAINER_FORMAT,
    Generators,
    latest,
    latest_checkpoint,
    restore_checkpoint,
    run_generators,
    save_checkpoint,
)
from pldt_bench.training.config import EVAL_SEED_OFFSET, TrainConfig, check_device
from pldt_bench.training.guard import Guard, check_memory
from pldt_bench.training.logs import CsvLog, log_eval, logged_eval, open_tensorboard, truncate_jsonl

if TYPE_CHECKING:
    from pldt_bench.catalog.agents import AgentCard

__all__ = [
    "EVAL_SEED_OFFSET", "TrainConfig", "TrainProgress", "TrainResult", "check_device",
    "latest_checkpoint", "load_datasets", "preflight", "train",
]  # fmt: skip


def preflight(
    card: AgentCard,
    task: TaskSpec,
    overrides: Mapping[str, Any] | None,
    cfg: TrainConfig,
    run_dir: str | Path | None = None,
    *,
    resume: bool = True,
) -> None:
    """The cheap checks of a training run, before any dataset is built or read (seconds, not
    the minutes a build takes): the budget and device, the card's hyperparameters for this
    task (names, types, ranges, batch_kind), whether the agent handles the task's action
    space, whether its model and a batch fit in memory, the run dir's task and its write
    access. Each failure is one line naming the fix."""
    cfg.check()
    config = config_for(card, task, overrides)  # unknown names, wrong types, ranges, family
    cls = agent_class(card)
    discrete = task.discrete_actions  # no environment made: seconds matter here
    if discrete and not cls.supports_discrete:
        raise BenchError(
            f"agent {cls.name!r} has no discrete-action variant; task {task.id!r} has discrete "
            "actions (pick an agent that handles them: bc, cql, dt, gdt, pldt)"
        )
    if not discrete and not cls.supports_continuous:
        raise BenchError(
            f"agent {cls.name!r} only handles discrete actions ({task.id!r} is continuous)"
        )
    check_memory_before_data(cls, task, config, cfg.seed, cfg.device)
    if run_dir is None:
        return
    run_dir = Path(run_dir)
    if resume and (run_dir / "run.json").is_file():
        old = _read_run_json(run_dir)
        if old.get("task_id") not in (None, task.id):
            raise BenchError(
                f"{run_dir} holds a run of task {old.get('task_id')!r}, not {task.id!r}; pick "
                "another --run-dir, or start over there with --no-resume"
            )
    check_writable(run_dir, "run", keep=False)  # train() makes it, once the checks pass


def check_windows(cls: type[Agent], task: TaskSpec, config: Any) -> None:
    """The agent's windows of steps (``cls.window_fields``) no longer than the task's episodes:
    beyond ``max_episode_steps`` every window is padding, and a sequence model's memory grows
    with it (``context = 100000`` ran out of memory in its first update). A value no larger
    than the Config's default is never refused (a user task of short episodes keeps DT's K)."""
    limit = task.max_episode_steps
    for name in cls.window_fields:
        value = getattr(config, name, None)
        default = field_default(config, name) if dataclasses.is_dataclass(config) else None
        if not isinstance(value, int) or isinstance(value, bool) or value <= limit:
            continue
        if isinstance(default, int) and value <= default:
            continue
        raise BenchError(
            f"{name} = {value} is longer than {task.id}'s episodes (at most {limit} steps): the "
            f"rest of every window would be padding; set {name} to at most {limit}"
        )


def check_memory_before_data(
    cls: type[Agent], task: TaskSpec, config: Any, seed: int, device: str = "cpu"
) -> None:
    """The model (built on the 'meta' device: nothing allocated) and, for the default
    samplers, one batch estimated from the task's spaces, against the device's memory; the
    spaces come from the environment (a fraction of a second), statistics are not needed."""
    check_windows(cls, task, config)
    info = TaskInfo.from_task(task, None)
    check_model_fits(cls, info, config, seed, device)
    batch_size = getattr(config, "batch_size", None)
    row = batch_row_bytes(info, cls.batch_kind, getattr(config, "context", None))
    if row and isinstance(batch_size, int):
        refuse_batch(batch_size, row, 0, device)


@dataclass(frozen=True)
class TrainProgress:
    """What ``train(on_progress=...)`` reports: after every metrics row and every evaluation."""

    step: int
    """Updates done so far (over all sessions of the run)."""
    steps: int
    """Updates the run does in total (``TrainConfig.steps``)."""
    wall_time: float
    """Seconds of training so far, over all sessions (what metrics.csv / evals.csv record)."""
    metrics: Mapping[str, float] | None = None
    """Means of the agent's metrics over the last ``log_every`` updates (a metrics row), or None."""
    eval: EvalResult | None = None
    """The evaluation done at ``step`` (an evaluation event), or None."""


@dataclass(frozen=True)
class TrainResult:
    """What a call to :func:`train` produced."""

    run_dir: Path
    """The run directory."""
    steps: int
    """Updates done in total (this session and the ones it resumed)."""
    checkpoint: Path
    """Stem of the final weights (``<stem>.safetensors`` / ``.json``), loadable by Agent.load."""
    final_eval: EvalResult | None
    """The evaluation at the last step."""
    evals: tuple[tuple[int, EvalResult], ...]
    """(step, result) of every evaluation done in this session."""
    wall_time: float
    """Seconds of training over all sessions of the run."""
    resumed_from: int | None
    """Step the session resumed from, or None for a fresh run."""

    def to_json(self) -> dict[str, Any]:
        return {
            "run_dir": str(self.run_dir),
            "steps": self.steps,
            "checkpoint": str(self.checkpoint),
            "final_eval": None if self.final_eval is None else self.final_eval.to_json(),
            "wall_time": self.wall_time,
            "resumed_from": self.resumed_from,
        }


# ---------------------------------------------------------------------------- entry
def load_datasets(agent: Agent, progress: bool = True) -> dict[str, EpisodeSet]:
    """The datasets ``agent.datasets()`` names, by role, from the data layer (built first if
    missing): what :func:`train` hands to ``make_sampler`` as ``extra``."""
    return {role: load_dataset(ds, progress=progress) for role, ds in agent.datasets().items()}


def train(
    agent: Agent,
    episodes: EpisodeSet,
    task: TaskSpec,
    cfg: TrainConfig,
    run_dir: str | Path,
    *,
    extra: Mapping[str, EpisodeSet] | None = None,
    resume: bool = True,
    progress: bool = True,
    run_info: Mapping[str, Any] | None = None,
    on_progress: Callable[[TrainProgress], None] | None = None,
) -> TrainResult:
    """Train ``agent`` on ``episodes`` for ``cfg.steps`` updates in ``run_dir``.

    ``extra`` holds the datasets ``agent.datasets()`` names (None: :func:`load_datasets` loads
    them). ``resume=True`` continues from the run's latest checkpoint (same agent, config,
    task, seed and data, or a one-line error); ``resume=False`` starts over, deleting the
    trainer's files in ``run_dir``. ``run_info`` is stored in run.json (the CLI records the
    agent card there). ``on_progress`` gets a :class:`TrainProgress` after every metrics row
    and every evaluation (the suite runner's progress display and results store). A NaN / inf
    loss stops the run with a BenchError, keeping the last good checkpoint."""
    cfg.check()
    if torch.device(cfg.device).type != agent.device.type:
        raise BenchError(
            f"the agent is on {agent.device} but TrainConfig.device is {cfg.device!r}; build the "
            "agent on the same device (make_agent(..., device=...))"
        )
    batch_size = agent.batch_size  # a Config without a positive batch_size fails here, up front
    problem = batch_kind_problem(type(agent))
    if problem:
        raise BenchError(f"agent {agent.name!r}: {problem}")
    if extra is None:
        extra = load_datasets(agent, progress)
    missing = sorted(set(agent.datasets()) - set(extra))
    if missing:
        raise BenchError(
            f"agent {agent.name!r} needs the dataset(s) {', '.join(map(repr, missing))} "
            "(agent.datasets()); pass them in extra=, or leave extra=None to load them"
        )
    run_dir = Path(run_dir)
    guard = Guard(agent, str((run_info or {}).get("card") or agent.name))
    with seeded_devices(cfg.seed, agent.device):
        # The sampler and the memory check come before anything is written to the run dir.
        sampler_rng = np.random.default_rng(cfg.seed)
        with guard("make_sampler"):
            sampler = agent.make_sampler(episodes, sampler_rng, extra)
        if not isinstance(sampler, Sampler):
            raise BenchError(
                f"agent {agent.name!r}: make_sampler returned a {type(sampler).__name__}, not a "
                "Sampler (sample(batch_size) and generators()); subclass "
                "pldt_bench.data.samplers.Sampler"
            )
        generators = run_generators(agent, sampler, sampler_rng)
        check_memory(agent, sampler, generators, batch_size, guard)
        run_dir.mkdir(parents=True, exist_ok=True)
        # One trainer per run dir: a second one would prune the first's checkpoints.
        with file_lock(run_dir / ".lock", f"run dir {run_dir}"):
            resumed = _open_run_dir(agent, episodes, task, cfg, run_dir, resume, run_info)
            session = _Session.prepare(
                agent, batch_size, sampler, generators, task, cfg, run_dir, resumed,
                on_progress, guard,
            )  # fmt: skip
            return session.run(progress)


# ---------------------------------------------------------------------------- the run dir
def _identity(
    agent: Agent, task: TaskSpec, cfg: TrainConfig, checksum: str, extra: Mapping[str, Any]
) -> dict[str, Any]:
    d = agent.describe()
    return {
        "format": "pldt-bench-run",
        "format_version": TRAINER_FORMAT,
        "agent": d["agent"],
        "class": d["class"],
        "config": d["config"],
        "task_id": task.id,
        "seed": cfg.seed,
        "agent_seed": agent.seed,
        "dataset_checksum": checksum,
        "train_config": dataclasses.asdict(cfg),
        **dict(extra),
    }


_IDENTITY_KEYS = ("agent", "config", "task_id", "seed", "agent_seed", "dataset_checksum")


def _read_run_json(run_dir: Path) -> dict[str, Any]:
    return read_json_object(
        run_dir / "run.json", error=BenchError,
        fix="delete the run dir's run.json (or the run dir) or use --no-resume",
    )  # fmt: skip


def _check_same_run(run_dir: Path, old: Mapping[str, Any], new: Mapping[str, Any]) -> None:
    for key in _IDENTITY_KEYS:
        if json.dumps(old.get(key), sort_keys=True) != json.dumps(new.get(key), sort_keys=True):
            raise BenchError(
                f"{run_dir} holds a run with another {key} ({old.get(key)!r} vs {new.get(key)!r}); "
                "resume it with the same settings, start over with --no-resume, or pick another --run-dir"
            )


def _clear_run(run_dir: Path) -> None:
    """Remove what a previous run wrote here (only the trainer's own files)."""
    for name in ("checkpoints", "tb"):
        shutil.rmtree(run_dir / name, ignore_errors=True)
    for name in ("run.json", "metrics.csv", "evals.csv", "evals.jsonl", "result.json"):
        (run_dir / name).unlink(missing_ok=True)


def _open_run_dir(
    agent: Agent, episodes: EpisodeSet, task: TaskSpec, cfg: TrainConfig, run_dir: Path,
    resume: bool, run_info: Mapping[str, Any] | None,
) -> tuple[int, Path] | None:  # fmt: skip
    """Check a resumed run is this one (or clear the dir) and write run.json; returns the
    (step, folder) of the checkpoint to resume from, or None for a fresh run."""
    identity = _identity(agent, task, cfg, episodes.checksum(), run_info or {})
    found = latest(run_dir) if resume else None
    if resume and (run_dir / "run.json").exists():
        _check_same_run(run_dir, _read_run_json(run_dir), identity)
    if found is None:
        _clear_run(run_dir)
    elif found[0] > cfg.steps:
        raise BenchError(
            f"{run_dir} already holds {found[0]} steps, more than the {cfg.steps} asked for; ask "
            f"for --steps {found[0]} or more, or start over with --no-resume"
        )
    atomic_write_text(run_dir / "run.json", json.dumps(identity, indent=2))
    return found


def _read_result(run_dir: Path, step: int, resumed_from: int | None) -> TrainResult | None:
    """A finished run's result.json, or None when it is unreadable (then the final
    evaluation is taken from evals.jsonl or redone, and result.json rewritten)."""
    try:
        final = read_json_object(run_dir / "result.json", error=BenchError)
        ev = final.get("final_eval")
        return TrainResult(
            run_dir, step, Path(final["checkpoint"]),
            None if ev is None else EvalResult.from_json(ev), (), float(final["wall_time"]),
            resumed_from,
        )  # fmt: skip
    except (BenchError, KeyError, TypeError, ValueError, AttributeError):
        return None


# ---------------------------------------------------------------------------- the loop
@dataclass
class _Session:
    """One call's training: what the loop works with, and its running totals."""

    agent: Agent
    batch_size: int
    sampler: Sampler
    generators: Generators
    optimizers: Mapping[str, torch.optim.Optimizer]
    schedulers: Mapping[str, torch.optim.lr_scheduler.LambdaLR]
    task: TaskSpec
    cfg: TrainConfig
    run_dir: Path
    start: int
    """Step this session starts at (0, or the resumed checkpoint's)."""
    resumed_from: int | None
    elapsed_before: float
    """Seconds of training of the sessions before this one."""
    metrics_log: CsvLog
    evals_log: CsvLog
    on_progress: Callable[[TrainProgress], None] | None
    guard: Guard
    t0: float = dataclasses.field(default_factory=time.perf_counter)
    evals: list[tuple[int, EvalResult]] = dataclasses.field(default_factory=list)
    final_eval: EvalResult | None = None
    tb: Any = None

    @classmethod
    def prepare(
        cls, agent: Agent, batch_size: int, sampler: Sampler, generators: Generators,
        task: TaskSpec, cfg: TrainConfig, run_dir: Path, resume_from: tuple[int, Path] | None,
        on_progress: Callable[[TrainProgress], None] | None, guard: Guard,
    ) -> _Session:  # fmt: skip
        """The optimisers' schedules and logs beside the sampler (built by :func:`train`);
        restore a checkpoint if given. Runs inside ``seeded_devices(cfg.seed)``, as the
        sampler's construction did."""
        warmup = agent.warmup_steps

        def lr_lambda(t: int) -> float:
            return min((t + 1) / warmup, 1.0) if warmup > 0 else 1.0

        optimizers = agent.optimizers()
        schedulers = {
            k: torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda) for k, opt in optimizers.items()
        }
        metrics_log, evals_log = CsvLog(run_dir / "metrics.csv"), CsvLog(run_dir / "evals.csv")
        start, elapsed_before = 0, 0.0
        if resume_from is not None:
            start, ckpt_dir = resume_from
            elapsed_before = restore_checkpoint(
                ckpt_dir, start, agent, optimizers, schedulers, generators
            )
            metrics_log.truncate(start)
            evals_log.truncate(start)
            truncate_jsonl(run_dir / "evals.jsonl", start)
        return cls(
            agent, batch_size, sampler, generators, optimizers, schedulers, task, cfg, run_dir,
            start, start if resume_from is not None else None, elapsed_before, metrics_log,
            evals_log, on_progress, guard,
        )  # fmt: skip

    def elapsed(self) -> float:
        return self.elapsed_before + time.perf_counter() - self.t0

    def run(self, progress: bool) -> TrainResult:
        """Train from ``start`` to ``cfg.steps``; evaluate, log and checkpoint on the way."""
        cfg, run_dir = self.cfg, self.run_dir
        self.t0 = time.perf_counter()
        if self.start == cfg.steps and (run_dir / "result.json").exists():  # already complete
            finished = _read_result(run_dir, self.start, self.resumed_from)
            if finished is not None:
                return finished
        self.tb = open_tensorboard(run_dir, cfg.tensorboard)
        bar = tqdm(
            total=cfg.steps, initial=self.start, disable=not progress, unit="step",
            dynamic_ncols=True, desc=f"{self.agent.name} {self.task.id}",
        )  # fmt: skip
        try:
            self._updates(bar)
            if self.start == cfg.steps:  # the last checkpoint was written, result.json was not
                self._final_eval_after_resume()
        finally:
            bar.close()
            if self.tb is not None:
                self.tb.close()
        checkpoint = run_dir / "checkpoints" / f"step_{cfg.steps:08d}" / "agent"
        out = TrainResult(
            run_dir, cfg.steps, checkpoint, self.final_eval, tuple(self.evals), self.elapsed(),
            self.resumed_from,
        )  # fmt: skip
        atomic_write_text(run_dir / "result.json", json.dumps(out.to_json(), indent=2))
        return out

    def _updates(self, bar: Any) -> None:
        cfg, agent, batch_size = self.cfg, self.agent, self.batch_size
        sums: dict[str, float] = {}
        count = 0
        last_good, last_ckpt_time = self.resumed_from, self.t0
        agent.train(True)
        guard = self.guard
        for step in range(self.start, cfg.steps):
            # (Plain try blocks, not the guard's context manager: no cost per update.)
            try:
                batch = self.sampler.sample(batch_size)
            except Exception as exc:
                guard.reraise(exc, "sample", step + 1)
                raise
            try:
                metrics = agent.update(batch, step)
            except Exception as exc:
                guard.reraise(exc, "update", step + 1)
                raise
            guard.refuse_metrics(metrics, step + 1)
            self._stop_on_nan(metrics, step, last_good)
            for sch in self.schedulers.values():
                sch.step()
            done = step + 1
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + float(v)
            count += 1
            bar.update(1)
            if done % cfg.log_every == 0 or done == cfg.steps:
                self._log_metrics(done, {k: v / count for k, v in sums.items()}, bar)
                sums, count = {}, 0
            if (cfg.eval_every and done % cfg.eval_every == 0) or done == cfg.steps:
                self._evaluate_at(done, bar)
            now = time.perf_counter()
            due = (cfg.checkpoint_every and done % cfg.checkpoint_every == 0) or (
                cfg.checkpoint_every_s and now - last_ckpt_time >= cfg.checkpoint_every_s
            )
            if due or done == cfg.steps:
                with guard("save", done):
                    save_checkpoint(
                        agent, self.optimizers, self.schedulers, self.generators, self.run_dir,
                        done, self.elapsed(), cfg.keep_checkpoints,
                    )  # fmt: skip
                last_good, last_ckpt_time = done, now

    def _stop_on_nan(self, metrics: Mapping[str, float], step: int, last_good: int | None) -> None:
        """Watch the losses (every metric when none is named so): a NaN there poisons the
        weights, so stop before checkpointing them."""
        watched = [k for k in metrics if "loss" in k] or list(metrics)
        bad = [k for k in watched if not math.isfinite(float(metrics[k]))]
        if not bad:
            return
        value = float(metrics[bad[0]])
        kept = (
            f"last good checkpoint kept at {self.run_dir / 'checkpoints' / f'step_{last_good:08d}'}"
            if last_good is not None
            else "no checkpoint was written yet"
        )
        raise BenchError(
            f"{bad[0]} became {'NaN' if math.isnan(value) else value} at step {step + 1}; "
            "lower the learning rate (--set lr=...) or the gradient clip, or check the "
            f"data for outliers; {kept}"
        )

    def _log_metrics(self, done: int, means: Mapping[str, float], bar: Any) -> None:
        opts = self.optimizers
        lr = next(iter(opts.values())).param_groups[0]["lr"] if opts else 0.0
        wall = round(self.elapsed(), 3)
        self.metrics_log.write({"step": done, "wall_time": wall, "lr": lr, **means})
        if self.on_progress is not None:
            self.on_progress(TrainProgress(done, self.cfg.steps, wall, metrics=means))
        if self.tb is not None:
            for k, v in means.items():
                self.tb.add_scalar(f"train/{k}", v, done)
            self.tb.add_scalar("train/lr", lr, done)
        bar.set_postfix({k: f"{v:.4g}" for k, v in list(means.items())[:2]}, refresh=False)

    def _evaluate_at(self, done: int, bar: Any) -> None:
        result = self._evaluate(done)
        wall = self.elapsed()
        log_eval(done, wall, result, self.evals_log, self.run_dir, self.tb)
        self.evals.append((done, result))
        if done == self.cfg.steps:
            self.final_eval = result
        if self.on_progress is not None:
            self.on_progress(TrainProgress(done, self.cfg.steps, round(wall, 3), eval=result))
        score = {"score": f"{result.score:.1f}"} if result.score is not None else {}
        bar.set_postfix({"return": f"{result.mean:.1f}", **score}, refresh=False)

    def _final_eval_after_resume(self) -> None:
        """A run resumed at its last step: the final evaluation from evals.jsonl, or redone."""
        start = self.start
        final = logged_eval(self.run_dir / "evals.jsonl", start)
        if final is None:
            final = self._evaluate(start)
            log_eval(start, self.elapsed(), final, self.evals_log, self.run_dir, self.tb)
        self.final_eval = final
        self.evals.append((start, final))
        if self.on_progress is not None:
            wall = round(self.elapsed(), 3)
            self.on_progress(TrainProgress(start, self.cfg.steps, wall, eval=final))

    def _evaluate(self, step: int) -> EvalResult:
        cfg = self.cfg
        try:
            with self.guard("policy / act (evaluation)", step):
                return evaluate(
                    self.agent, self.task, cfg.eval_episodes, cfg.first_eval_seed,
                    cfg.target_return, cfg.eval_n_envs,
                    max_episode_steps=cfg.eval_max_episode_steps,
                )  # fmt: skip
        finally:
            self.agent.train(True)  # policy() switched the networks to eval mode

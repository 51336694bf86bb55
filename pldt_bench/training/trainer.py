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

``trainer.pt`` holds what the weights do not: optimiser and scheduler state dicts, the step,
torch's RNG state, and the numpy generators' ``bit_generator.state`` as JSON text; it loads with
``torch.load(weights_only=True)``. Resume rebuilds the sampler from the seed (so any state the
agent sets while building it is rebuilt too), then restores weights, optimisers, schedulers and
every generator, so 10 + 10 steps give the same weights as 20 straight.

Warm-up: one ``LambdaLR`` per optimiser with DT's ``min((t + 1) / warmup_steps, 1)``
(kzl/decision-transformer gym/experiment.py), stepped after each update, where
``warmup_steps = getattr(agent.config, "warmup_steps", 0)``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pldt_bench.algos.base import Agent
from pldt_bench.algos.registry import agent_class, config_for
from pldt_bench.catalog import TaskSpec
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import BenchError
from pldt_bench.evaluation.evaluator import EvalResult, evaluate, seeded_devices
from pldt_bench.io import atomic_write_bytes, atomic_write_text, sha256_bytes, sha256_file

TRAINER_FORMAT = 1
EVAL_SEED_OFFSET = 1_000_000
"""Default evaluation seeds start at 1_000_000 + 1000 × seed: apart from the small seeds data
collection uses, and distinct for each training seed (up to 1000 episodes)."""


@dataclass(frozen=True)
class TrainConfig:
    """Budget and bookkeeping of one training run (the agent's hyperparameters are its Config)."""

    steps: int = 100_000
    """Gradient updates in total (DT: 100k)."""
    eval_every: int = 10_000
    """Evaluate every this many updates (0: only at the end); the end is always evaluated."""
    eval_episodes: int = 10
    """Episodes per evaluation."""
    checkpoint_every: int = 10_000
    """Checkpoint every this many updates (0: only by time and at the end)."""
    checkpoint_every_s: float = 600.0
    """Also checkpoint when this many seconds passed since the last one (0: off)."""
    log_every: int = 100
    """Write a metrics.csv row (means over the window) every this many updates."""
    seed: int = 0
    """Seeds the sampler's generator and torch's generator (dropout) for the run."""
    device: str = "cpu"
    """Device the agent was built on (checked against the agent)."""
    target_return: float | None = None
    """Return to condition on at evaluation (None: the task's first rtg target)."""
    eval_seed: int | None = None
    """First evaluation episode's seed (None: EVAL_SEED_OFFSET + 1000 × seed)."""
    eval_max_episode_steps: int | None = None
    """Shorter evaluation episodes than the task's time limit (tests, smoke runs)."""
    eval_n_envs: int | None = None
    """Environments run at once during evaluation (None: all episodes at once)."""
    keep_checkpoints: int = 1
    """How many checkpoint folders to keep (the newest)."""
    tensorboard: bool = True
    """Write TensorBoard events when torch.utils.tensorboard imports."""

    def check(self) -> None:
        """Refuse impossible budgets with one line naming the fix."""

        def whole(name: str, minimum: int) -> int:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
                raise BenchError(
                    f"{name} must be an integer >= {minimum}, got {v!r} (--{name.replace('_', '-')})"
                )
            return v

        whole("steps", 1)
        whole("eval_every", 0)
        whole("eval_episodes", 1)
        whole("checkpoint_every", 0)
        whole("log_every", 1)
        whole("keep_checkpoints", 1)
        if self.eval_max_episode_steps is not None:
            whole("eval_max_episode_steps", 1)
        if self.eval_n_envs is not None:
            whole("eval_n_envs", 1)
        if not self.checkpoint_every_s >= 0:
            raise BenchError(
                f"checkpoint_every_s must be >= 0 seconds, got {self.checkpoint_every_s}"
            )
        check_device(self.device)

    @property
    def first_eval_seed(self) -> int:
        return EVAL_SEED_OFFSET + 1000 * self.seed if self.eval_seed is None else self.eval_seed


def check_device(device: str) -> None:
    """Refuse a device this torch cannot use (``--device cuda`` on a CPU-only build) up front."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise BenchError(
            f"unknown device {device!r}; use 'cpu', 'cuda' or 'cuda:N' (--device)"
        ) from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise BenchError(
                f"device {device!r} asked for, but this torch ({torch.__version__}) sees no CUDA "
                "GPU; use --device cpu, or install a CUDA build of torch on a machine with a GPU"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise BenchError(
                f"device {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s); "
                "pick one of them"
            )
    elif dev.type not in ("cpu", "mps"):
        raise BenchError(f"device {device!r} is not supported; use 'cpu' or 'cuda' (--device)")
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise BenchError(f"device {device!r}: MPS is not available here; use --device cpu")


def preflight(
    card: Any,
    task: TaskSpec,
    overrides: Mapping[str, Any] | None,
    cfg: TrainConfig,
    run_dir: str | Path | None = None,
    *,
    resume: bool = True,
) -> None:
    """The cheap checks of a training run, before any dataset is built or read (seconds, not
    the minutes a build takes): the budget and device, the card's hyperparameters for this
    task, whether the agent handles the task's action space, the run dir's task and its write
    access. Each failure is one line naming the fix."""
    cfg.check()
    config_for(card, task, overrides)  # unknown hyperparameters, wrong types, family
    cls = agent_class(card)
    discrete = task.discrete_actions  # no environment made: seconds matter here
    if discrete and not getattr(cls, "supports_discrete", False):
        raise BenchError(
            f"agent {cls.name!r} has no discrete-action variant; task {task.id!r} has discrete "
            "actions (pick an agent that handles them: bc, cql, dt, gdt, pldt)"
        )
    if not discrete and not getattr(cls, "supports_continuous", True):
        raise BenchError(
            f"agent {cls.name!r} only handles discrete actions ({task.id!r} is continuous)"
        )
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
    from pldt_bench.io import check_writable

    check_writable(run_dir, "run")


def _read_run_json(run_dir: Path) -> dict[str, Any]:
    from pldt_bench.io import read_json_object

    return read_json_object(
        run_dir / "run.json", error=BenchError,
        fix="delete the run dir's run.json (or the run dir) or use --no-resume",
    )  # fmt: skip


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


# ---------------------------------------------------------------------------- RNG plumbing
_SKIP = (
    EpisodeSet, np.ndarray, torch.Tensor, torch.nn.Module, torch.optim.Optimizer, str, bytes,
    int, float,
)  # fmt: skip


def find_generators(root: Any, depth: int = 4) -> dict[str, Any]:
    """Every numpy ``Generator`` / ``torch.Generator`` reachable from ``root``'s attributes
    (and dict / list items), by attribute path, each object once. Samplers may keep the rng they
    were given or spawn children; saving all of them makes resume exact either way."""
    found: dict[str, Any] = {}
    seen: set[int] = set()

    def walk(obj: Any, path: str, left: int) -> None:
        if id(obj) in seen:
            return
        seen.add(id(obj))
        if isinstance(obj, np.random.Generator | torch.Generator):
            found[path] = obj
            return
        if left == 0 or isinstance(obj, _SKIP) or obj is None:
            return
        if isinstance(obj, Mapping):
            items = [
                (f"{path}[{k!r}]" if isinstance(k, str | int | float) else f"{path}[#{i}]", v)
                for i, (k, v) in enumerate(obj.items())
            ]
        elif isinstance(obj, list | tuple):
            items = [(f"{path}[{i}]", v) for i, v in enumerate(obj)]
        elif hasattr(obj, "__dict__"):
            items = [(f"{path}.{k}" if path else k, v) for k, v in vars(obj).items()]
        else:
            return
        for p, v in items:
            walk(v, p, left - 1)

    walk(root, "", depth)
    return found


def _generator_states(gens: Mapping[str, Any]) -> tuple[str, dict[str, torch.Tensor]]:
    numpy_states = {
        k: g.bit_generator.state for k, g in gens.items() if isinstance(g, np.random.Generator)
    }
    torch_states = {k: g.get_state() for k, g in gens.items() if isinstance(g, torch.Generator)}
    return json.dumps(numpy_states), torch_states


def _restore_generators(
    gens: Mapping[str, Any], numpy_json: str, torch_states: Mapping[str, Any], where: Path
) -> None:
    numpy_states = json.loads(numpy_json)
    want = {k for k, g in gens.items() if isinstance(g, np.random.Generator)}
    if set(numpy_states) != want or set(torch_states) != set(gens) - want:
        raise BenchError(
            f"{where}: the sampler's random generators differ from the checkpoint's "
            "(agent code changed?); resume with the same code or start over with --no-resume"
        )
    for k, state in numpy_states.items():
        gens[k].bit_generator.state = state
    for k, state in torch_states.items():
        gens[k].set_state(state)


# ---------------------------------------------------------------------------- logs
class _CsvLog:
    """An append-only CSV whose header is fixed by the first row; truncated on resume."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fields: list[str] | None = None

    def truncate(self, last_step: int) -> None:
        """Keep the rows of steps <= last_step (rows after the resumed checkpoint are redone)."""
        if not self.path.exists():
            return
        text = self.path.read_bytes().decode("utf-8", "replace").replace("\0", "")
        try:
            rows = list(csv.DictReader(io.StringIO(text)))
        except csv.Error:  # a corrupt log: rows after the checkpoint are redone anyway
            rows = []
        header = text.splitlines()[0].split(",") if text else None
        if header is not None and "step" not in header:
            header, rows = None, []  # not our header: start the log afresh
        keep = []
        for row in rows:
            try:
                if int(row["step"]) <= last_step and None not in row.values():
                    keep.append(row)
            except (TypeError, ValueError, KeyError):
                continue  # a half-written last line of an interrupted run
        out = io.StringIO()
        if header:
            w: csv.DictWriter[str] = csv.DictWriter(out, header)
            w.writeheader()
            w.writerows(keep)
            self.fields = header
        atomic_write_text(self.path, out.getvalue())

    def write(self, row: Mapping[str, Any]) -> None:
        new = not self.path.exists() or self.path.stat().st_size == 0
        if self.fields is None:
            self.fields = list(row)
        with open(self.path, "a", newline="", encoding="utf-8") as f:
            w: csv.DictWriter[str] = csv.DictWriter(f, self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)


def _tensorboard(run_dir: Path, enabled: bool) -> Any:
    if not enabled:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # optional: the tensorboard package is not a dependency
        return None
    return SummaryWriter(str(run_dir / "tb"))


# ---------------------------------------------------------------------------- checkpoints
MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = 1


def _latest(run_dir: Path) -> tuple[int, Path] | None:
    """(step, folder) of the checkpoint latest.json names, validated: the folder is the step's,
    and its manifest (when it has one) matches its files byte for byte."""
    from pldt_bench.io import read_json

    pointer = run_dir / "checkpoints" / "latest.json"
    if not pointer.exists():
        return None
    fix = "delete it to start over, or use --no-resume"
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
        _check_manifest(ckpt, step, manifest if isinstance(manifest, str) else None)
    return step, ckpt


def _previous_checkpoints(ckpt: Path) -> list[str]:
    return sorted(p.name for p in ckpt.parent.glob("step_*") if p.is_dir() and p.name < ckpt.name)


def _corrupt_checkpoint(ckpt: Path, what: str) -> BenchError:
    prev = _previous_checkpoints(ckpt)
    back = (
        f"resume from the previous checkpoint (delete {ckpt} and write "
        f'{{"step": {int(prev[-1][5:])}, "dir": "{prev[-1]}"}} into {ckpt.parent / "latest.json"})'
        " or "
        if prev
        else ""
    )
    return BenchError(f"checkpoint {ckpt} is corrupt ({what}); {back}start over with --no-resume")


def _check_manifest(ckpt: Path, step: int, manifest_sha: str | None) -> None:
    """Every file of a checkpoint has the sha256 its manifest (written last) records."""
    from pldt_bench.io import sha256_bytes, sha256_file

    path = ckpt / MANIFEST_FILE
    try:
        raw = path.read_bytes()
    except OSError:
        raise _corrupt_checkpoint(ckpt, f"its {MANIFEST_FILE} is missing") from None
    if manifest_sha is not None and sha256_bytes(raw) != manifest_sha:
        raise _corrupt_checkpoint(ckpt, f"{MANIFEST_FILE} is not the one latest.json names")
    try:
        doc = json.loads(raw.decode("utf-8"))
        files = doc["files"]
        ok = doc.get("format") == "pldt-bench-checkpoint" and isinstance(files, dict) and files
    except (ValueError, KeyError, TypeError):
        ok, files = False, {}
    if not ok:
        raise _corrupt_checkpoint(ckpt, f"{MANIFEST_FILE} is unreadable")
    if doc.get("step") != step:
        raise _corrupt_checkpoint(ckpt, f"its manifest is of step {doc.get('step')!r}, not {step}")
    for name, want in sorted(files.items()):
        f = ckpt / str(name)
        if Path(str(name)).name != name or not f.is_file():
            raise _corrupt_checkpoint(ckpt, f"{name} is missing")
        if sha256_file(f) != want:
            raise _corrupt_checkpoint(ckpt, f"{name} differs from its sha256 in the manifest")


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """Stem of a run's newest weights (``.../step_N/agent``), or None before the first one."""
    found = _latest(Path(run_dir))
    return None if found is None else found[1] / "agent"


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


# ---------------------------------------------------------------------------- the loop
def train(
    agent: Agent,
    episodes: EpisodeSet,
    task: TaskSpec,
    cfg: TrainConfig,
    run_dir: str | Path,
    *,
    resume: bool = True,
    progress: bool = True,
    on_eval: Callable[[int, EvalResult], None] | None = None,
    run_info: Mapping[str, Any] | None = None,
    on_progress: Callable[[TrainProgress], None] | None = None,
) -> TrainResult:
    """Train ``agent`` on ``episodes`` for ``cfg.steps`` updates in ``run_dir``.

    ``resume=True`` continues from the run's latest checkpoint (same agent, config, task, seed
    and data, or a one-line error); ``resume=False`` starts over, deleting the trainer's files
    in ``run_dir``. ``on_eval(step, result)`` is called after every evaluation. ``run_info`` is
    stored in run.json (the CLI records the agent card there). ``on_progress`` gets a
    :class:`TrainProgress` after every metrics row and every evaluation (the suite runner's
    progress display and results store). A NaN / inf loss stops the run with a BenchError,
    keeping the last good checkpoint."""
    cfg.check()
    if torch.device(cfg.device).type != agent.device.type:
        raise BenchError(
            f"the agent is on {agent.device} but TrainConfig.device is {cfg.device!r}; build the "
            "agent on the same device (make_agent(..., device=...))"
        )
    batch_size = getattr(agent.config, "batch_size", None)
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise BenchError(
            f"agent {agent.name!r}: its Config needs a positive integer field 'batch_size' "
            f"(got {batch_size!r}); the trainer draws batches of that size"
        )
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    from pldt_bench.io import file_lock

    # One trainer per run dir: a second one would prune the first's checkpoints.
    with file_lock(run_dir / ".lock", f"run dir {run_dir}"):
        return _train_locked(agent, episodes, task, cfg, run_dir, resume, progress, on_eval,
                             run_info, on_progress, batch_size)  # fmt: skip


def _train_locked(
    agent: Agent, episodes: EpisodeSet, task: TaskSpec, cfg: TrainConfig, run_dir: Path,
    resume: bool, progress: bool, on_eval: Callable[[int, EvalResult], None] | None,
    run_info: Mapping[str, Any] | None, on_progress: Callable[[TrainProgress], None] | None,
    batch_size: int,
) -> TrainResult:  # fmt: skip
    identity = _identity(agent, task, cfg, episodes.checksum(), run_info or {})

    latest = _latest(run_dir) if resume else None
    if resume and (run_dir / "run.json").exists():
        _check_same_run(run_dir, _read_run_json(run_dir), identity)
    if latest is None:
        _clear_run(run_dir)
    elif latest[0] > cfg.steps:
        raise BenchError(
            f"{run_dir} already holds {latest[0]} steps, more than the {cfg.steps} asked for; ask "
            f"for --steps {latest[0]} or more, or start over with --no-resume"
        )
    atomic_write_text(run_dir / "run.json", json.dumps(identity, indent=2))

    device = agent.device
    warmup = int(getattr(agent.config, "warmup_steps", 0) or 0)

    def lr_lambda(t: int) -> float:
        return min((t + 1) / warmup, 1.0) if warmup > 0 else 1.0

    with seeded_devices(cfg.seed, device):
        sampler_rng = np.random.default_rng(cfg.seed)
        sampler = agent.make_sampler(episodes, sampler_rng)
        generators = find_generators(
            {"sampler": sampler, "sampler_rng": sampler_rng, "agent": agent}
        )
        optimizers = agent.optimizers()
        schedulers = {
            k: torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda) for k, opt in optimizers.items()
        }
        start, elapsed_before = 0, 0.0
        metrics_log, evals_log = _CsvLog(run_dir / "metrics.csv"), _CsvLog(run_dir / "evals.csv")
        if latest is not None:
            start, ckpt_dir = latest
            state = _load_trainer_state(ckpt_dir / "trainer.pt", start)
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
                raise _corrupt_checkpoint(ckpt_dir, f"it does not load: {first}") from None
            if device.type == "cuda" and "cuda_rng" in state:
                torch.cuda.set_rng_state(state["cuda_rng"], device)
            elapsed_before = float(state["elapsed"])
            metrics_log.truncate(start)
            evals_log.truncate(start)
            _truncate_jsonl(run_dir / "evals.jsonl", start)
        return _loop(
            agent, sampler, generators, optimizers, schedulers, task, cfg, run_dir, start,
            elapsed_before, batch_size, metrics_log, evals_log, progress, on_eval,
            resumed_from=start if latest is not None else None, on_progress=on_progress,
        )  # fmt: skip


def _loop(
    agent: Agent,
    sampler: Any,
    generators: Mapping[str, Any],
    optimizers: Mapping[str, torch.optim.Optimizer],
    schedulers: Mapping[str, Any],
    task: TaskSpec,
    cfg: TrainConfig,
    run_dir: Path,
    start: int,
    elapsed_before: float,
    batch_size: int,
    metrics_log: _CsvLog,
    evals_log: _CsvLog,
    progress: bool,
    on_eval: Callable[[int, EvalResult], None] | None,
    resumed_from: int | None,
    on_progress: Callable[[TrainProgress], None] | None = None,
) -> TrainResult:
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    last_ckpt_time = t0

    def elapsed() -> float:
        return elapsed_before + time.perf_counter() - t0

    if start == cfg.steps and (run_dir / "result.json").exists():  # already complete
        finished = _read_result(run_dir, start, resumed_from)
        if finished is not None:
            return finished

    tb = _tensorboard(run_dir, cfg.tensorboard)
    evals: list[tuple[int, EvalResult]] = []
    sums: dict[str, float] = {}
    count = 0
    last_good: int | None = resumed_from
    bar = tqdm(
        total=cfg.steps, initial=start, disable=not progress, unit="step", dynamic_ncols=True,
        desc=f"{agent.name} {task.id}",
    )  # fmt: skip
    final_eval: EvalResult | None = None
    try:
        agent.train(True)
        for step in range(start, cfg.steps):
            batch = sampler.sample(batch_size)
            metrics = agent.update(batch, step)
            # Watch the losses (every metric when none is named so): a NaN there poisons the
            # weights, so stop before checkpointing them.
            watched = [k for k in metrics if "loss" in k] or list(metrics)
            bad = [k for k in watched if not math.isfinite(float(metrics[k]))]
            if bad:
                value = float(metrics[bad[0]])
                kept = (
                    f"last good checkpoint kept at {run_dir / 'checkpoints' / f'step_{last_good:08d}'}"
                    if last_good is not None
                    else "no checkpoint was written yet"
                )
                raise BenchError(
                    f"{bad[0]} became {'NaN' if math.isnan(value) else value} at step {step + 1}; "
                    "lower the learning rate (--set lr=...) or the gradient clip, or check the "
                    f"data for outliers; {kept}"
                )
            for sch in schedulers.values():
                sch.step()
            done = step + 1
            for k, v in metrics.items():
                sums[k] = sums.get(k, 0.0) + float(v)
            count += 1
            bar.update(1)

            if done % cfg.log_every == 0 or done == cfg.steps:
                means = {k: v / count for k, v in sums.items()}
                lr = next(iter(optimizers.values())).param_groups[0]["lr"] if optimizers else 0.0
                wall = round(elapsed(), 3)
                metrics_log.write({"step": done, "wall_time": wall, "lr": lr, **means})
                if on_progress is not None:
                    on_progress(TrainProgress(done, cfg.steps, wall, metrics=means))
                if tb is not None:
                    for k, v in means.items():
                        tb.add_scalar(f"train/{k}", v, done)
                    tb.add_scalar("train/lr", lr, done)
                bar.set_postfix({k: f"{v:.4g}" for k, v in list(means.items())[:2]}, refresh=False)
                sums, count = {}, 0

            if (cfg.eval_every and done % cfg.eval_every == 0) or done == cfg.steps:
                result = _evaluate(agent, task, cfg)
                wall = elapsed()
                _log_eval(done, wall, result, evals_log, run_dir, tb)
                evals.append((done, result))
                if done == cfg.steps:
                    final_eval = result
                if on_eval is not None:
                    on_eval(done, result)
                if on_progress is not None:
                    on_progress(TrainProgress(done, cfg.steps, round(wall, 3), eval=result))
                bar.set_postfix(
                    {
                        "return": f"{result.mean:.1f}",
                        **({"score": f"{result.score:.1f}"} if result.score is not None else {}),
                    },
                    refresh=False,
                )

            now = time.perf_counter()
            due = (cfg.checkpoint_every and done % cfg.checkpoint_every == 0) or (
                cfg.checkpoint_every_s and now - last_ckpt_time >= cfg.checkpoint_every_s
            )
            if due or done == cfg.steps:
                _save_checkpoint(
                    agent,
                    optimizers,
                    schedulers,
                    generators,
                    run_dir,
                    done,
                    elapsed(),
                    cfg.keep_checkpoints,
                )
                last_good, last_ckpt_time = done, now
        if start == cfg.steps:  # the last checkpoint was written, result.json was not
            final_eval = _logged_eval(run_dir / "evals.jsonl", start)
            if final_eval is None:
                final_eval = _evaluate(agent, task, cfg)
                _log_eval(start, elapsed(), final_eval, evals_log, run_dir, tb)
            evals.append((start, final_eval))
            if on_progress is not None:
                on_progress(TrainProgress(start, cfg.steps, round(elapsed(), 3), eval=final_eval))
    finally:
        bar.close()
        if tb is not None:
            tb.close()

    checkpoint = run_dir / "checkpoints" / f"step_{cfg.steps:08d}" / "agent"
    out = TrainResult(
        run_dir, cfg.steps, checkpoint, final_eval, tuple(evals), elapsed(), resumed_from
    )
    atomic_write_text(run_dir / "result.json", json.dumps(out.to_json(), indent=2))
    return out


def _read_result(run_dir: Path, step: int, resumed_from: int | None) -> TrainResult | None:
    """A finished run's result.json, or None when it is unreadable (then the final
    evaluation is taken from evals.jsonl or redone, and result.json rewritten)."""
    from pldt_bench.io import read_json_object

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


def _evaluate(agent: Agent, task: TaskSpec, cfg: TrainConfig) -> EvalResult:
    try:
        return evaluate(
            agent, task, cfg.eval_episodes, cfg.first_eval_seed, cfg.target_return,
            cfg.eval_n_envs, max_episode_steps=cfg.eval_max_episode_steps,
        )  # fmt: skip
    finally:
        agent.train(True)  # policy() switched the networks to eval mode


def _log_eval(step: int, wall: float, r: EvalResult, log: _CsvLog, run_dir: Path, tb: Any) -> None:
    log.write({
        "step": step, "wall_time": round(wall, 3), "return_mean": r.mean, "return_std": r.std,
        "score_mean": "" if r.score is None else r.score,
        "score_std": "" if r.score_std is None else r.score_std,
        "length_mean": float(r.lengths.mean()),
        "returns": " ".join(repr(float(x)) for x in r.returns),
    })  # fmt: skip
    with open(run_dir / "evals.jsonl", "a", encoding="utf-8") as f:
        f.write(json.dumps({"step": step, **r.to_json()}) + "\n")
    if tb is not None:
        tb.add_scalar("eval/return", r.mean, step)
        if r.score is not None:
            tb.add_scalar("eval/score", r.score, step)


def _logged_eval(path: Path, step: int) -> EvalResult | None:
    """The evaluation evals.jsonl holds for ``step``, if any."""
    if not path.exists():
        return None
    found = None
    for line in path.read_bytes().decode("utf-8", "replace").splitlines():
        try:
            data = json.loads(line)
            if data["step"] == step:
                found = EvalResult.from_json(data)
        except (ValueError, KeyError, TypeError, AttributeError):
            continue
    return found


def _truncate_jsonl(path: Path, last_step: int) -> None:
    if not path.exists():
        return
    keep = []
    for line in path.read_bytes().decode("utf-8", "replace").splitlines():
        try:
            if json.loads(line)["step"] <= last_step:
                keep.append(line)
        except (ValueError, KeyError, TypeError):
            continue
    atomic_write_text(path, "".join(line + "\n" for line in keep))


def _save_checkpoint(
    agent: Agent,
    optimizers: Mapping[str, torch.optim.Optimizer],
    schedulers: Mapping[str, Any],
    generators: Mapping[str, Any],
    run_dir: Path,
    step: int,
    elapsed: float,
    keep: int,
) -> None:
    """Weights + trainer state into step_N/, then the latest.json pointer, then prune."""
    ckpt_root = run_dir / "checkpoints"
    name = f"step_{step:08d}"
    folder = ckpt_root / name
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
        ckpt_root / "latest.json",
        json.dumps({"step": step, "dir": name, "manifest": sha256_bytes(manifest)}),
    )
    old = sorted(p for p in ckpt_root.glob("step_*") if p.is_dir() and p.name != name)
    for p in old[: max(0, len(old) - (keep - 1))]:
        shutil.rmtree(p, ignore_errors=True)


_STATE_KEYS = {"step": int, "elapsed": float, "optimizers": dict, "schedulers": dict,
               "torch_rng": torch.Tensor, "numpy_generators": str, "torch_generators": dict}  # fmt: skip


def _load_trainer_state(path: Path, step: int | None = None) -> dict[str, Any]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
        raise BenchError(
            f"{path} is unreadable ({first}); resume from an earlier checkpoint or use --no-resume"
        ) from None
    if not isinstance(state, dict) or state.get("format") != "pldt-bench-trainer":
        raise BenchError(f"{path} is not a pldt-bench trainer state; use --no-resume")
    if state.get("format_version", 0) > TRAINER_FORMAT:
        raise BenchError(f"{path} was written by a newer pldt-bench; upgrade the package")
    for key, kind in _STATE_KEYS.items():
        value = state.get(key)
        if not isinstance(value, kind) and not (kind is float and isinstance(value, int)):
            raise BenchError(f"{path} is incomplete (no valid {key!r}); use --no-resume")
    if step is not None and state["step"] != step:
        raise BenchError(
            f"{path} is of step {state['step']}, but latest.json names step {step}; the "
            "checkpoint was mixed up: use --no-resume"
        )
    return state

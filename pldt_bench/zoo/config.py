"""A zoo job's settings (``config.json``), its initial progress (``state.json``) and where
its run folder lives.

A job lives in one run folder, ``$PLDT_BENCH_HOME/zoo/<run>/``::

    config.json          the job (env, algorithm, step target, seed, hyperparameters)
    state.json           progress: steps, wall time, evaluations, checkpoint, medium snapshot
    ckpt-<steps>/        SB3 model.zip + replay_buffer.pkl + the recorder's open episode
    eval.csv             one row per evaluation
    snapshots/           every evaluation's actor as a BehaviourPolicy (safetensors + json)
    replay/              recorded episodes in EpisodeSet npz chunks, until the medium snapshot
    medium-replay.npz    all transitions from step 0 to the medium snapshot, as an EpisodeSet
    log.txt              progress lines (when started with the nohup command of the README)

The job itself is :mod:`pldt_bench.zoo.job`; shipping its snapshots :mod:`pldt_bench.zoo.ship`.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pldt_bench.errors import BenchError, DataError, UnknownIdError
from pldt_bench.paths import home
from pldt_bench.zoo.quality import MEDIUM_SCORE

ALGORITHMS = ("SAC", "TD3", "DQN")
CONFIG_VERSION = 1

# Per-algorithm defaults for continuous control. TD3: the author's code (sfujim/TD3 main.py:
# 256-256 MLPs, lr 3e-4, batch 256, 25k random start steps, exploration noise 0.1, policy
# delay 2, target noise 0.2 clipped at 0.5). SAC: SB3 defaults (256-256, lr 3e-4, batch 256,
# automatic entropy) with rl-baselines3-zoo's 10k start steps for MuJoCo. fused_adam: torch's
# fused CPU Adam for actor and critics (same update rule; ~10 % more steps/s here than SB3's
# default per-tensor loop, measured on Walker2d-v5 at 65 vs 72 steps/s).
CONTINUOUS_DEFAULTS: Mapping[str, Mapping[str, Any]] = {
    "TD3": {
        "learning_rate": 3e-4, "batch_size": 256, "learning_starts": 25_000, "tau": 0.005,
        "gamma": 0.99, "policy_delay": 2, "target_policy_noise": 0.2, "target_noise_clip": 0.5,
        "net_arch": [256, 256], "action_noise_std": 0.1, "fused_adam": True,
    },
    "SAC": {
        "learning_rate": 3e-4, "batch_size": 256, "learning_starts": 10_000, "tau": 0.005,
        "gamma": 0.99, "net_arch": [256, 256], "fused_adam": True,
    },
}  # fmt: skip
# DQN (Atari): rl-baselines3-zoo hyperparams/dqn.yml atari entry (Nature DQN CNN), except
# features_dim: the CNN's fully connected layer has 256 units, not Nature DQN's 512, because the
# Atari mixtures ship five snapshots per game (20 networks): at 512 units each is 1.68M
# parameters (3.4 MB in float16, 67 MB in all, over the zoo's 50 MB); at 256, 0.88M (1.8 MB).
DQN_DEFAULTS: Mapping[str, Any] = {
    "learning_rate": 1e-4, "batch_size": 32, "learning_starts": 100_000, "buffer_size": 100_000,
    "target_update_interval": 1000, "train_freq": 4, "gradient_steps": 1,
    "exploration_fraction": 0.1, "exploration_final_eps": 0.01, "optimize_memory_usage": False,
    "features_dim": 256, "fused_adam": True,
}  # fmt: skip
# Keys of the defaults that are not SB3 constructor arguments (they go into policy_kwargs or
# the action noise).
POLICY_KEYS = ("net_arch", "action_noise_std", "fused_adam", "features_dim")


@dataclass(frozen=True)
class JobConfig:
    """One zoo training job (written to config.json; a resumed job must match it)."""

    env: str
    """Catalogue env name ('hopper')."""
    algorithm: str = "TD3"
    """'TD3', 'SAC' (continuous control) or 'DQN' (Atari)."""
    total_steps: int = 1_000_000
    """Environment-step target of the whole run (all resumed segments together)."""
    seed: int = 0
    """Training seed (SB3 model and environment)."""
    quality: str = "expert"
    """What the run is for: 'expert' (train to the end), 'medium' (stop after the medium
    snapshot and its replay export), 'stages' (Atari mixture: keep every snapshot)."""
    eval_every: int = 10_000
    """Evaluate (and export a snapshot) every this many environment steps."""
    eval_episodes: int = 10
    """Episodes per evaluation (>= 10: the zoo issue's minimum)."""
    eval_seed: int = 1_000_000
    """Evaluation episode i uses reset(seed=eval_seed + i): fixed, apart from training seeds."""
    eval_epsilon: float | None = None
    """ε-greedy during evaluations of discrete policies; None → 0.05 for DQN (Mnih et al. 2015
    evaluated with ε = 0.05; a greedy Atari policy can stall forever, e.g. never pressing FIRE)."""
    eval_max_episode_steps: int | None = None
    """Time limit of evaluation episodes in agent steps when shorter than the catalogue's
    (Atari: 27 000 = 108k frames, Machado et al. 2018); None: the catalogue's. Mnih et al. 2015
    evaluated for at most 5 min of play (18 000 frames = 4 500 steps). A cap matters only for
    a policy that stalls without losing (Seaquest's early Q-networks idle at the surface, so
    every 27k-step evaluation episode ran to the limit); the cap is recorded in each
    evaluation, and shipping a snapshot re-measures it with the same cap."""
    checkpoint_every_s: float = 300.0
    """Seconds between periodic checkpoints."""
    record_replay: bool = True
    """Record every training transition until the medium snapshot (medium-replay)."""
    medium_score: float = MEDIUM_SCORE
    """Normalised score at which the first snapshot becomes the medium policy."""
    hyperparameters: Mapping[str, Any] = field(default_factory=dict)
    """Overrides of the algorithm defaults (CONTINUOUS_DEFAULTS / DQN_DEFAULTS)."""
    run: str = ""
    """Run folder name under $PLDT_BENCH_HOME/zoo ('' → '<env>-<algo>-s<seed>')."""
    init_from: str = ""
    """A parked run (``datasets/zoo-runs/<run>``) whose networks and optimiser state start this
    run: fine-tuning on a related environment with the same spaces (HalfCheetah-v5 → Cheetah-dir
    forward). The step count starts at 0; the replay buffer is filled with REFILL_STEPS steps of
    the inherited actor (with its exploration noise) before the updates begin."""

    @property
    def run_name(self) -> str:
        return self.run or f"{self.env.replace('_', '-')}-{self.algorithm.lower()}-s{self.seed}"

    @property
    def evaluation_epsilon(self) -> float:
        if self.eval_epsilon is not None:
            return float(self.eval_epsilon)
        return 0.05 if self.algorithm == "DQN" else 0.0

    def resolved_hyperparameters(self) -> dict[str, Any]:
        """The defaults of the algorithm with this job's overrides applied."""
        base = DQN_DEFAULTS if self.algorithm == "DQN" else CONTINUOUS_DEFAULTS[self.algorithm]
        return {**base, **self.hyperparameters}

    def validate(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise BenchError(f"unknown algorithm {self.algorithm!r}; use one of {ALGORITHMS}")
        if self.total_steps <= 0 or self.eval_every <= 0:
            raise BenchError("--steps and eval_every must be positive")
        if self.eval_episodes < 1:
            raise BenchError("eval_episodes must be >= 1 (the zoo ships evaluations of >= 10)")
        cap = self.eval_max_episode_steps
        if cap is not None and cap < 1:
            raise BenchError(f"--eval-max-episode-steps must be >= 1 (agent steps), got {cap}")
        if self.quality not in ("expert", "medium", "stages"):
            raise BenchError(f"unknown quality {self.quality!r}; use expert, medium or stages")


def run_dir(name: str) -> Path:
    """The folder of zoo run `name`: $PLDT_BENCH_HOME/zoo/<name>."""
    return home() / "zoo" / name


def write_json(path: Path, obj: Any) -> None:
    """Replace `path` with `obj` as JSON atomically (a crash leaves the old file)."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def local_run(run_name: str, marker: str, hint: str) -> Path:
    """The local run folder of `run_name`, which must hold `marker`; else the runs that do."""
    run = run_dir(run_name)
    if not (run / marker).exists():
        found = sorted(p.parent.name for p in run.parent.glob(f"*/{marker}"))
        raise UnknownIdError("zoo run", run_name, found, hint=hint)
    return run


def job_config(cfg_json: Mapping[str, Any]) -> JobConfig:
    """A run's config.json back as a JobConfig (keys it does not know, e.g. zoo_env, left out)."""
    known = {f.name for f in dataclasses.fields(JobConfig)}
    return JobConfig(**{k: v for k, v in cfg_json.items() if k in known})


def read_json(path: Path) -> Any:
    """A run file's JSON; a missing or corrupt file fails naming the fix."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path} is missing; start the run without --resume") from None
    except ValueError as exc:  # bad JSON, or bytes that are not UTF-8
        raise DataError(f"{path} is corrupt ({exc}); delete the run folder to restart") from None


# Settings a resumed run may change; every other one defines the run and must match.
# zoo_env is descriptive (catalogue references may be filled in later); eval_every and
# eval_max_episode_steps only set how often snapshots are taken and how long evaluation
# episodes may run (evaluations use their own environments and generator, so the training is
# the same); settings a newer version added are compared only when the run's
# config.json has them.
MUTABLE = frozenset(
    {"total_steps", "checkpoint_every_s", "quality", "config_version", "zoo_env", "eval_every",
     "eval_max_episode_steps"}
)  # fmt: skip


def initial_state() -> dict[str, Any]:
    """The state.json of a run at step 0."""
    return {
        "format_version": CONFIG_VERSION, "steps": 0, "wall_time_s": 0.0, "checkpoint": None,
        "evaluations": [], "best": None, "medium": None, "recording": False,
        "replay_chunks": [], "medium_replay": None, "status": "new", "evals_done_at": 0,
    }  # fmt: skip


def jsonable_config(cfg: JobConfig) -> dict[str, Any]:
    """`cfg` as config.json holds it (with the format version)."""
    d = asdict(cfg)
    d["hyperparameters"] = dict(cfg.hyperparameters)
    d["config_version"] = CONFIG_VERSION
    return d


__all__ = [
    "ALGORITHMS", "CONFIG_VERSION", "CONTINUOUS_DEFAULTS", "DQN_DEFAULTS", "MUTABLE", "POLICY_KEYS",
    "JobConfig", "initial_state", "job_config", "jsonable_config", "local_run", "read_json",
    "run_dir", "write_json",
]  # fmt: skip

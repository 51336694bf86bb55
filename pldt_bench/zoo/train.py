"""Zoo training jobs: one stable-baselines3 run on one environment, resumable, that exports
behaviour-policy snapshots and records its own transitions (for medium-replay).

A job lives in one run folder, ``$PLDT_BENCH_HOME/zoo/<run>/``::

    config.json          the job (env, algorithm, step target, seed, hyperparameters)
    state.json           progress: steps, wall time, evaluations, checkpoint, medium snapshot
    ckpt-<steps>/        SB3 model.zip + replay_buffer.pkl + the recorder's open episode
    eval.csv             one row per evaluation
    snapshots/           every evaluation's actor as a BehaviourPolicy (safetensors + json)
    replay/              recorded episodes in EpisodeSet npz chunks, until the medium snapshot
    medium-replay.npz    all transitions from step 0 to the medium snapshot, as an EpisodeSet
    log.txt              progress lines (when started with the nohup command of the README)

The SB3 checkpoint files (zip, replay-buffer pickle) are local only: they resume a run on the
machine that wrote them and never cross machines. Everything that leaves the machine is a
BehaviourPolicy (safetensors), an EpisodeSet (npz) or a parked run (:mod:`pldt_bench.zoo.park`:
networks and optimisers as safetensors, committed so another machine resumes the run).

Checkpoints are written every ``checkpoint_every_s`` seconds, at the end and on SIGTERM/SIGINT:
first into ``ckpt-<steps>.tmp/``, renamed when complete, then ``state.json`` is replaced — so a
crash at any moment leaves the previous checkpoint intact. ``--resume`` reloads the last one and
continues to the same step target. A resumed run is not bit-identical to an uninterrupted one
(the environment is reset and re-seeded with ``seed + steps``, the open episode is closed as
truncated, and the step in flight when a stop was requested is lost).

Quality levels (D4RL, Fu et al. 2020, sec. 5): "medium" = the policy of a run stopped at about a
third of expert performance; "medium-replay" = that run's replay buffer; "expert" = the fully
trained policy. Here the medium snapshot is the first evaluation whose normalised score reaches
MEDIUM_SCORE; the expert candidate is the best evaluation at the end; names are only given when
the measured score meets the level (:func:`quality_of`).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import inspect
import json
import os
import shutil
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pldt_bench.cli.zoo import ALGORITHMS, add_train_arguments
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.policy import (
    BehaviourPolicy,
    Evaluation,
    Provenance,
    from_sb3,
    load_policy,
    package_versions,
)
from pldt_bench.errors import BenchError, DataError, UnknownIdError
from pldt_bench.paths import home

CONFIG_VERSION = 1

# D4RL "medium": about one third of expert (Fu et al. 2020). We take the first evaluation at or
# above a normalised score of 100/3 and accept a shipped "medium" policy in [MEDIUM_MIN, MEDIUM_MAX]
# (D4RL's own medium datasets average 40-62 normalised: d4rl infos, halfcheetah/hopper/walker2d).
MEDIUM_SCORE = 100.0 / 3.0
MEDIUM_MIN, MEDIUM_MAX = 25.0, 65.0
# "expert": D4RL's expert defines 100; we call a policy expert when it reaches 90 (within 10%).
EXPERT_MIN = 90.0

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
_POLICY_KEYS = ("net_arch", "action_noise_std", "fused_adam", "features_dim")


# ------------------------------------------------------------------------ environments
@dataclass(frozen=True)
class ZooEnv:
    """Which environment a zoo job trains on, and how its returns are normalised."""

    name: str
    """Catalogue env name ('hopper', 'cheetah_dir_forward', 'pen', 'breakout')."""
    family: str
    """Catalogue family ('mujoco', 'cheetah_dir', 'adroit', 'atari')."""
    env_id: str
    """Gymnasium id ('Hopper-v5', 'pldt_bench/CheetahDir-v0')."""
    env_kwargs: Mapping[str, Any]
    """Keyword arguments for gymnasium.make (Cheetah-dir: direction)."""
    max_episode_steps: int
    """Episode time limit (the catalogue's)."""
    ref_min: float | None
    """Return scored 0 (None while the catalogue's reference is a placeholder)."""
    ref_max: float | None
    """Return scored 100."""
    ref_source: str
    """Where the references come from."""


def zoo_env(name: str) -> ZooEnv:
    """Look an environment up in the task catalogue by env name ('hopper', 'cheetah-dir')."""
    from pldt_bench.catalog import registry

    key = name.replace("-", "_")
    tasks: dict[str, Any] = {}
    for task in registry():
        tasks.setdefault(task.env_name, task)
    if key not in tasks:
        raise UnknownIdError(
            "zoo environment", name, tasks, hint="use a catalogue env name ('hopper', 'pen', ...)"
        )
    t = tasks[key]
    ref = t.reference
    return ZooEnv(
        name=key, family=t.family, env_id=t.env_id, env_kwargs=dict(t.env_kwargs),
        max_episode_steps=t.max_episode_steps, ref_min=ref.min if ref.ready else None,
        ref_max=ref.max if ref.ready else None, ref_source=ref.source,
    )  # fmt: skip


def make_env(
    env_id: str,
    env_kwargs: Mapping[str, Any] | None = None,
    *,
    train: bool = True,
    max_episode_steps: int | None = None,
) -> Any:
    """Build one Gymnasium environment by id + kwargs (every job goes through here).

    `max_episode_steps` (agent steps) replaces the registered time limit: the catalogue's may
    differ (AdroitHandPen-v1 registers 200 steps, D4RL's pen and its references use 100).

    MuJoCo / Adroit / Cheetah-dir: ``gymnasium.make(env_id, **kwargs)``. Atari (``ALE/...``): the
    DQN preprocessing of Mnih et al. 2015 as SB3's AtariWrapper does it (30 no-op starts, frame
    skip 4 with max-pool, 84×84 grey, 4-frame stack), plus, when ``train``, life loss as
    terminal and rewards clipped to their sign (training signals only; evaluations use
    ``train=False`` and score the game's true return)."""
    import gymnasium as gym

    import pldt_bench  # noqa: F401 - registers pldt_bench/* environments (Cheetah-dir)
    from pldt_bench.environments.registration import quiet_known_mujoco_warnings

    quiet_known_mujoco_warnings()

    kwargs = dict(env_kwargs or {})
    if env_id.startswith("ALE/"):
        import ale_py

        gym.register_envs(ale_py)
        env = gym.make(env_id, **kwargs)
        env = gym.wrappers.AtariPreprocessing(
            env, noop_max=30, frame_skip=4, screen_size=84, terminal_on_life_loss=train,
            grayscale_obs=True, scale_obs=False,
        )  # fmt: skip
        if max_episode_steps is not None:  # after the frame skip: agent steps, not frames
            env = gym.wrappers.TimeLimit(env, max_episode_steps)
        if train:
            env = gym.wrappers.TransformReward(env, lambda r: float(np.sign(float(r))))
        return gym.wrappers.FrameStackObservation(env, 4)
    if env_id.startswith("AdroitHand"):
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    return gym.make(env_id, **kwargs)


def env_factory(
    zenv: ZooEnv, *, train: bool = False, max_episode_steps: int | None = None
) -> Callable[[], Any]:
    """A maker of `zenv`'s environment with the catalogue's time limit, or the shorter
    `max_episode_steps` (an evaluation cap; see :func:`make_env`)."""
    limit = zenv.max_episode_steps
    if max_episode_steps is not None:
        limit = min(limit, max_episode_steps) if limit else max_episode_steps
    return lambda: make_env(zenv.env_id, zenv.env_kwargs, train=train,
                            max_episode_steps=limit)  # fmt: skip


# ------------------------------------------------------------------------ evaluation
def _ref_range(env: ZooEnv) -> float | None:
    if env.ref_min is None or env.ref_max is None:
        return None
    return env.ref_max - env.ref_min


def normalised(value: float, env: ZooEnv) -> float | None:
    """100·(R − ref_min)/(ref_max − ref_min), or None without references (scores.md)."""
    if env.ref_min is None or env.ref_max is None:
        return None
    return 100.0 * (value - env.ref_min) / (env.ref_max - env.ref_min)


def evaluate(
    policy: BehaviourPolicy,
    env_fn: Callable[[], Any],
    *,
    episodes: int = 10,
    first_seed: int = 0,
    rng: np.random.Generator | None = None,
    deterministic: bool = True,
    epsilon: float = 0.0,
    zenv: ZooEnv | None = None,
    env_id: str = "",
    max_episode_steps: int | None = None,
) -> Evaluation:
    """Play `episodes` episodes (episode i: reset(seed=first_seed + i)) in lockstep, one batched
    act() per step, and summarise the returns. Same seeds → same numbers.

    `max_episode_steps` is only recorded (Evaluation.max_episode_steps): an evaluation cap
    shorter than the task's limit must already be applied by `env_fn`
    (``env_factory(zenv, max_episode_steps=...)``)."""
    if episodes < 1:
        raise BenchError(f"episodes must be >= 1, got {episodes}")
    rng = rng if rng is not None else np.random.default_rng(first_seed)
    envs = [env_fn() for _ in range(episodes)]
    obs = np.stack([e.reset(seed=first_seed + i)[0] for i, e in enumerate(envs)])
    returns, lengths = np.zeros(episodes), np.zeros(episodes, dtype=np.int64)
    alive = np.ones(episodes, dtype=bool)
    while alive.any():
        idx = np.flatnonzero(alive)
        actions = policy.act(obs[idx], rng, deterministic=deterministic, epsilon=epsilon)
        for j, i in enumerate(idx):
            o, r, term, trunc, _ = envs[i].step(actions[j])
            returns[i] += float(r)
            lengths[i] += 1
            obs[i] = o
            if term or trunc:
                alive[i] = False
    for e in envs:
        e.close()
    mean, std = float(returns.mean()), float(returns.std())
    score = normalised(mean, zenv) if zenv else None
    scale = _ref_range(zenv) if zenv else None
    return Evaluation(
        return_mean=mean, return_std=std, episodes=episodes, first_seed=first_seed,
        env_id=env_id or (zenv.env_id if zenv else ""), deterministic=deterministic,
        epsilon=epsilon, length_mean=float(lengths.mean()), normalised_score=score,
        normalised_std=100.0 * std / scale if scale else None,
        reference=f"{zenv.name}: {zenv.ref_source}" if zenv and score is not None else "",
        max_episode_steps=max_episode_steps,
    )  # fmt: skip


def quality_of(score: float | None) -> str | None:
    """'expert' / 'medium' when a normalised score meets that level's definition, else None."""
    if score is None:
        return None
    if score >= EXPERT_MIN:
        return "expert"
    if MEDIUM_MIN <= score <= MEDIUM_MAX:
        return "medium"
    return None


# ------------------------------------------------------------------------ job config / state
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


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


def _local_run(run_name: str, marker: str, hint: str) -> Path:
    """The local run folder of `run_name`, which must hold `marker`; else the runs that do."""
    run = run_dir(run_name)
    if not (run / marker).exists():
        found = sorted(p.parent.name for p in run.parent.glob(f"*/{marker}"))
        raise UnknownIdError("zoo run", run_name, found, hint=hint)
    return run


def _job_config(cfg_json: Mapping[str, Any]) -> JobConfig:
    """A run's config.json back as a JobConfig (keys it does not know, e.g. zoo_env, left out)."""
    known = {f.name for f in dataclasses.fields(JobConfig)}
    return JobConfig(**{k: v for k, v in cfg_json.items() if k in known})


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path} is missing; start the run without --resume") from None
    except ValueError as exc:  # bad JSON, or bytes that are not UTF-8
        raise DataError(f"{path} is corrupt ({exc}); delete the run folder to restart") from None


# ------------------------------------------------------------------------ transition recorder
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


# ------------------------------------------------------------------------ the job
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
    def _env_fn(self, train: bool) -> Callable[[], Any]:
        cap = None if train else self.config.eval_max_episode_steps
        return env_factory(self.zenv, train=train, max_episode_steps=cap)

    def _new_model(self) -> Any:
        import stable_baselines3 as sb3
        from stable_baselines3.common.noise import NormalActionNoise

        hp = self.config.resolved_hyperparameters()
        env = self._env_fn(train=True)()
        kw: dict[str, Any] = {k: v for k, v in hp.items() if k not in _POLICY_KEYS}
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
        import stable_baselines3 as sb3

        cls = getattr(sb3, self.config.algorithm)
        env = self._env_fn(train=True)()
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
        """Create the run folder and model, or reload both from the last checkpoint."""
        from pldt_bench.zoo import park as parking

        cfg_path, state_path = self.dir / "config.json", self.dir / "state.json"
        parked = parking.parked_dir(self.config.run_name)
        unpark = resume and not state_path.exists() and (parked / "state.json").exists()
        if resume:
            if not state_path.exists() and not unpark:
                raise DataError(
                    f"no run to resume at {self.dir} (and none parked at {parked}); start it "
                    "without --resume first"
                )
            # Checked before anything is copied: a refused unpark leaves no local folder.
            old_path = cfg_path if state_path.exists() else parked / "config.json"
            old = _read_json(old_path)
            if not self.config.init_from and old.get("init_from"):
                # Where the networks came from is the run's history, not a setting to repeat.
                self.config = dataclasses.replace(self.config, init_from=old["init_from"])
            mine = self._config_json()
            diff = sorted(k for k in mine if k not in _MUTABLE and k in old and old[k] != mine[k])
            if diff:
                raise BenchError(
                    f"--resume with different settings ({', '.join(diff)}) than {old_path}; "
                    "use the original arguments or another --run name"
                )
            if unpark:
                parking.copy_parked(parked, self.dir)
                self.log(f"unparked {self.config.run_name} from {parked}")
            self.state = _read_json(state_path)
            if old.get("total_steps") != self.config.total_steps:
                self.log(
                    f"step target changed {old.get('total_steps')} -> {self.config.total_steps}"
                )
            _write_json(cfg_path, mine)
            self._clean_partial_files()
            ckpt = self.dir / self.state["checkpoint"] if self.state.get("checkpoint") else None
            if unpark:
                try:
                    self._unpark()
                except BaseException:
                    shutil.rmtree(self.dir, ignore_errors=True)  # the parked copy stays intact
                    raise
            elif ckpt is None:
                self.log("no checkpoint yet: restarting from step 0")
                for stale in ("eval.csv", "medium-replay.npz"):
                    (self.dir / stale).unlink(missing_ok=True)
                shutil.rmtree(self.dir / "snapshots", ignore_errors=True)
                shutil.rmtree(self.dir / "replay", ignore_errors=True)
                self._fresh_model_and_state()  # stopped during an --init-from refill: again
                if self.state.get("init_from"):
                    _write_json(state_path, self.state)
                    self._refill_inherited()
            else:
                self.model = self._load_model(ckpt)
                if self.state.get("recording", False):
                    self.recorder.load_open(ckpt / "open_episode.npz")
                self.log(f"resumed {self.config.run_name} at step {self.model.num_timesteps}")
        else:
            if state_path.exists():
                raise BenchError(
                    f"run {self.config.run_name!r} already exists at {self.dir}; pass --resume "
                    "to continue it, or --run NAME / --seed to start another"
                )
            self._fresh_model_and_state()  # first, so bad settings leave no run folder
            self.dir.mkdir(parents=True, exist_ok=True)
            _write_json(cfg_path, self._config_json())
            _write_json(state_path, self.state)
            self.log(f"started {self.config.run_name} in {self.dir}")
            if self.state.get("init_from"):
                self._refill_inherited()

    def _fresh_model_and_state(self) -> None:
        """A new model and a step-0 state; with ``init_from``, the parked run's networks."""
        self.model = self._new_model()
        inherited = self._inherit() if self.config.init_from else None
        self.state = _initial_state()
        self.state["recording"] = bool(self.config.record_replay) and self._can_record()
        if inherited is not None:
            self.state["init_from"] = inherited

    def _inherit(self) -> dict[str, Any]:
        """Load the networks and optimisers of the parked run ``init_from`` into the new model
        (same algorithm and sizes; checked) and reset its counters: this run's steps start at 0."""
        from pldt_bench.zoo import park as parking

        name = self.config.init_from
        source = parking.parked_dir(name)
        if not (source / "checkpoint.json").exists():
            parked = sorted(p.parent.name for p in source.parent.glob("*/checkpoint.json"))
            raise UnknownIdError("parked zoo run", name, parked,
                                 hint="park it first: `pldt-bench policies park RUN`")  # fmt: skip
        theirs = _read_json(source / "config.json")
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
        from pldt_bench.zoo import park as parking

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
        from pldt_bench.zoo import park as parking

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
        from pldt_bench.zoo import park as parking

        state_path = self.dir / "state.json"
        if not state_path.exists():
            raise DataError(f"no zoo run at {self.dir}; `pldt-bench policies list --runs`")
        name = _read_json(state_path).get("checkpoint")
        if not name:
            raise DataError(f"{self.config.run_name} has no checkpoint yet; park it after one")
        ckpt = self.dir / name
        # The checkpoint's own copy of the state (older checkpoints: state.json, which may list
        # evaluations made after the checkpoint).
        self.state = _read_json(
            ckpt / "state.json" if (ckpt / "state.json").exists() else state_path
        )
        self.model = self._load_model(ckpt, buffer=False)
        return parking.park(self.dir, self.state, self.model, out)

    def _config_json(self) -> dict[str, Any]:
        return {**_jsonable_config(self.config), "zoo_env": asdict(self.zenv)}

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
        _write_json(tmp / "state.json", {**self.state, "checkpoint": name, "steps": steps,
                                         "wall_time_s": wall})  # fmt: skip
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        old = self.state.get("checkpoint")
        self.state.update(checkpoint=name, steps=steps, wall_time_s=wall)
        _write_json(self.dir / "state.json", self.state)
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
            hyperparameters=self._provenance_hyperparameters(), versions=package_versions(),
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
            policy, self._env_fn(train=False), episodes=self.config.eval_episodes,
            first_seed=self.config.eval_seed, zenv=self.zenv,
            epsilon=self.config.evaluation_epsilon,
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
        _write_json(self.dir / "state.json", self.state)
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
    def run(self) -> dict[str, Any]:
        """Train to the step target (or until stopped), checkpointing; returns the state."""
        import torch
        from stable_baselines3.common.callbacks import BaseCallback

        torch.set_num_threads(1)
        job = self
        self._segment_start = time.time()
        self._wall_base = float(self.state.get("wall_time_s", 0.0))  # earlier segments
        self._last_ckpt = time.time()
        remaining = self.config.total_steps - int(self.model.num_timesteps)
        if self.config.quality == "medium" and self.state.get("medium") is not None:
            remaining = 0
        if remaining <= 0:
            self.log("nothing to do: the step target is reached")
            return self.state

        class ZooCallback(BaseCallback):
            def __init__(self) -> None:
                super().__init__()
                self.t_log, self.n_log = time.time(), int(job.model.num_timesteps)

            def _on_step(self) -> bool:
                medium_done = job.config.quality == "medium" and job.state.get("medium")
                if job.stop_requested or medium_done:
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

        def on_signal(signum: int, _frame: Any) -> None:
            job.log(f"signal {signum}: checkpointing and stopping")
            job.stop_requested = True

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
        self.state["status"] = "running"
        try:
            while remaining > 0 and not self.stop_requested:
                self.model.learn(remaining, callback=ZooCallback(), reset_num_timesteps=False,
                                 progress_bar=False)  # fmt: skip
                remaining = self.config.total_steps - int(self.model.num_timesteps)
                if self.config.quality == "medium" and self.state.get("medium") is not None:
                    break
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            done = int(self.model.num_timesteps) >= self.config.total_steps or (
                self.config.quality == "medium" and self.state.get("medium") is not None
            )
            self.state["status"] = "finished" if done else "stopped"
            if self.state.get("recording"):
                self.recorder.cut()  # the next segment starts a fresh episode in any case
            self.checkpoint()
        self.log(f"{self.state['status']} at step {self.model.num_timesteps}")
        return self.state


# Settings a resumed run may change; every other one defines the run and must match.
# zoo_env is descriptive (catalogue references may be filled in later); eval_every and
# eval_max_episode_steps only set how often snapshots are taken and how long evaluation
# episodes may run (evaluations use their own environments and generator, so the training is
# the same); settings a newer version added are compared only when the run's
# config.json has them.
_MUTABLE = frozenset(
    {"total_steps", "checkpoint_every_s", "quality", "config_version", "zoo_env", "eval_every",
     "eval_max_episode_steps"}
)  # fmt: skip


def _initial_state() -> dict[str, Any]:
    return {
        "format_version": CONFIG_VERSION, "steps": 0, "wall_time_s": 0.0, "checkpoint": None,
        "evaluations": [], "best": None, "medium": None, "recording": False,
        "replay_chunks": [], "medium_replay": None, "status": "new", "evals_done_at": 0,
    }  # fmt: skip


def _jsonable_config(cfg: JobConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["hyperparameters"] = dict(cfg.hyperparameters)
    d["config_version"] = CONFIG_VERSION
    return d


def _append_csv(path: Path, row: Mapping[str, Any]) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def export_replay(
    run: Path,
    state: Mapping[str, Any],
    zenv: ZooEnv,
    cfg: JobConfig,
    out: Path | None = None,
) -> Path:
    """Concatenate the run's replay chunks into ``medium-replay.npz`` (or `out`), an EpisodeSet
    with float32 observations (chunks of early runs hold float64)."""
    chunks = [EpisodeSet.load_npz(run / c) for c in state.get("replay_chunks", [])]
    if not chunks:
        raise DataError(f"{run} recorded no transitions; was record_replay off?")
    medium = state.get("medium") or {}
    meta = {
        "source": "pldt-bench zoo: every transition of the training run up to its medium snapshot",
        "env_id": zenv.env_id, "env_kwargs": dict(zenv.env_kwargs), "algorithm": cfg.algorithm,
        "seed": cfg.seed, "run": cfg.run_name, "until_step": medium.get("steps"),
        "medium_snapshot": medium.get("snapshot"), "versions": package_versions(),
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
    cfg_json = _read_json(run / "config.json")
    state = _read_json(run / "state.json")
    if not state.get("medium"):
        raise DataError(
            f"run {run_name!r} has no medium snapshot yet (best normalised score so far: "
            f"{(state.get('best') or {}).get('normalised')}); resume it until it does"
        )
    zenv = ZooEnv(**cfg_json["zoo_env"]) if "zoo_env" in cfg_json else zoo_env(cfg_json["env"])
    cfg = _job_config(cfg_json)
    return export_replay(run, state, zenv, cfg, Path(out) if out is not None else None)


# ------------------------------------------------------------------------ shipping
def ship(
    snapshot: str | Path,
    name: str,
    *,
    out_dir: str | Path | None = None,
    episodes: int = 100,
    first_seed: int = 0,
    half: bool = True,
    quality: str | None = None,
    note: str = "",
    max_episode_steps: int | None = None,
) -> Path:
    """Copy a run snapshot into the shipped policies (`datasets/policies/<name>`), re-measured.

    Re-evaluates over `episodes` seeded episodes (100 by default: hopper's first expert
    candidate measured 90.5 over 20 episodes and 86.1 over 100), float32 and, if `half`, float16
    weights: float16 is kept only when its mean return is within 1% of the reference range — or
    of |R| without references — of float32's. Episodes are capped at `max_episode_steps`, or
    as the snapshot's own evaluation was (the run's ``eval_max_episode_steps``). Refuses an
    'expert'/'medium' name (or `quality`) that the measured score does not reach. `note` is
    prepended to the shipped notes (e.g. which stage it is)."""
    from pldt_bench.data.policy import policies_dir

    policy = load_policy(snapshot)
    prov = policy.provenance
    if prov is None:
        raise DataError(f"{snapshot} has no provenance; export snapshots with the zoo")
    zenv = _zenv_for(prov)
    cap = max_episode_steps
    if cap is None and policy.evaluation is not None:
        cap = policy.evaluation.max_episode_steps  # as the run evaluated it
    env_fn = env_factory(zenv, max_episode_steps=cap)
    eps = 0.05 if policy.spec.discrete else 0.0  # as JobConfig.evaluation_epsilon
    ev32 = evaluate(policy, env_fn, episodes=episodes, first_seed=first_seed, zenv=zenv,
                    epsilon=eps, max_episode_steps=cap)  # fmt: skip
    level = quality or next((q for q in ("expert", "medium") if name.endswith(f"-{q}")), None)
    got = quality_of(ev32.normalised_score)
    unreferenced = ev32.normalised_score is None
    if level in ("expert", "medium") and got != level and not unreferenced:
        raise BenchError(
            f"{name!r} claims {level} but the measured normalised score is "
            f"{ev32.normalised_score}; name it for what it is (e.g. '{zenv.name}-"
            f"{prov.algorithm.lower()}-{prov.total_steps // 1000}k')"
        )
    out = Path(out_dir) if out_dir is not None else policies_dir()
    tmp = out / f".{name}-f16-check"
    use_half, ev = False, ev32
    if half:
        policy.save(tmp, half=True)
        ev16 = evaluate(load_policy(tmp), env_fn, episodes=episodes, first_seed=first_seed,
                        zenv=zenv, epsilon=eps, max_episode_steps=cap)  # fmt: skip
        scale = _ref_range(zenv) or abs(ev32.return_mean)
        use_half = abs(ev16.return_mean - ev32.return_mean) <= 0.01 * max(scale, 1e-9)
        ev = ev16 if use_half else ev32
        for suffix in (".json", ".safetensors"):
            tmp.with_suffix(suffix).unlink(missing_ok=True)
    notes = (
        f"float16 weights; float32 mean return {ev32.return_mean:.1f}" if use_half
        else "float32 weights"
    )  # fmt: skip
    if unreferenced:
        # Cheetah-dir: no published reference; its REF_MAX is defined as this policy's return.
        notes += "; no reference score for this environment: the quality name is the trainer's"
    if note:
        notes = f"{note}; {notes}"
    meta = policy.with_info(name=name, evaluation=ev, notes=notes).save(out / name, half=use_half)
    write_readme(out)
    return meta


def stage_snapshots(
    evaluations: Sequence[Mapping[str, Any]], stages: int, learning_starts: int = 0
) -> list[Mapping[str, Any]]:
    """The `stages` evaluations nearest to i/stages of the run's last evaluated step (i = 1..K),
    in training order, all distinct: a DQN-replay-like spread from early to final play.

    Snapshots taken before `learning_starts` all hold the initial network (no update yet): only
    the last of them counts, so that no two stages are the same policy."""
    evals = sorted(evaluations, key=lambda e: int(e["steps"]))
    untrained = [e for e in evals if int(e["steps"]) <= learning_starts]
    evals = untrained[-1:] + [e for e in evals if int(e["steps"]) > learning_starts]
    if stages < 1:
        raise BenchError(f"--stages must be >= 1, got {stages}")
    if len(evals) < stages:
        raise DataError(
            f"the run has {len(evals)} evaluated snapshots of distinct networks (one before "
            f"learning starts at step {learning_starts}), fewer than --stages {stages}; train "
            "it longer (--resume) or ship fewer stages"
        )
    last, prev = int(evals[-1]["steps"]), -1
    picked: list[Mapping[str, Any]] = []
    for i in range(1, stages + 1):
        # after the stage before, leaving one snapshot for each stage still to pick
        window = range(prev + 1, len(evals) - (stages - i))
        prev = min(window, key=lambda k: abs(int(evals[k]["steps"]) - last * i / stages))
        picked.append(evals[prev])
    return picked


def ship_stages(
    run_name: str,
    prefix: str = "",
    *,
    stages: int = 5,
    episodes: int = 10,
    out_dir: str | Path | None = None,
    half: bool = True,
) -> list[Path]:
    """Ship `stages` snapshots of one run as ``<prefix>-1 … <prefix>-K`` (training order): the
    Atari mixtures' policies (``datasets/atari.toml``). Each is re-measured over `episodes`
    (>= 10) seeded episodes by :func:`ship`, with the run's evaluation cap (its config's
    ``eval_max_episode_steps``, also for snapshots taken before it was set); its notes say which
    stage and step it is."""
    if episodes < 10:
        raise BenchError(
            f"--episodes must be >= 10 (the zoo ships evaluations of >= 10), got {episodes}"
        )
    run = _local_run(run_name, "state.json", "ship stages from a local run (`pldt-bench "
                     "policies list --runs`)")  # fmt: skip
    state = _read_json(run / "state.json")
    cfg = _read_json(run / "config.json")
    prefix = prefix or f"{cfg['env'].replace('_', '-')}-{cfg['algorithm'].lower()}"
    starts = int(_job_config(cfg).resolved_hyperparameters()["learning_starts"])
    picked = stage_snapshots(state.get("evaluations", []), stages, learning_starts=starts)
    missing = [e["snapshot"] for e in picked if not (run / f"{e['snapshot']}.json").exists()]
    if missing:
        raise DataError(f"snapshot files missing in {run}: {', '.join(missing)}")
    paths = []
    for i, e in enumerate(picked, start=1):
        note = (f"stage {i} of {stages} of run {run_name}: its snapshot at step {e['steps']} "
                f"(of {picked[-1]['steps']})")  # fmt: skip
        paths.append(ship(run / f"{e['snapshot']}.json", f"{prefix}-{i}", out_dir=out_dir,
                          episodes=episodes, half=half, note=note,
                          max_episode_steps=cfg.get("eval_max_episode_steps")))  # fmt: skip
    return paths


README_HEAD = """# Shipped behaviour policies

Generated by `pldt-bench policies ship` from zoo runs (`pldt_bench/zoo/train.py`); do not edit
the table by hand. Each policy is `<name>.safetensors` (actor weights only, no pickle) plus
`<name>.json` (architecture, spaces, training provenance, evaluation, sha256 of the weights);
`pldt-bench policies show NAME` prints the metadata and `pldt-bench policies evaluate NAME`
re-measures it.

Returns are undiscounted, deterministic actions (ε = 0.05 for DQN), episode i seeded
`reset(seed=i)`, on the Gymnasium environment named (MuJoCo v5, not D4RL's v2). Normalised
score = 100·(R − ref_min)/(ref_max − ref_min) with D4RL's references (`envs/*.toml`).
Names: `<env>-expert` only at ≥ 90 normalised, `<env>-medium` only in [25, 65] (D4RL: a run
stopped at about a third of expert); otherwise the name says what it is (algorithm, steps).

The **random** level needs no file: uniform random actions from the action space.

How they are made (hours of CPU, one torch thread per job, resumable; logs, checkpoints and
every evaluation's snapshot under `$PLDT_BENCH_HOME/zoo/<run>/`):

    pldt-bench policies train hopper --quality expert --steps 1000000 --seed 0
    pldt-bench policies train hopper --quality expert --steps 1000000 --seed 0 --resume
    pldt-bench policies list --runs
    pldt-bench policies ship ~/.cache/pldt-bench/zoo/hopper-td3-s0/snapshots/SNAP.json NAME
    pldt-bench policies replay hopper-td3-s0 --out datasets/replay/hopper-medium-replay-v0.npz
    pldt-bench policies park hopper-td3-s0     # before the machine goes: commit datasets/zoo-runs/
    pldt-bench policies train cheetah_dir_forward --init-from halfcheetah-td3-s0   # fine-tune a parked run
    pldt-bench policies reference cheetah_dir_forward --expert NAME --write   # REF_MIN/MAX where none is published
    pldt-bench policies ship-stages breakout-dqn-s0 --stages 5   # an Atari run's stages: breakout-dqn-1..5

A run's local checkpoint never leaves its machine (SB3 zip + replay-buffer pickle). `policies
park` writes the run's networks, optimiser moments and progress as safetensors + JSON into
`datasets/zoo-runs/<run>/` (≈ 3.5 MB for a TD3 MuJoCo run); committed, it lets a fresh clone
continue the run with the same `train ... --resume` command. The replay buffer does not travel:
the unparked run refills it with 10k steps of its own noisy actor before updates resume
(`pldt_bench/zoo/park.py`).

MuJoCo runs use TD3 (Fujimoto et al. 2018, the author's settings: 256-256, lr 3e-4, batch 256,
25k random steps, exploration noise 0.1): on this machine it ran 1.6x more steps per second
than SAC with the same networks (29.6 vs 18.5 steps/s on Hopper-v5, both jobs sharing 2
cores), and its paper's 1M-step returns (Table 1, v1 envs: HalfCheetah 9637, Hopper 3564,
Walker2d 4683) are at or near D4RL's expert references. D4RL used SAC; data
from a TD3 actor needs exploration noise (`noise_std`) to be stochastic like SAC's samples.

Adroit runs use the same TD3 settings (with 10k random start steps), from scratch: D4RL's Adroit
experts are DAPG policies, trained with 25 human demonstrations, which pure RL from scratch does
not match in hours of CPU; the names say the algorithm and steps, never "expert" below 90.

Atari runs use DQN (rl-baselines3-zoo's Atari settings, Nature-DQN CNN with a 256-unit fully
connected layer: `DQN_DEFAULTS`) and ship `<game>-dqn-1 … 5`, five snapshots of one run spread
from early to final play (`policies ship-stages`), for the DQN-replay-like mixtures of
`datasets/atari.toml`; they are evaluated with ε = 0.05 (Mnih et al. 2015) over 10 episodes.
Seaquest's evaluation episodes are capped at 4,500 agent steps (Mnih et al.'s 5 minutes of play;
`policies train --eval-max-episode-steps`, recorded as the evaluation's `max_episode_steps`): its
Q-network at 25k steps idles at the surface, and each uncapped episode ran to the 27,000-step
limit.
"""


def write_readme(directory: str | Path) -> Path:
    """Rewrite `directory`/README.md: a fixed header and a table of every policy there."""
    from pldt_bench.data.policy import list_policies, read_metadata

    d = Path(directory)
    rows = [
        "| name | env | algorithm | steps | seed | return (mean ± std) | episodes | normalised "
        "| weights | size | wall time |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    total = 0
    for name in list_policies(d):
        m = read_metadata(d / f"{name}.json")
        pv, ev = m.get("provenance") or {}, m.get("evaluation") or {}
        size = (d / f"{name}.safetensors").stat().st_size
        total += size
        score = ev.get("normalised_score")
        env = pv.get("env_id", "?") + (f" {pv['env_kwargs']}" if pv.get("env_kwargs") else "")
        rows.append(
            f"| {name} | {env} | {pv.get('algorithm', '?')} | {pv.get('total_steps', 0):,} "
            f"| {pv.get('seed', '?')} | {ev.get('return_mean', float('nan')):.1f} ± "
            f"{ev.get('return_std', float('nan')):.1f} | {ev.get('episodes', 0)} "
            f"| {'-' if score is None else f'{score:.1f}'} | {m['weights']['dtype']} "
            f"| {size / 1024:.0f} KiB | {pv.get('wall_time_s', 0) / 3600:.1f} h |"
        )
    text = README_HEAD + "\n" + "\n".join(rows) + f"\n\nTotal weights: {total / 2**20:.2f} MiB.\n"
    path = d / "README.md"
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def _zenv_for(prov: Provenance | None) -> ZooEnv:
    if prov is None or not prov.run:
        raise DataError("the snapshot has no provenance (run name); export it with the zoo")
    cfg_path = run_dir(prov.run) / "config.json"
    if cfg_path.exists():
        cfg = _read_json(cfg_path)
        if "zoo_env" in cfg:
            return ZooEnv(**cfg["zoo_env"])
        return zoo_env(cfg["env"])
    from pldt_bench.catalog import registry

    for task in registry():
        if task.env_id == prov.env_id and dict(task.env_kwargs) == dict(prov.env_kwargs):
            return zoo_env(task.env_name)
    raise DataError(f"no catalogue environment matches {prov.env_id} {dict(prov.env_kwargs)}")


# ------------------------------------------------------------------------ command line
def config_from_args(args: argparse.Namespace) -> JobConfig:
    """Build the JobConfig of `policies train` arguments."""
    zenv = zoo_env(args.env)
    algo = args.algo or ("DQN" if zenv.family == "atari" else "TD3")
    hp: dict[str, Any] = {}
    for item in args.hp:
        key, sep, value = item.partition("=")
        if not sep:
            raise BenchError(f"--hp {item!r}: expected KEY=VALUE, e.g. --hp learning_starts=1000")
        try:
            hp[key] = json.loads(value)
        except json.JSONDecodeError:
            hp[key] = value
    return JobConfig(
        env=zenv.name, algorithm=algo, total_steps=args.steps, seed=args.seed,
        quality=args.quality, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
        checkpoint_every_s=args.checkpoint_every, record_replay=not args.no_replay,
        hyperparameters=hp, run=args.run, init_from=getattr(args, "init_from", "") or "",
        eval_max_episode_steps=getattr(args, "eval_max_episode_steps", None),
    )  # fmt: skip


def park_run(run_name: str, out: str | Path | None = None) -> Path:
    """Park local zoo run `run_name` (its last checkpoint) into ``datasets/zoo-runs/<run>``."""
    run = _local_run(run_name, "config.json", "`pldt-bench policies list --runs` lists them")
    cfg_json = _read_json(run / "config.json")
    cfg = _job_config(cfg_json)
    zenv = ZooEnv(**cfg_json["zoo_env"]) if "zoo_env" in cfg_json else None
    return Job(cfg, zenv=zenv).park(Path(out) if out is not None else None)


def train_main(args: argparse.Namespace) -> int:
    """Run `policies train` with parsed arguments."""
    job = Job(config_from_args(args))
    job.start(resume=args.resume)
    state = job.run()
    return 0 if state.get("status") == "finished" else 3


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m pldt_bench.zoo.train ENV ...` (same arguments as `pldt-bench policies train`)."""
    parser = argparse.ArgumentParser(
        prog="python -m pldt_bench.zoo.train",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_train_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return train_main(args)
    except BenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


__all__ = [
    "EXPERT_MIN", "MEDIUM_MAX", "MEDIUM_MIN", "MEDIUM_SCORE", "Job", "JobConfig", "Recorder",
    "ZooEnv", "evaluate", "export_replay", "main", "make_env", "normalised", "park_run",
    "quality_of", "run_dir", "ship", "zoo_env",
]  # fmt: skip

if __name__ == "__main__":
    sys.exit(main())

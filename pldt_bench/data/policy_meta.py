"""A behaviour policy's JSON side: what its metadata says, where its files live, how to read it.

The schema of ``<name>.json`` (:class:`PolicySpec`: architecture and spaces; :class:`Provenance`:
how it was trained; :class:`Evaluation`: how well it plays), the shipped policies' folder, and
reading the metadata — all without torch, so that listing policies, recording a dataset's
provenance or rendering the leaderboard never imports it. The network, its acting and the
weights file are :mod:`pldt_bench.data.policy` (which re-exports every name here).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pldt_bench.errors import DataError, UnknownIdError
from pldt_bench.paths import catalog_dir

FORMAT = "pldt-bench-policy"
FORMAT_VERSION = 1
KINDS = ("squashed_gaussian", "deterministic", "q_mlp", "q_cnn")
ACTIVATION_NAMES = ("relu", "tanh", "elu", "leaky_relu")
"""The activations a policy may use (``policy.ACTIVATIONS`` maps each to its torch module)."""
# stable-baselines3 sac/policies.py: LOG_STD_MIN = -20, LOG_STD_MAX = 2.
SB3_LOG_STD_BOUNDS = (-20.0, 2.0)
_LIST_HINT = "`pldt-bench policies list` shows the shipped ones, or pass a path to a .json file"


@dataclass(frozen=True)
class PolicySpec:
    """The architecture and spaces of a behaviour policy (enough to rebuild the network)."""

    kind: str
    """One of KINDS."""
    obs_shape: tuple[int, ...]
    """Shape of one observation: (obs_dim,) for vectors, (4, 84, 84) for stacked Atari frames."""
    n_actions: int
    """Continuous: the action dimension. Discrete: the number of actions."""
    hidden: tuple[int, ...] = (256, 256)
    """MLP hidden sizes (for q_cnn: the fully connected layers after the CNN, SB3: (512,))."""
    activation: str = "relu"
    """Activation between layers, a key of ACTIVATIONS."""
    action_low: tuple[float, ...] = ()
    """Continuous only: the action space's lower bounds (per dimension)."""
    action_high: tuple[float, ...] = ()
    """Continuous only: the action space's upper bounds (per dimension)."""
    obs_normalised: bool = False
    """True when observations are standardised with stored mean/std before the network."""
    obs_clip: float | None = None
    """Clip standardised observations to [-clip, clip] (VecNormalize: 10); None = no clip."""
    log_std_bounds: tuple[float, float] = SB3_LOG_STD_BOUNDS
    """squashed_gaussian only: log-std clamp (SB3's values)."""

    @property
    def discrete(self) -> bool:
        """True for the Q-network kinds (integer actions)."""
        return self.kind in ("q_mlp", "q_cnn")

    def validate(self) -> None:
        """Raise DataError when the spec cannot describe a network."""
        if self.kind not in KINDS:
            raise DataError(
                f"unknown policy kind {self.kind!r}; expected one of {', '.join(KINDS)}"
            )
        if self.activation not in ACTIVATION_NAMES:
            raise DataError(
                f"unknown activation {self.activation!r}; expected one of "
                f"{', '.join(ACTIVATION_NAMES)}"
            )
        if self.n_actions <= 0 or not self.obs_shape or any(d <= 0 for d in self.obs_shape):
            raise DataError(f"bad policy spaces: obs {self.obs_shape}, {self.n_actions} actions")
        if self.kind == "q_cnn" and len(self.obs_shape) != 3:
            raise DataError(f"q_cnn needs (C, H, W) observations, got {self.obs_shape}")
        if self.kind != "q_cnn" and len(self.obs_shape) != 1:
            raise DataError(f"{self.kind} needs flat (obs_dim,) observations, got {self.obs_shape}")
        if not self.discrete and not (
            len(self.action_low) == len(self.action_high) == self.n_actions
        ):
            raise DataError(
                f"continuous policy needs {self.n_actions} action bounds, got "
                f"{len(self.action_low)} low / {len(self.action_high)} high"
            )
        numbers = [*self.action_low, *self.action_high, *self.log_std_bounds]
        numbers += [] if self.obs_clip is None else [self.obs_clip]
        if not all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
            for x in numbers
        ) or any(lo > hi for lo, hi in zip(self.action_low, self.action_high, strict=False)):
            raise DataError(
                "policy spec has non-finite or inverted action bounds, log-std bounds or "
                "observation clip; restore the policy's JSON from git or re-export it"
            )
        if not all(isinstance(h, int) and not isinstance(h, bool) and 0 < h <= 1 << 16
                   for h in (*self.hidden, self.n_actions, *self.obs_shape)):  # fmt: skip
            raise DataError(
                f"bad policy layer sizes: hidden {self.hidden}, {self.n_actions} actions"
            )


@dataclass(frozen=True)
class Provenance:
    """How a behaviour policy was trained (written into its JSON metadata)."""

    algorithm: str
    """Training algorithm ('SAC', 'TD3', 'DQN', or 'scripted')."""
    env_id: str
    """Gymnasium id the policy was trained on ('Hopper-v5')."""
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    """Keyword arguments of the training environment (e.g. Cheetah-dir's direction)."""
    total_steps: int = 0
    """Environment steps of training when this actor was exported."""
    seed: int = 0
    """Seed of the training run."""
    wall_time_s: float = 0.0
    """Training wall-clock seconds up to this export (all resumed segments together)."""
    hyperparameters: Mapping[str, Any] = field(default_factory=dict)
    """Algorithm settings that differ from, or define, the run (net_arch, lr, ...)."""
    versions: Mapping[str, str] = field(default_factory=dict)
    """Package versions of the training run (python, torch, sb3, gymnasium, mujoco, ...)."""
    run: str = ""
    """Name of the zoo run folder the actor came from ('' when unknown)."""


@dataclass(frozen=True)
class Evaluation:
    """How well a behaviour policy plays, measured by our code over seeded episodes."""

    return_mean: float
    """Mean undiscounted episode return."""
    return_std: float
    """Standard deviation of the episode returns (population, ddof=0)."""
    episodes: int
    """Number of episodes (seeds first_seed .. first_seed + episodes - 1)."""
    first_seed: int
    """reset(seed=...) of the first episode; episode i used first_seed + i."""
    env_id: str
    """Gymnasium id of the evaluation environment."""
    deterministic: bool = True
    """True when the policy acted deterministically (mean action / greedy)."""
    epsilon: float = 0.0
    """ε of ε-greedy acting during the evaluation (discrete policies)."""
    length_mean: float = 0.0
    """Mean episode length in steps."""
    normalised_score: float | None = None
    """100·(R − ref_min)/(ref_max − ref_min) with the task's references; None without them."""
    normalised_std: float | None = None
    """100·std/(ref_max − ref_min) (a std is scaled, never shifted)."""
    reference: str = ""
    """Which references normalised the score ('hopper: D4RL d4rl/infos.py')."""
    max_episode_steps: int | None = None
    """Time limit of the evaluation episodes in agent steps when it was shorter than the task's
    (a zoo run's ``eval_max_episode_steps``); None: the task's own limit (the catalogue's)."""


# -------------------------------------------------------------------- files
def policies_dir() -> Path:
    """Where shipped policies live: ``datasets/policies/`` of the catalogue."""
    return catalog_dir("datasets") / "policies"


def list_policies(directory: str | Path | None = None) -> list[str]:
    """Names of the policies in `directory` (default: the shipped ones), sorted."""
    d = Path(directory) if directory is not None else policies_dir()
    if not d.is_dir():
        return []
    return sorted(p.stem for p in d.glob("*.json") if p.with_suffix(".safetensors").exists())


def resolve_policy(path_or_name: str | Path) -> Path:
    """The .json path of a policy given by path (with or without suffix) or shipped name."""
    p = Path(path_or_name)
    if p.suffix in (".json", ".safetensors") or len(p.parts) > 1 or p.with_suffix(".json").exists():
        meta = stem(p).with_suffix(".json")
        if not meta.exists():
            raise DataError(
                f"no policy metadata at {meta}; export the policy again (`pldt-bench policies "
                "train ...` writes both files) or check the path"
            )
        return meta
    meta = policies_dir() / f"{p.name}.json"
    if not meta.exists():
        raise UnknownIdError("policy", str(path_or_name), list_policies(), hint=_LIST_HINT)
    return meta


def read_metadata(path_or_name: str | Path) -> dict[str, Any]:
    """The JSON metadata of a policy, without loading its weights (for list/show)."""
    meta_path = resolve_policy(path_or_name)
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(
            f"{meta_path} is not valid JSON ({exc}); restore it from git or re-export the policy"
        ) from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DataError(f"{meta_path} is not a pldt-bench policy file (format != {FORMAT!r})")
    version = meta.get("format_version", 0)
    if isinstance(version, bool) or not isinstance(version, int):
        raise DataError(
            f"{meta_path}: format_version is {version!r}, not an integer; restore it from git "
            "or re-export the policy"
        )
    if version > FORMAT_VERSION:
        raise DataError(f"{meta_path} was written by a newer pldt-bench; upgrade the package")
    return meta


def stem(path: Path) -> Path:
    """A policy's path without its .json / .safetensors suffix (its two files share it)."""
    return path.with_suffix("") if path.suffix in (".json", ".safetensors") else path


def spec_from_json(d: Mapping[str, Any]) -> PolicySpec:
    """The PolicySpec of a policy JSON's ``spec`` (JSON lists back to tuples), validated."""
    d = dict(d)
    for key in ("obs_shape", "hidden", "action_low", "action_high", "log_std_bounds"):
        if key in d:
            d[key] = tuple(d[key])
    spec = PolicySpec(**d)
    spec.validate()
    return spec


def record_from_json(cls: Any, d: Mapping[str, Any] | None) -> Any:
    """A Provenance / Evaluation from its JSON (None stays None); unknown keys are dropped, so
    files written with fields since removed still load."""
    if d is None:
        return None
    known = set(cls.__dataclass_fields__)
    return cls(**{k: v for k, v in d.items() if k in known})


__all__ = [
    "ACTIVATION_NAMES",
    "FORMAT",
    "FORMAT_VERSION",
    "KINDS",
    "SB3_LOG_STD_BOUNDS",
    "Evaluation",
    "PolicySpec",
    "Provenance",
    "list_policies",
    "policies_dir",
    "read_metadata",
    "record_from_json",
    "resolve_policy",
    "spec_from_json",
    "stem",
]

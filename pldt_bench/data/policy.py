"""Behaviour policies: the small actor networks that generate every dataset offline.

A behaviour policy is stored as two files side by side:

- ``<name>.safetensors``: the weights (float32, or float16 to keep the repository small), and
  the observation-normalisation statistics when the policy uses them. No pickle anywhere.
- ``<name>.json``: everything needed to rebuild and trust the network — format version, kind,
  spaces, architecture, how it was trained (algorithm, env, steps, seed, wall time, package
  versions), how well it plays (return mean ± std over seeded episodes, normalised score) and
  the sha256 of the weights file, checked on every load.

Four kinds cover the zoo (``KINDS``):

- ``squashed_gaussian``: SAC's actor (stable-baselines3 ``sac/policies.py``): MLP trunk, a mean
  head and a log-std head (clamped to [-20, 2] as SB3 does), action = tanh(mean [+ std·ε]).
  Deterministic acting gives SB3's ``predict(deterministic=True)``; sampling gives D4RL-style
  stochastic SAC data.
- ``deterministic``: TD3's actor: MLP, action = tanh(head); optional Gaussian noise.
- ``q_mlp`` / ``q_cnn``: DQN Q-networks (MLP, or the Nature-DQN CNN on (4, 84, 84) uint8 frames,
  divided by 255 inside), acting greedily or ε-greedily.

Continuous actions live in [-1, 1] inside the network and are mapped to the action space's
[low, high] as SB3's ``unscale_action`` does; ``noise_std`` is measured in that [-1, 1] space
(as SB3's TD3 action noise is). All randomness comes from the ``np.random.Generator`` passed to
:meth:`BehaviourPolicy.act` and is drawn with numpy.

Same seed, same data on every CPU is the aim, and torch's float32 kernels do not give it:
hopper-medium's 2000-step slice pinned on an Intel Xeon came out different on an AMD EPYC, while
the random and waypoint recipes, with no network, matched (a matrix product's summation order
follows the kernel chosen for the CPU). So :meth:`BehaviourPolicy.act` runs the network in
float64 and, for continuous actions, rounds the final [-1, 1] action to a grid of 2⁻²⁰
(``ACTION_GRID``): the float64 differences (~1e-16) cross a grid point with a probability of
about 1e-10 per action, float32's (~1e-7) would cross one every few thousand. Greedy discrete
actions need no grid: the Q-network runs in float32 (float64 convolutions cost 4-5x), and only
the rows whose two best Q-values are within ``TIE_MARGIN`` (relative), where float32's
CPU-to-CPU error (estimated at 1e-5 at most: a few thousand products summed, ~1e-7 each) could
swap them, are recomputed and compared in float64. ``forward`` keeps the network's own float32 for
callers that want SB3's numbers.

The JSON side — the metadata's schema (:class:`PolicySpec`, :class:`Provenance`,
:class:`Evaluation`), the shipped policies' folder and reading a policy's metadata — is
:mod:`pldt_bench.data.policy_meta`, which needs no torch; this module re-exports it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from types import MappingProxyType
from typing import Any, NamedTuple

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from pldt_bench.data.policy_meta import (
    ACTIVATION_NAMES,
    FORMAT,
    FORMAT_VERSION,
    KINDS,
    SB3_LOG_STD_BOUNDS,
    Evaluation,
    PolicySpec,
    Provenance,
    list_policies,
    policies_dir,
    read_metadata,
    record_from_json,
    resolve_policy,
    spec_from_json,
    stem,
)
from pldt_bench.errors import DataError
from pldt_bench.io import jsonable, sha256_file

ACTIVATIONS: Mapping[str, type[nn.Module]] = MappingProxyType(
    {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU}
)
assert tuple(ACTIVATIONS) == ACTIVATION_NAMES  # the JSON schema's names, each with its module
# act() rounds continuous actions (in the network's [-1, 1] scale) to multiples of this: far below
# any effect on returns, far above float64's CPU-to-CPU differences (module docstring).
ACTION_GRID = 2.0**-20
# act() recomputes in float64 the rows whose best two Q-values are closer than this, times
# (1 + |best|): float32's differences between CPUs should be ~100x smaller (module docstring).
TIE_MARGIN = 1e-3


def _mlp(in_dim: int, hidden: tuple[int, ...], activation: str) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(in_dim, h), ACTIVATIONS[activation]()]
        in_dim = h
    return nn.Sequential(*layers)


class NatureCNN(nn.Module):
    """Mnih et al. 2015's encoder, layer for layer as SB3's ``NatureCNN`` (torso only)."""

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        self.cnn = nn.Sequential(
            nn.Conv2d(in_channels, 32, 8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(),
            nn.Flatten(),
        )  # fmt: skip

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.cnn(x)


class BehaviourPolicy(nn.Module):
    """A behaviour policy: network + spec + provenance + evaluation (see module docstring)."""

    def __init__(
        self,
        spec: PolicySpec,
        *,
        name: str = "",
        provenance: Provenance | None = None,
        evaluation: Evaluation | None = None,
        notes: str = "",
    ) -> None:
        super().__init__()
        spec.validate()
        self.spec, self.name, self.notes = spec, name, notes
        self.provenance, self.evaluation = provenance, evaluation
        if spec.kind == "q_cnn":
            self.cnn = NatureCNN(spec.obs_shape[0])
            with torch.no_grad():
                in_dim = int(self.cnn(torch.zeros(1, *spec.obs_shape)).shape[1])
        else:
            in_dim = spec.obs_shape[0]
        self.trunk = _mlp(in_dim, spec.hidden, spec.activation)
        last = spec.hidden[-1] if spec.hidden else in_dim
        self.head = nn.Linear(last, spec.n_actions)  # mean (SAC), action (TD3) or Q-values
        if spec.kind == "squashed_gaussian":
            self.log_std = nn.Linear(last, spec.n_actions)
        if spec.obs_normalised:
            self.register_buffer("obs_mean", torch.zeros(spec.obs_shape))
            self.register_buffer("obs_std", torch.ones(spec.obs_shape))
        if not spec.discrete:
            self._low = np.asarray(spec.action_low, dtype=np.float32)
            self._high = np.asarray(spec.action_high, dtype=np.float32)
        self.eval()

    # ---------------------------------------------------------------- network
    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(n, *obs_shape) → (head output (n, n_actions), log_std (n, n_actions) or None).

        The head output is the pre-tanh mean (SAC), the pre-tanh action (TD3) or Q-values."""
        x = obs.to(self.head.weight.dtype)  # float32, or float64 under act()'s functional_call
        if self.spec.kind == "q_cnn":
            x = self.cnn(x / 255.0)  # SB3 preprocess_obs divides image observations by 255
        elif self.spec.obs_normalised:
            x = (x - self.get_buffer("obs_mean")) / self.get_buffer("obs_std")
            if self.spec.obs_clip is not None:
                x = x.clamp(-self.spec.obs_clip, self.spec.obs_clip)
        z = self.trunk(x)
        if self.spec.kind == "squashed_gaussian":
            return self.head(z), self.log_std(z).clamp(*self.spec.log_std_bounds)
        return self.head(z), None

    def act(
        self,
        obs: np.ndarray,
        rng: np.random.Generator,
        *,
        deterministic: bool = True,
        noise_std: float = 0.0,
        epsilon: float = 0.0,
    ) -> np.ndarray:
        """Actions for a batch of observations (n, *obs_shape) → (n, act_dim) float32 clipped
        to the action space, or (n,) int64 for discrete policies.

        deterministic=False samples SAC's Gaussian (before tanh); noise_std adds N(0, σ²) in the
        [-1, 1] action scale (TD3 exploration noise); epsilon picks a uniform random action with
        that probability (discrete). Every random number is drawn from `rng`, and how many are
        drawn depends only on the batch size and options, never on the values."""
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
        if noise_std < 0.0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        obs = np.asarray(obs)
        if obs.shape[1:] != self.spec.obs_shape:
            raise DataError(
                f"observations of shape {obs.shape} do not match this policy's "
                f"(n, {', '.join(map(str, self.spec.obs_shape))}); is it another task's policy?"
            )
        n = obs.shape[0]
        if self.spec.discrete:
            greedy = self._greedy(obs)
            if epsilon > 0.0:
                explore = rng.random(n) < epsilon
                random_actions = rng.integers(self.spec.n_actions, size=n)
                greedy = np.where(explore, random_actions, greedy).astype(np.int64)
            return greedy
        out, log_std = self._forward64(obs)
        pre = out.numpy()
        if log_std is not None and not deterministic:
            pre = pre + np.exp(log_std.numpy().astype(np.float64)) * rng.standard_normal(pre.shape)
        scaled = np.tanh(pre)
        if noise_std > 0.0:
            scaled = np.clip(scaled + noise_std * rng.standard_normal(scaled.shape), -1.0, 1.0)
        scaled = np.round(scaled / ACTION_GRID) * ACTION_GRID  # exact: a power of two
        # SB3 policies.py unscale_action: low + 0.5 * (scaled + 1) * (high - low)
        action = self._low + 0.5 * (scaled + 1.0) * (self._high - self._low)
        return np.clip(action, self._low, self._high).astype(np.float32)

    def _forward64(self, obs: np.ndarray) -> tuple[torch.Tensor, torch.Tensor | None]:
        """forward() in float64 (a float64 copy of the weights; the module stays float32)."""
        with torch.no_grad():
            weights = {k: v.double() for k, v in self.state_dict().items()}
            out: tuple[torch.Tensor, torch.Tensor | None] = torch.func.functional_call(
                self, weights, (torch.as_tensor(obs).double(),)
            )
        return out

    def _greedy(self, obs: np.ndarray) -> np.ndarray:
        """argmax Q, the same on every CPU: float32, near-ties settled in float64."""
        with torch.no_grad():
            q = self(torch.as_tensor(obs))[0].numpy().astype(np.float64)
        greedy = q.argmax(axis=1)
        if q.shape[1] > 1:
            best_two = np.sort(q, axis=1)[:, -2:]
            close = best_two[:, 1] - best_two[:, 0] <= TIE_MARGIN * (1.0 + np.abs(best_two[:, 1]))
            if close.any():
                greedy[close] = self._forward64(obs[close])[0].numpy().argmax(axis=1)
        return greedy.astype(np.int64)

    # ---------------------------------------------------------------- files
    def metadata(self, weights_dtype: str = "float32", sha256: str = "") -> dict[str, Any]:
        """The JSON document written next to the weights."""
        spec = asdict(self.spec)
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": self.name,
            "kind": self.spec.kind,
            "spec": spec,
            "provenance": jsonable(asdict(self.provenance)) if self.provenance else None,
            "evaluation": jsonable(asdict(self.evaluation)) if self.evaluation else None,
            "notes": self.notes,
            "weights": {"file": "", "dtype": weights_dtype, "sha256": sha256},
        }

    def save(self, path: str | Path, *, half: bool = False) -> Path:
        """Write ``<path>.safetensors`` and ``<path>.json`` atomically; return the json path.

        half=True stores float16 weights (halves the size; loaded back as float32). Only do
        that after checking the returns do not change measurably (the zoo checks it)."""
        base = stem(Path(path))
        base.parent.mkdir(parents=True, exist_ok=True)
        dtype = torch.float16 if half else torch.float32
        tensors = {k: v.detach().to(dtype).contiguous() for k, v in self.state_dict().items()}
        weights, meta_path = base.with_suffix(".safetensors"), base.with_suffix(".json")
        tmp_w = weights.with_name(f".{weights.name}.tmp-{os.getpid()}")
        tmp_m = meta_path.with_name(f".{meta_path.name}.tmp-{os.getpid()}")
        try:
            save_file(tensors, str(tmp_w), metadata={"format": FORMAT})
            os.chmod(tmp_w, 0o644)  # safetensors creates 0600 files; these are shared data
            digest = sha256_file(tmp_w)
            meta = self.metadata("float16" if half else "float32", digest)
            meta["name"] = base.name  # a policy is called by its file name
            meta["weights"]["file"] = weights.name
            tmp_m.write_text(json.dumps(meta, indent=2, sort_keys=False) + "\n")
            os.replace(tmp_w, weights)
            os.replace(tmp_m, meta_path)
        finally:
            tmp_w.unlink(missing_ok=True)
            tmp_m.unlink(missing_ok=True)
        return meta_path

    def with_info(
        self,
        *,
        name: str | None = None,
        provenance: Provenance | None = None,
        evaluation: Evaluation | None = None,
        notes: str | None = None,
    ) -> BehaviourPolicy:
        """Set metadata in place (returns self, for chaining)."""
        if name is not None:
            self.name = name
        if provenance is not None:
            self.provenance = provenance
        if evaluation is not None:
            self.evaluation = evaluation
        if notes is not None:
            self.notes = notes
        return self

    def __repr__(self) -> str:
        s = self.spec
        return (
            f"BehaviourPolicy({self.name or '?'}: {s.kind}, obs {s.obs_shape}, "
            f"{s.n_actions} actions, hidden {s.hidden})"
        )


def load_policy(path_or_name: str | Path) -> BehaviourPolicy:
    """Load a policy by path or shipped name; verifies the weights' sha256 (no pickle)."""
    meta_path = resolve_policy(path_or_name)
    meta = read_metadata(meta_path)
    weights = meta_path.with_suffix(".safetensors")
    fix = "re-export it or restore both files from git"
    if not weights.exists():
        raise DataError(f"policy weights {weights} are missing; {fix}")
    weights_meta = meta.get("weights")
    want = weights_meta.get("sha256", "") if isinstance(weights_meta, dict) else ""
    got = sha256_file(weights)
    if want != got:
        raise DataError(
            f"{weights}: sha256 mismatch with {meta_path.name} (file corrupt, edited or from "
            f"another export); {fix}"
        )
    try:
        spec = spec_from_json(meta["spec"])
        policy = BehaviourPolicy(
            spec,
            name=meta.get("name") or meta_path.stem,
            provenance=record_from_json(Provenance, meta.get("provenance")),
            evaluation=record_from_json(Evaluation, meta.get("evaluation")),
            notes=meta.get("notes", ""),
        )
        tensors = load_file(str(weights))
        state = {k: v.float() for k, v in tensors.items()}
        policy.load_state_dict(state, strict=True)
    except (SafetensorError, RuntimeError, KeyError, TypeError, ValueError, AttributeError,
            IndexError, OverflowError) as exc:  # fmt: skip
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DataError(f"{weights} does not match {meta_path.name} ({first}); {fix}") from None
    return policy.eval()


# -------------------------------------------------------------------- SB3 conversion
class _SB3Actor(NamedTuple):
    """The acting part of an SB3 model, taken apart layer by layer."""

    kind: str  # one of KINDS
    body: list[nn.Module]  # the trunk's layers: Linear and activation modules, in order
    heads: dict[str, nn.Linear]  # our parameter prefix -> SB3's output layer
    low: list[float]  # continuous: the action space's bounds ([] for discrete)
    high: list[float]
    n_actions: int
    state: dict[str, torch.Tensor]  # weights outside body and heads (the q_cnn's CNN)


def from_sb3(
    model: Any, *, name: str = "", provenance: Provenance | None = None
) -> BehaviourPolicy:
    """Copy the actor of a stable-baselines3 SAC / TD3 / DQN model into a BehaviourPolicy.

    Only the part that acts is kept (SAC: latent_pi + mu + log_std; TD3: the actor MLP; DQN: the
    online Q-network). A VecNormalize wrapper's observation statistics are copied when present."""
    actor = _sb3_actor(model)
    linears = [m for m in actor.body if isinstance(m, nn.Linear)]
    act_name = _activation_name(actor.body)
    vec_norm: Any = (
        model.get_vec_normalize_env() if hasattr(model, "get_vec_normalize_env") else None
    )
    norm = vec_norm is not None and getattr(vec_norm, "norm_obs", False)
    spec = PolicySpec(
        kind=actor.kind,
        obs_shape=tuple(int(d) for d in model.policy.observation_space.shape),
        n_actions=actor.n_actions,
        hidden=tuple(m.out_features for m in linears),
        activation=act_name,
        action_low=tuple(actor.low),
        action_high=tuple(actor.high),
        obs_normalised=bool(norm),
        obs_clip=float(vec_norm.clip_obs) if norm else None,
    )
    state = dict(actor.state)
    for i, lin in enumerate(linears):
        state[f"trunk.{2 * i}.weight"] = lin.weight
        state[f"trunk.{2 * i}.bias"] = lin.bias
    for prefix, lin in actor.heads.items():
        state[f"{prefix}.weight"], state[f"{prefix}.bias"] = lin.weight, lin.bias
    if norm:
        rms = vec_norm.obs_rms
        state["obs_mean"] = torch.as_tensor(rms.mean, dtype=torch.float32)
        state["obs_std"] = torch.as_tensor(np.sqrt(rms.var + vec_norm.epsilon), dtype=torch.float32)
    out = BehaviourPolicy(spec, name=name, provenance=provenance)
    out.load_state_dict({k: v.detach().cpu().float().clone() for k, v in state.items()})
    return out.eval()


def _sb3_actor(model: Any) -> _SB3Actor:
    """Which of our kinds an SB3 model's policy is, and its layers (anything else is refused)."""
    # Lazy: stable_baselines3 takes seconds to import and only the zoo's export calls this.
    from gymnasium import spaces
    from stable_baselines3.common.torch_layers import FlattenExtractor
    from stable_baselines3.common.torch_layers import NatureCNN as SB3NatureCNN
    from stable_baselines3.dqn.policies import DQNPolicy
    from stable_baselines3.sac.policies import SACPolicy
    from stable_baselines3.td3.policies import TD3Policy

    policy = model.policy
    act_space = policy.action_space
    heads: dict[str, Any]
    if isinstance(policy, SACPolicy | TD3Policy):
        actor: Any = policy.actor
        if not isinstance(actor.features_extractor, FlattenExtractor):
            raise DataError("from_sb3 supports MlpPolicy actors only (flat observations)")
        if getattr(actor, "use_sde", False):
            raise DataError("from_sb3 does not support gSDE actors; train with use_sde=False")
        if isinstance(policy, SACPolicy):
            kind, body = "squashed_gaussian", list(actor.latent_pi)
            heads = {"head": actor.mu, "log_std": actor.log_std}
        else:
            kind, mods = "deterministic", list(actor.mu)
            if not isinstance(mods[-1], nn.Tanh):
                raise DataError("TD3 actor without a final Tanh is not supported")
            body, heads = mods[:-2], {"head": mods[-2]}
        if not isinstance(act_space, spaces.Box):
            raise DataError(f"{type(model).__name__} with a non-Box action space is not supported")
        low, high = act_space.low.astype(float).tolist(), act_space.high.astype(float).tolist()
        return _SB3Actor(kind, body, heads, low, high, int(np.prod(act_space.shape)), {})
    if isinstance(policy, DQNPolicy):
        qnet = policy.q_net
        mods = list(qnet.q_net)
        body, heads = mods[:-1], {"head": mods[-1]}
        state: dict[str, torch.Tensor] = {}
        if isinstance(qnet.features_extractor, SB3NatureCNN):
            kind = "q_cnn"
            cnn_lin = list(qnet.features_extractor.linear)
            body = cnn_lin + body  # the CNN's Linear(3136, 512) + ReLU starts our trunk
            state.update(
                {f"cnn.cnn.{k}": v for k, v in qnet.features_extractor.cnn.state_dict().items()}
            )
        elif isinstance(qnet.features_extractor, FlattenExtractor):
            kind = "q_mlp"
        else:
            raise DataError("from_sb3 supports DQN MlpPolicy and CnnPolicy (NatureCNN) only")
        return _SB3Actor(kind, body, heads, [], [], int(act_space.n), state)
    raise DataError(
        f"from_sb3 supports SAC, TD3 and DQN models, got {type(model).__name__}; convert "
        "other actors by building a BehaviourPolicy by hand"
    )


def _activation_name(body: list[nn.Module]) -> str:
    """The one activation between the trunk's Linear layers (an ACTIVATIONS key; relu if none)."""
    acts = {type(m) for m in body if not isinstance(m, nn.Linear)}
    act_name = "relu"
    for key, cls in ACTIVATIONS.items():
        if acts == {cls}:
            act_name = key
    if acts and acts != {ACTIVATIONS[act_name]}:
        raise DataError(f"unsupported activation(s) {sorted(a.__name__ for a in acts)}")
    return act_name


__all__ = [
    "ACTION_GRID",
    "ACTIVATIONS",
    "FORMAT",
    "FORMAT_VERSION",
    "KINDS",
    "SB3_LOG_STD_BOUNDS",
    "TIE_MARGIN",
    "BehaviourPolicy",
    "Evaluation",
    "PolicySpec",
    "Provenance",
    "from_sb3",
    "list_policies",
    "load_policy",
    "policies_dir",
    "read_metadata",
    "resolve_policy",
]

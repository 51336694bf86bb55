"""Measure a task's reference scores where none is published (Cheetah-dir, our own experts).

The registry's procedure (``ref_source`` of the placeholder entries, ``../shared/reference/
scores.md``): REF_MIN is the mean return of a uniform-random policy and REF_MAX the mean return
of our expert behaviour policy, each over the same N episodes, episode i seeded
``reset(seed=i)``, on the task's own environment (its catalogue id, kwargs and time limit).

    pldt-bench policies reference cheetah_dir_forward --expert cheetah-dir-forward-expert
    pldt-bench policies reference cheetah_dir_forward --expert ... --write   # into envs/*.toml

``--write`` rewrites the four ``ref_*`` lines of that ``[env.NAME]`` table (the rest of the file,
comments included, is kept byte for byte), checks that the catalogue still loads and replaces
the file atomically: a failure leaves the old file.
"""

from __future__ import annotations

import re
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import date
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import tomllib

from pldt_bench.catalog import load_family_file, registry
from pldt_bench.data.policy import load_policy
from pldt_bench.errors import BenchError, DataError
from pldt_bench.io import atomic_write_text
from pldt_bench.paths import catalog_dir
from pldt_bench.zoo.envs import make_env, zoo_env
from pldt_bench.zoo.evaluation import evaluate

DEFAULT_EPISODES = 100
REF_KEYS = ("ref_min", "ref_max", "ref_status", "ref_source")


class UniformRandomPolicy:
    """Uniform random actions from a Box (or Discrete) action space — D4RL's random level. The
    same ``act`` signature as a BehaviourPolicy, so the zoo's seeded evaluator can play it."""

    name = "uniform-random"

    def __init__(self, action_space: Any) -> None:
        self.space = action_space
        self.discrete = isinstance(action_space, gym.spaces.Discrete)
        if not self.discrete and not isinstance(action_space, gym.spaces.Box):
            raise BenchError(
                f"uniform random actions need a Box or Discrete space, got {action_space}"
            )

    def act(
        self, obs: np.ndarray, rng: np.random.Generator, *, deterministic: bool = True,
        epsilon: float = 0.0,
    ) -> np.ndarray:  # fmt: skip
        n = len(obs)
        if self.discrete:
            return rng.integers(0, int(self.space.n), size=n)
        low, high = self.space.low, self.space.high
        return rng.uniform(low, high, size=(n, *low.shape)).astype(self.space.dtype)


@dataclass(frozen=True)
class Reference:
    """A measured reference pair and how it was measured."""

    env: str
    ref_min: float
    ref_max: float
    random_std: float
    expert_std: float
    expert: str
    episodes: int
    note: str = ""
    """The whole ref_source text, when the pair was not measured by playing (an average)."""

    @property
    def source(self) -> str:
        if self.note:
            return self.note
        return (
            f"measured {date.today().isoformat()} by `pldt-bench policies reference {self.env} "
            f"--expert {self.expert} --episodes {self.episodes}`: REF_MIN = mean return of "
            f"uniform-random actions (std {self.random_std:.1f}), REF_MAX = mean return of our "
            f"behaviour policy {self.expert} (deterministic, std {self.expert_std:.1f}), each over "
            f"{self.episodes} episodes seeded 0..{self.episodes - 1} on this environment"
        )

    def toml_lines(self) -> list[str]:
        return [
            f"ref_min = {self.ref_min:.6f}",
            f"ref_max = {self.ref_max:.6f}",
            'ref_status = "measured"',
            f"ref_source = {_toml_string(self.source)}",
        ]


def measure(env: str, expert: str | Path, *, episodes: int = DEFAULT_EPISODES) -> Reference:
    """Play uniform-random actions and the expert policy over the same seeded episodes."""
    if episodes < 1:
        raise BenchError(f"--episodes must be >= 1, got {episodes}")
    zenv = zoo_env(env)
    policy = load_policy(expert)
    prov = policy.provenance
    if prov is not None and (
        prov.env_id != zenv.env_id or dict(prov.env_kwargs) != dict(zenv.env_kwargs)
    ):
        raise DataError(
            f"policy {policy.name or expert!r} was trained on {prov.env_id} "
            f"{dict(prov.env_kwargs)}, not on {zenv.name} ({zenv.env_id} {dict(zenv.env_kwargs)}); "
            "pass that environment's policy"
        )

    probe = make_env(zenv)
    random_policy = UniformRandomPolicy(probe.action_space)
    probe.close()
    low = evaluate(random_policy, zenv, episodes=episodes, rng=np.random.default_rng(0))
    high = evaluate(policy, zenv, episodes=episodes, rng=np.random.default_rng(0))
    if not high.return_mean > low.return_mean:
        raise DataError(
            f"{policy.name or expert}: mean return {high.return_mean:.1f} is not above uniform "
            f"random's {low.return_mean:.1f} on {zenv.name}; pass a trained policy with --expert"
        )
    return Reference(
        env=zenv.name, ref_min=low.return_mean, ref_max=high.return_mean,
        random_std=low.return_std, expert_std=high.return_std,
        expert=policy.name or str(expert), episodes=episodes,
    )  # fmt: skip


def average(env: str, parts: Sequence[str]) -> Reference:
    """The references of a multi-direction env (``cheetah_dir_multi``): the means of its
    single-direction envs' measured references, as the registry documents."""
    if len(parts) < 2:
        raise BenchError("--average-of needs at least two envs, e.g. the two directions")
    zenvs = [zoo_env(name) for name in parts]
    missing = [z.name for z in zenvs if z.ref_min is None or z.ref_max is None]
    if missing:
        raise DataError(
            f"{', '.join(missing)} has no measured references yet; measure it first with "
            "`pldt-bench policies reference ENV --expert POLICY --write`"
        )
    lows = [float(z.ref_min) for z in zenvs]  # type: ignore[arg-type]
    highs = [float(z.ref_max) for z in zenvs]  # type: ignore[arg-type]
    names = ", ".join(z.name for z in zenvs)
    note = (
        f"measured {date.today().isoformat()} by `pldt-bench policies reference {env} "
        f"--average-of {' '.join(z.name for z in zenvs)}`: the mean of the measured references of "
        f"{names} (REF_MIN {', '.join(f'{x:.1f}' for x in lows)}; REF_MAX "
        f"{', '.join(f'{x:.1f}' for x in highs)}; see their ref_source)"
    )
    return Reference(
        env=zoo_env(env).name, ref_min=float(np.mean(lows)), ref_max=float(np.mean(highs)),
        random_std=float("nan"), expert_std=float("nan"), expert="", episodes=0, note=note,
    )  # fmt: skip


def write_reference(ref: Reference) -> Path:
    """Rewrite the ``ref_*`` lines of ``[env.<ref.env>]`` in its catalogue file (atomically)."""
    header = re.compile(rf"^\[env\.{re.escape(ref.env)}\]\s*(#.*)?$")
    for path in sorted(catalog_dir("envs").glob("*.toml")):
        lines = path.read_text().splitlines(keepends=True)
        starts = [i for i, line in enumerate(lines) if header.match(line.strip())]
        if starts:
            break
    else:
        raise DataError(
            f"no [env.{ref.env}] table in {catalog_dir('envs')}/*.toml; add it to the family's "
            "file (`pldt-bench tasks` lists the envs)"
        )
    start = starts[0] + 1
    end = next((i for i in range(start, len(lines)) if lines[i].startswith("[")), len(lines))
    ref_line = re.compile(rf"^\s*({'|'.join(REF_KEYS)})\s*=")
    old = [i for i in range(start, end) if ref_line.match(lines[i])]
    at = old[0] if old else end
    while not old and at > start and not lines[at - 1].strip():
        at -= 1  # a table with no ref lines: append them before its trailing blank lines
    kept = [line for i, line in enumerate(lines) if i not in set(old)]  # `at` stays valid
    text = "".join(kept[:at] + [line + "\n" for line in ref.toml_lines()] + kept[at:])
    if not _only_refs_changed(path.read_text(), text, ref):
        raise DataError(
            f"could not rewrite [env.{ref.env}] in {path} line by line (an unusual layout); "
            f"put these lines in that table by hand: {'; '.join(ref.toml_lines())}"
        )
    with tempfile.TemporaryDirectory() as tmp:  # the file must still load as a catalogue
        check = Path(tmp) / path.name
        check.write_text(text)
        load_family_file(check)
    atomic_write_text(path, text)
    registry.cache_clear()
    return path


def _only_refs_changed(before: str, after: str, ref: Reference) -> bool:
    """True when `after` parses and differs from `before` only in [env.<env>]'s ref_* keys,
    which hold the measured values."""
    try:
        old, new = tomllib.loads(before), tomllib.loads(after)
    except tomllib.TOMLDecodeError:
        return False
    old_env = dict(old.get("env", {}).get(ref.env, {}))
    new_env = dict(new.get("env", {}).get(ref.env, {}))
    for key in REF_KEYS:
        old_env.pop(key, None)
    expected = {"ref_min": round(ref.ref_min, 6), "ref_max": round(ref.ref_max, 6),
                "ref_status": "measured", "ref_source": ref.source}  # fmt: skip
    got = {key: new_env.pop(key, None) for key in REF_KEYS}
    old["env"] = {k: v for k, v in old.get("env", {}).items() if k != ref.env}
    new["env"] = {k: v for k, v in new.get("env", {}).items() if k != ref.env}
    return got == expected and old_env == new_env and old == new


def _toml_string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'

"""Shipping: a zoo run's snapshot becomes a behaviour policy in ``datasets/policies/``.

A shipped policy is re-measured over seeded episodes (:mod:`pldt_bench.zoo.evaluation`), kept
in float16 when that changes nothing that matters, refused an 'expert'/'medium' name its score
does not earn, and listed in the folder's README: a fixed text (the package file
``README.template.md``, beside this module) and a table of every policy there.
"""

from __future__ import annotations

import importlib.resources
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pldt_bench.catalog import registry
from pldt_bench.data.policy import (
    Provenance,
    list_policies,
    load_policy,
    policies_dir,
    read_metadata,
)
from pldt_bench.errors import BenchError, DataError
from pldt_bench.zoo.config import job_config, local_run, read_json, run_dir
from pldt_bench.zoo.envs import ZooEnv, zoo_env
from pldt_bench.zoo.evaluation import evaluate
from pldt_bench.zoo.quality import quality_of

README_TEMPLATE = "README.template.md"
"""The fixed part of ``datasets/policies/README.md``: package data of ``pldt_bench.zoo``."""


def readme_template() -> str:
    """The README's fixed text (how the policies are made, what the names mean)."""
    return importlib.resources.files("pldt_bench.zoo").joinpath(README_TEMPLATE).read_text()


def _ref_range(env: ZooEnv) -> float | None:
    if env.ref_min is None or env.ref_max is None:
        return None
    return env.ref_max - env.ref_min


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
    policy = load_policy(snapshot)
    prov = policy.provenance
    if prov is None:
        raise DataError(f"{snapshot} has no provenance; export snapshots with the zoo")
    zenv = zenv_for(prov)
    cap = max_episode_steps
    if cap is None and policy.evaluation is not None:
        cap = policy.evaluation.max_episode_steps  # as the run evaluated it
    eps = 0.05 if policy.spec.discrete else 0.0  # as JobConfig.evaluation_epsilon
    ev32 = evaluate(policy, zenv, episodes=episodes, first_seed=first_seed, epsilon=eps,
                    max_episode_steps=cap)  # fmt: skip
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
        ev16 = evaluate(load_policy(tmp), zenv, episodes=episodes, first_seed=first_seed,
                        epsilon=eps, max_episode_steps=cap)  # fmt: skip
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
    run = local_run(run_name, "state.json", "ship stages from a local run (`pldt-bench "
                     "policies list --runs`)")  # fmt: skip
    state = read_json(run / "state.json")
    cfg = read_json(run / "config.json")
    prefix = prefix or f"{cfg['env'].replace('_', '-')}-{cfg['algorithm'].lower()}"
    starts = int(job_config(cfg).resolved_hyperparameters()["learning_starts"])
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


def write_readme(directory: str | Path) -> Path:
    """Rewrite `directory`/README.md: a fixed header and a table of every policy there."""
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
    text = (
        readme_template()
        + "\n"
        + "\n".join(rows)
        + f"\n\nTotal weights: {total / 2**20:.2f} MiB.\n"
    )
    path = d / "README.md"
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def zenv_for(prov: Provenance | None) -> ZooEnv:
    """The environment a snapshot was trained on: its run's ``zoo_env`` when the run is here
    (as the run measured it), else the catalogue env with the same id and kwargs."""
    if prov is None or not prov.run:
        raise DataError("the snapshot has no provenance (run name); export it with the zoo")
    cfg_path = run_dir(prov.run) / "config.json"
    if cfg_path.exists():
        cfg = read_json(cfg_path)
        if "zoo_env" in cfg:
            return ZooEnv(**cfg["zoo_env"])
        return zoo_env(cfg["env"])
    for task in registry():
        if task.env_id == prov.env_id and dict(task.env_kwargs) == dict(prov.env_kwargs):
            return zoo_env(task.env_name)
    raise DataError(f"no catalogue environment matches {prov.env_id} {dict(prov.env_kwargs)}")


__all__ = [
    "README_TEMPLATE", "readme_template", "ship", "ship_stages", "stage_snapshots",
    "write_readme", "zenv_for",
]  # fmt: skip

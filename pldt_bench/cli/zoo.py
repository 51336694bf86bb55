"""`pldt-bench policies ...`: train, list, show, evaluate and ship behaviour policies.

The package CLI calls :func:`register` with its subparsers; every subcommand sets
``func(args) -> int`` (exit code) as its default, so the main CLI runs ``args.func(args)``.
``python -m pldt_bench.cli.zoo policies ...`` works the same. This module only parses
arguments and calls the zoo's library modules (job, ship, reference, replay).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pldt_bench.cli.common import (
    ANY_SEED,
    TRAINING_SEED,
    check_file_target,
    count,
    finite,
    folder,
    print_json,
)
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import BenchError
from pldt_bench.io import read_json_object
from pldt_bench.paths import home
from pldt_bench.zoo.config import ALGORITHMS, JobConfig
from pldt_bench.zoo.envs import zoo_env
from pldt_bench.zoo.park import parked_dir

# The modules that load torch and stable-baselines3 (data.policy, and the zoo's evaluation,
# job, replay, ship and reference) are imported inside the command that needs them: building
# the CLI (`pldt-bench --help`) stays fast, the command layer's one exception to imports at
# the top.


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of `policies train` (shared by this module's main and the package CLI)."""
    p.add_argument("env", help="catalogue env name: hopper, halfcheetah, walker2d, pen, ...")
    p.add_argument(
        "--quality",
        default="expert",
        choices=["expert", "medium", "stages"],
        help="expert: train to --steps; medium: stop once the medium snapshot and "
        "its replay are exported; stages: Atari mixture (keep every snapshot)",
    )
    p.add_argument(
        "--algo",
        default=None,
        choices=ALGORITHMS,
        help="default: TD3 for continuous control, DQN for Atari",
    )
    p.add_argument("--steps", type=count(1), default=1_000_000, help="environment-step target")
    p.add_argument("--seed", type=TRAINING_SEED, default=0, help="training seed in [0, 1000)")
    p.add_argument("--eval-every", type=count(1), default=10_000)
    p.add_argument("--eval-episodes", type=count(1), default=10)
    p.add_argument(
        "--eval-max-episode-steps", type=count(1), default=None, metavar="STEPS",
        help="cap evaluation episodes at STEPS agent steps (default: the catalogue's limit; "
        "Mnih et al. 2015's 5 min of Atari play is 4500), for policies that stall without "
        "losing; may change on --resume",
    )  # fmt: skip
    p.add_argument("--checkpoint-every", type=finite(0), default=300.0, help="seconds")
    p.add_argument("--no-replay", action="store_true", help="do not record transitions")
    p.add_argument(
        "--hp",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a hyperparameter (JSON value), e.g. --hp learning_starts=1000",
    )
    p.add_argument("--run", default="", help="run folder name (default <env>-<algo>-s<seed>)")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p.add_argument(
        "--init-from", default="", metavar="PARKED_RUN",
        help="start from a parked run's networks and optimisers (same spaces): fine-tune on a "
        "related environment, e.g. --init-from halfcheetah-td3-s0 for cheetah_dir_forward",
    )  # fmt: skip


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `policies` command (and its subcommands) to the main CLI's subparsers."""
    p = subparsers.add_parser(
        "policies",
        help="behaviour-policy zoo: train, list, show, evaluate, ship, park",
        description="Behaviour policies that generate the benchmark's datasets.",
    )
    sub = p.add_subparsers(dest="policies_command", metavar="SUBCOMMAND", required=True)

    t = sub.add_parser(
        "train",
        help="train (or --resume) a zoo run with stable-baselines3",
        description="One SB3 run on one environment; checkpoints under $PLDT_BENCH_HOME/zoo/<run>. "
        "Example: pldt-bench policies train hopper --quality expert --steps 1000000 --seed 0",
    )
    add_train_arguments(t)
    t.set_defaults(func=_train)

    _add_inspect_commands(sub)
    _add_ship_commands(sub)
    _add_run_commands(sub)


def _add_inspect_commands(sub: argparse._SubParsersAction) -> None:
    """`policies list`, `show` and `evaluate`: what is shipped and how well it plays."""
    ls = sub.add_parser("list", help="list shipped policies (and zoo runs with --runs)")
    ls.add_argument("--runs", action="store_true", help="also list local zoo runs and progress")
    ls.set_defaults(func=_list)

    sh = sub.add_parser("show", help="print a policy's metadata (name or path)")
    sh.add_argument("name", help="shipped policy name, or path to a policy .json")
    sh.set_defaults(func=_show)

    ev = sub.add_parser("evaluate", help="measure a policy's return over seeded episodes")
    ev.add_argument("name", help="shipped policy name, or path to a policy .json")
    ev.add_argument("--episodes", type=count(1), default=10)
    ev.add_argument("--seed", type=ANY_SEED, default=0, help="episode i uses reset(seed=SEED+i)")
    ev.add_argument("--stochastic", action="store_true", help="sample actions (SAC) instead")
    ev.add_argument(
        "--epsilon", type=finite(0, 1), default=0.0, help="ε-greedy (discrete policies)"
    )
    ev.set_defaults(func=_evaluate)


def _add_ship_commands(sub: argparse._SubParsersAction) -> None:
    """`policies ship` and `ship-stages`: snapshots of a run into datasets/policies."""
    sp = sub.add_parser(
        "ship",
        help="copy a run snapshot into datasets/policies/NAME, re-measured (float16 if harmless)",
    )
    sp.add_argument("snapshot", help="path to a snapshot .json under a zoo run's snapshots/")
    sp.add_argument("name", help="shipped name, e.g. hopper-medium or hopper-td3-300k")
    sp.add_argument("--episodes", type=count(1), default=100)
    sp.add_argument("--float32", action="store_true", help="keep float32 weights")
    sp.add_argument("--out", type=folder, default=None,
                    help="target folder (default: datasets/policies)")  # fmt: skip
    sp.set_defaults(func=_ship)

    ss = sub.add_parser(
        "ship-stages",
        help="ship K snapshots of one run as PREFIX-1..K (the Atari mixtures' policies)",
        description="Pick the run's evaluated snapshots nearest to 1/K, 2/K, ..., K/K of its "
        "last evaluated step and ship each (re-measured) as PREFIX-i, in training order; of "
        "the snapshots before learning starts (all the initial network) only the last counts. "
        "Example: pldt-bench policies ship-stages breakout-dqn-s0 --stages 5",
    )
    ss.add_argument("run", help="local zoo run name, e.g. breakout-dqn-s0")
    ss.add_argument("--stages", type=count(1), default=5)
    ss.add_argument("--prefix", default="", help="default <env>-<algo>, e.g. breakout-dqn")
    ss.add_argument("--episodes", type=count(10), default=10, help="episodes per policy (>= 10)")
    ss.add_argument("--float32", action="store_true", help="keep float32 weights")
    ss.add_argument("--out", type=folder, default=None,
                    help="target folder (default: datasets/policies)")  # fmt: skip
    ss.set_defaults(func=_ship_stages)


def _add_run_commands(sub: argparse._SubParsersAction) -> None:
    """`policies park`, `reference` and `replay`: what else a run gives."""
    pk = sub.add_parser(
        "park",
        help="save a zoo run's last checkpoint as portable files in datasets/zoo-runs/RUN",
        description="Park a run so that a machine with only the repository resumes it "
        "(`policies train ... --resume`): networks and optimisers as safetensors, progress as "
        "JSON; the replay buffer is refilled by acting on resume. Commit the folder.",
    )
    pk.add_argument("run", help="zoo run name, e.g. walker2d-td3-s0")
    pk.add_argument("--out", type=folder, default=None,
                    help="target folder (default datasets/zoo-runs/RUN)")  # fmt: skip
    pk.set_defaults(func=_park)

    rf = sub.add_parser(
        "reference",
        help="measure an environment's reference scores (uniform random vs our expert)",
        description="REF_MIN = mean return of uniform-random actions, REF_MAX = mean return of "
        "the expert policy, over the same seeded episodes; for tasks with no published reference "
        "(Cheetah-dir). Example: pldt-bench policies reference cheetah_dir_forward --expert "
        "cheetah-dir-forward-expert --write",
    )
    rf.add_argument("env", help="catalogue env name, e.g. cheetah_dir_forward")
    how = rf.add_mutually_exclusive_group(required=True)
    how.add_argument("--expert", help="shipped policy name or path to its .json")
    how.add_argument(
        "--average-of", nargs="+", metavar="ENV",
        help="a multi-direction env: the mean of these envs' measured references, e.g. "
        "cheetah_dir_forward cheetah_dir_backward",
    )  # fmt: skip
    rf.add_argument("--episodes", type=count(1), default=100, help="episodes seeded 0..N-1 (100)")
    rf.add_argument("--write", action="store_true", help="write the ref_* lines into envs/*.toml")
    rf.set_defaults(func=_reference)

    rp = sub.add_parser(
        "replay", help="export a zoo run's medium-replay episodes (EpisodeSet npz) to a file"
    )
    rp.add_argument("run", help="zoo run name, e.g. hopper-td3-s0")
    rp.add_argument("--out", default=None, help="default: <run>/medium-replay.npz")
    rp.set_defaults(func=_replay)


def _train(args: argparse.Namespace) -> int:
    return train_main(args)


def _list(args: argparse.Namespace) -> int:
    from pldt_bench.data.policy import list_policies, policies_dir, read_metadata

    names = list_policies()
    if not names:
        print(f"no shipped policies in {policies_dir()}")
    for name in names:
        m = read_metadata(name)
        ev, prov = m.get("evaluation") or {}, m.get("provenance") or {}
        score = ev.get("normalised_score")
        print(
            f"{name:32s} {prov.get('algorithm', '?'):4s} {prov.get('total_steps', 0):>9d} steps  "
            f"return {ev.get('return_mean', float('nan')):9.1f} ± {ev.get('return_std', 0):7.1f}  "
            f"score {'-' if score is None else f'{score:6.1f}'}"
        )
    if args.runs:
        local = sorted((home() / "zoo").glob("*/state.json"))
        local_names = {p.parent.name for p in local}
        parked = [p for p in sorted(parked_dir("x").parent.glob("*/state.json"))
                  if p.parent.name not in local_names]  # fmt: skip
        for state_path in local + parked:
            s = read_json_object(state_path, fix="delete or restore that run's state.json")
            best = s.get("best") or {}
            status = "parked" if state_path in parked else s.get("status", "?")
            print(
                f"run {state_path.parent.name:28s} {status:8s} "
                f"step {s.get('steps', 0):>9d}  best {best.get('return_mean', float('nan')):9.1f}"
                f" (score {best.get('normalised')})  medium @ "
                f"{(s.get('medium') or {}).get('steps', '-')}"
            )
    return 0


def _show(args: argparse.Namespace) -> int:
    from pldt_bench.data.policy import read_metadata

    print_json(read_metadata(args.name))
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from pldt_bench.data.policy import load_policy
    from pldt_bench.zoo.evaluation import evaluate
    from pldt_bench.zoo.ship import zenv_for

    policy = load_policy(args.name)
    zenv = zenv_for(policy.provenance)
    cap = policy.evaluation.max_episode_steps if policy.evaluation else None  # as it was shipped
    ev = evaluate(
        policy,
        zenv,
        max_episode_steps=cap,
        episodes=args.episodes,
        first_seed=args.seed,
        rng=np.random.default_rng(args.seed),
        deterministic=not args.stochastic,
        epsilon=args.epsilon,
    )
    score = "-" if ev.normalised_score is None else f"{ev.normalised_score:.1f}"
    print(
        f"{policy.name}: return {ev.return_mean:.1f} ± {ev.return_std:.1f} over {ev.episodes} "
        f"episodes (seeds {ev.first_seed}..{ev.first_seed + ev.episodes - 1}), normalised {score}"
        + (f", episodes capped at {cap} steps as shipped" if cap else "")
    )
    return 0


def _reference(args: argparse.Namespace) -> int:
    from pldt_bench.zoo.reference import average, measure, write_reference

    if args.average_of:
        ref = average(args.env, args.average_of)
        print(f"{ref.env}: REF_MIN {ref.ref_min:.1f}, REF_MAX {ref.ref_max:.1f} ({ref.source})")
    else:
        ref = measure(args.env, args.expert, episodes=args.episodes)
        print(
            f"{ref.env}: uniform random {ref.ref_min:.1f} ± {ref.random_std:.1f}, {ref.expert} "
            f"{ref.ref_max:.1f} ± {ref.expert_std:.1f} over {ref.episodes} episodes"
        )
    if args.write:
        print(f"wrote the references of [env.{ref.env}] into {write_reference(ref)}")
    else:
        print(f"[env.{ref.env}] lines (--write puts them in the catalogue):")
        print("\n".join(ref.toml_lines()))
    return 0


def _ship(args: argparse.Namespace) -> int:
    from pldt_bench.zoo.ship import ship

    path = ship(
        args.snapshot, args.name, out_dir=args.out, episodes=args.episodes, half=not args.float32
    )
    print(f"wrote {path} and {Path(path).with_suffix('.safetensors')}")
    return 0


def _ship_stages(args: argparse.Namespace) -> int:
    from pldt_bench.data.policy import read_metadata
    from pldt_bench.zoo.ship import ship_stages

    paths = ship_stages(args.run, args.prefix, stages=args.stages, episodes=args.episodes,
                        out_dir=args.out, half=not args.float32)  # fmt: skip
    for path in paths:
        m = read_metadata(path)
        ev = m.get("evaluation") or {}
        print(f"wrote {path}: step {m['provenance']['total_steps']}, return "
              f"{ev.get('return_mean', float('nan')):.1f} ± {ev.get('return_std', 0):.1f}")  # fmt: skip
    return 0


def _park(args: argparse.Namespace) -> int:
    from pldt_bench.zoo.job import park_run

    out = park_run(args.run, args.out)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    state = read_json_object(out / "state.json")
    print(f"parked {args.run} at step {state['parked']['steps']} in {out} ({size / 2**20:.1f} MiB)")
    return 0


def _replay(args: argparse.Namespace) -> int:
    from pldt_bench.zoo.replay import reexport_replay

    if args.out is not None:  # before the chunks are read
        check_file_target("--out", Path(args.out))
    path = reexport_replay(args.run, args.out)
    es = EpisodeSet.load_npz(path)
    print(
        f"wrote {path}: {es.n_episodes} episodes, {es.n_steps} steps, "
        f"{path.stat().st_size / 2**20:.1f} MiB"
    )
    return 0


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


def train_main(args: argparse.Namespace) -> int:
    """Run `policies train` with parsed arguments."""
    from pldt_bench.zoo.job import Job

    job = Job(config_from_args(args))
    job.start(resume=args.resume)
    state = job.run()
    return 0 if state.get("status") == "finished" else 3


def main(argv: Sequence[str] | None = None) -> int:
    """Standalone entry point: ``python -m pldt_bench.cli.zoo policies ...``."""
    parser = argparse.ArgumentParser(prog="pldt-bench")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except BenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

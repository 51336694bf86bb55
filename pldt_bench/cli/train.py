"""`pldt-bench train | evaluate | agents`: train an agent card on a task, evaluate a checkpoint,
list and show the agent cards.

The package CLI calls :func:`register` with its subparsers; every command sets
``func(args) -> int``.

    pldt-bench train --agent dt --task hopper-medium --seed 0 --steps 100000
    pldt-bench train --agent examples/my_agent/my_agent.toml --task hopper-medium --steps 50 \\
        --dataset-file my_data.npz --set lr=3e-4
    pldt-bench evaluate RUN_DIR --episodes 10 --json      # the task the run recorded
    pldt-bench agents show pldt
    pldt-bench agents check examples/my_agent/my_agent.toml
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pldt_bench.cli.common import (
    ANY_SEED,
    MAX_PARALLEL,
    TRAINING_SEED,
    count,
    finite,
    folder,
    print_json,
    render_table,
)
from pldt_bench.errors import BenchError
from pldt_bench.io import read_json

if TYPE_CHECKING:
    from pldt_bench.algos.base import Agent


_THREADS_HELP = (
    "torch CPU threads (default: torch's choice; 1 is often fastest for small models). The same "
    "seed gives the same weights at the same thread count (on a CPU)"
)


def _set_threads(n: int | None) -> None:
    if n is None:  # else in [1, MAX_PARALLEL]: its argparse type
        return
    import torch

    torch.set_num_threads(n)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `train`, `evaluate` and `agents` commands to the main CLI's subparsers."""
    t = subparsers.add_parser(
        "train",
        help="train an agent (card name or path) on a task, with checkpoints and resume",
        description="Train one agent on one task. Runs live in --run-dir (default "
        "$PLDT_BENCH_HOME/runs/AGENT/TASK/seedSEED) and resume from their last checkpoint. "
        "Example: pldt-bench train --agent dt --task hopper-medium --seed 0 --steps 100000",
    )
    t.add_argument(
        "--agent", required=True, help="card name (`pldt-bench agents`) or path to a card .toml"
    )
    t.add_argument("--task", required=True, help="task id (`pldt-bench tasks`)")
    t.add_argument(
        "--seed", type=TRAINING_SEED, default=0, help="training seed in [0, 1000) (default 0)"
    )
    t.add_argument(
        "--steps", type=count(1), help="gradient updates (default: the card's [training])"
    )
    t.add_argument(
        "--eval-every", type=count(0), help="evaluate every N updates (0: only at the end)"
    )
    t.add_argument("--eval-episodes", type=count(1), help="episodes per evaluation")
    t.add_argument(
        "--eval-max-steps", "--max-episode-steps", dest="eval_max_steps", type=count(1),
        metavar="N", help="cap evaluation episodes at N steps (smoke runs)",
    )  # fmt: skip
    t.add_argument(
        "--target-return", type=finite(), help="return to condition on (default: the task's)"
    )
    t.add_argument(
        "--checkpoint-every", type=count(0),
        help="checkpoint every N updates (default: a tenth of the steps)",
    )  # fmt: skip
    t.add_argument(
        "--log-every", type=count(1), help="metrics.csv row every N updates (default 100)"
    )
    t.add_argument("--run-dir", type=folder, help="where the run lives")
    t.add_argument(
        "--resume", action=argparse.BooleanOptionalAction, default=True,
        help="continue from the run's last checkpoint (default) or start over",
    )  # fmt: skip
    t.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="override a hyperparameter of the card (repeatable), e.g. --set lr=3e-4",
    )  # fmt: skip
    t.add_argument(
        "--dataset-file",
        help="train on this EpisodeSet .npz (EpisodeSet.save_npz) instead of the task's dataset",
    )
    t.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1)")
    t.add_argument("--threads", type=count(1, MAX_PARALLEL), help=_THREADS_HELP)
    t.add_argument(
        "--no-progress", action="store_true",
        help="no training progress bar (a dataset build still says when it starts and ends)",
    )  # fmt: skip
    t.add_argument("--json", action="store_true", help="print the result as JSON")
    t.set_defaults(func=_train)

    e = subparsers.add_parser(
        "evaluate",
        help="evaluate a checkpoint (run dir or weights path) on its task",
        description="Rebuild the agent a checkpoint was trained as, load its weights and run "
        "seeded episodes. Example: pldt-bench evaluate RUN_DIR --task hopper-medium --episodes 10",
    )
    e.add_argument("checkpoint", help="run dir, checkpoint folder, or <stem>[.json|.safetensors]")
    e.add_argument(
        "--task", help="task id (default: the task the checkpoint records it was trained on)"
    )
    e.add_argument("--episodes", type=count(1), default=10, help="episodes (default 10)")
    e.add_argument("--seed", type=ANY_SEED, default=0, help="episode i is reset with SEED + i")
    e.add_argument(
        "--target-return", type=finite(), help="return to condition on (default: the task's)"
    )
    e.add_argument(
        "--eval-max-steps", "--max-episode-steps", dest="max_episode_steps", type=count(1),
        metavar="N", help="cap episodes at N steps (as train's --eval-max-steps)",
    )  # fmt: skip
    e.add_argument("--no-progress", action="store_true", help="accepted for symmetry: "
                   "evaluate shows no progress bar")  # fmt: skip
    e.add_argument("--n-envs", type=count(1), help="environments at once (default: all episodes)")
    e.add_argument("--agent", help="card (name or path) of a user agent the checkpoint came from")
    e.add_argument("--device", default="cpu", help="torch device")
    e.add_argument("--threads", type=count(1, MAX_PARALLEL), help=_THREADS_HELP)
    e.add_argument("--json", action="store_true", help="print JSON")
    e.set_defaults(func=_evaluate)

    a = subparsers.add_parser("agents", help="list the agent cards, or show one")
    a.add_argument("--json", action="store_true", help="print JSON")
    a.set_defaults(func=_agents, action="list")
    a_sub = a.add_subparsers(dest="action", metavar="ACTION")
    show = a_sub.add_parser("show", help="show one card in full (name or path)")
    show.add_argument("name", help="card name or path to a card .toml")
    show.add_argument("--json", action="store_true", help="print JSON")
    show.set_defaults(func=_agents, action="show")
    chk = a_sub.add_parser(
        "check",
        help="check a plug-in agent: protocol, save/load, same seed → same weights (< 1 min)",
        description="Import the card, check the Config, spaces, sampler, update and batched "
        "policy on small synthetic data of the task's environment, then train a few steps "
        "twice with seed 0 and once with seed 1 and say whether the same seed gives identical "
        "weights and actions, whether a run stopped half-way and resumed gives the "
        "uninterrupted one, and whether one update repeated at 2 torch threads gives the same "
        "weights each time. Exit 0 when every check passes, 1 otherwise. Example: "
        "pldt-bench agents check examples/my_agent/my_agent.toml",
    )
    chk.add_argument("card", help="card name or path to a card .toml")
    chk.add_argument("--task", help="task id (default: a small task of the card's first family)")
    chk.add_argument(
        "--steps", type=count(1), default=10, help="updates per training run (default 10)"
    )
    chk.add_argument("--no-progress", action="store_true", help="accepted; the check prints lines")
    chk.set_defaults(func=_agents_check)


# ---------------------------------------------------------------------------- train
def _default_run_dir(card_name: str, task_id: str, seed: int) -> Path:
    from pldt_bench.paths import home

    return home() / "runs" / card_name / task_id / f"seed{seed}"


def _train(args: argparse.Namespace) -> int:
    from pldt_bench.algos.registry import agent_class, make_agent, parse_overrides
    from pldt_bench.catalog import get_task
    from pldt_bench.catalog.agents import load_card
    from pldt_bench.data import training_set
    from pldt_bench.training import TrainConfig, train
    from pldt_bench.training.trainer import preflight

    _set_threads(args.threads)
    card = load_card(args.agent)
    task = get_task(args.task)
    card.check_family(task)
    overrides = parse_overrides(agent_class(card).Config, args.set)
    flags = {
        "steps": args.steps, "eval_every": args.eval_every, "eval_episodes": args.eval_episodes,
        "checkpoint_every": args.checkpoint_every, "log_every": args.log_every,
        "eval_max_episode_steps": args.eval_max_steps,
    }  # fmt: skip
    cfg = TrainConfig.from_budget(
        card.training_for(task), {k: v for k, v in flags.items() if v is not None},
        seed=args.seed, target_return=args.target_return, device=args.device, tensorboard=True,
        where=f"agent card {card.name!r} on {task.id!r}", fix_steps="pass --steps N",
    )  # fmt: skip
    run_dir = (
        Path(args.run_dir) if args.run_dir else _default_run_dir(card.name, task.id, args.seed)
    )
    # Budget, device, hyperparameters, action space, run dir: seconds, before the (possibly
    # long) dataset build.
    preflight(card, task, overrides, cfg, run_dir, resume=args.resume)
    episodes = training_set.load_training_set(
        task, args.dataset_file, progress=not args.no_progress
    )
    agent = make_agent(card, task, episodes, args.seed, overrides, device=args.device)
    info = {
        "card": str(card.file) if card.file else card.name,
        "overrides": overrides,
        "dataset_file": str(Path(args.dataset_file).resolve()) if args.dataset_file else None,
    }
    result = train(
        agent, episodes, task, cfg, run_dir, resume=args.resume, progress=not args.no_progress,
        run_info=info,
    )  # fmt: skip
    if args.json:
        print_json(result.to_json())
        return 0
    resumed = "" if result.resumed_from is None else f" (resumed from step {result.resumed_from})"
    print(f"trained {card.name} on {task.id}, seed {args.seed}: {result.steps} steps{resumed}")
    print(f"  run dir     {result.run_dir}")
    print(f"  checkpoint  {result.checkpoint}")
    if result.final_eval is not None:
        print(f"  final eval  {result.final_eval.summary()}")
    return 0


# ---------------------------------------------------------------------------- evaluate
def _checkpoint_stem(path: str) -> Path:
    """A run dir (→ its latest checkpoint), a checkpoint folder, or a weights stem/file."""
    from pldt_bench.training import latest_checkpoint

    p = Path(path)
    if p.is_dir():
        if (p / "checkpoints").is_dir() or (p / "run.json").exists():
            stem = latest_checkpoint(p)
            if stem is None:
                raise BenchError(f"run dir {p} has no checkpoint yet; train it first")
            return stem
        if (p / "agent.json").exists():
            return p / "agent"
        raise BenchError(f"{p} holds no checkpoint (no checkpoints/ or agent.json)")
    if p.suffix in (".json", ".safetensors"):
        p = p.with_suffix("")
    if not p.with_suffix(".json").exists():
        raise BenchError(
            f"no checkpoint at {path} (expected {p.with_suffix('.json')}); check the path"
        )
    return p


def _check_step_folder(stem: Path) -> None:
    """Weights inside a trainer's step_N/ folder are checked against its manifest, as resuming
    from it would be (evaluating the run dir checks the same folder through latest.json)."""
    from pldt_bench.training.checkpoints import MANIFEST_FILE, check_manifest

    folder = stem.parent
    m = re.fullmatch(r"step_(\d+)", folder.name)
    if m and (folder / MANIFEST_FILE).exists():
        check_manifest(folder, int(m.group(1)), None)


def _recorded_task(stem: Path) -> str:
    """The task a checkpoint records (its agent.json, else the run's run.json)."""
    try:
        recorded = json.loads(stem.with_suffix(".json").read_text())["task"]["task_id"]
        return str(recorded)
    except (OSError, ValueError, KeyError, TypeError):
        pass
    for parent in list(stem.parents)[:4]:
        run = parent / "run.json"
        if run.exists():
            try:
                return str(json.loads(run.read_text())["task_id"])
            except (ValueError, KeyError, TypeError):
                break
    raise BenchError(f"{stem} does not record its task; pass --task TASK")


def _run_card(stem: Path) -> str | None:
    """The card a run was trained with, from the run.json above a checkpoint."""
    for parent in list(stem.parents)[:4]:
        run = parent / "run.json"
        if run.exists():
            try:
                return json.loads(run.read_text()).get("card")
            except ValueError:
                return None
    return None


def _resolve_checkpoint_class(
    meta: dict[str, Any], stem: Path, agent_arg: str | None
) -> type[Agent]:
    """The Agent class a checkpoint needs: --agent's card, the run's card, a shipped card of the
    checkpoint's agent name, or its recorded import path."""
    from pldt_bench.algos.registry import agent_class, resolve_class
    from pldt_bench.catalog.agents import list_cards, load_card

    if agent_arg:
        return agent_class(load_card(agent_arg))
    card_ref = _run_card(stem)
    if card_ref:
        try:
            return agent_class(load_card(card_ref))
        except BenchError:
            pass  # the card moved; fall back on the names the checkpoint records
    name = meta.get("agent")
    if name in list_cards():
        card = load_card(name)
        if card.class_path == meta.get("class"):
            return agent_class(card)
    return resolve_class(str(meta.get("class")), None, f"checkpoint {stem}")


def _evaluate(args: argparse.Namespace) -> int:
    from pldt_bench.algos.base import TaskInfo, check_checkpoint_identity, config_from_mapping
    from pldt_bench.catalog import get_task
    from pldt_bench.evaluation import evaluate
    from pldt_bench.training.trainer import check_device

    _set_threads(args.threads)
    stem = _checkpoint_stem(args.checkpoint)
    _check_step_folder(stem)
    # The file is read and checked before anything trusts it (its task included).
    meta = read_json(stem.with_suffix(".json"), error=BenchError, fix="retrain or restore it")
    if not isinstance(meta, dict) or meta.get("format") != "pldt-bench-agent":
        raise BenchError(f"{stem.with_suffix('.json')} is not a pldt-bench agent checkpoint")
    task = get_task(args.task or _recorded_task(stem))
    cls = _resolve_checkpoint_class(meta, stem, args.agent)
    try:
        check_checkpoint_identity(meta, cls.name, task.id)
        config = config_from_mapping(cls.Config, meta["config"], f"checkpoint {stem}")
        info = TaskInfo.from_json(meta["task"])
        seed = int(meta.get("seed", 0))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise BenchError(
            f"{stem.with_suffix('.json')} is incomplete or corrupt ({type(exc).__name__}: {exc}); "
            "retrain or restore it"
        ) from None
    check_device(args.device)
    agent = cls(info, config, seed, args.device)
    agent.load(stem)
    result = evaluate(
        agent, task, args.episodes, args.seed, args.target_return, args.n_envs,
        max_episode_steps=args.max_episode_steps,
    )  # fmt: skip
    if args.json:
        print_json({"checkpoint": str(stem), "agent": cls.name, **result.to_json()})
        return 0
    print(f"{cls.name} on {task.id} ({stem}), seeds {args.seed}..{args.seed + args.episodes - 1}")
    rows = [(f"direction {d:+g}", r) for d, r in result.per_direction.items()] or [("", result)]
    for label, r in rows:
        prefix = f"  {label}: " if label else "  "
        print(f"{prefix}returns " + " ".join(f"{x:.2f}" for x in r.returns))
        print(f"{prefix}{r.summary()}")
    if result.per_direction:
        print(f"  overall: {result.summary()}")
    if result.normalized is None:
        print(f"  (no normalised score: the task's reference is {task.reference.status})")
    return 0


# ---------------------------------------------------------------------------- agents
def _card_record(card: Any) -> dict[str, Any]:
    return {
        "name": card.name,
        "class": card.class_path,
        "file": str(card.file) if card.file else None,
        "citation": card.citation,
        "description": card.description,
        "families": list(card.families),
        "hyperparameters": {k: dict(v) for k, v in card.hyperparameters.items()},
        "task_hyperparameters": {k: dict(v) for k, v in card.task_hyperparameters.items()},
        "training": {k: dict(v) for k, v in card.training.items()},
        "paper_scores_key": card.paper_scores_key,
        "paper_scores": [{"source": r.source, "scores": dict(r.scores)} for r in card.reported],
        "notes": list(card.notes),
    }


def _agents(args: argparse.Namespace) -> int:
    from pldt_bench.catalog.agents import list_cards, load_card
    from pldt_bench.paths import catalog_dir

    if args.action == "show":
        card = load_card(args.name)
        if args.json:
            print_json(_card_record(card))
            return 0
        print(f"{card.name}  ({card.class_path})")
        print(f"  {card.description}")
        print(f"  citation   {card.citation}")
        print(f"  families   {', '.join(card.families)}")
        print(f"  file       {card.file}")
        for key, table in [*card.hyperparameters.items(), *(
            (f"task.{k}", v) for k, v in card.task_hyperparameters.items()
        )]:  # fmt: skip
            values = ", ".join(f"{k}={v}" for k, v in table.items())
            print(f"  [{key}] {values}")
        for key, table in card.training.items():
            print(f"  training [{key}] " + ", ".join(f"{k}={v}" for k, v in table.items()))
        if card.paper_scores_key:
            print(f"  paper scores: column {card.paper_scores_key!r} of the task registry")
        for rep in card.reported:
            print(
                f"  reported ({rep.source}): "
                + ", ".join(f"{k} {v:g}" for k, v in rep.scores.items())
            )
        for note in card.notes:
            print(f"  note: {note}")
        return 0
    cards = [load_card(n) for n in list_cards()]
    if not cards:  # as `tasks` does for a catalogue with no tasks: say where it looked
        raise BenchError(
            f"no agent cards (*.toml) found in {catalog_dir('agents')}; put cards there or "
            "unset PLDT_BENCH_CATALOG"
        )
    if args.json:
        print_json([_card_record(c) for c in cards])
        return 0
    rows = [[c.name, c.class_path, ", ".join(c.families), c.description] for c in cards]
    print(render_table(["agent", "class", "families", "description"], rows))
    print(f"\n{len(cards)} agents. `pldt-bench agents show NAME` gives one in full.")
    return 0


def _agents_check(args: argparse.Namespace) -> int:
    from pldt_bench.training.check import run_check

    return run_check(args.card, args.task, args.steps)

"""``pldt-bench agents check CARD [--task T]``: does a plug-in agent keep the protocol, does the
same seed give the same agent, and does a resumed run give the uninterrupted one?

Runs in well under a minute on small synthetic data (random-action episodes of the task's own
environment, so no dataset is built): imports the card, checks the Config, the spaces, the
sampler, ``update`` and the batched ``policy``, a save / load round trip, then trains a few
steps with the one trainer — twice with seed 0, once with seed 1, and once stopped half-way and
resumed — and compares the weights and the actions on fixed observations. Same seed, different
weights nearly always means layers built outside ``with seeded(seed):`` (they draw from torch's
global generator, which differs between two constructions in one process and between two
processes); a resumed run that differs means a random generator missing from the agent's (or
its sampler's) ``generators()``, which the trainer checkpoints.

It lives with the trainer (not with the agents) because it trains with it.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import tempfile
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pldt_bench.algos.base import Agent, TaskInfo, seeded
from pldt_bench.algos.registry import (
    agent_class,
    batch_kind_problem,
    check_model_fits,
    config_for,
)
from pldt_bench.catalog import TaskSpec, get_task
from pldt_bench.catalog.agents import load_card
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.environments import make_task_env
from pldt_bench.errors import BenchError
from pldt_bench.training.config import TrainConfig
from pldt_bench.training.trainer import train

DEFAULT_TASKS = {
    "mujoco": "hopper-medium",
    "cheetah_dir": "cheetah-dir-forward-expert",
    "maze2d": "maze2d-umaze",
    "adroit": "pen-human",
    "atari": "pong-mixed",
}
"""The task each family is checked on when ``--task`` is not given (the card's first family)."""


@dataclass(frozen=True)
class Check:
    """One line of the report."""

    name: str
    ok: bool
    detail: str


def synthetic_episodes(task: TaskSpec, n: int = 6, steps: int = 40, seed: int = 0) -> EpisodeSet:
    """``n`` episodes of uniform-random actions in the task's environment (at most ``steps``
    each): an EpisodeSet with the task's spaces, made in a second, for protocol checks only."""
    env = make_task_env(task)
    env.action_space.seed(seed)
    eps: list[dict[str, Any]] = []
    try:
        for i in range(n):
            obs, _ = env.reset(seed=seed + i)
            o, a, r = [np.asarray(obs)], [], []
            terminated = truncated = False
            for _ in range(steps):
                act = env.action_space.sample()
                obs, rew, terminated, truncated, _ = env.step(act)
                o.append(np.asarray(obs))
                a.append(np.asarray(act))
                r.append(float(rew))
                if terminated or truncated:
                    break
            eps.append({"observations": np.array(o), "actions": np.array(a),
                        "rewards": np.array(r, np.float32), "terminated": terminated,
                        "truncated": not terminated})  # fmt: skip
    finally:
        env.close()
    frame_stack = 1
    if eps[0]["observations"].ndim == 4:  # stacked frames (T+1, fs, H, W) → single frames
        frame_stack = int(eps[0]["observations"].shape[1])
        for ep in eps:
            ep["observations"] = ep["observations"][:, -1]
    if np.issubdtype(eps[0]["actions"].dtype, np.integer):
        for ep in eps:
            ep["actions"] = ep["actions"].astype(np.int64)
    else:
        for ep in eps:
            ep["actions"] = ep["actions"].astype(np.float32)
            ep["observations"] = ep["observations"].astype(np.float32)
    return EpisodeSet.from_episodes(eps, frame_stack=frame_stack)


def _weights(agent: Any) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in agent.state_dict().items()}


def _same(a: Mapping[str, torch.Tensor], b: Mapping[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _differing(a: Mapping[str, torch.Tensor], b: Mapping[str, torch.Tensor]) -> list[str]:
    return [k for k in a if k not in b or not torch.equal(a[k], b[k])]


def _actions(agent: Any, obs: np.ndarray, target: float) -> np.ndarray:
    policy = agent.policy()
    policy.reset(obs.shape[0], target)
    first = np.asarray(policy.act(obs, None))
    second = np.asarray(policy.act(obs, np.zeros(obs.shape[0], np.float32)))
    agent.train(True)
    return np.stack([first, second])


class _Report:
    """The checks decided so far; ``log`` gets each line as it is decided."""

    def __init__(self, log: Callable[[Check], None] | None) -> None:
        self.checks: list[Check] = []
        self.log = log

    def add(self, name: str, ok: bool, detail: str) -> bool:
        c = Check(name, ok, detail)
        self.checks.append(c)
        if self.log is not None:
            self.log(c)
        return ok


def check_agent(card_ref: str, task_id: str | None = None, *, steps: int = 10,
                log: Callable[[Check], None] | None = None) -> list[Check]:  # fmt: skip
    """Run every check; ``log`` gets each line as it is decided. A card that does not load or
    a task the card does not cover raises BenchError (a usage error), a failed check does not."""
    report = _Report(log)
    add = report.add
    card = load_card(card_ref)
    if task_id is None:
        fam = card.families[0] if card.families else "mujoco"
        task_id = DEFAULT_TASKS.get(fam, "hopper-medium")
    task = get_task(task_id)
    card.check_family(task)
    cls = agent_class(card)
    add("card", True, f"{card.name}: {card.class_path}, an Agent subclass, batch_kind "
        f"{cls.batch_kind!r}")  # fmt: skip
    problem = batch_kind_problem(cls)
    if problem:  # before config_for, which refuses it as a usage error
        add("batch_kind", False, problem)
        return report.checks
    config = config_for(card, task)
    if not _check_config(cls, config, add):
        return report.checks

    t0 = time.perf_counter()
    episodes = synthetic_episodes(task)
    info = TaskInfo.from_task(task, episodes)
    add("data", True, f"{episodes.n_episodes} random-action episodes of {task.id} "
        f"({episodes.n_steps} steps; synthetic, for these checks only)")  # fmt: skip

    def build(seed: int) -> Agent:
        check_model_fits(cls, info, config, seed)
        return cls(info, config, seed, "cpu")

    try:
        agent = build(0)
    except Exception as exc:
        add("construct", False, f"{cls.__name__}(task, config, seed=0, device='cpu') "
            f"{raised(exc, cls)}")  # fmt: skip
        return report.checks
    try:
        # The datasets the agent names beside the task's: the synthetic episodes stand in.
        extra = {role: episodes for role in agent.datasets()}
    except Exception as exc:
        add("datasets", False, f"datasets() {raised(exc, cls)}")
        return report.checks
    if not _check_weights(agent, add):
        return report.checks
    if not _check_update(agent, episodes, extra, add):
        return report.checks
    n_envs = 3
    obs_rows = episodes.observations[:n_envs]
    if episodes.frame_stack > 1:  # (n, H, W) frames → (n, fs, H, W) as the environment gives
        obs_rows = np.repeat(obs_rows[:, None], episodes.frame_stack, axis=1)
    target = float(task.rtg_targets[0])
    acts = _check_policy(agent, info, obs_rows, target, add)
    if acts is None:  # the trainer's evaluations would fail the same way
        return report.checks
    with tempfile.TemporaryDirectory(prefix="pldt-check-") as tmp:
        if not _check_save_load(agent, build, Path(tmp), obs_rows, target, acts, add):
            return report.checks  # every training run saves checkpoints
        try:
            updates = _check_seeds(
                build, episodes, extra, task, steps, obs_rows, target, Path(tmp), add
            )
        except Exception as exc:
            add("training", False, f"a short run with the trainer {raised(exc, cls)}")
            return report.checks
    # Threads only where 1 thread reproduces (else the cause named above would be blamed on them)
    if all(c.ok for c in report.checks if c.name.startswith("same seed")):
        try:
            updates += _check_threads(build, episodes, extra, add)
        except Exception as exc:
            add("threads", False, f"an update at {CHECK_THREADS} torch threads {raised(exc, cls)}")
            return report.checks
    add("time", True, f"{time.perf_counter() - t0:.1f} s for data, checks and {updates} updates")
    return report.checks


def _check_save_load(
    agent: Agent, build: Callable[[int], Agent], tmp: Path, obs_rows: np.ndarray, target: float,
    acts: np.ndarray, add: Callable[[str, bool, str], bool],
) -> bool:  # fmt: skip
    """Save, load into a second agent built with the same seed, and compare weights and
    actions; False when saving or loading raised (nothing further can be checked)."""
    cls, step = type(agent), "save()"
    try:
        agent.save(tmp / "agent")
        step = "a second agent's construction"
        other = build(0)
        step = "load()"
        other.load(tmp / "agent")
        step = "the loaded agent's policy"
        same = _same(_weights(agent), _weights(other)) and bool(
            np.array_equal(_actions(other, obs_rows, target), acts)
        )
    except Exception as exc:
        return add("save / load", False, f"{step} {raised(exc, cls)}")
    add("save / load", same, "safetensors round trip: same weights, same actions" if same
        else "the loaded agent differs from the saved one: save every weight through "
        "modules() (state_dict / load_state_dict)")  # fmt: skip
    return True


def raised(exc: BaseException, cls: type) -> str:
    """'raised KeyError: 'boom' (at /path/agent.py:13)': the exception — the original one for
    an error the trainer converted into one line — and the last place in the plug-in's own
    folder where it passed (the deepest frame when none is there)."""
    err = exc.__cause__ if isinstance(exc, BenchError) and exc.__cause__ is not None else exc
    frames = traceback.extract_tb(err.__traceback__)
    try:
        folder = Path(inspect.getsourcefile(cls) or "").resolve().parent
    except (OSError, TypeError):  # a class without a source file (built at run time)
        folder = None
    own = [f for f in frames if folder and Path(f.filename).resolve().is_relative_to(folder)]
    frame = (own or frames)[-1] if own or frames else None
    where = f" (at {frame.filename}:{frame.lineno})" if frame is not None else ""
    lines = str(err).strip().splitlines()
    return f"raised {type(err).__name__}: {lines[0] if lines else '(no message)'}{where}"


def _check_config(cls: type[Agent], config: Any, add: Callable[[str, bool, str], bool]) -> bool:
    """A frozen dataclass with a positive batch_size, and for 'segments' batches from the
    default sampler an integer context (the batch_kind itself is checked before)."""
    cfg_cls = cls.Config
    frozen = dataclasses.is_dataclass(cfg_cls) and cfg_cls.__dataclass_params__.frozen  # type: ignore[attr-defined]
    names = (
        [f.name for f in dataclasses.fields(cfg_cls)] if dataclasses.is_dataclass(cfg_cls) else []
    )
    batch = getattr(config, "batch_size", None)  # a plug-in's Config may lack it: report that
    ok = bool(frozen) and isinstance(batch, int) and not isinstance(batch, bool) and batch > 0
    if not add("Config", ok, f"{cfg_cls.__name__}: frozen dataclass, {len(names)} fields, "
               f"batch_size {batch}" if ok else f"{cfg_cls.__name__} must be a frozen dataclass "
               f"with a positive integer batch_size field (frozen={bool(frozen)}, "
               f"batch_size={batch!r})"):  # fmt: skip
        return False
    if cls.batch_kind == "segments" and cls.make_sampler is Agent.make_sampler:
        if not isinstance(getattr(config, "context", None), int):
            add("batch_kind", False, "batch_kind 'segments' needs an integer Config field "
                "'context' (the window length K) or an own make_sampler")  # fmt: skip
            return False
    return True


def _check_weights(agent: Agent, add: Callable[[str, bool, str], bool]) -> bool:
    """modules() and optimizers(); False when one of them raised (nothing later can run)."""
    cls = type(agent)
    try:
        mods = agent.modules()
    except Exception as exc:
        return add("modules", False, f"modules() {raised(exc, cls)}")
    ok = isinstance(mods, Mapping) and all(isinstance(m, torch.nn.Module) for m in mods.values())
    n_params = sum(p.numel() for m in mods.values() for p in m.parameters()) if ok else 0
    ok = ok and bool(mods) and n_params > 0
    add("modules", ok, f"{len(mods)} module(s), {n_params:,} parameters" if ok else
        "modules() must return {name: nn.Module} holding every weight (got none)")  # fmt: skip
    try:
        opts = agent.optimizers()
    except Exception as exc:
        return add("optimizers", False, f"optimizers() {raised(exc, cls)}")
    ok = isinstance(opts, Mapping) and all(
        isinstance(o, torch.optim.Optimizer) for o in opts.values()
    )
    add("optimizers", ok, f"{len(opts)} optimiser(s)" if ok else
        "optimizers() must return {name: torch.optim.Optimizer}")  # fmt: skip
    return True


def _check_update(
    agent: Agent, episodes: EpisodeSet, extra: Mapping[str, EpisodeSet],
    add: Callable[[str, bool, str], bool],
) -> bool:  # fmt: skip
    """One batch from the agent's sampler and one update with finite scalar metrics; False
    when there is no point going on (the trainer would refuse the same)."""
    cls, batch = type(agent), agent.batch_size
    try:
        sampler = agent.make_sampler(episodes, np.random.default_rng(0), extra)
    except Exception as exc:  # a plug-in's own bug: report it, do not hide it
        return add("sampler", False, f"make_sampler() {raised(exc, cls)}")
    try:
        b = sampler.sample(batch)
    except Exception as exc:
        return add("sampler", False, f"sample({batch}) {raised(exc, cls)}")
    try:
        metrics = agent.update(b, 0)
    except Exception as exc:
        return add("update", False, f"update(<a {type(b).__name__} of {batch}>, 0) "
                   f"{raised(exc, cls)}")  # fmt: skip
    if not isinstance(metrics, Mapping):
        return add("update", False, f"update must return a mapping of metric names to floats "
                   f"(e.g. {{'loss': 0.25}}), got a {type(metrics).__name__}: {metrics!r}")  # fmt: skip
    bad = {
        k: v for k, v in metrics.items()
        if isinstance(v, bool) or not isinstance(v, float | int) or not math.isfinite(v)
    }  # fmt: skip
    return add("update", not bad and bool(metrics), f"one step on a {type(b).__name__}: "
               + ", ".join(f"{k} {v:.4g}" for k, v in metrics.items()) if not bad and metrics
               else f"update must return finite scalar metrics, got {metrics!r}")  # fmt: skip


def _check_policy(
    agent: Agent, info: TaskInfo, obs_rows: np.ndarray, target: float,
    add: Callable[[str, bool, str], bool],
) -> np.ndarray | None:  # fmt: skip
    """Batched actions of the task's shape inside its action space; the actions, or None when
    the policy raised."""
    n_envs = obs_rows.shape[0]
    try:
        acts = _actions(agent, obs_rows, target)
    except Exception as exc:
        add("policy", False, f"policy() / reset({n_envs}, {target:g}) / act(obs "
            f"{obs_rows.shape}) {raised(exc, type(agent))}")  # fmt: skip
        return None
    problem = _action_problem(acts, info, n_envs)
    if problem:
        add("policy", False, f"act(obs {tuple(obs_rows.shape)}) must return {problem}")
        return None
    add("policy", True, f"batched: obs {tuple(obs_rows.shape)} -> actions "
        f"{tuple(acts.shape[1:])}, within the action space")  # fmt: skip
    return acts


def _action_problem(acts: np.ndarray, info: TaskInfo, n_envs: int) -> str | None:
    """What is wrong with two steps of actions (2, n_envs, ...), or None."""
    want = (n_envs,) if info.discrete else (n_envs, info.action_dim)
    space = f"{want} actions inside the action space"
    if acts.shape[1:] != want:
        return f"{space}; got shape {tuple(acts.shape[1:])}"
    if not np.issubdtype(acts.dtype, np.number) and acts.dtype != np.bool_:
        return f"{space}; got dtype {acts.dtype}"
    values = acts.astype(np.float64)
    nan, inf = int(np.isnan(values).sum()), int(np.isinf(values).sum())
    if nan or inf:
        what = " and ".join(f"{n} {kind}" for n, kind in ((nan, "NaN"), (inf, "infinite")) if n)
        return f"finite {space}; got {what} of {values.size} values"
    if info.discrete:
        ids = (values == np.round(values)) & (values >= 0) & (values < info.action_dim)
        if not np.all(ids):
            return (
                f"{space}: integer ids in 0..{info.action_dim - 1}; got values from "
                f"{values.min():g} to {values.max():g}"
            )
        return None
    low, high = info.action_low - 1e-6, info.action_high + 1e-6
    if np.any((values < low) | (values > high)):
        return (
            f"{space} [{info.action_low:g}, {info.action_high:g}]; got values from "
            f"{values.min():g} to {values.max():g}"
        )
    return None


def _check_seeds(
    build: Callable[[int], Agent], episodes: EpisodeSet, extra: Mapping[str, EpisodeSet],
    task: TaskSpec, steps: int, obs_rows: np.ndarray, target: float, tmp: Path,
    add: Callable[[str, bool, str], bool],
) -> int:  # fmt: skip
    """Short runs with the one trainer, each agent built just before its run, as a suite's
    worker builds it: seed 0 twice, seed 1, and seed 0 stopped half-way and resumed. Returns
    the updates done."""

    def run(label: str, seed: int, n: int, agent: Agent | None = None) -> Agent:
        a = build(seed) if agent is None else agent
        cfg = TrainConfig(steps=n, eval_every=0, eval_episodes=1, checkpoint_every=0,
                          checkpoint_every_s=0, log_every=n, seed=seed,
                          eval_max_episode_steps=5, tensorboard=False)  # fmt: skip
        train(a, episodes, task, cfg, tmp / label.replace(" ", "_"), extra=extra, progress=False)
        return a

    runs: dict[str, tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], np.ndarray]] = {}
    for label, seed in (("seed 0", 0), ("seed 0 again", 0), ("seed 1", 1)):
        a = build(seed)
        init = _weights(a)
        run(label, seed, steps, a)
        runs[label] = (init, _weights(a), _actions(a, obs_rows, target))
    (i0, w0, a0), (i0b, w0b, a0b), (_, w1, a1) = runs.values()
    if not _same(i0, i0b):
        diff = _differing(i0, i0b)
        add("same seed: initial weights", False,
            f"two agents built with seed 0 differ before training ({len(diff)} tensors, e.g. "
            f"{diff[0]}): build every layer inside `with seeded(seed):` in __init__")  # fmt: skip
    else:
        add("same seed: initial weights", True, "identical")
    same_w, same_a = _same(w0, w0b), bool(np.array_equal(a0, a0b))
    add(f"same seed: weights and actions after {steps} updates", same_w and same_a,
        "identical" if same_w and same_a else
        f"weights {'identical' if same_w else 'differ'}, actions "
        f"{'identical' if same_a else 'differ'}: "
        + ("layers built outside `seeded(seed)`" if not _same(i0, i0b) else
           "a random draw outside the sampler's rng and torch's seeded generator (keep random "
           "state in a np.random.Generator / torch.Generator that generators() returns)"))  # fmt: skip
    differs = not _same(w1, w0) or not np.array_equal(a1, a0)
    add("another seed: other weights", differs, "seed 1 differs from seed 0" if differs else
        "seed 1 gave exactly seed 0's weights and actions: the agent ignores its seed")  # fmt: skip
    if not (same_w and same_a):
        return 3 * steps  # a resumed run cannot match a run that does not reproduce itself
    half = max(1, steps // 2)
    run("resumed", 0, half)
    resumed = run("resumed", 0, steps)
    same = _same(_weights(resumed), w0) and np.array_equal(_actions(resumed, obs_rows, target), a0)
    add(f"resume: {half} + {steps - half} updates give the {steps}-update run", bool(same),
        "identical weights and actions" if same else "the resumed run differs from the "
        "uninterrupted one: return every random generator the agent draws from in its "
        "generators() (and the sampler's in the sampler's generators()), so the trainer "
        "checkpoints them")  # fmt: skip
    return 4 * steps


CHECK_THREADS, THREAD_REPEATS = 2, 8
"""The thread check: this many torch threads, this many repeats of one update."""


def _check_threads(
    build: Callable[[int], Agent], episodes: EpisodeSet, extra: Mapping[str, EpisodeSet],
    add: Callable[[str, bool, str], bool], threads: int = CHECK_THREADS,
    repeats: int = THREAD_REPEATS,
) -> int:  # fmt: skip
    """One update of seed 0's agent on its first batch, ``repeats`` times at ``threads`` torch
    threads (``pldt-bench train``'s default is torch's count, often more than 1): the same seed
    must give the same weights there too. A backward that adds in a thread-dependent order
    does not — on a CPU, ``x[index]`` with repeated indices (index_put_ with accumulate), which
    PLDT's prompt gather had (about half of its repeats differed: 8 repeats miss it about once
    in 128). A check that passes has seen no difference in these repeats; it proves nothing
    about sizes it did not try. Run only after the 1-thread same-seed checks pass. Returns the
    updates done."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        weights = []
        for _ in range(repeats):
            agent = build(0)
            batch = agent.make_sampler(episodes, np.random.default_rng(0), extra).sample(
                agent.batch_size
            )
            agent.train(True)
            with seeded(0):  # dropout draws from torch's generator, as the trainer seeds it
                agent.update(batch, 0)
            weights.append(_weights(agent))
    finally:
        torch.set_num_threads(before)
    diff = sorted({k for w in weights[1:] for k in _differing(weights[0], w)})
    add(f"same seed at {threads} threads: {repeats} repeats of one update", not diff,
        "identical" if not diff else
        f"{len(diff)} tensors differ between repeats (e.g. {diff[0]}): a backward that adds in a "
        "thread-dependent order; on a CPU `x[index]` with repeated indices does (use "
        "`x.index_select(0, index)`)")  # fmt: skip
    return repeats


def format_check(c: Check) -> str:
    return f"  {'ok  ' if c.ok else 'FAIL'}  {c.name}: {c.detail}"


def run_check(card_ref: str, task_id: str | None, steps: int) -> int:
    """The CLI's body: print each check as it is decided; exit 0 when all pass, 1 otherwise."""
    if isinstance(steps, bool) or steps < 1:
        raise BenchError(f"--steps must be a positive integer, got {steps}")
    torch.set_num_threads(1)  # small models on a shared CPU: one thread is fastest (CLI only)
    print(
        f"pldt-bench agents check {card_ref}" + (f" --task {task_id}" if task_id else ""),
        flush=True,
    )
    checks = check_agent(
        card_ref, task_id, steps=steps, log=lambda c: print(format_check(c), flush=True)
    )
    failed = [c for c in checks if not c.ok]
    print(
        f"{len(checks)} checks, {len(failed)} failed"
        + ("" if failed else ": the agent keeps the protocol and its seed")
    )
    return 1 if failed else 0


__all__ = ["Check", "check_agent", "run_check", "synthetic_episodes"]

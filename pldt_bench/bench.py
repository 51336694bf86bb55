"""`pldt-bench bench`: every agent's cost on this machine, as a fraction of its GEMM peak.

What it measures, on one torch thread (issue 17 §1):

- the CPU's fp32 GEMM peak (``torch.matmul`` of n × n matrices, n = 512-2048, the best rate),
  and bf16's only where the CPU computes it natively (pldt_bench/precision.py);
- per agent and settings (the cards' for the task, and each ``--suite``'s): milliseconds per
  update (this thread's CPU time, the steadier figure on a shared machine; wall beside it), the
  update's matmul FLOPs (torch's ``FlopCounterMode``), GFLOP/s and the fraction of the fp32
  peak; the update's matmuls replayed alone at their own shapes (``gemm_ms``: what the update
  would cost if nothing but its GEMMs took time) and their share of the update; the batch
  sampler's time as a fraction of a step;
- the evaluation policy's time per batched step at 10 and 50 environments, its FLOPs,
  fraction of peak and GEMM share (its matmuls replayed alone, as for the update; sequence
  models with a full K-step window), and the raw environment step
  of the same 10 environments (random actions), for comparison.

Data are random, shaped like the task (``--task``): speed depends on shapes, not values.
Timings on a shared machine drift with its load: compare rows of one run (ratios), not runs.
``--save`` stores the figures for this CPU, where ``pldt-bench run --dry-run`` reads them.
"""

from __future__ import annotations

import dataclasses
import json
import re
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from pldt_bench.algos.base import TaskInfo
from pldt_bench.algos.registry import agent_class, config_for
from pldt_bench.catalog import get_task
from pldt_bench.catalog.agents import list_cards, load_card
from pldt_bench.catalog.suites import Suite
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import BenchError
from pldt_bench.paths import home
from pldt_bench.precision import native_bf16
from pldt_bench.provenance import cpu_count, cpu_model
from pldt_bench.runner.runs import load_suite
from pldt_bench.text import render_table
from pldt_bench.training.trainer import load_datasets

BENCH_FORMAT = 1
EVAL_ENVS = (10, 50)


# ---------------------------------------------------------------------------- the machine
def machine_key() -> str:
    """A file-name-safe key for this kind of machine: CPU model and logical CPU count."""
    slug = re.sub(r"[^A-Za-z0-9]+", "-", cpu_model()).strip("-").lower() or "cpu"
    return f"{slug}-{cpu_count() or 1}cpu"


def gemm_peak(dtype: str = "fp32", sizes: Sequence[int] = (512, 1024, 2048)) -> float:
    """Best GFLOP/s of an n × n × n matmul over ``sizes`` on the current torch threads."""
    import torch

    dt = {"fp32": torch.float32, "bf16": torch.bfloat16}[dtype]
    best = 0.0
    g = torch.Generator().manual_seed(0)
    for n in sizes:
        a = torch.randn(n, n, generator=g).to(dt)
        b = torch.randn(n, n, generator=g).to(dt)
        a @ b  # warm-up
        reps = max(2, int(2e9 / (2 * n**3)))  # about 2 GFLOP per size
        times = []
        for _ in range(3):
            start = time.thread_time()
            for _ in range(reps):
                a @ b
            times.append((time.thread_time() - start) / reps)
        best = max(best, 2 * n**3 / max(min(times), 1e-9) / 1e9)
    return best


def count_flops(fn: Callable[[], Any]) -> float:
    """Matmul FLOPs of ``fn()`` (torch's FlopCounterMode, plus in-place ``addmm_``, which it
    does not count: the LSTM recurrence accumulates into its gates with it)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    def addmm_(
        self_shape: Any, a: Any, b: Any, *args: Any, out_shape: Any = None, **kw: Any
    ) -> int:
        return 2 * a[0] * a[1] * b[1]

    counter = FlopCounterMode(display=False, custom_mapping={torch.ops.aten.addmm_: addmm_})
    with counter:
        fn()
    return float(counter.get_total_flops())


def gemm_ms(fn: Callable[[], Any], reps: int = 3) -> float:
    """CPU ms that the matmuls of one ``fn()`` take on their own: each matmul it dispatches
    (mm, addmm, addmm_, bmm, baddbmm) is recorded with its operands' shapes and strides, then
    replayed alone on fresh tensors of that layout (median of ``reps``). Against the measured
    time of ``fn`` it says how much of it is GEMM at the rate a GEMM of that shape runs on this
    CPU, and how much is everything else (small ops, allocation, Python, the optimizer)."""
    import torch
    from torch.utils._python_dispatch import TorchDispatchMode

    aten = torch.ops.aten
    kinds = {aten.mm, aten.addmm, aten.addmm_, aten.bmm, aten.baddbmm}
    calls: list[tuple[Any, list[Any]]] = []

    class Record(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
            if func.overloadpacket in kinds:
                layout = [
                    (a.shape, a.stride(), a.dtype) if isinstance(a, torch.Tensor) else a
                    for a in args
                ]
                calls.append((func.overloadpacket, layout))
            return func(*args, **(kwargs or {}))

    with Record():
        fn()
    total = 0.0
    with torch.no_grad():
        for op, layout in calls:
            args = [
                _like(*x)
                if isinstance(x, tuple) and len(x) == 3 and isinstance(x[0], torch.Size)
                else x
                for x in layout
            ]
            op(*args)  # warm-up
            times = []
            for _ in range(reps):
                start = time.thread_time()
                op(*args)
                times.append(time.thread_time() - start)
            total += float(np.median(times))
    return 1000 * total


def _like(shape: Any, stride: Any, dtype: Any) -> Any:
    """A tensor of this shape, stride (expanded dimensions included) and dtype, random."""
    import torch

    size = 1 + sum((n - 1) * st for n, st in zip(shape, stride, strict=True) if n > 0)
    return torch.rand(size).to(dtype).as_strided(shape, stride)


# ---------------------------------------------------------------------------- one agent
@dataclasses.dataclass(frozen=True)
class Row:
    """One agent at one setting: the figures of the table (times in ms, CPU time)."""

    agent: str
    settings: str
    config: dict[str, Any]
    ms_per_update: float
    ms_per_update_wall: float
    gflop_per_update: float
    gemm_ms: float
    sample_ms: float
    eval: dict[str, dict[str, float]]

    def gflops(self) -> float:
        return self.gflop_per_update / self.ms_per_update * 1000 if self.ms_per_update else 0.0


def _episodes(task: Any, n: int, rng: np.random.Generator) -> Any:
    """``n`` random episodes shaped like the task (observations, actions, rewards)."""

    steps = min(task.max_episode_steps, 1000)
    eps = []
    for _ in range(n):
        eps.append(
            dict(
                observations=rng.normal(size=(steps + 1, *task.obs_shape)).astype(np.float32),
                actions=rng.uniform(task.action_low, task.action_high, (steps, task.action_dim))
                .astype(np.float32)
                .reshape(steps, -1),
                rewards=rng.normal(size=steps).astype(np.float32),
                terminated=False,
                truncated=True,
            )
        )
    return EpisodeSet.from_episodes(eps)


def suite_agent(
    suite: str, agent_id: str, task_id: str = "hopper-medium", n_batches: int = 30
) -> tuple[Callable[[], Any], list[Any]]:
    """A suite's agent entry (its card and ``set``) on random data shaped like ``task_id``:
    ``make()`` builds a fresh agent (seed 0) each call, and ``n_batches`` batches are sampled
    for it. For the side-by-side scripts in benchmarks/ that time two variants of one update."""
    entry = next((a for a in load_suite(suite).agents if a.id == agent_id), None)
    if entry is None:
        raise BenchError(f"suite {suite!r} has no agent {agent_id!r}")
    spec = get_task(task_id)
    episodes = _episodes(TaskInfo.from_task(spec, None), 20, np.random.default_rng(0))
    info = TaskInfo.from_task(spec, episodes)
    card = load_card(entry.card)
    config = config_for(card, spec, dict(entry.overrides))

    def make() -> Any:
        return agent_class(card)(info, config, 0)

    agent = make()
    sampler = agent.make_sampler(episodes, np.random.default_rng(0), load_datasets(agent))
    return make, [sampler.sample(agent.batch_size) for _ in range(n_batches)]


def _median_times(fn: Callable[[], Any], n: int) -> tuple[float, float]:
    """Median (CPU ms, wall ms) of ``n`` calls."""
    cpu, wall = [], []
    for _ in range(n):
        w, c = time.perf_counter(), time.thread_time()
        fn()
        cpu.append(time.thread_time() - c)
        wall.append(time.perf_counter() - w)
    return 1000 * float(np.median(cpu)), 1000 * float(np.median(wall))


def bench_agent(
    card: Any, spec: Any, info: Any, episodes: Any, settings: str, label: str,
    overrides: dict[str, Any], steps: int, eval_envs: Sequence[int],
) -> Row:  # fmt: skip
    """Time one agent's update, sampler and evaluation policy (see the module docstring)."""
    import torch

    config = config_for(card, spec, overrides)
    agent = agent_class(card)(info, config, 0)
    batch_size = agent.batch_size
    sampler = agent.make_sampler(episodes, np.random.default_rng(0), load_datasets(agent))
    step = iter(range(10**9))
    for _ in range(2):  # warm-up: allocator, oneDNN kernels
        agent.update(sampler.sample(batch_size), next(step))
    batch = sampler.sample(batch_size)
    flops = count_flops(lambda: agent.update(batch, next(step)))
    gemm = gemm_ms(lambda: agent.update(batch, next(step)))
    batches = [sampler.sample(batch_size) for _ in range(steps)]
    it = iter(batches)
    ms, ms_wall = _median_times(lambda: agent.update(next(it), next(step)), steps)
    sample_ms, _ = _median_times(lambda: sampler.sample(batch_size), max(steps, 3))
    policy = agent.policy()
    K = int(getattr(config, "context", 1))
    rng = np.random.default_rng(1)
    out: dict[str, dict[str, float]] = {}
    with torch.no_grad():
        for n in eval_envs:
            policy.reset(n, float(info.rtg_targets[0]))
            obs = rng.normal(size=(n, *info.obs_shape)).astype(np.float32)
            reward = np.zeros(n, np.float32)
            for _ in range(K):  # fill the window: the cost of a step once it has K steps
                policy.act(obs, reward)
            e_flops = count_flops(lambda: policy.act(obs, reward))  # noqa: B023
            e_ms, _ = _median_times(lambda: policy.act(obs, reward), max(steps, 3))  # noqa: B023
            e_gemm = gemm_ms(lambda: policy.act(obs, reward))  # noqa: B023
            out[str(n)] = {"ms_per_step": e_ms, "gflop_per_step": e_flops / 1e9, "gemm_ms": e_gemm}
    cfg = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    return Row(label, settings, cfg, ms, ms_wall, flops / 1e9, gemm, sample_ms, out)


def env_step_ms(spec: Any, n_envs: int, steps: int) -> float:
    """CPU ms of one step of ``n_envs`` of the task's environments with random actions."""
    import gymnasium as gym

    envs = [gym.make(spec.gym_id) for _ in range(n_envs)]
    try:
        for i, env in enumerate(envs):
            env.reset(seed=i)
            env.action_space.seed(i)

        def one() -> None:
            for env in envs:
                _, _, term, trunc, _ = env.step(env.action_space.sample())
                if term or trunc:
                    env.reset()

        one()
        return _median_times(one, max(steps, 5))[0]
    finally:
        for env in envs:
            env.close()


# ---------------------------------------------------------------------------- the run
def run_bench(
    task_id: str = "hopper-medium",
    suites: Sequence[str] = ("cpu-leaderboard",),
    cards: bool = True,
    agents: Sequence[str] = (),
    steps: int = 8,
    quick: bool = False,
) -> dict[str, Any]:
    """All figures as a JSON-able dict (see the module docstring)."""
    import torch

    if steps < 1:
        raise BenchError(f"--steps must be a positive integer, got {steps}")
    spec = get_task(task_id)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        plan: list[tuple[str, str, Any, dict[str, Any]]] = []  # (settings, label, card, set)
        loaded = [load_suite(s) for s in suites]  # bad names fail here, before any timing
        if cards:
            plan += [("card", name, load_card(name), {}) for name in list_cards()]
        for suite in loaded:
            plan += [(suite.name, a.id, load_card(a.card), dict(a.overrides)) for a in suite.agents]
        if agents:
            known = {p[1] for p in plan}
            unknown = sorted(set(agents) - known)
            if unknown:
                raise BenchError(
                    f"--agent {', '.join(unknown)}: not among {', '.join(sorted(known))}"
                )
            plan = [p for p in plan if p[1] in agents]
        base = TaskInfo.from_task(spec, None)
        if base.images or base.discrete:
            raise BenchError(
                f"bench times continuous-control vector tasks; {task_id} is not one "
                "(try --task hopper-medium)"
            )
        rng = np.random.default_rng(0)
        episodes = _episodes(base, 4 if quick else 20, rng)
        info = TaskInfo.from_task(spec, episodes)
        sizes = (256, 512) if quick else (512, 1024, 2048)
        peak = gemm_peak("fp32", sizes)
        peak_bf16 = gemm_peak("bf16", sizes) if native_bf16() else None
        n_steps = 2 if quick else steps
        envs = (10,) if quick else EVAL_ENVS
        rows = [
            bench_agent(card, spec, info, episodes, settings, label, sets, n_steps, envs)
            for settings, label, card, sets in plan
        ]
        env_ms = {str(n): env_step_ms(spec, n, n_steps) for n in envs}
    finally:
        torch.set_num_threads(threads)
    return {
        "format": BENCH_FORMAT,
        "machine": machine_key(),
        "cpu": cpu_model(),
        "torch": torch.__version__,
        "threads": 1,
        "measured_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "quick": quick,
        "task": task_id,
        "max_episode_steps": spec.max_episode_steps,
        "peak_gflops": {"fp32": peak, "bf16": peak_bf16},
        "env_step_ms": env_ms,
        "rows": [_row_json(r, peak) for r in rows],
    }


def _row_json(r: Row, peak: float) -> dict[str, Any]:
    ev = {}
    for n, e in r.eval.items():
        gflops = e["gflop_per_step"] / e["ms_per_step"] * 1000 if e["ms_per_step"] else 0.0
        ev[n] = {**e, "gflops": gflops, "fraction_of_peak": gflops / peak}
    return {
        "agent": r.agent, "settings": r.settings, "config": r.config,
        "ms_per_update": r.ms_per_update, "ms_per_update_wall": r.ms_per_update_wall,
        "gflop_per_update": r.gflop_per_update, "gflops": r.gflops(),
        "fraction_of_peak": r.gflops() / peak, "gemm_ms": r.gemm_ms,
        "gemm_share": r.gemm_ms / r.ms_per_update, "sample_ms": r.sample_ms,
        "sample_fraction": r.sample_ms / (r.sample_ms + r.ms_per_update), "eval": ev,
    }  # fmt: skip


def render(result: dict[str, Any]) -> str:
    """The one table (plus its header lines) that ``pldt-bench bench`` prints."""

    peak = result["peak_gflops"]
    bf16 = "not native (refused)" if peak["bf16"] is None else f"{peak['bf16']:.1f} GFLOP/s"
    envs = sorted(result["env_step_ms"], key=int)
    head = [
        f"CPU: {result['cpu']} ({result['machine']}), torch {result['torch']}, 1 thread, "
        f"{result['measured_at']}{', QUICK (few steps)' if result['quick'] else ''}",
        f"GEMM peak: fp32 {peak['fp32']:.1f} GFLOP/s; bf16 {bf16}",
        f"task shape: {result['task']}; raw env step ("
        + ", ".join(f"{n} envs {result['env_step_ms'][n]:.2f} ms" for n in envs)
        + ")",
        "ms = this thread's CPU time, median; on a shared machine compare rows, not runs.",
        "GEMM ms: the update's matmuls replayed alone at their own shapes; GEMM share = GEMM ms "
        "/ ms/update (the rest is not GEMM: small ops, allocation, Python, optimizer); "
        "GEMM@n: the same share of one evaluation step at n envs.",
        "",
    ]
    headers = [
        "agent", "settings", "ms/update", "wall", "GFLOP", "GFLOP/s", "% peak", "GEMM ms",
        "GEMM share", "sample",
    ]  # fmt: skip
    for n in envs:
        headers += [f"eval ms@{n}", f"%peak@{n}", f"GEMM@{n}"]
    rows = []
    for r in result["rows"]:
        cells = [
            r["agent"], r["settings"], f"{r['ms_per_update']:.1f}", f"{r['ms_per_update_wall']:.1f}",
            f"{r['gflop_per_update']:.3f}", f"{r['gflops']:.1f}", f"{100 * r['fraction_of_peak']:.0f}",
            f"{r['gemm_ms']:.1f}", f"{100 * r['gemm_share']:.0f}%", f"{100 * r['sample_fraction']:.0f}%",
        ]  # fmt: skip
        for n in envs:
            e = r["eval"].get(n)
            share = "—"
            if e is not None and e.get("gemm_ms") is not None and e["ms_per_step"]:
                share = f"{100 * e['gemm_ms'] / e['ms_per_step']:.0f}%"  # older files lack it
            cells += ["—", "—", "—"] if e is None else [
                f"{e['ms_per_step']:.2f}", f"{100 * e['fraction_of_peak']:.0f}", share
            ]  # fmt: skip
        rows.append(cells)
    return "\n".join(head) + render_table(headers, rows)


# ---------------------------------------------------------------------------- stored figures
def bench_dir() -> Path:

    return home() / "bench"


def save(result: dict[str, Any], folder: Path | None = None) -> Path:
    """Store ``result`` as this machine's figures (``<home>/bench/<machine>.json``)."""
    folder = folder or bench_dir()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{result['machine']}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2, default=str) + "\n", encoding="utf-8")
    tmp.replace(path)
    return path


def stored(folder: Path | None = None) -> dict[str, Any] | None:
    """This machine's stored figures, or None (none saved, or another format)."""
    path = (folder or bench_dir()) / f"{machine_key()}.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if data.get("format") == BENCH_FORMAT and not data.get("quick") else None


def suite_estimates(suite: Suite, eval_episodes: int, folder: Path | None = None) -> tuple[
    dict[str, tuple[float, float]], str
]:  # fmt: skip
    """{agent id: (ms_per_step, eval_s)} from this machine's stored bench of ``suite``, and
    where they came from ('' when nothing is stored). Only rows measured at the settings the
    suite gives each agent now count: a bench saved before the suite changed (another Config)
    is not used for it. ms_per_step = update + sampling; eval_s = max_episode_steps × (policy
    step at the nearest measured env count + that many env steps): an upper bound, episodes that
    end early cost less."""
    data = stored(folder)
    if data is None:
        return {}, ""
    out = {}
    envs = sorted(data["env_step_ms"], key=int)
    entries = {a.id: a for a in suite.agents}
    for r in data["rows"]:
        entry = entries.get(r["agent"])
        if entry is None:
            continue
        if r["settings"] != (entry.runs_from.name if entry.runs_from else suite.name):
            continue  # a shared arm is benched with the suite that defines it
        try:
            now = config_for(load_card(entry.card), get_task(data["task"]), entry.overrides)
        except BenchError:
            continue
        fields = {f.name: getattr(now, f.name) for f in dataclasses.fields(now)}
        if json.loads(json.dumps(fields, default=str)) != r.get("config"):
            continue  # measured at other settings
        n = min(envs, key=lambda k: abs(int(k) - eval_episodes))
        per_step = r["eval"][n]["ms_per_step"] + data["env_step_ms"][n] * eval_episodes / int(n)
        out[r["agent"]] = (
            r["ms_per_update"] + r["sample_ms"],
            data["max_episode_steps"] * per_step / 1000,
        )
    source = (
        f"`pldt-bench bench` on this machine: {data['cpu']}, {data['measured_at']}, "
        f"{data['task']} shapes"
    )
    return out, source


# ---------------------------------------------------------------------------- the command

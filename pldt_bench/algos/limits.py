"""What an agent's hyperparameters may be: the range checks every Config's ``__post_init__``
runs, and the estimate of the memory a model and a batch need, checked against the machine
before anything that large is allocated.

A Config refuses an out-of-range field with :class:`HyperparameterError`, one line naming the
field, its value, the allowed range and the default — when the Config is built (a card, a
suite's ``set``, ``--set``), so before any dataset is loaded and at ``run --dry-run`` time.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Iterable, Mapping
from numbers import Integral, Real
from typing import Any

import numpy as np
import torch

from pldt_bench.errors import BenchError

MEMORY_FRACTION = 0.5
"""Refuse a run whose model or batch needs more than this fraction of the device's memory:
the rest is the dataset, the activations and the other processes (the machine gets no OOM
kill halfway through a run)."""


class HyperparameterError(BenchError, ValueError):
    """A Config field outside its allowed range. A ValueError too: code that builds a Config
    directly catches what a dataclass's callers expect."""


# ---------------------------------------------------------------------------- field ranges
def field_default(config: Any, name: str) -> Any:
    """A Config field's declared default (``dataclasses.MISSING`` when it has none)."""
    for f in dataclasses.fields(config):
        if f.name == name:
            return f.default
    return dataclasses.MISSING


def refuse(config: Any, name: str, allowed: str, noun: str | None = None) -> None:
    """Raise the one-line error for ``config.<name>``: its value, the range (``allowed``, after
    "must be"; ``noun`` after "set it to", default "a value <allowed>"), the default."""
    value, default = getattr(config, name), field_default(config, name)
    fix = f"set {name} to {noun or f'a value {allowed}'}"
    if default is not dataclasses.MISSING:
        fix += f", e.g. the default {default!r}"
    raise HyperparameterError(f"{name} = {value!r} is out of range: it must be {allowed}; {fix}")


def _real(value: Any) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)


def _whole(value: Any) -> bool:
    return isinstance(value, Integral) and not isinstance(value, bool)


def positive(config: Any, *names: str) -> None:
    """Each field a finite number > 0 (learning rates, temperatures)."""
    for name in names:
        v = getattr(config, name)
        if not (_real(v) and v > 0):
            refuse(config, name, "> 0")


def non_negative(config: Any, *names: str) -> None:
    """Each field a finite number >= 0 (weights of a loss term, weight decay)."""
    for name in names:
        v = getattr(config, name)
        if not (_real(v) and v >= 0):
            refuse(config, name, ">= 0")


def finite(config: Any, *names: str) -> None:
    """Each field a finite number (any sign)."""
    for name in names:
        if not _real(getattr(config, name)):
            refuse(config, name, "a finite number", "a finite number")


def at_least(config: Any, minimum: int, *names: str) -> None:
    """Each field an integer >= ``minimum`` (sizes, layers, heads: 1; counts of steps: 0)."""
    for name in names:
        v = getattr(config, name)
        if not (_whole(v) and v >= minimum):
            refuse(config, name, f"an integer >= {minimum}", f"an integer >= {minimum}")


def in_interval(config: Any, name: str, low: float, high: float, closed: str) -> None:
    """``low < v <= high`` (closed "right"), ``low <= v < high`` ("left") or both ("both")."""
    v = getattr(config, name)
    ok = _real(v) and (
        (low < v if closed == "right" else low <= v)
        and (v <= high if closed in ("right", "both") else v < high)
    )
    if not ok:
        lb = "(" if closed == "right" else "["
        rb = "]" if closed in ("right", "both") else ")"
        refuse(config, name, f"in {lb}{low:g}, {high:g}{rb}")


def one_of(config: Any, name: str, allowed: Iterable[str]) -> None:
    """A choice field against its allowed set."""
    allowed = tuple(allowed)
    if getattr(config, name) not in allowed:
        choices = "one of " + ", ".join(map(repr, allowed))
        refuse(config, name, choices, choices)


def divisible(config: Any, name: str, by: str) -> None:
    """``config.<name>`` a multiple of ``config.<by>`` (n_embd by n_head: equal head widths)."""
    n, d = getattr(config, name), getattr(config, by)
    if n % d:
        ok = [h for h in range(1, min(n, 64) + 1) if n % h == 0]
        raise HyperparameterError(
            f"{name} = {n} is not divisible by {by} = {d} (each head gets {name} / {by} "
            f"dimensions); pick {by} from {', '.join(map(str, ok))} or change {name}"
        )


# ---------------------------------------------------------------------------- memory
def device_memory(device: Any) -> tuple[int, str]:
    """(bytes, description) of the memory a device's tensors live in: the GPU's own for CUDA,
    the machine's physical memory otherwise."""
    dev = torch.device(device)
    if dev.type == "cuda" and torch.cuda.is_available():
        index = torch.cuda.current_device() if dev.index is None else dev.index
        return torch.cuda.get_device_properties(index).total_memory, f"GPU {index}'s"
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "this machine's"


def gb(n_bytes: float) -> str:
    return f"{n_bytes / 1e9:,.1f} GB"


def check_fits(need: float, device: Any, what: str, fix: str) -> None:
    """Refuse (one line naming ``fix``) when ``need`` bytes exceed MEMORY_FRACTION of the
    device's memory."""
    have, whose = device_memory(device)
    if need > MEMORY_FRACTION * have:
        raise BenchError(
            f"{what} needs about {gb(need)}, more than half of {whose} {gb(have)} of memory; {fix}"
        )


def refuse_batch(batch_size: int, row_bytes: float, model_bytes: int, device: Any) -> None:
    """One batch of ``batch_size`` rows of ``row_bytes`` each (the batch, and what the update
    keeps for its backward pass where measured), beside ``model_bytes`` of weights and
    optimiser state, against the device's memory; one line naming how many rows fit when it
    does not."""
    have = device_memory(device)[0]
    fit = max(0, int((MEMORY_FRACTION * have - model_bytes) // max(row_bytes, 1)))
    beside = f" (beside {gb(model_bytes)} of weights and optimiser state)"
    check_fits(
        batch_size * row_bytes + model_bytes, device,
        f"one batch of batch_size = {batch_size:,}" + (beside if model_bytes > 5e7 else ""),
        f"lower batch_size (about {fit:,} rows fit)",
    )  # fmt: skip


def nbytes(obj: Any) -> int:
    """Bytes of every array and tensor in a batch (dataclasses, mappings, sequences walked)."""
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return sum(nbytes(getattr(obj, f.name)) for f in dataclasses.fields(obj))
    if isinstance(obj, Mapping):
        return sum(nbytes(v) for v in obj.values())
    if isinstance(obj, tuple | list):
        return sum(nbytes(v) for v in obj)
    return 0


def batch_row_bytes(info: Any, batch_kind: str, context: Any) -> int | None:
    """Bytes of one row of the default samplers' batches, from the task's spaces (the layout
    of data/samplers.py's TransitionBatch and SegmentBatch; PLDT's prompts come on top), or
    None for another batch_kind. A row of frames is uint8, of vectors float32."""
    obs = int(np.prod(info.obs_shape)) * (1 if info.images else 4)
    act = 8 if info.discrete else 4 * info.action_dim  # int64 ids, or float32 vectors
    if batch_kind == "transitions":
        return 2 * obs + act + 4 + 1  # obs, next obs, action, reward, terminated
    if batch_kind == "segments" and _whole(context) and context > 0:
        return context * (obs + act + 4 + 4 + 8 + 1 + 8)  # + reward, rtg, timestep, mask, index
    return None


def training_bytes(modules: Iterable[torch.nn.Module]) -> int:
    """Weights, their gradients and two Adam moments per weight (4 × the parameters' bytes)."""
    seen: set[int] = set()
    total = 0
    for m in modules:
        for p in m.parameters():
            if id(p) not in seen:
                seen.add(id(p))
                total += p.numel() * p.element_size()
    return 4 * total


def size_fix(config: Any, skip: Iterable[str] = ("batch_size",)) -> str:
    """'lower the model size (hidden_dim = 100000, default 256)': the integer fields set above
    their defaults, the likely culprits; or a generic hint."""
    big = []
    if dataclasses.is_dataclass(config):
        for f in dataclasses.fields(config):
            v = getattr(config, f.name)
            if f.name in skip or not _whole(v) or not _whole(f.default):
                continue
            if v > f.default:
                big.append(f"{f.name} = {v}, default {f.default}")
    return "lower the model size" + (f" ({'; '.join(big)})" if big else "")


def meta_training_bytes(build: Callable[[], Any]) -> int | None:
    """Weights + gradients + optimiser state of an agent built on PyTorch's 'meta' device
    (shapes only: nothing allocated, no random draw), or None when the agent cannot be built
    there (its code needs real tensors; the caller then builds it for real)."""
    try:
        with torch.device("meta"):
            agent = build()
        return training_bytes(agent.modules().values())
    except Exception:  # any failure: the real build reports it, or catches the allocation
        return None


ALLOCATION_FAILED = ("can't allocate memory", "not enough memory", "out of memory")
"""Phrases of torch's RuntimeError when an allocation fails (CPU allocator, CUDA)."""


def allocation_failed(exc: BaseException) -> bool:
    return isinstance(exc, RuntimeError | MemoryError) and (
        isinstance(exc, MemoryError) or any(s in str(exc).lower() for s in ALLOCATION_FAILED)
    )

"""The trainer's guards around an agent's own code: a plug-in's exception, or an update()
that returns no metrics, as one line naming the method and step (:class:`Guard`); and the
memory check before the first batch (:func:`check_memory`: weights, gradients and optimiser
state, plus one batch measured on PROBE_ROWS rows with every generator restored)."""

from __future__ import annotations

import copy
import numbers
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch

from pldt_bench.algos.base import Agent, Sampler
from pldt_bench.algos.limits import (
    allocation_failed,
    check_fits,
    nbytes,
    refuse_batch,
    size_fix,
    training_bytes,
)
from pldt_bench.algos.registry import class_name, user_code_error
from pldt_bench.errors import BenchError
from pldt_bench.training.checkpoints import Generators

PROBE_ROWS = 8
"""Rows of the batch sampled to measure a row's bytes before the first full batch is drawn."""


class Guard:
    """Turns an exception from a plug-in agent's own code into one line naming the agent, the
    method and the step (``registry.user_code_error``; the original stays the ``__cause__``),
    and a failed allocation in any agent into one line naming what to lower. A shipped agent's
    other exceptions and every BenchError pass through unchanged."""

    def __init__(self, agent: Agent, card: str) -> None:
        self.agent, self.card = agent, card

    @contextmanager
    def __call__(self, method: str, step: int | None = None) -> Iterator[None]:
        try:
            yield
        except Exception as exc:
            self.reraise(exc, method, step)
            raise

    def reraise(self, exc: Exception, method: str, step: int | None) -> None:
        """Raise the converted error if ``exc`` is one to convert (a failed allocation, from
        any agent, or a plug-in's exception); else return (re-raise it)."""
        if allocation_failed(exc):
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            at = f" at step {step}" if step is not None else ""
            raise BenchError(
                f"agent {self.agent.name!r}: {method}{at} ran out of memory ({first}); "
                f"lower batch_size or {size_fix(self.agent.config)}"
            ) from exc
        err = user_code_error(type(self.agent), method, exc, self.card, step)
        if err is not None:
            raise err from exc

    def refuse_metrics(self, metrics: Any, step: int) -> None:
        """update() must return {name: number}; anything else is one line naming it."""
        if isinstance(metrics, Mapping) and all(
            isinstance(k, str) and _is_scalar(v) for k, v in metrics.items()
        ):
            return
        if isinstance(metrics, Mapping):
            k, v = next(
                (k, v) for k, v in metrics.items() if not isinstance(k, str) or not _is_scalar(v)
            )
            got = f"{{{k!r}: {v!r}}} (a {type(v).__name__})"
        else:
            got = f"a {type(metrics).__name__}"
        raise BenchError(
            f"agent {self.agent.name!r} ({class_name(type(self.agent))}) returned {got} from "
            f"update at step {step}, not a mapping of metric names to floats "
            f"(e.g. {{'loss': 0.25}}) — run `pldt-bench agents check {self.card}` to see where"
        )


def _is_scalar(v: Any) -> bool:
    """A number the metrics log can hold: an int or float (numpy's too), or a one-element
    numeric array or tensor."""
    if isinstance(v, numbers.Real):
        return True
    if isinstance(v, np.ndarray):
        return v.size == 1 and bool(np.issubdtype(v.dtype, np.number))
    return isinstance(v, torch.Tensor) and v.numel() == 1


def check_memory(
    agent: Agent, sampler: Sampler, generators: Generators, batch_size: int, guard: Guard
) -> None:
    """Weights, gradients and optimiser state plus one full batch against the device's
    memory, before the first batch is drawn. The batch's size is measured on PROBE_ROWS rows,
    drawn with every generator's state saved and restored, so the run's draws are unchanged."""
    model = training_bytes(agent.modules().values())
    check_fits(
        model, agent.device, f"agent {agent.name!r} (weights, gradients and optimiser state)",
        size_fix(agent.config),
    )  # fmt: skip
    if batch_size <= PROBE_ROWS:
        return  # the first batch is no larger than the probe would be
    saved = _generator_states(generators)
    with torch.random.fork_rng(devices=[]), guard("sample"):
        probe = sampler.sample(PROBE_ROWS)
    _restore_generator_states(generators, saved)
    row = (nbytes(probe) + _saved_for_backward(agent, probe)) / PROBE_ROWS
    refuse_batch(batch_size, row, model, agent.device)


def _saved_for_backward(agent: Agent, batch: Any) -> int:
    """Bytes autograd keeps for the backward pass of one update on ``batch`` (activations:
    at large batches they, not the batch, fill the memory), measured on a copy of the agent so
    the agent, its optimisers and every generator stay untouched; weights are not counted
    (they are already). 0 when the copy cannot be made or updated (the real update reports)."""
    total = 0
    weights: set[int] = set()

    def pack(t: torch.Tensor) -> torch.Tensor:
        nonlocal total
        if t.untyped_storage().data_ptr() not in weights:
            total += t.numel() * t.element_size()
        return t

    try:
        twin = copy.deepcopy(agent)
        weights.update(
            p.untyped_storage().data_ptr() for m in twin.modules().values() for p in m.parameters()
        )
        with torch.random.fork_rng(devices=[]):
            with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
                twin.update(batch, 0)
    except Exception:
        return 0
    return total


def _generator_states(gens: Generators) -> dict[str, Any]:
    return {
        k: g.bit_generator.state if isinstance(g, np.random.Generator) else g.get_state()
        for k, g in gens.items()
    }


def _restore_generator_states(gens: Generators, states: Mapping[str, Any]) -> None:
    for k, g in gens.items():
        if isinstance(g, np.random.Generator):
            g.bit_generator.state = states[k]
        else:
            g.set_state(states[k])

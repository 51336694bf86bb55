"""From an agent card to an agent: the card's implementation class, its Config for a task,
the agent itself, and ``--set key=value`` overrides typed by the Config's fields.

The card (:mod:`pldt_bench.catalog.agents`) is data; this module is where it meets code — it
imports the user's module (with the card's ``path`` on ``sys.path``), checks it is an
:class:`~pldt_bench.algos.base.Agent` with a ``Config`` dataclass, and builds that Config from
the card's hyperparameter tables, one line naming the fix for every mistake.
"""

from __future__ import annotations

import dataclasses
import importlib
import sys
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pldt_bench.algos.base import Agent, TaskInfo, config_from_mapping
from pldt_bench.algos.limits import allocation_failed, check_fits, meta_training_bytes, size_fix
from pldt_bench.catalog.agents import AgentCard, load_card
from pldt_bench.catalog.tasks import TaskSpec, get_task
from pldt_bench.errors import BenchError, UnknownIdError


def agent_class(card: AgentCard) -> type[Agent]:
    """Import and return the Agent subclass the card names (errors name the fix)."""
    return resolve_class(card.class_path, card.import_dir, card.where)


def config_for(card: AgentCard, task: TaskSpec, overrides: Mapping[str, Any] | None = None) -> Any:
    """The agent's frozen Config for ``task``: card tables merged, then ``overrides``; the
    Config checks every field's range (``__post_init__``), and an agent whose batches no
    sampler makes is refused here too (the checks a suite's ``--dry-run`` and ``train``'s
    preflight run before any data)."""
    cls = agent_class(card)
    problem = batch_kind_problem(cls)
    if problem:
        raise BenchError(f"{card.where}: {problem}")
    known = {f.name for f in dataclasses.fields(cls.Config)}
    typo = sorted(set(card.variant_fields) - known)
    if typo:
        raise BenchError(
            f"{card.where}: variant_fields names {typo[0]!r}, not a hyperparameter of "
            f"{cls.__name__}; known: {', '.join(sorted(known))}"
        )
    layers = card.hyperparameter_layers(task)
    if overrides:
        layers.append(("--set", overrides))
    merged: dict[str, Any] = {}
    for where, table in layers:
        unknown = sorted(set(table) - known)
        if unknown:
            raise BenchError(
                f"{card.where} {where}: unknown hyperparameter(s) "
                f"{', '.join(map(repr, unknown))} for {cls.__name__}; known: "
                f"{', '.join(sorted(known))}"
            )
        merged.update(table)
    return config_from_mapping(cls.Config, merged, f"{card.where} for task {task.id!r}")


# ---------------------------------------------------------------------------- classes
def resolve_class(
    class_path: str, import_dir: Path | None = None, where: str = "agent card"
) -> type[Agent]:
    """Import ``module:Class`` (with ``import_dir`` on sys.path) and check it is an Agent."""
    module_name, _, cls_name = class_path.partition(":")
    if import_dir is not None and str(import_dir) not in sys.path:
        sys.path.insert(0, str(import_dir))
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and (module_name == exc.name or module_name.startswith(exc.name + ".")):
            hint = (
                f"it is looked up under {import_dir} and sys.path"
                if import_dir
                else 'set `path = "dir"` in the card (relative to it) or install the module'
            )
            raise BenchError(
                f"{where}: cannot import module {module_name!r} (class = {class_path!r}); "
                f"check its name — {hint}"
            ) from None
        raise BenchError(
            f"{where}: importing {module_name!r} failed: module {exc.name!r} is missing; install it"
        ) from None
    except Exception as exc:  # a broken user module: one line, naming it
        raise BenchError(
            f"{where}: importing {module_name!r} failed ({type(exc).__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else ''}); fix that module"
        ) from None
    cls = getattr(module, cls_name, None)
    if cls is None:
        raise BenchError(
            f"{where}: module {module_name!r} has no {cls_name!r}; check `class` in the card"
        )
    if not isinstance(cls, type) or not issubclass(cls, Agent):
        raise BenchError(
            f"{where}: {class_path!r} is not a subclass of pldt_bench.algos.base.Agent; "
            "subclass Agent (see docs/agents.md)"
        )
    if not dataclasses.is_dataclass(getattr(cls, "Config", None)):
        raise BenchError(f"{where}: {class_path!r} needs a `Config` dataclass class attribute")
    return cls


def batch_kind_problem(cls: type[Agent]) -> str | None:
    """Why the trainer could not make the class's batches (a ``batch_kind`` the default
    sampler does not know, and no ``make_sampler`` of its own), or None."""
    if cls.batch_kind in ("segments", "transitions") or cls.make_sampler is not Agent.make_sampler:
        return None
    return (
        f"{class_name(cls)} has batch_kind {cls.batch_kind!r}, which no sampler makes; set "
        "batch_kind = 'segments' or 'transitions', or override make_sampler (docs/agents.md)"
    )


def make_agent(
    card: AgentCard | str | Path,
    task: TaskSpec | str,
    episodes: Any,
    seed: int,
    overrides: Mapping[str, Any] | None = None,
    device: str = "cpu",
) -> Any:
    """Build the card's agent for ``task`` from its training set (observation statistics come
    from ``episodes``), with the card's hyperparameters merged and ``overrides`` on top.

    A model too large for the device is refused before its weights are allocated; an
    exception from a plug-in's constructor becomes one line naming it (see
    :func:`user_code_error`)."""
    card = card if isinstance(card, AgentCard) else load_card(card)
    spec = get_task(task) if isinstance(task, str) else task
    cls = agent_class(card)
    config = config_for(card, spec, overrides)
    info = TaskInfo.from_task(spec, episodes)
    check_model_fits(cls, info, config, seed, device)
    return build_agent(cls, info, config, seed, device, card_ref(card))


# ---------------------------------------------------------------------------- user code
def card_ref(card: AgentCard) -> str:
    """How `pldt-bench` commands name the card: its file, or a shipped card's name."""
    return str(card.file) if card.file else card.name


def class_name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def is_plugin(cls: type) -> bool:
    """True for an agent class defined outside the pldt_bench package (a user's plug-in)."""
    return cls.__module__ != "pldt_bench" and not cls.__module__.startswith("pldt_bench.")


def user_code_error(
    cls: type, method: str, exc: BaseException, card: str, step: int | None = None
) -> BenchError | None:
    """The one line for an exception a plug-in agent's own code raised (``method`` names
    what was called), or None when it is not one to convert: an error of a shipped agent
    (a real bug keeps its traceback) or a BenchError (already one line). Raise the result
    ``from exc`` so the original stays the ``__cause__``."""
    if isinstance(exc, BenchError) or not is_plugin(cls):
        return None
    lines = str(exc).strip().splitlines()
    at = f" at step {step}" if step is not None else ""
    return BenchError(
        f"agent {getattr(cls, 'name', cls.__name__)!r} ({class_name(cls)}) raised "
        f"{type(exc).__name__} in {method}{at}: {lines[0] if lines else '(no message)'} — run "
        f"`pldt-bench agents check {card}` to see where"
    )


def check_model_fits(
    cls: type[Agent], info: TaskInfo, config: Any, seed: int, device: str = "cpu"
) -> None:
    """Refuse a model whose weights, gradients and optimiser state would not fit the device,
    counted on an agent built on PyTorch's 'meta' device (shapes only, nothing allocated);
    an agent that cannot be built there is left to :func:`build_agent`."""
    need = meta_training_bytes(lambda: cls(info, config, seed, "meta"))
    if need is not None:
        check_fits(
            need, device, f"agent {cls.name!r} (weights, gradients and optimiser state)",
            size_fix(config),
        )  # fmt: skip


def build_agent(
    cls: type[Agent], info: TaskInfo, config: Any, seed: int, device: str, card: str
) -> Agent:
    """``cls(info, config, seed, device)``; a failed allocation, or a plug-in's exception, is
    one line naming the fix."""
    try:
        return cls(info, config, seed, device)
    except Exception as exc:
        if allocation_failed(exc):
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise BenchError(
                f"agent {cls.name!r}: building its networks ran out of memory ({first}); "
                f"{size_fix(config)}"
            ) from exc
        err = user_code_error(cls, "__init__", exc, card)
        if err is None:
            raise
        raise err from exc


# ---------------------------------------------------------------------------- --set
_TRUE, _FALSE = {"true", "1", "yes", "on"}, {"false", "0", "no", "off"}


def _convert(text: str, kind: Any, name: str) -> Any:
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.strip().lower() in {"none", "null"}:
            return None
        last: BenchError | None = None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _convert(text, arg, name)
            except BenchError as exc:
                last = exc
        raise last or BenchError(f"--set {name}: cannot read {text!r}")
    if origin is typing.Literal:
        if text not in [str(a) for a in args]:
            raise BenchError(f"--set {name}={text}: must be one of {', '.join(map(str, args))}")
        return next(a for a in args if str(a) == text)
    if origin is tuple:
        parts = [p.strip() for p in text.strip("()[] ").split(",") if p.strip()]
        elem = args[0] if args else str
        return tuple(_convert(p, elem, name) for p in parts)
    if kind is bool:
        low = text.strip().lower()
        if low in _TRUE | _FALSE:
            return low in _TRUE
        raise BenchError(f"--set {name}={text}: must be true or false")
    if kind is int:
        try:
            value = float(text)
        except ValueError:
            raise BenchError(f"--set {name}={text}: must be an integer") from None
        if not value.is_integer():
            raise BenchError(f"--set {name}={text}: must be an integer")
        return int(value)
    if kind is float:
        try:
            return float(text)
        except ValueError:
            raise BenchError(f"--set {name}={text}: must be a number") from None
    return text


def parse_overrides(config_cls: type, items: Sequence[str]) -> dict[str, Any]:
    """``["lr=3e-4", "n_layer=2"]`` → typed values, by the Config's field types."""
    hints = typing.get_type_hints(config_cls)
    known = {f.name for f in dataclasses.fields(config_cls)}
    out: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise BenchError(f"--set {item!r}: write key=value, e.g. --set lr=3e-4")
        if name not in known:
            raise UnknownIdError(
                "hyperparameter",
                name,
                known,
                hint=f"({config_cls.__qualname__} has {', '.join(sorted(known))})",
            )
        out[name] = _convert(text.strip(), hints.get(name, str), name)
    return out

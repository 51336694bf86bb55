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
from pldt_bench.catalog.agents import AgentCard, load_card
from pldt_bench.catalog.tasks import TaskSpec, get_task
from pldt_bench.errors import BenchError, UnknownIdError


def agent_class(card: AgentCard) -> type[Agent]:
    """Import and return the Agent subclass the card names (errors name the fix)."""
    return resolve_class(card.class_path, card.import_dir, card.where)


def config_for(card: AgentCard, task: TaskSpec, overrides: Mapping[str, Any] | None = None) -> Any:
    """The agent's frozen Config for ``task``: card tables merged, then ``overrides``."""
    cls = agent_class(card)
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


def make_agent(
    card: AgentCard | str | Path,
    task: TaskSpec | str,
    episodes: Any,
    seed: int,
    overrides: Mapping[str, Any] | None = None,
    device: str = "cpu",
) -> Any:
    """Build the card's agent for ``task`` from its training set (observation statistics come
    from ``episodes``), with the card's hyperparameters merged and ``overrides`` on top."""
    card = card if isinstance(card, AgentCard) else load_card(card)
    spec = get_task(task) if isinstance(task, str) else task
    cls = agent_class(card)
    config = config_for(card, spec, overrides)
    return cls(TaskInfo.from_task(spec, episodes), config, seed, device)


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

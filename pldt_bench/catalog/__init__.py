"""The catalogues: the TOML files under ``envs/``, ``agents/``, ``datasets/`` and ``suites/``
read into frozen, validated models — the floor just above paths, errors and io.

- :mod:`~pldt_bench.catalog.tasks`: the task registry (``TaskSpec``), and the TOML helpers the
  other catalogues share (its names are re-exported here: ``from pldt_bench.catalog import
  get_task``);
- :mod:`~pldt_bench.catalog.agents`: agent cards (``AgentCard``; the class a card names is
  resolved one floor up, in :mod:`pldt_bench.algos.registry`);
- :mod:`~pldt_bench.catalog.datasets`: dataset cards (``DatasetCard``);
- :mod:`~pldt_bench.catalog.suites`: suites (``Suite``; expanded into runs by
  :mod:`pldt_bench.runner.runs`).

Nothing here imports torch, gymnasium or any agent code.
"""

from pldt_bench.catalog.tasks import (
    DISCRETE_FAMILIES,
    FAMILIES,
    ID_PATTERN,
    ID_RULE,
    MAX_COUNT,
    REFERENCE_STATUSES,
    SCORE_KINDS,
    VARIANTS,
    WRAPPER_NAMES,
    Fields,
    IdLookup,
    Reference,
    TaskRegistry,
    TaskSpec,
    WrapperSpec,
    check_id,
    display_path,
    get_task,
    is_finite_number,
    load_family_file,
    load_tasks,
    read_toml,
    registry,
    valid_id,
)

__all__ = [
    "DISCRETE_FAMILIES", "FAMILIES", "ID_PATTERN", "ID_RULE", "MAX_COUNT", "REFERENCE_STATUSES",
    "SCORE_KINDS", "VARIANTS", "WRAPPER_NAMES", "Fields", "IdLookup", "Reference", "TaskRegistry",
    "TaskSpec", "WrapperSpec", "check_id", "display_path", "get_task", "is_finite_number",
    "load_family_file", "load_tasks", "read_toml", "registry", "valid_id",
]  # fmt: skip

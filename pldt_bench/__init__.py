"""pldt-bench: an offline-RL benchmark suite and environment pack centred on PLDT.

``import pldt_bench`` registers every task with Gymnasium as ``pldt_bench/<task-id>``
(``gymnasium.make("pldt_bench/hopper-medium")`` gives that task's evaluation environment).
"""

from pldt_bench.catalog import TaskSpec, get_task, registry
from pldt_bench.environments import register_all as _register_all
from pldt_bench.errors import BenchError
from pldt_bench.version import __version__

__all__ = ["TaskSpec", "__version__", "get_task", "registry"]

try:
    _register_all()
except BenchError:
    # A malformed catalogue must not make `import pldt_bench` crash: the same error is raised
    # again, as one line, by the first registry() call (the CLI prints it).
    pass

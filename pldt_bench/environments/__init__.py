"""The environment pack: Cheetah-dir, reward and observation wrappers, the task factory.

``pldt_bench/<task id>`` ids are registered with Gymnasium by :func:`register_all`, which
``import pldt_bench`` calls; :func:`make_task_env` builds the same envs from a ``TaskSpec``.
Importing this package imports Gymnasium only: MuJoCo, ale-py and gymnasium-robotics load on the
first ``make`` that needs them.
"""

from pldt_bench.environments.registration import CHEETAH_DIR_ID, make_task_env, register_all
from pldt_bench.environments.wrappers import (
    WRAPPERS,
    AtariDT,
    DelayedReward,
    FlattenGoal,
    IntervalReward,
)

__all__ = [
    "CHEETAH_DIR_ID",
    "WRAPPERS",
    "AtariDT",
    "DelayedReward",
    "FlattenGoal",
    "IntervalReward",
    "make_task_env",
    "register_all",
]

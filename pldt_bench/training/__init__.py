"""The one training loop for every agent: schedule, evaluation, checkpoints, resume, logs.

``config`` (TrainConfig and the budget → TrainConfig path), ``trainer`` (the loop),
``checkpoints`` (checkpoint I/O), ``logs`` (metrics / evaluation logs), ``check`` (the
``agents check`` protocol checks, which train with the loop).
"""

from pldt_bench.training.checkpoints import latest_checkpoint
from pldt_bench.training.config import TrainConfig
from pldt_bench.training.trainer import TrainResult, train

__all__ = ["TrainConfig", "TrainResult", "latest_checkpoint", "train"]

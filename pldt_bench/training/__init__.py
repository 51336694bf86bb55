"""The one training loop for every agent: schedule, evaluation, checkpoints, resume, logs."""

from pldt_bench.training.trainer import TrainConfig, TrainResult, latest_checkpoint, train

__all__ = ["TrainConfig", "TrainResult", "latest_checkpoint", "train"]

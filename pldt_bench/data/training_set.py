"""A task's training set, wherever it comes from: the user's own EpisodeSet .npz or the dataset
cache (which builds the task's dataset on first use). The one entry the ``train`` command and
the runner share."""

from __future__ import annotations

import sys
import time

from pldt_bench.catalog import TaskSpec
from pldt_bench.data import cache
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.data.transforms import delayed_rewards
from pldt_bench.environments import make_task_env


def load_training_set(
    task: TaskSpec, dataset_file: str | None = None, progress: bool = True
) -> EpisodeSet:
    """The task's training set: a user's .npz (checked against the task's spaces and action box
    as ``datasets import`` checks a file; its rewards delayed when the task is a delayed
    variant), or the dataset cache (built on first use)."""
    if dataset_file:
        episodes = EpisodeSet.load_npz(dataset_file, fix="write it again (EpisodeSet.save_npz)")
        env = make_task_env(task)
        try:
            episodes.check_spaces(
                env.observation_space, env.action_space, box_tolerance=cache.ACTION_BOX_TOLERANCE
            )
        finally:
            env.close()
        # A delayed task trains on delayed rewards; a user's dense file is transformed like the
        # cache transforms the task's own dataset.
        if (
            task.reward_transform == "delayed"
            and episodes.metadata.get("reward_transform") != "delayed"
        ):
            episodes = delayed_rewards(episodes)
        return episodes
    if progress or cache.is_built(task.dataset_id):
        return cache.load_dataset(task.id, progress=progress)
    # --no-progress hides the bar, not the fact that a build takes minutes.
    print(f"building dataset {task.dataset_id} for {task.id} (offline; this can take minutes)",
          file=sys.stderr, flush=True)  # fmt: skip
    t0 = time.perf_counter()
    episodes = cache.load_dataset(task.id, progress=False)
    print(f"built {task.dataset_id} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return episodes

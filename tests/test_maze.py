"""Maze2D waypoint controller: planning, goal resampling, D4RL-style datasets, reference scores."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from pldt_bench.catalog import get_task
from pldt_bench.data.collect import make_env
from pldt_bench.data.maze import (
    GOAL_RADIUS,
    MazeGrid,
    ResampleGoalWhenReached,
    WaypointPolicy,
    collect_maze,
    evaluate_controller,
)
from pldt_bench.errors import BenchError, DataError


@pytest.fixture(scope="module")
def umaze_env():
    env = make_env("maze2d-umaze")
    yield env
    env.close()


@pytest.fixture(scope="module")
def medium_grid():
    env = make_env("maze2d-medium")
    yield MazeGrid.from_env(env)
    env.close()


def test_grid_conversions_match_gymnasium_robotics(umaze_env, medium_grid) -> None:
    for env_id in ("maze2d-umaze", "maze2d-medium", "maze2d-large"):
        env = make_env(env_id)
        maze, grid = env.unwrapped.maze, MazeGrid.from_env(env)
        assert len(grid.cells) == sum(c != 1 for row in maze.maze_map for c in row)
        rng = np.random.default_rng(0)
        for cell in grid.cells:
            np.testing.assert_allclose(grid.center(cell), maze.cell_rowcol_to_xy(np.array(cell)))
            xy = grid.center(cell) + rng.uniform(-0.45, 0.45, size=2)
            assert grid.cell(xy) == tuple(maze.cell_xy_to_rowcol(xy))
        env.close()


def test_shortest_paths_known_lengths(umaze_env, medium_grid) -> None:
    grid = MazeGrid.from_env(umaze_env)
    # U-maze: round the bend from one arm's end to the other's.
    assert grid.path((1, 1), (3, 1)) == [(1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]
    assert grid.path((2, 3), (2, 3)) == []
    # Medium maze: the top-left room reaches the top-right one only through row 3 (9 moves,
    # though the Manhattan distance is 5).
    path = medium_grid.path((1, 1), (1, 6))
    assert len(path) == 9 and path[-1] == (1, 6)
    steps = np.abs(np.diff(np.array([(1, 1), *path]), axis=0)).sum(axis=1)
    assert (steps == 1).all() and all(medium_grid.free[c] for c in path)
    with pytest.raises(BenchError, match="open cells"):
        medium_grid.path((0, 0), (1, 1))


def test_controller_reaches_fixed_goals_above_d4rl_ref_max() -> None:
    """Evaluation protocol (fixed goal per episode, 300 steps): D4RL's REF_MAX came from this
    controller, so the noise-free controller should score about 100 or more (we measured ~150
    on PointMaze v3, which reaches goals faster than D4RL's v1 maze)."""
    task = get_task("maze2d-umaze")
    returns = evaluate_controller(task, 10, seed=100)
    ref = task.reference
    score = 100 * (returns.mean() - ref.min) / (ref.max - ref.min)
    assert (returns > 0).all()  # every episode reached its goal
    assert score > 100, score


def _reward_checks(ds, task_id: str) -> None:
    """reward[t] is the env's reward of the position after action t at the goal of step t."""
    goals = ds.extras["goals"]
    np.testing.assert_array_equal(goals, ds.observations[:, 4:6])
    nxt = np.empty_like(ds.observations[:, :2])
    for i in range(ds.n_episodes):
        a, b = ds.offsets[i], ds.offsets[i + 1]
        nxt[a : b - 1] = ds.observations[a + 1 : b, :2]
        nxt[b - 1] = ds.final_observations[i, :2]
    dist = np.linalg.norm(nxt.astype(np.float64) - goals, axis=1)
    if task_id.endswith("dense"):
        np.testing.assert_allclose(ds.rewards, np.exp(-dist), rtol=1e-5, atol=1e-6)
    else:
        far = np.abs(dist - 0.45) > 1e-4  # float32 storage blurs the boundary itself
        np.testing.assert_array_equal(ds.rewards[far], (dist[far] <= 0.45).astype(np.float32))
    # The goal moves only once reached (within GOAL_RADIUS, up to float32 storage).
    moved = np.flatnonzero(np.any(goals[1:] != goals[:-1], axis=1))
    same_episode = np.isin(moved + 1, ds.offsets, invert=True)
    assert same_episode.sum() >= ds.n_episodes  # about one new goal per episode at least
    assert (dist[moved[same_episode]] <= GOAL_RADIUS + 1e-5).all()


@pytest.mark.parametrize("task_id", ["maze2d-umaze", "maze2d-medium-dense"])
def test_dataset_is_d4rl_style(task_id: str) -> None:
    task = get_task(task_id)
    T = task.max_episode_steps
    ds = collect_maze(task, 2 * T + 50, seed=0, n_envs=2)
    assert ds.n_steps == 2 * T + 50
    assert sorted(ds.lengths.tolist()) == sorted([T, T, 25, 25])
    assert not ds.terminated.any() and ds.truncated.all()
    assert np.abs(ds.actions).max() <= 1.0
    _reward_checks(ds, task_id)
    assert ds.metadata["noise_std"] == 0.5


def test_determinism() -> None:
    a = collect_maze("maze2d-umaze", 400, seed=1, n_envs=2)
    b = collect_maze("maze2d-umaze", 400, seed=1, n_envs=2)
    c = collect_maze("maze2d-umaze", 400, seed=2, n_envs=2)
    assert a.checksum() == b.checksum() != c.checksum()


def test_resampling_wrapper_changes_goal_in_obs_and_env(umaze_env) -> None:
    env = ResampleGoalWhenReached(make_env("maze2d-umaze"), radius=0.1)
    obs, _ = env.reset(seed=0, options={"goal_cell": np.array([1, 1]), "reset_cell": [1, 2]})
    policy = WaypointPolicy(MazeGrid.from_env(env), noise_std=0.0)
    rng = np.random.default_rng(0)
    for _ in range(200):
        obs, reward, *_, info = env.step(policy(obs[None], rng)[0])
        if info.get("goal_resampled"):
            break
    assert info.get("goal_resampled") and reward == 1.0  # scored at the goal just reached
    np.testing.assert_array_equal(obs[4:6], env.unwrapped.goal)
    assert MazeGrid.from_env(env).cell(obs[4:6]) != (1, 1)
    env.close()
    with pytest.raises(BenchError, match="maze"):
        ResampleGoalWhenReached(gym.make("CartPole-v1"))


def test_policy_needs_goal_observations(medium_grid) -> None:
    with pytest.raises(DataError, match="flatten_goal"):
        WaypointPolicy(medium_grid)(np.zeros((2, 4)), np.random.default_rng(0))
    with pytest.raises(BenchError, match="noise_std"):
        WaypointPolicy(medium_grid, noise_std=-1.0)

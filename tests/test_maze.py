"""Maze2D: D4RL's fixed-goal tasks, the waypoint controller, relabelled datasets, references."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium_robotics.envs.maze import maps

from pldt_bench.catalog import get_task, registry
from pldt_bench.data.collect import make_env
from pldt_bench.data.maze import (
    CHASED,
    GOAL_RADIUS,
    ChaseGoals,
    MazeGrid,
    WaypointPolicy,
    collect_maze,
    evaluate_controller,
)
from pldt_bench.errors import BenchError, DataError

# D4RL d4rl/pointmaze/maze_model.py (Farama-Foundation/D4RL): U_MAZE, MEDIUM_MAZE, LARGE_MAZE,
# OPEN, rows joined by "\\" there; '#' wall, 'O' open, 'G' the goal of the maze2d tasks.
D4RL_MAZES = {
    "umaze": ["#####", "#GOO#", "###O#", "#OOO#", "#####"],
    "medium": [
        "########", "#OO##OO#", "#OO#OOO#", "##OOO###",
        "#OO#OOO#", "#O#OO#O#", "#OOO#OG#", "########",
    ],
    "large": [
        "############", "#OOOO#OOOOO#", "#O##O#O#O#O#", "#OOOOOO#OOO#", "#O####O###O#",
        "#OO#O#OOOOO#", "##O#O#O#O###", "#OO#OOO#OGO#", "############",
    ],
    "open": ["#######", "#OOOOO#", "#OOGOO#", "#OOOOO#", "#######"],
}  # fmt: skip
GYM_MAPS = {"umaze": maps.U_MAZE, "medium": maps.MEDIUM_MAZE, "large": maps.LARGE_MAZE,
            "open": maps.OPEN}  # fmt: skip
# The G cell's centre in gymnasium-robotics' frame: x = col + 0.5 - width / 2,
# y = height / 2 - row - 0.5 (Maze.cell_rowcol_to_xy), worked out by hand.
TARGET_XY = {"umaze": (-1.0, 1.0), "medium": (2.5, -2.5), "large": (3.5, -3.0), "open": (0.0, 0.0)}
MAZE_TASKS = [s.id for s in registry() if s.family == "maze2d"]
NOISE = 0.25  # gymnasium-robotics' position_noise_range * maze_size_scaling (1 for PointMaze)


def _maze(task_id: str) -> str:
    return task_id.removeprefix("maze2d-").removesuffix("-dense")


def _g_cell(maze: str) -> tuple[int, int]:
    rows = D4RL_MAZES[maze]
    return next((i, j) for i, r in enumerate(rows) for j, c in enumerate(r) if c == "G")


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


# -- the evaluation env is D4RL's task -----------------------------------------------------------


@pytest.mark.parametrize("task_id", MAZE_TASKS)
def test_maze_map_is_d4rls_with_its_goal_cell(task_id: str) -> None:
    maze = _maze(task_id)
    env = make_env(task_id)
    maze_map = env.unwrapped.maze.maze_map
    env.close()
    rows = D4RL_MAZES[maze]
    walls = [[1 if c == "#" else 0 for c in r] for r in rows]
    assert walls == GYM_MAPS[maze]  # gymnasium-robotics' own map has D4RL's walls
    want = [[1 if c == "#" else "g" if c == "G" else 0 for c in r] for r in rows]
    assert maze_map == want  # ours: the same walls, "g" at G, every other open cell a start


@pytest.mark.parametrize(
    "task_id", ["maze2d-open", "maze2d-umaze", "maze2d-medium", "maze2d-large"]
)
def test_goal_is_fixed_at_the_d4rl_target(task_id: str) -> None:
    maze = _maze(task_id)
    env = make_env(task_id)
    grid = MazeGrid.from_env(env)
    g = _g_cell(maze)
    assert grid.goal_cells == (g,)
    np.testing.assert_allclose(grid.center(g), TARGET_XY[maze])
    np.testing.assert_allclose(env.unwrapped.maze.cell_rowcol_to_xy(np.array(g)), TARGET_XY[maze])
    starts = set()
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        offset = obs[4:6] - TARGET_XY[maze]
        assert np.all(np.abs(offset) <= NOISE), (seed, offset)
        np.testing.assert_array_equal(obs[4:6], env.unwrapped.goal)
        starts.add(grid.cell(obs[:2]))
        for _ in range(3):  # the goal never moves within an episode
            obs, *_ = env.step(env.action_space.sample())
        np.testing.assert_array_equal(obs[4:6], env.unwrapped.goal)
        assert np.all(np.abs(obs[4:6] - TARGET_XY[maze]) <= NOISE)
    env.close()
    assert g not in starts and len(starts) >= min(5, len(grid.cells) - 1)


def test_grid_conversions_match_gymnasium_robotics() -> None:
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


@pytest.mark.slow
@pytest.mark.parametrize("task_id", MAZE_TASKS)
def test_controller_reaches_the_target_at_or_above_d4rl_ref_max(task_id: str) -> None:
    """Evaluation protocol (the task's env: random start, fixed target, max_episode_steps):
    D4RL's REF_MAX came from this controller, so the noise-free controller should score about
    100 or more. Measured with seed 100, 20 episodes (normalised): open 510, open-dense 671,
    umaze 150, umaze-dense 139, medium 148, medium-dense 149, large 210, large-dense 206 (D4RL's
    open references are maze2d-open-v0's, far below what 150 steps allow)."""
    task = get_task(task_id)
    returns = evaluate_controller(task, 20, seed=100)
    ref = task.reference
    score = 100 * (returns.mean() - ref.min) / (ref.max - ref.min)
    if task_id.endswith("dense"):
        assert returns.min() > 0.5 * returns.mean()  # no episode far from the goal throughout
    else:
        assert (returns > 0).all()  # every episode reached the target
    assert score > 100, score


# -- datasets: D4RL's goal chasing, rewards relabelled against the fixed target ------------------


def _next_xy(ds) -> np.ndarray:
    """(N, 2) ball position after each step's action (next observation or final observation)."""
    nxt = np.empty_like(ds.observations[:, :2])
    for i in range(ds.n_episodes):
        a, b = ds.offsets[i], ds.offsets[i + 1]
        nxt[a : b - 1] = ds.observations[a + 1 : b, :2]
        nxt[b - 1] = ds.final_observations[i, :2]
    return nxt.astype(np.float64)


def _check_rewards(ds, env: gym.Env, goal: np.ndarray) -> None:
    """rewards == the env's compute_reward of the next position against `goal` (N, 2)."""
    got = env.unwrapped.compute_reward(_next_xy(ds), goal.astype(np.float64), {})
    dist = np.linalg.norm(_next_xy(ds) - goal, axis=1)
    keep = np.abs(dist - 0.45) > 1e-4  # float32 storage blurs the sparse boundary itself
    np.testing.assert_allclose(ds.rewards[keep], got[keep], rtol=1e-5, atol=1e-6)


def _check_chased_goals(ds, grid: MazeGrid) -> None:
    """The chased goal moves only when reached, to uniformly drawn open cells."""
    goals = ds.extras["goals"].astype(np.float64)
    moved = np.flatnonzero(np.any(goals[1:] != goals[:-1], axis=1))
    same_episode = np.isin(moved + 1, ds.offsets, invert=True)
    assert same_episode.sum() >= ds.n_episodes  # about one new goal per episode at least
    dist = np.linalg.norm(_next_xy(ds)[moved[same_episode]] - goals[moved[same_episode]], axis=1)
    assert (dist <= GOAL_RADIUS + 1e-5).all()
    cells = [grid.cell(g) for g in goals]
    assert np.all(np.abs(goals - np.array([grid.center(c) for c in cells])) <= NOISE + 1e-6)
    if len(grid.cells) <= 10:  # a short collection visits every cell of a small maze
        assert set(cells) == set(grid.cells)


@pytest.mark.parametrize("task_id", ["maze2d-umaze", "maze2d-medium-dense"])
def test_dataset_rewards_score_the_fixed_target(task_id: str) -> None:
    task = get_task(task_id)
    T = task.max_episode_steps
    ds = collect_maze(task, 4 * T + 50, seed=0, n_envs=2)
    assert ds.n_steps == 4 * T + 50 and ds.observations.shape[1] == 6
    assert sorted(ds.lengths.tolist()) == sorted([T] * 4 + [25, 25])
    assert not ds.terminated.any() and ds.truncated.all()
    assert np.abs(ds.actions).max() <= 1.0
    assert ds.metadata["noise_std"] == 0.5 and ds.metadata["relabel"] == "target"
    env = make_env(task)
    grid = MazeGrid.from_env(env)
    g = grid.goal_cells[0]
    assert ds.metadata["target_cells"] == [list(g)]
    # The observation's goal part is the target: one point per episode, in the G cell.
    target = ds.observations[:, 4:6].astype(np.float64)
    for i in range(ds.n_episodes):
        a, b = ds.offsets[i], ds.offsets[i + 1]
        assert (target[a:b] == target[a]).all()
        np.testing.assert_array_equal(ds.final_observations[i, 4:6], target[a])
    assert np.all(np.abs(target - grid.center(g)) <= NOISE + 1e-6)
    # ... the very goal of the evaluation env reset with the same seed (env 0, first episode).
    obs, _ = env.reset(seed=0)
    first = int(np.flatnonzero(np.abs(ds.observations[:, :4] - obs[:4]).max(axis=1) < 1e-6)[0])
    np.testing.assert_allclose(target[first], obs[4:6], atol=1e-6)
    # Every reward is the env's own reward function at the target; the chased goal is elsewhere.
    _check_rewards(ds, env, target)
    _check_chased_goals(ds, grid)
    chased = ds.extras["goals"]
    assert np.mean(np.linalg.norm(chased - target, axis=1) > 0.5) > 0.5
    if not task_id.endswith("dense"):
        assert set(np.unique(ds.rewards).tolist()) == {0.0, 1.0}
    env.close()


def test_rewards_equal_compute_reward_at_every_step() -> None:
    """Stepped by hand in float64: each reward of the collection env is exactly the evaluation
    env's compute_reward against its fixed goal, while the controller chases other goals."""
    env = ChaseGoals(make_env("maze2d-umaze-dense"))
    policy = WaypointPolicy(MazeGrid.from_env(env), goal=CHASED)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=3)
    target = env.unwrapped.goal.copy()
    ref, _ = make_env("maze2d-umaze-dense").reset(seed=3)
    np.testing.assert_array_equal(obs[4:6], ref[4:6])  # the eval env's goal for that seed
    resampled = 0
    for _ in range(300):
        obs, reward, terminated, truncated, info = env.step(policy(obs[None], rng)[0])
        assert reward == env.unwrapped.compute_reward(obs[:2], target, {})
        np.testing.assert_array_equal(obs[4:6], target)
        np.testing.assert_array_equal(env.unwrapped.goal, target)
        resampled += bool(info.get("goal_resampled"))
    assert truncated and not terminated and resampled >= 2
    env.close()


def test_relabel_current_scores_the_chased_goal() -> None:
    """Same seed, same trajectories: only the labels differ, and relabelling the 'current'
    data against the target (D4RL's relabel_maze2d_rewards.py) gives the 'target' data."""
    task = get_task("maze2d-umaze")
    a = collect_maze(task, 700, seed=5, n_envs=2)
    b = collect_maze(task, 700, seed=5, n_envs=2, relabel="current")
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.observations[:, :4], b.observations[:, :4])
    np.testing.assert_array_equal(a.extras["goals"], b.extras["goals"])
    np.testing.assert_array_equal(b.observations[:, 4:6], b.extras["goals"])
    assert b.metadata["relabel"] == "current" and b.rewards.sum() > a.rewards.sum()
    env = make_env(task)
    _check_rewards(b, env, b.extras["goals"])
    _check_rewards(a, env, a.observations[:, 4:6])
    target = np.repeat(a.observations[a.offsets[:-1], 4:6], a.lengths, axis=0)
    relabelled = env.unwrapped.compute_reward(_next_xy(b), target.astype(np.float64), {})
    keep = np.abs(np.linalg.norm(_next_xy(b) - target, axis=1) - 0.45) > 1e-4
    np.testing.assert_array_equal(relabelled[keep].astype(np.float32), a.rewards[keep])
    env.close()
    with pytest.raises(BenchError, match="relabel"):
        collect_maze(task, 10, seed=0, relabel="goal")


def test_determinism() -> None:
    a = collect_maze("maze2d-umaze", 400, seed=1, n_envs=2)
    b = collect_maze("maze2d-umaze", 400, seed=1, n_envs=2)
    c = collect_maze("maze2d-umaze", 400, seed=2, n_envs=2)
    assert a.checksum() == b.checksum() != c.checksum()
    np.testing.assert_array_equal(a.extras["goals"], b.extras["goals"])


def test_chase_goals_wrapper() -> None:
    env = ChaseGoals(make_env("maze2d-umaze"), radius=0.1, relabel="current")
    assert env.observation_space.shape == (8,)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs[4:6], obs[6:8])  # 'current': the env's goal moves too
    np.testing.assert_array_equal(obs[4:6], env.unwrapped.goal)
    policy = WaypointPolicy(MazeGrid.from_env(env), noise_std=0.0, goal=CHASED)
    rng = np.random.default_rng(0)
    for _ in range(300):
        before = obs[6:8].copy()
        obs, reward, *_, info = env.step(policy(obs[None], rng)[0])
        if info.get("goal_resampled"):
            break
    assert info.get("goal_resampled")
    assert np.linalg.norm(obs[:2] - before) <= 0.1 and reward == 1.0  # scored at the old goal
    np.testing.assert_array_equal(obs[4:6], env.unwrapped.goal)
    np.testing.assert_array_equal(obs[6:8], env.unwrapped.goal)
    env.close()
    fixed = ChaseGoals(make_env("maze2d-umaze"), resample=False)
    obs, _ = fixed.reset(seed=0)
    np.testing.assert_array_equal(obs[6:8], obs[4:6])  # chases the target itself
    fixed.close()
    with pytest.raises(BenchError, match="maze"):
        ChaseGoals(gym.make("CartPole-v1"))
    with pytest.raises(BenchError, match="relabel"):
        ChaseGoals(make_env("maze2d-umaze"), relabel="chased")


def test_policy_needs_goal_observations(medium_grid) -> None:
    with pytest.raises(DataError, match="flatten_goal"):
        WaypointPolicy(medium_grid)(np.zeros((2, 4)), np.random.default_rng(0))
    with pytest.raises(DataError, match=r"goal at \[6:8\]"):
        WaypointPolicy(medium_grid, goal=CHASED)(np.zeros((2, 6)), np.random.default_rng(0))
    with pytest.raises(BenchError, match="noise_std"):
        WaypointPolicy(medium_grid, noise_std=-1.0)

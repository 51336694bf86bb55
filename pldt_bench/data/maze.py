"""Maze2D data the way D4RL made it: a scripted waypoint controller on PointMaze.

The tasks (``envs/maze2d.toml``) are D4RL's fixed-goal navigation: one goal per maze, at the G
cell of D4RL's maze strings, and a random start. D4RL's maze2d datasets were not made by a
learned policy but by a planner plus a PD controller (Fu et al. 2020,
d4rl/pointmaze/waypoint_controller.py and scripts/generation/generate_maze2d_datasets.py,
Farama-Foundation/D4RL) chasing goals that moved whenever reached, and their rewards were then
**relabelled** against the fixed evaluation target (scripts/relabel_maze2d_rewards.py: sparse
``||xy - target|| <= 0.5``, dense ``exp(-||xy - target||)``), which is what lets a
return-conditioned agent learn "reach G" by stitching pieces of those trajectories. This module
rebuilds that controller for gymnasium-robotics' PointMaze v3 and collects datasets with it:

- **Planning** (:class:`MazeGrid`): breadth-first search over the maze's open cells (4-neighbour
  moves) from the ball's cell to the goal's cell. D4RL ran 50 sweeps of Q-iteration on the same
  grid; both give a shortest path in cell moves (ties may be broken differently).
- **Waypoints** (:class:`WaypointController`): the centres of the cells on that path, each moved
  by U(-0.2, 0) per axis as D4RL does (``waypoint - uniform(size=2) * 0.2``; Minari's PointMaze
  scripts keep it), then the goal itself. The next waypoint is taken when the ball is within 0.1
  of the current one (D4RL's ``solve_thresh``). D4RL also required the per-step displacement to
  be under 0.1, which a ball of speed ≤ 5 and dt = 0.01 always is, so that test is left out.
  D4RL's last waypoint was the goal's cell centre; we steer to the goal's exact position, since
  PointMaze v3 places goals up to 0.25 from the centre (D4RL: 0.1).
- **Control**: ``a = clip(p·(waypoint − xy) + d·velocity, −1, 1)`` with D4RL's gains p = 10,
  d = −1. Exploration noise: D4RL's ``--noisy`` flag and Minari's PointMaze scripts add
  N(0, 0.5²) to each action, then clip (``noise_std``, default 0.5).
- **Chased goals** (:class:`ChaseGoals`): D4RL's data was one long stream in which the chased
  goal was moved to a uniformly drawn open cell (``MazeEnv.set_target()``) whenever the
  controller reached it (within 0.1). We collect fixed-length episodes of the task's
  ``max_episode_steps``, each from the env's reset (random start, the task's fixed target); the
  first chased goal is drawn at reset and each next one when the ball comes within 0.1 of it,
  uniformly over the open cells (the target's cell included, as D4RL's
  ``empty_and_goal_locations``) plus the env's own position noise, from the env's generator.
  The chased goal is stored in ``extras["goals"]``.
- **Labels** (``relabel``): ``"target"`` (default, D4RL's relabelling) leaves the env's goal at
  the fixed target, so every reward is the evaluation env's own (``compute_reward`` of the next
  position against the target: sparse within 0.45, gymnasium-robotics' radius, where D4RL's
  script used 0.5; dense exp(-distance)) and the observation's goal part
  ``[x, y, vx, vy, goal_x, goal_y]`` shows the target, exactly as the evaluation env does.
  ``"current"`` moves the env's goal with the chased one instead: the goal part and the reward
  then follow the chased goal (a goal-conditioned dataset, not D4RL's task). D4RL's relabelled
  ``rewards[t]`` scored ``obs[t]``; ours score the state after action t, like the env (D4RL
  issue #194).

D4RL's maze2d REF_MAX is this controller's mean return on evaluation episodes (fixed goal);
:func:`evaluate_controller` measures that protocol on our environment.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Sequence
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np

from pldt_bench.catalog import get_task
from pldt_bench.data import collect as _collect
from pldt_bench.data.episodes import EpisodeSet
from pldt_bench.errors import BenchError, DataError

if TYPE_CHECKING:
    from pldt_bench.catalog import TaskSpec

# D4RL d4rl/pointmaze/waypoint_controller.py: WaypointController(p_gain=10.0, d_gain=-1.0,
# solve_thresh=0.1) and the waypoint jitter `- np.random.uniform(size=(2,)) * 0.2`.
P_GAIN = 10.0
D_GAIN = -1.0
WAYPOINT_RADIUS = 0.1
WAYPOINT_JITTER = 0.2
# D4RL scripts/generation/generate_maze2d_datasets.py --noisy: `act + np.random.randn(2) * 0.5`;
# Minari's pointmaze/create_pointmaze_dataset.py adds the same noise to every action.
ACTION_NOISE_STD = 0.5
# Moving the goal once reached: D4RL's controller reports "done" within solve_thresh = 0.1.
GOAL_RADIUS = 0.1
# Observation layout of the `flatten_goal` wrapper; ChaseGoals appends the chased goal.
POS, VEL, GOAL = slice(0, 2), slice(2, 4), slice(4, 6)
CHASED = slice(6, 8)
# What the stored rewards and observed goal follow (see module docstring).
RELABEL_MODES = ("target", "current")
RELABEL = "target"

_MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))  # up, down, left, right in (row, col)


@dataclasses.dataclass(frozen=True, eq=False)
class MazeGrid:
    """A maze's open cells and the cell ↔ xy conversion of gymnasium-robotics' ``Maze``."""

    free: np.ndarray
    """(rows, cols) bool: True where the ball can be (maze_map cell is not 1)."""
    scaling: float
    """Cell side in simulation units (``maze_size_scaling``, 1 for PointMaze)."""
    x_center: float
    """``Maze.x_map_center``: x of the map's centre, the origin of the simulation."""
    y_center: float
    """``Maze.y_map_center``."""
    goal_cells: tuple[tuple[int, int], ...] = ()
    """(row, col) of the cells the map marks "g" or "c", among which gymnasium-robotics draws
    the goal at reset (the task's fixed target cell); empty when the map marks none."""
    _cells: list[tuple[int, int]] = dataclasses.field(init=False, repr=False)
    _index: dict[tuple[int, int], int] = dataclasses.field(init=False, repr=False)
    _next_hop: np.ndarray = dataclasses.field(init=False, repr=False)

    def __post_init__(self) -> None:
        cells = [tuple(c) for c in np.argwhere(self.free).tolist()]
        if not cells:
            raise DataError("the maze has no open cell; check its maze_map")
        index = {c: k for k, c in enumerate(cells)}
        # next_hop[g, c]: the cell index to move to from c on a shortest path to g (g itself at g;
        # -1 where g cannot be reached). BFS from every goal over the open cells.
        next_hop = np.full((len(cells), len(cells)), -1, dtype=np.int64)
        for g, goal in enumerate(cells):
            next_hop[g, g] = g
            queue = deque([goal])
            while queue:
                cur = queue.popleft()
                for dr, dc in _MOVES:
                    nb = (cur[0] + dr, cur[1] + dc)
                    k = index.get(nb)
                    if k is not None and next_hop[g, k] < 0:
                        next_hop[g, k] = index[cur]
                        queue.append(nb)
        object.__setattr__(self, "_cells", cells)
        object.__setattr__(self, "_index", index)
        object.__setattr__(self, "_next_hop", next_hop)

    @classmethod
    def from_maze(cls, maze: Any) -> MazeGrid:
        """From a gymnasium-robotics ``Maze`` (``env.unwrapped.maze``)."""
        cells = maze.maze_map
        free = np.array([[cell != 1 for cell in row] for row in cells], dtype=bool)
        goals = tuple(
            (i, j) for i, row in enumerate(cells) for j, c in enumerate(row) if c in ("g", "c")
        )
        return cls(free, float(maze.maze_size_scaling), float(maze.x_map_center),
                   float(maze.y_map_center), goals)  # fmt: skip

    @classmethod
    def from_env(cls, env: gym.Env) -> MazeGrid:
        """From a PointMaze environment, however wrapped."""
        maze = getattr(env.unwrapped, "maze", None)
        if maze is None:
            raise BenchError(
                f"{env.unwrapped.__class__.__name__} has no `maze`; the waypoint controller "
                "needs a gymnasium-robotics PointMaze environment"
            )
        return cls.from_maze(maze)

    @property
    def cells(self) -> list[tuple[int, int]]:
        """The open cells as (row, col), in row-major order."""
        return list(self._cells)

    def center(self, cell: Sequence[int]) -> np.ndarray:
        """(2,) xy of a cell's centre (``Maze.cell_rowcol_to_xy``)."""
        x = (cell[1] + 0.5) * self.scaling - self.x_center
        y = self.y_center - (cell[0] + 0.5) * self.scaling
        return np.array([x, y], dtype=np.float64)

    def cell(self, xy: np.ndarray | Sequence[float]) -> tuple[int, int]:
        """The open cell holding point `xy` (``Maze.cell_xy_to_rowcol``).

        A point on or past a wall's edge (the ball's centre can touch it only through contact
        softness) is given the nearest open cell, so planning always starts somewhere valid."""
        row = math.floor((self.y_center - xy[1]) / self.scaling)
        col = math.floor((xy[0] + self.x_center) / self.scaling)
        if (row, col) in self._index:
            return (row, col)
        centers = np.array([self.center(c) for c in self._cells])
        k = int(np.argmin(np.linalg.norm(centers - np.asarray(xy, dtype=np.float64), axis=1)))
        return self._cells[k]

    def path(self, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
        """Cells of a shortest path from `start` to `goal`: start excluded, goal included
        (empty when start == goal)."""
        index, cells = self._index, self._cells
        if start not in index or goal not in index:
            raise BenchError(f"cells {start} and {goal} must both be open cells of the maze")
        g, cur = index[goal], index[start]
        if self._next_hop[g, cur] < 0:
            raise DataError(f"goal cell {goal} cannot be reached from {start} in this maze")
        out = []
        while cur != g:
            cur = int(self._next_hop[g, cur])
            out.append(cells[cur])
        return out


class WaypointController:
    """D4RL's waypoint controller for one ball (see module docstring): plan, then PD-steer."""

    def __init__(
        self,
        grid: MazeGrid,
        *,
        p_gain: float = P_GAIN,
        d_gain: float = D_GAIN,
        waypoint_radius: float = WAYPOINT_RADIUS,
        waypoint_jitter: float = WAYPOINT_JITTER,
    ) -> None:
        self.grid = grid
        self.p_gain, self.d_gain = p_gain, d_gain
        self.waypoint_radius, self.waypoint_jitter = waypoint_radius, waypoint_jitter
        self.waypoints: list[np.ndarray] = []
        self.index = 0
        self.goal: np.ndarray | None = None
        self.last_position: np.ndarray | None = None

    def plan(self, position: np.ndarray, goal: np.ndarray, rng: np.random.Generator) -> None:
        """Waypoints from the ball's cell to the goal: jittered cell centres, then the goal."""
        cells = self.grid.path(self.grid.cell(position), self.grid.cell(goal))
        # D4RL: `waypoint - np.random.uniform(size=(2,)) * 0.2` for every waypoint but the goal.
        inner = [
            self.grid.center(c) - rng.uniform(size=2) * self.waypoint_jitter for c in cells[:-1]
        ]
        self.waypoints = [*inner, np.array(goal, dtype=np.float64)]
        self.index = 0
        self.goal = np.array(goal, dtype=np.float64)

    def action(
        self,
        position: np.ndarray,
        velocity: np.ndarray,
        goal: np.ndarray,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """(2,) action in [-1, 1] towards the current waypoint; replans when the goal changed or
        the ball jumped (an episode reset)."""
        jumped = (
            self.last_position is not None
            and np.linalg.norm(position - self.last_position) > 0.5 * self.grid.scaling
        )
        if self.goal is None or jumped or np.linalg.norm(goal - self.goal) > 1e-6:
            self.plan(position, goal, rng)
        self.last_position = np.array(position, dtype=np.float64)
        last = len(self.waypoints) - 1
        while (
            self.index < last
            and np.linalg.norm(self.waypoints[self.index] - position) <= self.waypoint_radius
        ):
            self.index += 1
        target = self.waypoints[self.index]
        action = self.p_gain * (target - position) + self.d_gain * velocity
        return np.clip(action, -1.0, 1.0)


class WaypointPolicy:
    """A batched :data:`~pldt_bench.data.collect.PolicyFn`: one controller per vector-env slot,
    plus D4RL's Gaussian action noise.

    Reads ``[x, y, vx, vy, ...]`` observations and steers to the goal at ``obs[goal]``: the
    ``flatten_goal`` goal part ``[4:6]`` on the evaluation env (the default), the chased goal
    ``[6:8]`` (:data:`CHASED`) on the collection env of :class:`ChaseGoals`."""

    def __init__(
        self,
        grid: MazeGrid,
        *,
        noise_std: float = ACTION_NOISE_STD,
        goal: slice = GOAL,
        **gains: float,
    ) -> None:
        if noise_std < 0:
            raise BenchError(f"noise_std must be >= 0, got {noise_std}")
        self.grid, self.noise_std, self.gains = grid, float(noise_std), gains
        self.goal = goal
        self.controllers: list[WaypointController] = []

    def __call__(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        width = max(6, self.goal.stop)
        if obs.ndim != 2 or obs.shape[1] != width:
            raise DataError(
                f"the waypoint controller reads [x, y, vx, vy, goal_x, goal_y] observations "
                f"({width} numbers with its goal at [{self.goal.start}:{self.goal.stop}]), got "
                f"shape {obs.shape}; build the env with the `flatten_goal` wrapper"
            )
        while len(self.controllers) < len(obs):
            self.controllers.append(WaypointController(self.grid, **self.gains))
        actions = np.stack(
            [
                c.action(o[POS], o[VEL], o[self.goal], rng)
                for c, o in zip(self.controllers[: len(obs)], obs, strict=True)
            ]
        )
        if self.noise_std > 0:
            # D4RL: noise added after the controller's clip, then clipped again.
            actions = np.clip(actions + self.noise_std * rng.standard_normal(actions.shape), -1, 1)
        return actions.astype(np.float32)


class ChaseGoals(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """The collection env of a Maze2D task: D4RL's moving goals for the controller to chase.

    Sits on top of the ``flatten_goal`` wrapper and appends the chased goal to its observation:
    ``[x, y, vx, vy, goal_x, goal_y, chased_x, chased_y]`` (8 numbers). A new chased goal is
    drawn at reset and whenever the ball ends a step within `radius` of it: a uniformly drawn
    open cell's centre (the target's cell included, as D4RL's ``set_target()``) plus the env's
    ``add_xy_position_noise``, all from the env's generator, so the env's reset seed fixes it.

    ``relabel="target"``: the env's goal stays the task's fixed target, so rewards,
    termination and ``[4:6]`` are the evaluation env's, untouched. ``relabel="current"``: the
    env's goal is moved with the chased goal (``[4:6]`` equals ``[6:8]``, and each reward is
    scored at the goal chased when the action was taken; the step that reaches a goal is scored
    at that goal, and the returned observation already shows the next). ``resample=False``: the
    chased goal is the env's goal and never moves (the controller chases the target).
    ``info["goal_resampled"]`` is True on a step that drew a new chased goal."""

    def __init__(
        self,
        env: gym.Env,
        radius: float = GOAL_RADIUS,
        relabel: str = RELABEL,
        resample: bool = True,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(
            self, radius=radius, relabel=relabel, resample=resample
        )
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        if not all(
            hasattr(base, a) for a in ("maze", "add_xy_position_noise", "update_target_site_pos")
        ):
            raise BenchError("ChaseGoals needs a gymnasium-robotics maze env (PointMaze)")
        if radius <= 0:
            raise BenchError(f"radius must be positive, got {radius}")
        self.radius = float(radius)
        self.relabel = _check_relabel(relabel)
        self.resample = bool(resample)
        self.grid = MazeGrid.from_env(env)
        self.chased = np.zeros(2, dtype=np.float64)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (8,), np.float64)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._check_layout(obs)
        obs = np.array(obs, dtype=np.float64)
        base: Any = self.env.unwrapped
        self.chased = self._draw() if self.resample else np.array(base.goal, dtype=np.float64)
        if self.relabel == "current":
            obs[GOAL] = self._move_env_goal()
        return np.concatenate([obs, self.chased]), info

    def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        obs = np.array(obs, dtype=np.float64)
        if (
            self.resample
            and not terminated
            and np.linalg.norm(obs[POS] - self.chased) <= self.radius
        ):
            self.chased = self._draw()
            if self.relabel == "current":
                obs[GOAL] = self._move_env_goal()
            info = {**info, "goal_resampled": True}
        return np.concatenate([obs, self.chased]), reward, terminated, truncated, info

    def _draw(self) -> np.ndarray:
        """A uniformly drawn open cell's centre plus the env's position noise."""
        base: Any = self.env.unwrapped
        cells = self.grid.cells
        cell = cells[int(base.np_random.integers(len(cells)))]
        return np.asarray(base.add_xy_position_noise(self.grid.center(cell)), dtype=np.float64)

    def _move_env_goal(self) -> np.ndarray:
        base: Any = self.env.unwrapped
        base.goal = self.chased.copy()
        base.update_target_site_pos()
        return self.chased

    def _check_layout(self, obs: np.ndarray) -> None:
        goal = cast(Any, self.env.unwrapped).goal
        if np.shape(obs) != (6,) or not np.allclose(obs[GOAL], goal):
            raise DataError(
                "ChaseGoals expects the `flatten_goal` observation [x, y, vx, vy, goal_x, "
                f"goal_y] with the env's goal at [4:6], got shape {np.shape(obs)}"
            )


def _check_relabel(relabel: str) -> str:
    if relabel not in RELABEL_MODES:
        raise BenchError(
            f"relabel must be one of {', '.join(map(repr, RELABEL_MODES))}, got {relabel!r}; "
            "'target' scores the task's fixed goal (D4RL), 'current' the chased goal"
        )
    return relabel


def maze_env_fns(
    task: TaskSpec | str,
    n_envs: int,
    *,
    resample_goals: bool = True,
    goal_radius: float = GOAL_RADIUS,
    relabel: str = RELABEL,
) -> list[_collect.EnvFn]:
    """Factories of the task's collection env: its evaluation env under :class:`ChaseGoals`
    (the evaluation protocol itself is the plain env, ``collect.task_env_fns``)."""
    _check_relabel(relabel)
    if n_envs < 1:
        raise BenchError(f"n_envs must be at least 1, got {n_envs}")

    def make() -> gym.Env:
        return ChaseGoals(_collect.make_env(task), goal_radius, relabel, resample_goals)

    return [make for _ in range(n_envs)]


def _grid_of(task: TaskSpec | str) -> tuple[MazeGrid, str]:
    env = _collect.make_env(task)
    try:
        return MazeGrid.from_env(env), str(cast(Any, env.unwrapped).reward_type)
    finally:
        env.close()


def collect_maze(
    task: TaskSpec | str,
    n_steps: int,
    seed: int,
    *,
    n_envs: int = _collect.DEFAULT_N_ENVS,
    noise_std: float = ACTION_NOISE_STD,
    goal_radius: float = GOAL_RADIUS,
    resample_goals: bool = True,
    relabel: str = RELABEL,
    progress: bool = False,
    desc: str = "waypoint",
) -> EpisodeSet:
    """A D4RL-style Maze2D dataset of `n_steps` transitions (see module docstring).

    Episodes last the task's ``max_episode_steps`` (truncated, never terminated: the tasks are
    continuing) except the budget-cut last ones. Observations are the evaluation env's
    ``[x, y, vx, vy, goal_x, goal_y]``; ``extras["goals"]`` (N, 2) is the goal each step's action
    chased. With ``relabel="target"`` the goal part is the fixed target and rewards score it;
    with ``"current"`` both follow the chased goal."""
    grid, reward_type = _grid_of(task)
    policy = WaypointPolicy(grid, noise_std=noise_std, goal=CHASED)
    fns = maze_env_fns(
        task, n_envs, resample_goals=resample_goals, goal_radius=goal_radius, relabel=relabel
    )
    meta = {
        "controller": "waypoint (D4RL d4rl/pointmaze/waypoint_controller.py, re-implemented)",
        "p_gain": P_GAIN,
        "d_gain": D_GAIN,
        "waypoint_radius": WAYPOINT_RADIUS,
        "waypoint_jitter": WAYPOINT_JITTER,
        "noise_std": float(noise_std),
        "goal_radius": float(goal_radius),
        "resample_goals": bool(resample_goals),
        "relabel": relabel,
        "reward_type": reward_type,
        "target_cells": [list(c) for c in grid.goal_cells],
    }
    ds = _collect.collect(fns, policy, n_steps, seed, progress=progress, metadata=meta, desc=desc)
    # (N, 8) -> the evaluation env's (N, 6) observations, plus the chased goals.
    goals = np.ascontiguousarray(ds.observations[:, CHASED])
    return dataclasses.replace(
        ds,
        observations=np.ascontiguousarray(ds.observations[:, :6]),
        final_observations=np.ascontiguousarray(ds.final_observations[:, :6]),
        extras=MappingProxyType({**ds.extras, "goals": goals}),
    )


def evaluate_controller(
    task: TaskSpec | str,
    n_episodes: int,
    seed: int,
    *,
    noise_std: float = 0.0,
    n_envs: int = 10,
) -> np.ndarray:
    """(n_episodes,) returns of the controller under the evaluation protocol: the task's own
    env (random start, the fixed target), ``max_episode_steps`` steps, the controller steering
    to the goal it observes.

    This is how D4RL's maze2d REF_MAX was obtained (the same controller on the evaluation env),
    so its normalised score is the one to compare with 100."""
    spec = get_task(task) if isinstance(task, str) else task
    n_envs = max(d for d in range(1, min(n_envs, n_episodes) + 1) if n_episodes % d == 0)
    policy = WaypointPolicy(_grid_of(spec)[0], noise_std=noise_std)
    fns = _collect.task_env_fns(spec, n_envs)
    ds = _collect.collect(fns, policy, n_episodes * spec.max_episode_steps, seed, desc="eval")
    if ds.n_episodes != n_episodes or np.any(ds.lengths != spec.max_episode_steps):
        raise DataError(
            f"expected {n_episodes} episodes of {spec.max_episode_steps} steps, got lengths "
            f"{sorted(set(ds.lengths.tolist()))}; is the task's env episodic (continuing_task)?"
        )
    return ds.returns


__all__ = [
    "ACTION_NOISE_STD",
    "CHASED",
    "GOAL_RADIUS",
    "RELABEL",
    "RELABEL_MODES",
    "ChaseGoals",
    "MazeGrid",
    "WaypointController",
    "WaypointPolicy",
    "collect_maze",
    "evaluate_controller",
    "maze_env_fns",
]

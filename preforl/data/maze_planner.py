"""A waypoint planner over a maze grid and a PD controller that follows it (D4RL's Maze2D scheme).

Planner. ``MazePlanner`` reads a gymnasium-robotics ``Maze`` (``env.unwrapped.maze``: the
``maze_map`` grid, 1 = wall, anything else free; ``cell_rowcol_to_xy`` / ``cell_xy_to_rowcol``).
For a goal cell it runs one breadth-first search over the 4-connected free cells (cached per goal
cell), which gives every cell's step distance to the goal and the next cell on a shortest path
(ties broken in the fixed order up, down, left, right). This is the grid Q-iteration of D4RL
with unit costs, solved exactly.

Controller. ``WaypointController`` drives the point mass through the centres of the planned
cells and then onto the (continuous) goal: the action is
``clip(kp * (target - position) + kd * velocity, -1, 1)`` with D4RL's gains kp = 10, kd = -1.
The waypoint advances to the next cell once the ball is within ``switch_radius`` (0.1, D4RL's
``solve_thresh``) of the current waypoint's centre. The controller replans from the ball's own
cell when the goal moves, or when the ball is no longer on or next to its waypoint's cell (noise
or a wall bounce pushed it off the path), so it never steers at a waypoint behind a wall.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["Cell", "KD", "KP", "MazePlanner", "SWITCH_RADIUS", "WaypointController"]

Cell = tuple[int, int]
_MOVES: tuple[Cell, ...] = ((-1, 0), (1, 0), (0, -1), (0, 1))  # up, down, left, right

KP = 10.0
KD = -1.0
SWITCH_RADIUS = 0.1


class MazePlanner:
    """Shortest paths between cells of a maze grid (see the module docstring)."""

    def __init__(self, maze: Any) -> None:
        self.maze = maze
        self.grid = np.array([[cell != 1 for cell in row] for row in maze.maze_map], dtype=bool)
        self._tables: dict[Cell, np.ndarray] = {}

    @property
    def free_cells(self) -> list[Cell]:
        return [(int(i), int(j)) for i, j in np.argwhere(self.grid)]

    def is_free(self, cell: Cell) -> bool:
        i, j = cell
        return 0 <= i < self.grid.shape[0] and 0 <= j < self.grid.shape[1] and bool(self.grid[i, j])

    def cell_of(self, xy: np.ndarray) -> Cell:
        i, j = self.maze.cell_xy_to_rowcol(np.asarray(xy, dtype=np.float64))
        return int(i), int(j)

    def center(self, cell: Cell) -> np.ndarray:
        return np.asarray(self.maze.cell_rowcol_to_xy(np.array(cell)), dtype=np.float64)

    def distances(self, goal: Cell) -> np.ndarray:
        """Steps from every cell to ``goal`` (-1 for walls and unreachable cells)."""
        if goal not in self._tables:
            if not self.is_free(goal):
                raise ValueError(f"goal cell {goal} is a wall or outside the maze")
            dist = np.full(self.grid.shape, -1, dtype=np.int64)
            dist[goal] = 0
            queue = deque([goal])
            while queue:
                i, j = queue.popleft()
                for di, dj in _MOVES:
                    nxt = (i + di, j + dj)
                    if self.is_free(nxt) and dist[nxt] < 0:
                        dist[nxt] = dist[i, j] + 1
                        queue.append(nxt)
            self._tables[goal] = dist
        return self._tables[goal]

    def next_cell(self, cell: Cell, goal: Cell) -> Cell:
        """The neighbour of ``cell`` one step closer to ``goal`` (``goal`` itself at the goal)."""
        dist = self.distances(goal)
        if not self.is_free(cell) or dist[cell] < 0:
            raise ValueError(f"no path from cell {cell} to {goal}")
        if cell == goal:
            return goal
        for di, dj in _MOVES:
            nxt = (cell[0] + di, cell[1] + dj)
            if self.is_free(nxt) and dist[nxt] == dist[cell] - 1:
                return nxt
        raise AssertionError("BFS table without a predecessor")  # pragma: no cover

    def path(self, start: Cell, goal: Cell) -> list[Cell]:
        """The cells from ``start`` to ``goal``, both included."""
        cells = [start]
        while cells[-1] != goal:
            cells.append(self.next_cell(cells[-1], goal))
        return cells


class WaypointController:
    """PD control along the planner's waypoints (see the module docstring)."""

    def __init__(self, maze: Any, *, kp: float = KP, kd: float = KD,
                 switch_radius: float = SWITCH_RADIUS) -> None:
        self.planner = maze if isinstance(maze, MazePlanner) else MazePlanner(maze)
        self.kp, self.kd, self.switch_radius = kp, kd, switch_radius
        self.reset()

    def reset(self) -> None:
        self._goal: np.ndarray | None = None
        self._waypoint: Cell | None = None

    def target(self, position: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The point the controller steers at now (a cell centre or the goal)."""
        planner = self.planner
        goal_cell = planner.cell_of(goal)
        here = planner.cell_of(position)
        if (self._goal is None or not np.array_equal(self._goal, goal) or self._waypoint is None
                or self._off_path(here)):
            self._goal = np.array(goal, dtype=np.float64)
            self._waypoint = planner.next_cell(here, goal_cell)
        while (self._waypoint != goal_cell and np.linalg.norm(
                planner.center(self._waypoint) - position) < self.switch_radius):
            self._waypoint = planner.next_cell(self._waypoint, goal_cell)
        if here == goal_cell:
            return np.asarray(goal, dtype=np.float64)
        return planner.center(self._waypoint)

    def _off_path(self, here: Cell) -> bool:
        assert self._waypoint is not None  # called once a waypoint is set
        wi, wj = self._waypoint
        return abs(here[0] - wi) + abs(here[1] - wj) > 1

    def action(self, observation: np.ndarray | Mapping[str, np.ndarray],
               goal: np.ndarray | None = None) -> np.ndarray:
        """The action for a PointMaze observation: the dict, or the 4-d ``observation`` array
        (x, y, vx, vy) with ``goal``."""
        if isinstance(observation, Mapping):
            goal = observation["desired_goal"]
            observation = observation["observation"]
        if goal is None:
            raise ValueError("pass the goal with an array observation")
        obs = np.asarray(observation, dtype=np.float64)
        position, velocity = obs[:2], obs[2:4]
        command = self.kp * (self.target(position, np.asarray(goal)) - position) + self.kd * velocity
        clipped: np.ndarray = np.clip(command, -1.0, 1.0)
        return clipped

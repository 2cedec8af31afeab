"""AntMaze mazes and the waypoint planner that Minari's AntMaze datasets were collected with.

A maze is a grid of cells in gymnasium-robotics' codes (``1`` wall, ``0`` free, ``"r"`` reset
cell, ``"g"`` goal cell, ``"c"`` both). `AntMaze` holds the map the data is generated in, the
evaluation map (one ``"r"``, one ``"g"``: D4RL's fixed evaluation start and goal) and the
AntMaze v4 id whose registration builds it; both maps go to ``gym.make(id, maze_map=...)``.

Built-in mazes (`builtin_maze`) are gymnasium-robotics' own maps, as Minari's AntMaze v1 data
used them: ``diverse`` the ``*_Diverse_GR`` maps (starts and goals drawn from their ``c``
cells; the U-maze has none, so every free cell), ``play`` the ``AntMaze_Medium-v4`` /
``AntMaze_Large-v4`` maps (no markers: every free cell; the U-maze's play map is Minari's
``umaze-v1`` one, goal (1, 1), start (3, 1)). Text files (`parse_maze_text`): ``#`` wall, ``.``
free, ``r`` reset, ``g`` goal, ``c`` both, ``R`` / ``G`` the evaluation start / goal (free cells
for generation; exactly one of each).

`MazeGrid` converts between cells ``(row, col)`` and MuJoCo XY exactly as gymnasium-robotics'
``Maze`` does (cell size 4 m for the ant, origin at the maze centre, rows grow towards -y).
`WaypointPlanner` holds breadth-first shortest paths between all free cells;
`WaypointFollower` steers a batch of ants through them as Minari's ``WaypointController``
does: head for the centre of the next cell on a shortest path, move on within 0.45 m of it
(later waypoints shifted by U(0, 0.2) m per axis towards -x, -y), and the goal itself once the
next cell is the goal's.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from mocapkit.errors import InputError, UsageError

ANT_CELL_SIZE = 4.0  # m: gymnasium-robotics' maze_size_scaling for AntMaze
MODES = ("diverse", "play")
BUILTIN_MAZES = ("umaze", "medium", "large")
WAYPOINT_THRESHOLD = 0.45  # m: Minari's WaypointController (also AntMaze's success radius)
WAYPOINT_JITTER = 0.2  # m: Minari's shift of every waypoint after the first

MazeMap = list[list[int | str]]

_FILE_CODES = {"#": 1, ".": 0, "r": "r", "g": "g", "c": "c", "R": 0, "G": 0}
# Minari's AntMaze v1 evaluation cells (D4RL's fixed start R and goal G) per built-in maze
_EVAL_CELLS = {"umaze": ((1, 3), (3, 3)), "medium": ((1, 1), (6, 6)), "large": ((1, 1), (7, 9))}
_UMAZE_PLAY_CELLS = ((3, 1), (1, 1))  # Minari's antmaze-umaze-v1: reset (3, 1), goal (1, 1)


@dataclass(frozen=True)
class AntMaze:
    """One maze to generate data in (see the module docstring)."""

    name: str  # umaze | medium | large, or the maze file's path
    mode: str  # diverse | play
    env_id: str  # the AntMaze v4 id gym.make builds it from (with maze_map=...)
    maze_map: MazeMap  # generation map, gymnasium-robotics codes
    eval_map: MazeMap  # one "r" and one "g"
    text: str | None = None  # the maze file's text (None for built-in mazes)

    @property
    def grid(self) -> MazeGrid:
        return MazeGrid(self.maze_map)

    def to_json(self) -> dict:
        return {"name": self.name, "mode": self.mode, "env_id": self.env_id,
                "maze_map": self.maze_map, "eval_map": self.eval_map, "text": self.text}


def resolve_maze(maze: str, mode: str) -> AntMaze:
    """``--maze umaze|medium|large|FILE`` in ``--mode diverse|play``."""
    if mode not in MODES:
        raise UsageError(f"--mode must be one of {', '.join(MODES)}, not {mode!r}")
    if maze in BUILTIN_MAZES:
        return builtin_maze(maze, mode)
    path = Path(maze)
    if not path.is_file():
        raise UsageError(f"--maze {maze!r} is neither {', '.join(BUILTIN_MAZES)} nor a maze file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, f"cannot read the maze file: {err}") from None
    return parse_maze_text(text, mode, source=str(path))


def builtin_maze(name: str, mode: str) -> AntMaze:
    """gymnasium-robotics' map ``name`` as Minari's AntMaze v1 datasets of ``mode`` used it."""
    from gymnasium_robotics.envs.maze import maps

    if name not in BUILTIN_MAZES:
        raise UsageError(f"unknown maze {name!r}: use one of {', '.join(BUILTIN_MAZES)}")
    base = {"umaze": maps.U_MAZE, "medium": maps.MEDIUM_MAZE, "large": maps.LARGE_MAZE}[name]
    if name == "umaze":
        env_id = "AntMaze_UMaze-v4"
        maze_map = with_cells(base, *_UMAZE_PLAY_CELLS) if mode == "play" else base
    else:
        title = name.capitalize()
        env_id = f"AntMaze_{title}_Diverse_GR-v4" if mode == "diverse" else f"AntMaze_{title}-v4"
        maze_map = getattr(maps, f"{name.upper()}_MAZE_DIVERSE_GR") if mode == "diverse" \
            else base
    return AntMaze(name, mode, env_id, copy.deepcopy(maze_map),
                   with_cells(base, *_EVAL_CELLS[name]))


def with_cells(base: MazeMap, reset: tuple[int, int], goal: tuple[int, int]) -> MazeMap:
    """``base`` with only free and wall cells, plus an ``r`` at ``reset`` and a ``g`` at
    ``goal``."""
    maze_map: MazeMap = [[1 if cell == 1 else 0 for cell in row] for row in base]
    maze_map[reset[0]][reset[1]] = "r"
    maze_map[goal[0]][goal[1]] = "g"
    return maze_map


# -- maze files -------------------------------------------------------------------------------
def parse_maze_text(text: str, mode: str, source: str = "<maze>") -> AntMaze:
    """A text maze (one row per line; see the module docstring) as an `AntMaze`; every problem
    is an `InputError` naming ``source`` and the line."""
    rows, lines = [], []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.rstrip()
        if not line:
            continue
        if rows and lines[-1] != number - 1:
            raise InputError(source, f"line {number}: a blank line inside the maze")
        if len(rows) and len(line) != len(rows[0]):
            raise InputError(source, f"line {number}: {len(line)} cells, line {lines[0]} has "
                                     f"{len(rows[0])} (every row needs the same length)")
        for column, char in enumerate(line, start=1):
            if char not in _FILE_CODES:
                raise InputError(source, f"line {number}, column {column}: {char!r} is not a "
                                         "cell (# wall, . free, r reset, g goal, c both, R / G "
                                         "evaluation start / goal)")
        rows.append(line)
        lines.append(number)
    if not rows:
        raise InputError(source, "line 1: no maze rows")
    height, width = len(rows), len(rows[0])
    span = f"lines {lines[0]}-{lines[-1]}"

    def at(cell: tuple[int, int]) -> str:
        return f"line {lines[cell[0]]}, column {cell[1] + 1}"

    for i, row in enumerate(rows):
        for j, char in enumerate(row):
            if (i in (0, height - 1) or j in (0, width - 1)) and char != "#":
                raise InputError(source, f"{at((i, j))}: the outer border must be walls (#)")
    cells = {char: [(i, j) for i, row in enumerate(rows) for j, c in enumerate(row) if c == char]
             for char in _FILE_CODES}
    if not any(cells[char] for char in _FILE_CODES if char != "#"):
        raise InputError(source, f"{span}: no free cell in the maze")
    for char, role in (("R", "start"), ("G", "goal")):
        if not cells[char]:
            raise InputError(source, f"{span}: no {char} cell (the evaluation {role}; exactly "
                                     "one R and one G are required)")
        if len(cells[char]) > 1:
            raise InputError(source, f"{at(cells[char][1])}: a second {char} cell (exactly one "
                                     "R and one G are required)")
    if mode == "play":
        goals = cells["g"] + cells["c"]
        if not goals:
            raise InputError(source, f"{span}: --mode play needs goal cells (g or c)")
        maze_map = [[1 if c == "#" else "g" if c in "gc" else 0 for c in row] for row in rows]
    else:
        maze_map = [[_FILE_CODES[c] for c in row] for row in rows]
    reset_cells, goal_cells = start_and_goal_cells(maze_map)
    component = MazeGrid(maze_map).reachable_from(cells["R"][0])
    for cell, what in ([(cells["G"][0], "G")] + [(c, "goal") for c in goal_cells]
                       + [(c, "start") for c in reset_cells]):
        if not component[cell]:
            raise InputError(source, f"{at(cell)}: this {what} cell cannot be reached from R")
    for goal in goal_cells:
        if all(cell == goal for cell in reset_cells):
            raise InputError(source, f"{at(goal)}: the only start cell is also a goal cell "
                                     "(AntMaze needs a start in another cell)")
    eval_map = [[1 if c == "#" else "r" if c == "R" else "g" if c == "G" else 0 for c in row]
                for row in rows]
    return AntMaze(source, mode, "AntMaze_UMaze-v4", maze_map, eval_map, text=text)


def start_and_goal_cells(maze_map: MazeMap) -> tuple[list[tuple[int, int]],
                                                     list[tuple[int, int]]]:
    """The cells AntMaze v4 draws starts and goals from, by gymnasium-robotics' rule: ``r`` /
    ``g`` cells plus ``c`` cells; without any marker every free cell is both; with only goal
    (only reset) markers every ``0`` cell is a start (goal)."""
    marked = {code: [(i, j) for i, row in enumerate(maze_map) for j, c in enumerate(row)
                     if c == code] for code in (0, "r", "g", "c")}
    resets, goals, both = marked["r"], marked["g"], marked["c"]
    if not resets and not goals and not both:
        both = marked[0]
    elif not resets and not both:
        resets = marked[0]
    elif not goals and not both:
        goals = marked[0]
    return resets + both, goals + both


# -- geometry and planning --------------------------------------------------------------------
class MazeGrid:
    """Cells <-> MuJoCo XY exactly as gymnasium-robotics' ``Maze`` (cell centres at
    ``x = (col + 0.5) s - W s / 2``, ``y = H s / 2 - (row + 0.5) s``, ``s`` = 4 m)."""

    def __init__(self, maze_map: Sequence[Sequence[int | str]], cell_size: float = ANT_CELL_SIZE):
        self.walls = np.array([[cell == 1 for cell in row] for row in maze_map], dtype=bool)
        self.height, self.width = self.walls.shape
        self.cell_size = float(cell_size)
        self.x_center = self.width / 2 * self.cell_size
        self.y_center = self.height / 2 * self.cell_size

    def cell_to_xy(self, cells: np.ndarray) -> np.ndarray:
        """(..., 2) int (row, col) -> (..., 2) float64 XY of the cell centres (m)."""
        cells = np.asarray(cells)
        x = (cells[..., 1] + 0.5) * self.cell_size - self.x_center
        y = self.y_center - (cells[..., 0] + 0.5) * self.cell_size
        return np.stack([x, y], axis=-1)

    def xy_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) XY (m) -> (..., 2) int64 (row, col) of the cell containing it."""
        xy = np.asarray(xy, dtype=np.float64)
        row = np.floor((self.y_center - xy[..., 1]) / self.cell_size)
        col = np.floor((xy[..., 0] + self.x_center) / self.cell_size)
        return np.stack([row, col], axis=-1).astype(np.int64)

    def reachable_from(self, cell: tuple[int, int]) -> np.ndarray:
        """(H, W) bool: the free cells connected to ``cell`` through free neighbours."""
        from scipy import ndimage

        labels, _ = ndimage.label(~self.walls)  # 4-connectivity
        return (labels == labels[cell]) & ~self.walls


class WaypointPlanner:
    """Shortest paths between all free cells of a maze (breadth-first: every move to one of the
    4 neighbouring free cells costs 1, as Minari's Q-iteration over the grid).

    ``index`` (H, W) int: a free cell's number, -1 for walls; ``distance`` (n, n): moves between
    free cells (inf when unconnected); ``next_index`` (n, n): for (goal, cell) the neighbour of
    ``cell`` one move closer to ``goal`` (``goal`` itself at the goal; -1 when unconnected);
    ties go to the first neighbour in the order up, down, left, right.
    """

    def __init__(self, maze_map: Sequence[Sequence[int | str]]):
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import shortest_path

        self.grid = MazeGrid(maze_map)
        free = ~self.grid.walls
        self.cells = np.argwhere(free)  # (n, 2) row-major
        n = len(self.cells)
        self.index = np.full(free.shape, -1, dtype=np.int64)
        self.index[free] = np.arange(n)
        self._padded_index = np.pad(self.index, 1, constant_values=-1)  # outside: -1
        grid = self.grid
        self._flip = np.array([-1.0, 1.0])
        self._shift = np.array([grid.y_center, grid.x_center]) + grid.cell_size
        self._last = np.array(self._padded_index.shape) - 1
        neighbours = np.full((n, 4), -1, dtype=np.int64)
        for k, (di, dj) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
            i, j = self.cells[:, 0] + di, self.cells[:, 1] + dj
            inside = (i >= 0) & (i < free.shape[0]) & (j >= 0) & (j < free.shape[1])
            neighbours[inside, k] = self.index[i[inside], j[inside]]
        self.neighbours = neighbours
        rows, cols = np.nonzero(neighbours >= 0)
        graph = coo_matrix((np.ones(len(rows)), (rows, neighbours[rows, cols])), shape=(n, n))
        self.distance = shortest_path(graph.tocsr(), unweighted=True, directed=False)
        # via[goal, cell, k]: moves to goal from neighbour k of cell (inf where there is none)
        via = np.where(neighbours[None] >= 0, self.distance[:, np.maximum(neighbours, 0)], np.inf)
        best = np.argmin(via, axis=-1)  # first minimum: up, down, left, right
        next_index = np.take_along_axis(neighbours[None].repeat(n, 0), best[..., None],
                                        axis=-1)[..., 0]
        next_index[~np.isfinite(self.distance)] = -1
        next_index[np.arange(n), np.arange(n)] = np.arange(n)
        self.next_index = next_index

    def cell_index(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) XY (m) -> (N,) the free-cell number of the cell each lies in (-1: a wall or
        outside the maze)."""
        # (row, col) + 1 of the border-padded index: ((y_c - y) // s + 1, (x + x_c) // s + 1)
        rc = ((xy[:, ::-1] * self._flip + self._shift) // self.grid.cell_size).astype(np.int64)
        rc = np.minimum(np.maximum(rc, 0), self._last)
        return self._padded_index[rc[:, 0], rc[:, 1]]

    def path(self, start: tuple[int, int], goal: tuple[int, int]) -> np.ndarray:
        """(K, 2) cells from ``start`` to ``goal`` inclusive on a shortest path; ValueError when
        either is a wall or they are not connected."""
        a, b = self.index[tuple(start)], self.index[tuple(goal)]
        if a < 0 or b < 0 or not np.isfinite(self.distance[b, a]):
            raise ValueError(f"no path from {tuple(start)} to {tuple(goal)}")
        path = [a]
        while path[-1] != b:
            path.append(self.next_index[b, path[-1]])
        return self.cells[path]


class WaypointFollower:
    """Waypoints for ``n`` ants at once (Minari's ``WaypointController``, vectorised).

    Per ant: a goal cell and XY, and a target cell on a shortest path to it. `waypoints` moves
    the target on when the ant is within ``threshold`` m of the target's waypoint, re-plans
    when the desired goal moves (a new episode, or AntMaze's ``reset_target``) or the ant
    strays more than one cell from its target, and returns each ant's waypoint.
    """

    def __init__(self, planner: WaypointPlanner, n: int, threshold: float = WAYPOINT_THRESHOLD,
                 jitter: float = WAYPOINT_JITTER):
        self.planner, self.threshold, self.jitter = planner, float(threshold), float(jitter)
        self.goal_xy = np.full((n, 2), np.inf)  # inf: re-plan at the next call
        self.goal = np.zeros(n, dtype=np.int64)
        self.target = np.zeros(n, dtype=np.int64)
        self.waypoint = np.zeros((n, 2))
        self.cell = np.full(n, -1, dtype=np.int64)  # the ant's cell at the last call
        self.heading_for_goal = np.zeros(n, dtype=bool)  # target == goal

    def waypoints(self, achieved: np.ndarray, desired: np.ndarray,
                  jitter: np.ndarray) -> np.ndarray:
        """(n, 2) waypoint XY for ants at ``achieved`` (n, 2) heading for ``desired`` (n, 2);
        ``jitter`` (n, 2) U(0, 1) samples, used (x ``self.jitter``) where a target moves on."""
        planner = self.planner
        cell = planner.cell_index(achieved)
        fresh = None
        if (desired != self.goal_xy).any():  # a new goal: re-plan from the ant's cell
            replan = (desired != self.goal_xy).any(axis=1) & (cell >= 0)
            self.goal[replan] = planner.cell_index(desired[replan])
            self.goal_xy[replan] = desired[replan]
            fresh = replan
        if (cell != self.cell).any():  # only a new cell can take the ant off its path
            stray = (cell >= 0) & (planner.distance[cell, self.target] > 1)
            fresh = stray if fresh is None else fresh | stray
            self.cell = cell
        if fresh is not None and fresh.any():
            self._set_target(fresh, planner.next_index[self.goal[fresh], cell[fresh]], None)
        offset = self.waypoint - achieved
        advance = (np.einsum("ij,ij->i", offset, offset) <= self.threshold ** 2) & \
            ~self.heading_for_goal
        if fresh is not None:
            advance &= ~fresh
        if advance.any():
            self._set_target(advance, planner.next_index[self.goal[advance], self.target[advance]],
                             jitter[advance] * self.jitter)
        return self.waypoint.copy()

    def _set_target(self, rows: np.ndarray, target: np.ndarray, shift: np.ndarray | None) -> None:
        self.target[rows] = target
        xy = self.planner.grid.cell_to_xy(self.planner.cells[target])
        if shift is not None:
            xy = xy - shift
        at_goal = target == self.goal[rows]
        xy[at_goal] = self.goal_xy[rows][at_goal]
        self.waypoint[rows] = xy
        self.heading_for_goal[rows] = at_goal

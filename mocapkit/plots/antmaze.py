"""Figures of offline datasets: `plot_antmaze_dataset` draws an imported AntMaze dataset's maze
with every episode's XY path, so its coverage can be seen at a glance.

Drawn with matplotlib's Agg canvas (no display, no global pyplot state).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mocapkit.errors import InputError
from mocapkit.fileio import atomic_path
from mocapkit.offline.maze import MazeGrid
from mocapkit.shards.dataset import Dataset


def antmaze_maps(dataset: Dataset) -> tuple[list, list | None]:
    """(generation maze map, evaluation maze map or None) from an imported AntMaze dataset's
    Minari env specs (InputError when the dataset records none)."""
    metadata = dataset.manifest.config.get("minari_metadata", {})
    maps = []
    for key in ("env_spec", "eval_env_spec"):
        spec = metadata.get(key)
        maps.append((spec.get("kwargs") or {}).get("maze_map") if isinstance(spec, dict)
                    else None)
    if maps[0] is None:
        raise InputError(dataset.root, "the dataset's Minari env spec has no maze_map to draw")
    return maps[0], maps[1]


def plot_antmaze_dataset(dataset: Dataset | str | Path, out_png: str | Path,
                         dpi: int = 120) -> Path:
    """Draw the maze (walls, the evaluation start R and goal G when recorded) and every
    episode's path (``achieved_goal``, one colour per episode, a dot at its start, a cross at
    its goal) into ``out_png``; returns the path."""
    if not isinstance(dataset, Dataset):
        dataset = Dataset.open(dataset)
    maze_map, eval_map = antmaze_maps(dataset)
    paths, goals, reached = [], [], 0
    for clip in dataset.iter_clips(["achieved_goal", "desired_goal", "infos.success"]):
        paths.append(np.asarray(clip.arrays["achieved_goal"], dtype=np.float64))
        goals.append(np.asarray(clip.arrays["desired_goal"][0], dtype=np.float64))
        reached += bool(np.any(clip.arrays["infos.success"][1:]))
    source = dataset.manifest.config.get("minari_dataset_id", dataset.root.name)
    steps = sum(len(p) - 1 for p in paths)
    return plot_maze_paths(maze_map, paths, goals, out_png, eval_map=eval_map, dpi=dpi,
                           title=f"{source}: {len(paths)} episodes, {steps:,} steps, {reached} "
                                 "reached their goal")


def plot_maze_paths(maze_map: list, paths: list[np.ndarray], goals: list[np.ndarray],
                    out_png: str | Path, eval_map: list | None = None, title: str = "",
                    dpi: int = 120) -> Path:
    """The maze of ``maze_map`` (walls; the start R and goal G of ``eval_map``) with XY
    ``paths`` ((T, 2) m each, one colour per path, a dot at its start) and their ``goals`` (a
    cross each) into ``out_png``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    grid = MazeGrid(maze_map)
    width, height = grid.width * grid.cell_size, grid.height * grid.cell_size
    figure = Figure(figsize=(min(12.0, 0.6 * grid.width + 2), min(10.0, 0.6 * grid.height + 1.5)))
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    half = grid.cell_size / 2
    for (row, col) in np.argwhere(grid.walls):
        x, y = grid.cell_to_xy(np.array([row, col]))
        axes.add_patch(Rectangle((x - half, y - half), grid.cell_size, grid.cell_size,
                                 color="#9a7b5f", linewidth=0))
    colours = _episode_colours(len(paths))
    axes.add_collection(LineCollection(paths, colors=colours, alpha=0.7,
                                       linewidths=0.6 if len(paths) > 20 else 1.5))
    if paths:
        axes.scatter([p[0, 0] for p in paths], [p[0, 1] for p in paths], s=8, c=colours,
                     marker="o", label="episode start", zorder=3)
        goal_xy = np.stack(goals)
        axes.scatter(goal_xy[:, 0], goal_xy[:, 1], s=20, c=colours, marker="x",
                     label="episode goal", zorder=3)
    if eval_map is not None:
        for code, marker, colour, label in (("r", "^", "#1b9e3a", "evaluation start R"),
                                            ("g", "*", "#d62728", "evaluation goal G")):
            cells = np.array([(i, j) for i, row in enumerate(eval_map)
                              for j, cell in enumerate(row) if cell == code])
            if len(cells):
                xy = grid.cell_to_xy(cells)
                axes.scatter(xy[:, 0], xy[:, 1], s=160, marker=marker, c=colour,
                             edgecolors="black", label=label, zorder=4)
    axes.set_xlim(-width / 2, width / 2)
    axes.set_ylim(-height / 2, height / 2)
    axes.set_aspect("equal")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    axes.set_title(title, fontsize=10)
    axes.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    figure.tight_layout()
    out_png = Path(out_png)
    with atomic_path(out_png) as tmp:
        figure.savefig(tmp, format="png", dpi=dpi, bbox_inches="tight")
    return out_png


def _episode_colours(count: int) -> np.ndarray:
    from matplotlib import colormaps

    return colormaps["viridis"](np.linspace(0.0, 1.0, max(count, 1)))[:count]
